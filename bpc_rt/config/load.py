"""Read a YAML file into a validated :class:`Config`, or raise ConfigError with every problem."""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import ConfigError
from ._yaml import MAX_FILE_BYTES, parse_yaml
from .model import Config
from .schema import _MISSING, build


#: a normalised step of this or more diverges (normalised LMS converges for 0 < step < 2)
NORMALIZED_STEP_MAX = 2.0


def _cross_checks(cfg: Config, errors: list[str]) -> None:
    """Checks between fields, once every field is well-typed and in range."""
    g = cfg.geometry
    if g.source_radius <= g.sphere_radius:
        errors.append(f"geometry.source_radius: must be larger than geometry.sphere_radius "
                      f"({g.sphere_radius} m), got {g.source_radius}")
    if g.mic_layout == "paper" and g.n_mics != 30:
        errors.append(f"geometry.mic_layout: 'paper' is the paper's 30-microphone layout, "
                      f"but geometry.n_mics is {g.n_mics}; use 'rings' or 'fibonacci'")
    if g.mic_layout == "rings" and g.n_mics < g.n_rings:
        errors.append(f"geometry.n_rings: {g.n_rings} rings need at least as many mics, "
                      f"got geometry.n_mics = {g.n_mics}")
    if g.primary.position is not None:
        r = math.sqrt(sum(v * v for v in g.primary.position))
        if r <= g.sphere_radius:
            errors.append(f"geometry.primary.position: the primary source must be outside the "
                          f"microphone sphere (radius {g.sphere_radius} m), got r = {r:.3g} m")
    elif g.primary.distance <= g.sphere_radius:
        errors.append(f"geometry.primary.distance: must be larger than geometry.sphere_radius "
                      f"({g.sphere_radius} m), got {g.primary.distance}")
    names = [m.name for m in g.interior_mics]
    for i, m in enumerate(g.interior_mics):
        if m.radius_fraction >= 1.0:
            errors.append(f"geometry.interior_mics[{i}].radius_fraction: must be < 1 "
                          f"(inside the sphere), got {m.radius_fraction}")
        if names.count(m.name) > 1 and names.index(m.name) == i:
            errors.append(f"geometry.interior_mics[{i}].name: {m.name!r} used twice")
    if g.groups is not None:
        _group_checks(g, errors)
    _audio_checks(cfg, errors)
    _multirate_checks(cfg, errors)
    _delay_checks(cfg, errors)
    if cfg.control.normalized and not cfg.control.step < NORMALIZED_STEP_MAX:
        errors.append(f"control.step: {cfg.control.step:g} is a normalised step of "
                      f"{NORMALIZED_STEP_MAX:g} or more, where normalised LMS cannot converge "
                      f"(it must lie in (0, {NORMALIZED_STEP_MAX:g}); 0.01-0.3 is usual)")
    if cfg.control.variant == "fd-block" and cfg.control.parallel:
        errors.append("control.parallel: the fd-block variant runs on one thread; "
                      "set control.parallel: false (or control.variant: block)")
    f = cfg.simulate.freq
    if f.fmax < f.fmin:
        errors.append(f"simulate.freq.fmax: must be >= simulate.freq.fmin ({f.fmin}), "
                      f"got {f.fmax}")
    if cfg.acoustics.ir_taps > cfg.acoustics.ir_fft_size:
        errors.append(f"acoustics.ir_taps: must be <= acoustics.ir_fft_size "
                      f"({cfg.acoustics.ir_fft_size}), got {cfg.acoustics.ir_taps}")
    _placeholder_checks(cfg, errors)


#: what a template leaves for the user to fill in (configs/lab-30x30.yaml)
PLACEHOLDER = "FILL IN"


def _placeholder_checks(cfg: Config, errors: list[str]) -> None:
    """A template's ``FILL IN`` left in any text field is an error naming the field."""
    from .schema import to_plain

    def walk(v, path):
        if isinstance(v, str) and PLACEHOLDER.lower() in v.lower():
            hint = ("a substring of the card's name: `bpc-rt devices` lists them"
                    if path == "audio.device" else "the value this set-up needs")
            errors.append(f"{path}: still the template's placeholder {v!r}; fill in {hint}")
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{path}.{k}" if path else str(k))
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                walk(x, f"{path}[{i}]")
    walk(to_plain(cfg), "")


def _channels_text(chans) -> str:
    """Channel numbers (from 1) as a user writes them: ``3, 7, 13-30``."""
    chans = sorted(set(chans))
    runs: list[str] = []
    i = 0
    while i < len(chans):
        j = i
        while j + 1 < len(chans) and chans[j + 1] == chans[j] + 1:
            j += 1
        runs.append(str(chans[i]) if i == j else f"{chans[i]}-{chans[j]}")
        i = j + 1
    shown = ", ".join(runs[:8])
    return shown + (" ..." if len(runs) > 8 else "")


def _group_checks(g, errors: list[str]) -> None:
    """Every mic and every source in exactly one group; one line per kind of mistake."""
    n = g.n_mics
    # error mics: the sphere's, a second layer's, and the interior mics weighted into the error
    n_err_all = (n * (2 if getattr(g, "double_layer", None) is not None else 1)
                 + sum(1 for m in g.interior_mics if getattr(m, "weight", 0) > 0))
    beyond_of: dict[str, dict[int, list[int]]] = {}
    lines: list[str] = []
    for kind in ("mics", "sources"):
        limit = n_err_all if kind == "mics" else n
        seen: dict[int, int] = {}
        beyond: dict[int, list[int]] = {}
        twice: dict[int, list[int]] = {}
        for gi, grp in enumerate(g.groups):
            for v in getattr(grp, kind):
                if v >= limit:
                    beyond.setdefault(gi, []).append(v + 1)
                elif v in seen:
                    twice.setdefault(gi, []).append(v + 1)
                else:
                    seen[v] = gi
        beyond_of[kind] = beyond
        for gi, chans in twice.items():
            first = seen[chans[0] - 1]
            lines.append(f"geometry.groups[{gi}].{kind}: channel {_channels_text(chans)} "
                         f"is already in group {first}")
        missing = [s + 1 for s in range(n) if s not in seen]
        if missing and not beyond and not twice:
            lines.append(f"geometry.groups: {kind} {_channels_text(missing)} are in no group "
                         f"(every mic and every source belongs to exactly one group)")

    def where(beyond, kind):
        return (f"geometry.groups[{next(iter(beyond))}].{kind}" if len(beyond) == 1
                else f"geometry.groups.{kind}")

    def chans(beyond):
        return _channels_text([c for cs in beyond.values() for c in cs])

    bm, bs = beyond_of["mics"], beyond_of["sources"]
    if bm and bm == bs:   # the same mistake twice (groups left from another set-up): one line
        errors.append(f"{where(bm, 'mics')} and .sources: channel {chans(bm)} does not exist "
                      f"(there are {n})" + (f", in groups {sorted(bm)}" if len(bm) > 1 else ""))
    else:
        for kind, b in (("mics", bm), ("sources", bs)):
            if b:
                errors.append(f"{where(b, kind)}: channel {chans(b)} does not exist "
                              f"(there are {n})"
                              + (f", in groups {sorted(b)}" if len(b) > 1 else ""))
    errors.extend(lines)


PEAK_MARGIN_TAPS = 2  # the main peak and the next tap of its fractional-delay sinc


def _delay_checks(cfg: Config, errors: list[str]) -> None:
    """On the loopback card, every path's main peak must lie inside the models.

    The latest main peak is the loop delay (latency_blocks * block +
    converter_delay) plus the longest flight, (sphere_radius + source_radius)
    / c * fs; it must come PEAK_MARGIN_TAPS before the end of the model
    (control.path_taps) and of the plant (acoustics.ir_taps).
    """
    if cfg.audio.backend != "loopback":
        return
    g, lb = cfg.geometry, cfg.loopback
    c = min(cfg.acoustics.speed_of_sound, lb.plant_speed_of_sound or math.inf)
    flight = (g.sphere_radius + g.source_radius) / c * cfg.fs
    loop = lb.latency_blocks * cfg.audio.block + lb.converter_delay
    if cfg.ratio > 1:   # card samples to control samples, and the chain's delay
        from ..multirate import chain_for
        try:
            chain_s = chain_for(cfg).delay_s
        except ConfigError:
            return                              # said by _multirate_checks
        loop = math.ceil(loop / cfg.ratio + chain_s * cfg.fs)
    if not math.isfinite(flight) or flight > 1e9:
        errors.append(f"geometry.source_radius: {g.source_radius:g} m puts the sources "
                      f"{flight:.3g} samples of flight away; no model holds that")
        return
    peak = math.ceil(loop + flight)
    taps = cfg.control.path_taps
    if peak + PEAK_MARGIN_TAPS > taps:
        errors.append(f"control.path_taps: {taps} taps cannot hold the paths, whose main peaks "
                      f"come up to {peak} samples late (loop delay loopback.latency_blocks x "
                      f"audio.block + loopback.converter_delay"
                      f"{' at the control rate, plus the chain' if cfg.ratio > 1 else ''} = "
                      f"{loop}, plus {flight:.1f} "
                      f"of flight); use at least {peak + PEAK_MARGIN_TAPS}")
    plant_peak = math.ceil(lb.converter_delay / cfg.ratio + flight)
    if plant_peak + PEAK_MARGIN_TAPS > cfg.acoustics.ir_taps:
        errors.append(f"acoustics.ir_taps: {cfg.acoustics.ir_taps} taps cannot hold the "
                      f"plant's paths, whose main peaks come {plant_peak} samples late "
                      f"(loopback.converter_delay + flight); use at least "
                      f"{plant_peak + PEAK_MARGIN_TAPS}")


def _standard_layout_checks(cfg: Config, errors: list[str]) -> None:
    """An empty map takes the standard layout (see bpc_rt.plan): it must fit the card too."""
    g, a = cfg.geometry, cfg.audio
    M = 30 if g.mic_layout == "paper" else g.n_mics
    Q = len(g.interior_mics)
    if not a.inputs.error_mics and a.channels_in is not None:
        top = M + 1 + (Q if not a.inputs.interior_mics else 0)
        if top > a.channels_in:
            errors.append(f"audio.channels_in: {a.channels_in} channels, but the standard "
                          f"layout (audio.inputs left empty) uses inputs 1-{top}: the "
                          f"reference, {M} error mics and {Q} interior mics; map them in "
                          f"audio.inputs")
    if not a.outputs.sources and a.channels_out is not None:
        top = M + (1 if a.outputs.primary is None else 0)
        if top > a.channels_out:
            errors.append(f"audio.channels_out: {a.channels_out} channels, but the standard "
                          f"layout (audio.outputs left empty) uses outputs 1-{top}; map them "
                          f"in audio.outputs")


def _multirate_checks(cfg: Config, errors: list[str]) -> None:
    """A card rate other than the control rate: a chain that can be designed."""
    if cfg.audio.fs is None or cfg.audio.fs == cfg.fs:
        return
    from ..multirate import band_top, design_chain
    try:
        design_chain(cfg.card_fs, cfg.fs, band_top(cfg), passband_hz=cfg.audio.passband_hz,
                     block=cfg.audio.block, control_block=cfg.audio.control_block)
    except ConfigError as exc:
        errors.extend(exc.errors)


def _audio_checks(cfg: Config, errors: list[str]) -> None:
    g, a, sig, ctl = cfg.geometry, cfg.audio, cfg.signal, cfg.control
    n_int = len(g.interior_mics)
    ins, outs = a.inputs, a.outputs
    n_err = g.n_mics * (2 if g.double_layer is not None else 1)
    if ins.error_mics and len(ins.error_mics) != n_err:
        errors.append(f"audio.inputs.error_mics: {len(ins.error_mics)} channels for "
                      f"{n_err} error mics (geometry.n_mics = {g.n_mics}"
                      + (", twice with geometry.double_layer)" if g.double_layer else ")"))
    if any(m.weight > 0 for m in g.interior_mics) and ins.error_mics and \
            not ins.interior_mics:
        errors.append("geometry.interior_mics: a mic with a weight is an error mic too: give "
                      "its channel in audio.inputs.interior_mics")
    if g.double_layer is not None and g.double_layer.radius == g.sphere_radius:
        errors.append("geometry.double_layer.radius: must differ from geometry.sphere_radius")
    if ins.interior_mics and len(ins.interior_mics) != n_int:
        errors.append(f"audio.inputs.interior_mics: {len(ins.interior_mics)} channels for "
                      f"{n_int} geometry.interior_mics")
    if outs.sources and len(outs.sources) != g.n_mics:
        errors.append(f"audio.outputs.sources: {len(outs.sources)} channels for "
                      f"{g.n_mics} secondary sources")
    for side, roles in (("inputs", (("reference", (ins.reference,)),
                                    ("error_mics", ins.error_mics),
                                    ("interior_mics", ins.interior_mics))),
                        ("outputs", (("sources", outs.sources), ("primary", (outs.primary,))))):
        used: dict[int, str] = {}
        for role, chans in roles:
            for ch in chans:
                if ch is None:
                    continue
                if ch in used:
                    errors.append(f"audio.{side}.{role}: channel {ch + 1} is already "
                                  f"audio.{side}.{used[ch]}")
                else:
                    used[ch] = role
        count = "channels_in" if side == "inputs" else "channels_out"
        limit = getattr(a, count)
        if limit is not None and used and max(used) >= limit:
            ch = max(used)
            errors.append(f"audio.{side}.{used[ch]}: channel {ch + 1} is beyond "
                          f"audio.{count} = {limit}")
    _standard_layout_checks(cfg, errors)
    nyq = cfg.fs / 2.0
    if sig.kind == "tone" and sig.frequency_hz >= nyq:
        errors.append(f"signal.frequency_hz: must be below fs/2 = {nyq:g} Hz, "
                      f"got {sig.frequency_hz}")
    if sig.kind == "noise":
        lo, hi = sig.band_hz
        if not (0.0 <= lo < hi):
            errors.append(f"signal.band_hz: must be [low, high] with 0 <= low < high, "
                          f"got {[lo, hi]}")
        elif hi > nyq:
            errors.append(f"signal.band_hz: upper edge {hi:g} Hz is above fs/2 = {nyq:g} Hz")
    if sig.kind == "wav":
        if sig.wav is None:
            errors.append("signal.wav: required when signal.kind is 'wav'")
        elif not Path(sig.wav).is_file():
            errors.append(f"signal.wav: no such file: {sig.wav}")
    if sig.reference == "input" and ins.reference is None and ins.error_mics:
        errors.append("signal.reference: 'input' needs audio.inputs.reference (a channel)")
    fl = cfg.loopback.faults
    for name in ("swap_mics", "swap_sources", "dead_mics", "dead_sources", "flip_mics",
                 "flip_sources"):
        chans = getattr(fl, name)
        if name.startswith("swap") and len(chans) not in (0, 2):
            errors.append(f"loopback.faults.{name}: name two channels, got {len(chans)}")
        bad = [c + 1 for c in chans if c >= g.n_mics]
        if bad:
            errors.append(f"loopback.faults.{name}: channel {bad[0]} does not exist "
                          f"(there are {g.n_mics})")
    for i, ev in enumerate(fl.events):
        where = f"loopback.faults.events[{i}]"
        if ev.kind in ("stall", "step_spike"):
            continue
        count = g.n_mics    # sources are homothetic to the mics: as many
        if ev.channel is None:
            errors.append(f"{where}.channel: {ev.kind} needs the channel it hits")
        elif ev.channel >= count:
            errors.append(f"{where}.channel: {ev.channel + 1} does not exist (there are "
                          f"{count})")
    if any(ev.kind == "stall" and ev.duration_s is None for ev in fl.events):
        errors.append("loopback.faults.events: a stall needs duration_s")
    idf = cfg.identify
    if idf.excitation == "sweep" and not (0 < idf.sweep_band_hz[0] < idf.sweep_band_hz[1]
                                          <= cfg.fs / 2):
        errors.append(f"identify.sweep_band_hz: must be 0 < start < end <= fs/2, "
                      f"got {list(idf.sweep_band_hz)}")
    if ctl.duration_s and ctl.off_s + ctl.fade_s + ctl.measure_s > ctl.duration_s:
        errors.append(f"control.duration_s: {ctl.duration_s:g} s is shorter than "
                      f"off_s + fade_s + measure_s = "
                      f"{ctl.off_s + ctl.fade_s + ctl.measure_s:g} s")


def validate_data(data, source: str | None = None) -> Config:
    """Plain data (as from YAML) to a Config; raise ConfigError listing every problem."""
    errors: list[str] = []
    cfg = build(Config, data, "", errors)
    if cfg is not _MISSING:
        _cross_checks(cfg, errors)
    if errors:
        raise ConfigError(errors, source)
    return cfg


def loads_config(text: str, source: str | None = None) -> Config:
    """Parse YAML text into a validated Config."""
    return validate_data(parse_yaml(text, source), source)


def load_config(path) -> Config:
    """Read and validate a YAML configuration file."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ConfigError([f"{size} bytes is too large for a configuration file "
                               f"(at most {MAX_FILE_BYTES}); is it the right file?"], str(path))
        if path.is_dir():
            raise ConfigError([f"{path} is a directory, not a configuration file"])
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"no such file: {path}"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"cannot read {path}: {exc}"]) from None
    return loads_config(text, str(path))
