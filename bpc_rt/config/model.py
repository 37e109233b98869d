"""The configuration model: frozen dataclasses, one per YAML section.

Channel numbers in YAML (groups, wiring) count from 1, as the paper and as
the labels on a sound card; arrays inside bpc-rt count from 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .schema import _MISSING, spec

MAX_CHANNEL = 8192  # channel numbers above this are a typo, not a card


def parse_indices(value, path: str, errors: list[str]):
    """Channel numbers from 1: a list of ints, or a string like ``"1-16"`` or ``"1-4, 9"``.

    Returns a tuple of 0-based indices.
    """
    items: list[int] = []
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if isinstance(value, str):
        for part in value.split(","):
            part = part.strip()
            if not part:
                continue
            try:
                if "-" in part:
                    a, b = (int(s) for s in part.split("-", 1))
                    if b < a:
                        raise ValueError
                    if b > MAX_CHANNEL:
                        errors.append(f"{path}: channel {b} is beyond the largest card "
                                      f"bpc-rt opens ({MAX_CHANNEL} channels)")
                        return _MISSING
                    items.extend(range(a, b + 1))
                else:
                    items.append(int(part))
                if len(items) > MAX_CHANNEL:
                    errors.append(f"{path}: more than {MAX_CHANNEL} channels")
                    return _MISSING
            except ValueError:
                errors.append(f"{path}: cannot read channel range {part!r} "
                              f"(write e.g. \"1-16\" or [1, 2, 3])")
                return _MISSING
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int):
                errors.append(f"{path}[{i}]: channel numbers are integers, got {v!r}")
                return _MISSING
            items.append(v)
    else:
        errors.append(f"{path}: must be a list of channel numbers or a range like \"1-16\", "
                      f"got {value!r}")
        return _MISSING
    if not items:
        errors.append(f"{path}: empty")
        return _MISSING
    low = [v for v in items if v < 1]
    if low:
        errors.append(f"{path}: channel numbers count from 1, got {low[0]}")
        return _MISSING
    high = [v for v in items if v > MAX_CHANNEL]
    if high:
        errors.append(f"{path}: channel {high[0]} is beyond the largest card bpc-rt opens "
                      f"({MAX_CHANNEL} channels)")
        return _MISSING
    if len(set(items)) != len(items):
        errors.append(f"{path}: channel listed twice")
        return _MISSING
    return tuple(v - 1 for v in items)


@dataclass(frozen=True)
class PrimaryConfig:
    """The primary (noise) source: spherical coordinates from the centre, or a position."""
    distance: float = spec(4.0, gt=0.0, doc="distance from the sphere's centre, m")
    azimuth_deg: float = spec(0.0, range=(-360.0, 360.0))
    elevation_deg: float = spec(0.0, range=(-90.0, 90.0))
    position: tuple[float, float, float] | None = spec(
        None, doc="[x, y, z] in m; overrides distance/azimuth/elevation")


@dataclass(frozen=True)
class InteriorMicConfig:
    """A microphone inside the sphere: observation only (weight 0), or also an error mic
    with this weight in the cost (a remedy for the interior Dirichlet resonances)."""
    name: str = spec()
    radius_fraction: float = spec(0.0, range=(0.0, 1.0), doc="distance from centre / radius")
    azimuth_deg: float = spec(0.0, range=(-360.0, 360.0))
    elevation_deg: float = spec(0.0, range=(-90.0, 90.0))
    weight: float = spec(0.0, range=(0.0, 100.0),
                         doc="its weight in the cost; 0: observation only")


@dataclass(frozen=True)
class DoubleLayerConfig:
    """A second, concentric layer of boundary mics: pressure and its normal derivative
    both controlled, which makes the interior problem unique (no Dirichlet resonance)."""
    radius: float = spec(gt=0.0, doc="radius of the second layer, m")


@dataclass(frozen=True)
class GroupConfig:
    """One block-diagonal sub-controller: its error mics and its sources (numbered from 1)."""
    mics: tuple[int, ...] = spec(parse=parse_indices)
    sources: tuple[int, ...] = spec(parse=parse_indices)


_DEFAULT_INTERIOR = (
    InteriorMicConfig(name="centre", radius_fraction=0.0),
    InteriorMicConfig(name="mid-radius", radius_fraction=0.5, azimuth_deg=90.0),
)


@dataclass(frozen=True)
class GeometryConfig:
    """Transducer layout: mics on a sphere, sources homothetic on a larger one."""
    sphere_radius: float = spec(0.30, gt=0.0, doc="radius of the microphone sphere, m")
    n_mics: int = spec(30, range=(1, 4096))
    mic_layout: Literal["paper", "rings", "fibonacci"] = spec(
        "paper", doc="paper: 30 mics on 8 rings; rings: n_rings rings; fibonacci: any count")
    n_rings: int = spec(8, range=(3, 512), doc="number of rings for the rings layout")
    source_radius: float = spec(0.60, gt=0.0, doc="radius of the source sphere, m")
    primary: PrimaryConfig = spec(PrimaryConfig())
    observation_points: int = spec(160, range=(1, 200000),
                                   doc="target size of the interior observation mesh")
    interior_mics: tuple[InteriorMicConfig, ...] = spec(_DEFAULT_INTERIOR)
    groups: tuple[GroupConfig, ...] | None = spec(
        None, doc="block-diagonal groups; null = one group of everything")
    double_layer: DoubleLayerConfig | None = spec(
        None, doc="a second layer of n_mics error mics at this radius (mics n_mics+1..2 n_mics)")
    positions_file: str | None = spec(
        None, doc="measured positions (CSV or YAML): mics, sources and interior mics; "
                  "what it gives replaces the formula (see bpc_rt/geometry.py)")
    positions_units: Literal["m", "cm", "mm"] = spec("m", doc="units of positions_file")
    positions_tolerance_m: float = spec(
        0.01, range=(0.0, 1.0), doc="a measured mic (source) farther than this off the mic "
                                    "(source) sphere is named in a warning; beyond 15 % of "
                                    "the radius a mic is refused")


@dataclass(frozen=True)
class AcousticsConfig:
    """Free-field propagation and the paper's impulse-response method."""
    speed_of_sound: float = spec(340.0, range=(100.0, 2000.0), doc="m/s")
    ir_fft_size: int = spec(8192, range=(64, 1 << 22), doc="frequency bins of the IFFT")
    ir_taps: int = spec(256, range=(1, 1 << 20), doc="taps kept of each impulse response")


@dataclass(frozen=True)
class FreqStudyConfig:
    """The paper's frequency-domain optimal-control study (section 3.2)."""
    fmin: float = spec(20.0, gt=0.0, doc="Hz")
    fmax: float = spec(1000.0, gt=0.0, doc="Hz")
    fstep: float = spec(1.0, gt=0.0, doc="Hz")
    beta: float = spec(0.9, range=(0.0, None), doc="Tikhonov regularisation")


@dataclass(frozen=True)
class TimeStudyConfig:
    """The paper's time-domain studies (section 3.3) on bpc-rt's own engine.

    Tones and noise run on the controller of ``control`` (its step, leakage,
    L and I); the noise study may set its own L, I and step (the paper: 90).
    """
    fmin: float = spec(200.0, gt=0.0, doc="first tone, Hz")
    fmax: float = spec(1000.0, gt=0.0, doc="last tone, Hz")
    fstep: float = spec(5.0, gt=0.0, doc="tone step, Hz")
    converge_samples: int = spec(8192, range=(1, 1 << 26),
                                 doc="per tone: samples of adaptation before the measure")
    measure_samples: int = spec(1000, range=(16, 1 << 24),
                                doc="per tone: the attenuation is averaged over these last "
                                    "samples")
    noise_converge_samples: int = spec(61440, range=(1, 1 << 28),
                                       doc="noise: samples of adaptation")
    noise_measure_samples: int = spec(16384, range=(256, 1 << 26),
                                      doc="noise: samples of the off and on measures")
    noise_band_hz: tuple[float, float] | None = spec(
        None, doc="noise band, Hz; null: signal.band_hz")
    noise_filter_taps: int | None = spec(None, range=(1, 1 << 16),
                                         doc="L for noise; null: control.filter_taps")
    noise_path_taps: int | None = spec(None, range=(1, 1 << 16),
                                       doc="I for noise; null: control.path_taps")
    noise_step: float | None = spec(None, gt=0.0, doc="alpha for noise; null: control.step")
    tone_groups: Literal["config", "full"] = spec(
        "config", doc="tones: the groups of geometry.groups, or one full controller (the "
                      "paper's pure-tone runs used a single 32x32 controller)")
    noise_groups: Literal["config", "full"] = spec(
        "config", doc="noise: the groups of geometry.groups, or one full controller")


@dataclass(frozen=True)
class SimulateConfig:
    freq: FreqStudyConfig = spec(FreqStudyConfig())
    time: TimeStudyConfig = spec(TimeStudyConfig())


def parse_channel(value, path: str, errors: list[str]):
    """One physical channel number from 1, or null; returned 0-based (or None)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        errors.append(f"{path}: must be a channel number (from 1) or null, got {value!r}")
        return _MISSING
    if value < 1:
        errors.append(f"{path}: channel numbers count from 1, got {value}")
        return _MISSING
    if value > MAX_CHANNEL:
        errors.append(f"{path}: channel {value} is beyond the largest card bpc-rt opens "
                      f"({MAX_CHANNEL} channels)")
        return _MISSING
    return value - 1


def parse_optional_indices(value, path: str, errors: list[str]):
    if value is None or value == []:
        return ()
    return parse_indices(value, path, errors)


@dataclass(frozen=True)
class InputMapConfig:
    """Physical input channels (from 1) by role."""
    reference: int | None = spec(None, parse=parse_channel,
                                 doc="channel that carries the reference, or null")
    error_mics: tuple[int, ...] = spec((), parse=parse_indices,
                                       doc="one channel per error mic, in mic order")
    interior_mics: tuple[int, ...] = spec((), parse=parse_optional_indices,
                                          doc="one channel per interior mic, in order")


@dataclass(frozen=True)
class OutputMapConfig:
    """Physical output channels (from 1) by role."""
    sources: tuple[int, ...] = spec((), parse=parse_indices,
                                    doc="one channel per secondary source, in source order")
    primary: int | None = spec(None, parse=parse_channel,
                               doc="channel that drives the primary source, or null")


@dataclass(frozen=True)
class AudioConfig:
    """The sound card: a real one (device) or the simulated one (loopback)."""
    backend: Literal["loopback", "device"] = spec("loopback")
    block: int = spec(32, range=(1, 8192), doc="samples per block (frames per callback), "
                                               "at the card's rate")
    fs: float | None = spec(None, range=(1.0, 384000.0),
                            doc="the card's rate, Hz, an integer multiple R of the control "
                                "rate fs (decimated and interpolated between them); null: fs")
    control_block: int | None = spec(
        None, range=(1, 8192), doc="multirate: samples per control block; null: block / R "
                                   "when R divides the block, else at most 2 ms (the "
                                   "outputs then wait one control block)")
    passband_hz: float | None = spec(None, gt=0.0,
                                     doc="multirate: the chain filters' passband edge, Hz "
                                         "(below fs / 2); null: 0.4 fs")
    device: str | int | None = spec(None, doc="device name (substring) or index; null: default")
    host_api: str | None = spec(None, doc="host API name (e.g. JACK, ALSA); null: any")
    latency: float | Literal["low", "high"] = spec("low", doc="PortAudio latency, s or low/high")
    channels_in: int | None = spec(None, range=(1, 1024),
                                   doc="input channels to open; null: the highest mapped")
    channels_out: int | None = spec(None, range=(1, 1024),
                                    doc="output channels to open; null: the highest mapped")
    inputs: InputMapConfig = spec(InputMapConfig())
    outputs: OutputMapConfig = spec(OutputMapConfig())


@dataclass(frozen=True)
class FaultEventConfig:
    """A fault the loopback card injects mid-run (see bpc_rt/audio/faults.py)."""
    kind: Literal["flip_source", "scale_source", "dead_mic", "clip_mic", "nan_burst",
                  "stall", "step_spike"] = spec()
    at_s: float = spec(0.0, range=(0.0, None), doc="stream time it starts, s")
    duration_s: float | None = spec(None, gt=0.0, doc="how long it lasts, s; null: to the end")
    channel: int | None = spec(None, parse=parse_channel,
                               doc="the source or mic it hits (from 1, in role order)")
    factor: float = spec(1.0, doc="scale_source: gain of the paths; step_spike: step factor")
    level: float = spec(0.01, gt=0.0, doc="clip_mic: the clipping level")


@dataclass(frozen=True)
class FaultsConfig:
    """Wiring faults of the loopback card, for testing identification's checks."""
    swap_mics: tuple[int, ...] = spec((), parse=parse_optional_indices,
                                      doc="two error mics (from 1) whose cables are swapped")
    swap_sources: tuple[int, ...] = spec((), parse=parse_optional_indices)
    dead_mics: tuple[int, ...] = spec((), parse=parse_optional_indices)
    dead_sources: tuple[int, ...] = spec((), parse=parse_optional_indices)
    flip_mics: tuple[int, ...] = spec((), parse=parse_optional_indices,
                                      doc="mics wired with reversed polarity")
    flip_sources: tuple[int, ...] = spec((), parse=parse_optional_indices)
    events: tuple[FaultEventConfig, ...] = spec((), doc="faults mid-run, on a schedule")


@dataclass(frozen=True)
class RoomConfig:
    """A shoebox room around the array (image sources by pyroomacoustics)."""
    dimensions: tuple[float, float, float] = spec((10.0, 7.0, 4.0), doc="room size x, y, z, m")
    array_position: tuple[float, float, float] = spec(
        (4.5, 3.3, 1.7), doc="where the mic sphere's centre sits in the room, m")
    absorption: float = spec(0.5, range=(0.01, 1.0),
                             doc="energy absorption of every wall (1: anechoic)")
    rt60: float | None = spec(None, gt=0.0, doc="reverberation time, s; overrides "
                                                "absorption (Sabine)")
    max_order: int = spec(3, range=(0, 50), doc="image-source order")


@dataclass(frozen=True)
class LoopbackConfig:
    """The simulated sound card: the free-field plant of the geometry."""
    latency_blocks: int = spec(1, range=(1, 64), doc="I/O latency of the card, in blocks")
    converter_delay: int = spec(16, range=(0, 4096),
                                doc="the converters' own delay, samples, in every path")
    snr_db: float | None = spec(40.0, range=(-20.0, 200.0),
                                doc="sensor SNR against the primary field at the mics; "
                                    "null: no noise")
    plant_speed_of_sound: float | None = spec(
        None, range=(100.0, 2000.0), doc="true plant's c (model mismatch); null: same as model")
    paced: bool = spec(False, doc="pace blocks to real time (else as fast as the CPU allows)")
    seed: int = spec(1, range=(0, None))
    plant_dtype: Literal["float32", "float64"] = spec(
        "float32", doc="the simulated plant's arithmetic: float32, as the card's samples "
                       "(rounding below 1e-6 of the signal), or float64")
    faults: FaultsConfig = spec(FaultsConfig())
    room: RoomConfig | None = spec(None, doc="a shoebox room; null: free field")


@dataclass(frozen=True)
class SignalConfig:
    """The primary signal, generated by bpc-rt; its command signal is the reference."""
    kind: Literal["tone", "noise", "wav"] = spec("tone")
    frequency_hz: float = spec(300.0, gt=0.0, doc="tone frequency")
    level: float = spec(0.5, gt=0.0, range=(None, 1.0), doc="peak (tone) or rms (noise)")
    band_hz: tuple[float, float] = spec((0.0, 1024.0), doc="noise band, Hz")
    wav: str | None = spec(None, doc="WAV file for kind: wav (first channel, looped)")
    seed: int = spec(7, range=(0, None))
    reference: Literal["internal", "input"] = spec(
        "internal", doc="internal: the command signal itself; input: read back from "
                        "audio.inputs.reference")


@dataclass(frozen=True)
class SafetyConfig:
    """The divergence detector (every block, in the engine) and what a trip does.

    Config can narrow these limits, never remove them: every one is finite and
    bounded."""
    short_s: float = spec(0.05, range=(0.005, 1.0), doc="short window of the error power, s")
    long_s: float = spec(1.0, range=(0.1, 30.0), doc="long window of the error power, s")
    mic_db: float = spec(30.0, range=(3.0, 60.0),
                         doc="trip when one mic's short-window power rises this far above "
                             "its control-off power")
    slow_db: float = spec(1.0, range=(-10.0, 20.0),
                          doc="trip when the long-window error power stays this far above "
                              "control off (0: louder than with no control at all) ...")
    slow_s: float = spec(3.0, range=(0.2, 30.0), doc="... for this long, s")
    clip_s: float = spec(0.05, range=(0.005, 0.5),
                         doc="trip when the limiter engages in every block for this long, s")
    weight_growth_db: float = spec(30.0, range=(5.0, 80.0),
                                   doc="trip when the weights' norm grows this far above its "
                                       "value at the best attenuation while the mics are not "
                                       "quieter than control off")
    output_growth_db: float = spec(
        3.0, range=(1.0, 9.0),
        doc="trip when the outputs' power, against the reference's, grows this far above its "
            "level at the best attenuation since the last trip ...")
    output_error_db: float = spec(2.0, range=(0.5, 20.0),
                                  doc="... while the attenuation has fallen this far below "
                                      "that best")
    on_trip: Literal["recover", "stop"] = spec(
        "recover", doc="recover: fade out, roll the weights back to the last good copy, "
                       "multiply the step by step_factor, resume; stop: end the run (exit 3)")
    step_factor: float = spec(0.5, range=(0.01, 1.0), doc="step multiplier after a trip")
    resume_s: float = spec(1.0, range=(0.1, 60.0), doc="muted time before resuming, s")
    max_trips: int = spec(3, range=(1, 100), doc="this many trips within trip_window_s "
                                                  "stop the run (exit 3)")
    trip_window_s: float = spec(600.0, range=(1.0, 86400.0))


@dataclass(frozen=True)
class ControlConfig:
    """The leaky FXLMS controller and the run."""
    paths: str = spec("from-plant", doc="secondary-path file (.npz), or from-plant (loopback)")
    path_taps: int = spec(200, range=(1, 1 << 16), doc="I, taps of each secondary-path model")
    filter_taps: int = spec(10, range=(1, 1 << 16), doc="L, taps of each control filter")
    step: float = spec(0.03, gt=0.0, doc="alpha (normalised: divided by the filtered-reference "
                                           "power of the group)")
    leakage: float = spec(1e-3, range=(0.0, None), doc="beta', leakage")
    normalized: bool = spec(True, doc="divide the step by the filtered-reference power")
    eps_rel: float = spec(0.01, gt=0.0, doc="normalised: floor of that power, relative to "
                                           "its nominal value for the primary signal")
    variant: Literal["sample", "block", "fd-block"] = spec(
        "sample", doc="sample: per-sample update (the paper's); block: weights frozen over "
                      "the block, one update per block; fd-block: the block update by FFTs "
                      "(serial; for long blocks and filters, e.g. 48 kHz)")
    parallel: bool = spec(False, doc="run the groups on separate cores")
    dtype: Literal["float64", "float32"] = spec("float64")
    duration_s: float = spec(20.0, range=(0.0, None),
                             doc="whole run, s (the CLI's --duration); 0: until a signal "
                                 "stops it")
    off_s: float = spec(2.0, gt=0.0, doc="control-off measurement, s")
    fade_s: float = spec(0.5, range=(0.0, None), doc="fade-in of the control outputs, s")
    measure_s: float = spec(4.0, gt=0.0, doc="control-on measurement at the end, s")
    output_limit: float = spec(1.0, gt=0.0, range=(None, 1.0),
                               doc="limiter: largest output sample (at most full scale, 1.0)")
    divergence_db: float = spec(20.0, range=(1.0, 40.0),
                                doc="trip if the short-window error power rises this far above "
                                    "control off")
    safety: SafetyConfig = spec(SafetyConfig())


@dataclass(frozen=True)
class IdentifyConfig:
    """Secondary-path identification: excitation, estimation and quality gates."""
    excitation: Literal["noise", "sequential", "sweep"] = spec(
        "noise", doc="noise: uncorrelated white noise on all sources at once; sequential: "
                     "white noise on one source at a time; sweep: exponential sweeps, one "
                     "source at a time")
    level: float = spec(0.1, gt=0.0, range=(None, 1.0), doc="rms (noise) or peak (sweep)")
    duration_s: float = spec(30.0, gt=0.0, doc="excitation time in all, s")
    repetitions: int = spec(2, range=(1, 64), doc="excitation repeated this many times")
    silence_s: float = spec(2.0, gt=0.0, doc="silence first, to measure the background")
    sweep_band_hz: tuple[float, float] = spec((10.0, 1000.0), doc="sweep start and end")
    out: str = spec("out/paths.npz", doc="where the paths go (the CLI's --out)")
    sofa: bool = spec(False, doc="also write a SOFA file (GeneralFIR-E) beside the .npz")
    min_snr_db: float = spec(20.0, doc="gate: each path's SNR against the background")
    max_repeat_db: float = spec(-20.0, doc="gate: misalignment between repetitions")
    max_residual_db: float = spec(-20.0, doc="gate: part of a mic's recording the model "
                                             "leaves unexplained")
    dead_db: float = spec(-30.0, doc="a channel this far below the median energy is dead")
    regularisation: float = spec(1e-6, range=(0.0, 1.0),
                                 doc="Tikhonov, relative to the excitation power")


@dataclass(frozen=True)
class ServiceConfig:
    """Life as a service: the state directory, checkpoints, warm start, status."""
    state_dir: str | None = spec(None, doc="checkpoints and the status file go here "
                                           "(the CLI's --state-dir); null: none")
    checkpoint_s: float = spec(60.0, range=(1.0, 86400.0),
                               doc="wall seconds between checkpoints of the weights")
    keep_checkpoints: int = spec(3, range=(1, 1000), doc="checkpoints kept")
    warm_start: bool = spec(False, doc="start from the newest matching checkpoint "
                                       "(the CLI's --warm-start)")
    status_s: float = spec(1.0, range=(0.1, 60.0), doc="wall seconds between status writes")


@dataclass(frozen=True)
class ReproduceConfig:
    """Soundfield reproduction: the target the boundary pressure is driven to."""
    target: str | None = spec(None, doc="target file (.wav/.flac + .json sidecar; the CLI's "
                                        "--target)")
    prewhiten_order: int = spec(
        8, range=(0, 256),
        doc="order of the linear-prediction filter that whitens the target's reference "
            "before it reaches the controller (0 = off): FXLMS converges at each frequency "
            "in proportion to the reference's power there, so a steep spectrum (an N-wave "
            "falls ~40 dB over 50-500 Hz) leaves the upper band ~100x slower")
    prewhiten_floor_db: float = spec(
        -40.0, range=(-120.0, -3.0),
        doc="the whitening's spectral floor, dB below the reference's strongest bin: "
            "how much a weak band may be raised at most")


@dataclass(frozen=True)
class Config:
    """A whole bpc-rt configuration file."""
    mode: Literal["identify", "control", "reproduce"] = spec(
        "control", doc="what `bpc-rt run` does: identify the paths, control (noise "
                       "cancellation), or reproduce a target")
    fs: float = spec(2048.0, range=(1.0, 384000.0),
                     doc="the control rate, Hz (the card's too unless audio.fs)")
    geometry: GeometryConfig = spec(GeometryConfig())
    acoustics: AcousticsConfig = spec(AcousticsConfig())
    simulate: SimulateConfig = spec(SimulateConfig())
    audio: AudioConfig = spec(AudioConfig())
    loopback: LoopbackConfig = spec(LoopbackConfig())
    signal: SignalConfig = spec(SignalConfig())
    control: ControlConfig = spec(ControlConfig())
    identify: IdentifyConfig = spec(IdentifyConfig())
    service: ServiceConfig = spec(ServiceConfig())
    reproduce: ReproduceConfig = spec(ReproduceConfig())

    @property
    def card_fs(self) -> float:
        """The card's rate, Hz (``audio.fs``, else ``fs``)."""
        return float(self.audio.fs or self.fs)

    @property
    def ratio(self) -> int:
        """``card_fs / fs``, rounded (the config's checks refuse a non-integer)."""
        return max(1, int(round(self.card_fs / self.fs)))

    @property
    def block(self) -> int:
        """The control-rate block (``audio.block`` at one rate; see
        :func:`bpc_rt.multirate.control_block_size`)."""
        if self.ratio == 1:
            return self.audio.block
        from ..multirate import control_block_size
        return control_block_size(self.audio.block, self.ratio, self.fs,
                                  self.audio.control_block)
