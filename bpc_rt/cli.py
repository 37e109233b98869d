"""The command line: ``bpc-rt SUBCOMMAND ...``; ``main(argv=None) -> int``."""

from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

from . import __version__
from .errors import EXIT_SOFTWARE, BpcError

PACKAGE_CONFIGS = Path(__file__).resolve().parent / "configs"


def _cmd_config_validate(args) -> int:
    from .config import load_config
    from .preflight import check_resources
    cfg = load_config(args.file)
    for command in ("control", "identify", "simulate freq"):
        check_resources(cfg, command)
    if cfg.geometry.positions_file:     # the measured positions, read and checked
        from .geometry import build_geometry
        from .positions import check_counts
        geo = build_geometry(cfg.geometry)
        check_counts(cfg, geo)
        for note in geo.notes:
            print(note)
    print("ok")
    return 0


def _cmd_simulate_freq(args) -> int:
    from .config import load_config
    from .modes.simulate_freq import run_freq_study, summary_table, write_freq_outputs
    from .preflight import check_finite_args, check_output_dir, check_resources
    cfg = load_config(args.config)
    check_finite_args(beta=args.beta, fmin=args.fmin, fmax=args.fmax, fstep=args.fstep)
    check_output_dir(args.out, "--out")
    check_resources(cfg, "simulate freq", fmin=args.fmin, fmax=args.fmax, fstep=args.fstep)
    res = run_freq_study(cfg, beta=args.beta, fmin=args.fmin, fmax=args.fmax,
                         fstep=args.fstep, progress=True)
    paths = write_freq_outputs(res, args.out)
    g = res.geometry
    print(f"frequency-domain BPC: {g.n_mics} mics on r = {g.sphere_radius:g} m, "
          f"{g.n_sources} sources, {len(g.observation)} interior points, "
          f"beta = {res.beta:g}, c = {res.speed_of_sound:g} m/s, "
          f"{len(res.frequency_hz)} frequencies in {res.seconds:.2f} s")
    eig = ", ".join(f"{f:.1f}" for f in res.eigenfrequencies_hz[:6])
    print(f"Dirichlet eigenfrequencies (Hz): {eig or 'none in range'}")
    print(summary_table(res))
    return _print_written(paths)


def _cmd_simulate_time(args) -> int:
    from .config import load_config
    from .modes.simulate_time import run_time_study, time_summary, write_time_outputs
    cfg = load_config(args.config)
    res = run_time_study(cfg, args.signal, fmin=args.fmin, fmax=args.fmax, fstep=args.fstep,
                         workers=args.workers, dask=args.dask, progress=True)
    paths = write_time_outputs(res, args.out)
    print(time_summary(res))
    return _print_written(paths)


def _print_written(paths: dict) -> int:
    for p in paths.values():
        print(f"wrote {p}")
    if "png" not in paths:
        print("no plot: matplotlib is not installed (pip install 'bpc-rt[plot]')",
              file=sys.stderr)
    return 0


def _default_config() -> Path:
    return PACKAGE_CONFIGS / "loopback.yaml"


def _duration_arg(v):
    from .errors import ConfigError
    if v is None:
        return None
    if not (v >= 0) or v == float("inf"):
        raise ConfigError([f"--duration: must be >= 0 seconds (0: until stopped), got {v}"])
    return v


def _realtime_kwargs(args, cfg, path) -> dict:
    """The checks before the stream and the keyword arguments that control and reproduce
    share (``run_control``'s)."""
    from .preflight import check_duration, check_output_file, check_resources
    check_duration(args.duration, cfg)
    if args.report:
        check_output_file(args.report, "--report")
    check_resources(cfg, "control", duration=args.duration)
    return dict(paths=args.paths, duration=_duration_arg(args.duration), report=args.report,
                state_dir=args.state_dir, warm_start=True if args.warm_start else None,
                config_path=path if args.config else None, force=args.force,
                trust_paths=args.trust_paths, accept_weak_paths=args.accept_weak_paths)


def _cmd_control(args) -> int:
    from .config import load_config
    from .modes.control import run_control
    path = Path(args.config) if args.config else _default_config()
    cfg = load_config(path)
    run_control(cfg, **_realtime_kwargs(args, cfg, path))
    return 0


def _identify_service(cfg, state_dir, config_path):
    from .modes.control import service_for
    return service_for(cfg, state_dir=state_dir, config_path=config_path)


def _cmd_identify(args) -> int:
    from .config import load_config
    from .modes.identify import run_identify
    path = Path(args.config) if args.config else _default_config()
    from .preflight import check_output_file, check_resources
    cfg = load_config(path)
    g = cfg.geometry
    n = 30 if g.mic_layout == "paper" else g.n_mics
    check_output_file(args.out or cfg.identify.out, "--out" if args.out else "identify.out",
                      need_bytes=3 * 8.0 * n * n * cfg.control.path_taps)
    if args.report:
        check_output_file(args.report, "--report")
    check_resources(cfg, "identify")
    run_identify(cfg, out=args.out, report=args.report, strict=args.strict,
                 sofa=args.sofa or None,
                 service=_identify_service(cfg, args.state_dir, path if args.config else None))
    return 0


def _cmd_run(args) -> int:
    """The service's ExecStart: the mode the config names."""
    from .config import load_config
    from .errors import PathModelError
    import os
    from .preflight import check_output_file, check_resources
    from .service.realtime import lock_memory, probe, summary
    path = Path(args.config)
    cfg = load_config(path)
    # every start says whether it has what a real card needs (docs/service.md)
    print(summary(probe(), locked=lock_memory() if cfg.audio.backend == "device" else None),
          flush=True)
    if args.report:
        check_output_file(args.report, "--report")
    check_resources(cfg, "identify" if cfg.mode == "identify" else "control")
    # under systemd, StateDirectory= names the state directory when the config does not
    args.state_dir = args.state_dir or cfg.service.state_dir or os.environ.get("STATE_DIRECTORY")
    if cfg.mode == "identify":
        from .modes.identify import previous_identification, run_identify
        done = previous_identification(args.state_dir, cfg) if args.state_dir else None
        if done:        # a one-shot: measured (or tried) once for this set-up
            from .service.notify import Notifier
            print(done, flush=True)
            Notifier().ready("identification: already done; nothing played")
            return 0
        run_identify(cfg, report=args.report, strict=False,
                     service=_identify_service(cfg, args.state_dir, path))
        return 0
    src = cfg.control.paths
    if src == "from-plant" and cfg.audio.backend != "loopback":
        raise PathModelError("control.paths: from-plant exists only on the loopback card; "
                             "run identification first (mode: identify) and name its file "
                             "here")
    if src != "from-plant" and not Path(src).is_file():
        raise PathModelError(f"control.paths: no secondary-path file {src}; run "
                             f"identification first (mode: identify, identify.out: {src})")
    # the service's picture at a signal stop: the unit's ExecStopPost (`bpc-rt plot`)
    kw = dict(report=args.report, state_dir=args.state_dir,
              warm_start=True if args.warm_start else None, config_path=path, force=args.force,
              plot_at_stop="later")
    if cfg.mode == "reproduce":
        from .modes.reproduce import run_reproduce
        if not cfg.reproduce.target:
            raise PathModelError("reproduce.target: mode reproduce needs a target file "
                                 "(bpc-rt target makes one)")
        run_reproduce(cfg, target=cfg.reproduce.target, **kw)
        return 0
    from .modes.control import run_control
    run_control(cfg, **kw)
    return 0


def _cmd_status(args) -> int:
    import json
    import os

    from .service.state import read_status
    from .service.status import format_status, judge
    sd = args.state_dir
    if sd is None and args.config:
        from .config import load_config
        sd = load_config(args.config).service.state_dir
    sd = sd or os.environ.get("STATE_DIRECTORY")
    if not sd:
        from .errors import ConfigError
        raise ConfigError(["--state-dir: which state directory? (or --config with "
                           "service.state_dir, or $STATE_DIRECTORY)"])
    if args.watch:
        from .live import watch_status
        return watch_status(sd)
    if args.serve:
        from .live import serve_status
        return serve_status(sd, args.serve)
    st, age = read_status(sd)
    running, why = judge(st, age)
    if args.json:
        print(json.dumps(dict(st, age_s=age, running=running, state_dir=str(sd)), indent=1))
    else:
        print(format_status(st, age, sd))
    if not running:
        print(f"bpc-rt status: {why}", file=sys.stderr)
        return 1
    return 0


def _cmd_plot(args) -> int:
    from .plots import draw_report
    report = args.report
    if report is None:
        import os
        sd = args.state_dir or os.environ.get("STATE_DIRECTORY")
        if not sd:
            from .errors import ConfigError
            raise ConfigError(["plot: which report? (REPORT, or --state-dir / "
                               "$STATE_DIRECTORY for its report.json)"])
        report = Path(sd.split(":")[0]) / "report.json"
    return draw_report(report, args.png, if_stale=args.if_stale)


def _cmd_doctor(args) -> int:
    from .service.doctor import UNIT_PATH, diagnose, format_findings
    found, path = diagnose(args.config, unit_path=args.unit or UNIT_PATH)
    print(format_findings(found, path))
    return 1 if any(f.level == "FAIL" for f in found) else 0


def _cmd_groups(args) -> int:
    from .modes import groups
    return (groups.cmd_check if args.groups_command == "check" else groups.cmd_suggest)(args)


def _cmd_reproduce(args) -> int:
    from .config import load_config
    from .modes.reproduce import run_reproduce
    path = Path(args.config) if args.config else _default_config()
    cfg = load_config(path)
    target = args.target or cfg.reproduce.target
    if not target:
        from .errors import ConfigError
        raise ConfigError(["--target: which target file? (or reproduce.target in the "
                           "config; make one with bpc-rt target)"])
    run_reproduce(cfg, target=target, **_realtime_kwargs(args, cfg, path))
    return 0


def _cmd_target(args) -> int:
    from .config import load_config
    from .geometry import build_geometry
    from .target import synthesise, write_target
    path = Path(args.config) if args.config else _default_config()
    cfg = load_config(path)
    geo = build_geometry(cfg.geometry)
    t = synthesise(cfg, geo, kind=args.kind, frequency=args.frequency,
                   direction=args.direction, position=args.position, level=args.level,
                   band=tuple(args.band) if args.band else None, duration_ms=args.duration_ms,
                   seconds=args.seconds, latency_samples=args.latency_samples)
    for p in write_target(args.out, t):
        print(f"wrote {p}")
    print(f"target: {t.meta['description']}; {t.mics.shape[0]} mics"
          + (f" + {t.interior.shape[0]} interior" if t.interior is not None else "")
          + f", {t.reference.shape[0] / t.fs:g} s at {t.fs:g} Hz (looped)")
    return 0


def _cmd_devices(args) -> int:
    from .audio.device import list_devices
    devs = list_devices()
    if args.json:
        import json
        print(json.dumps(devs, indent=1))
        return 0
    if not devs:
        print("no audio devices (PortAudio sees none)")
    for d in devs:
        print(f"{d['index']:3d}  {d['name']:<40.40s} {d['host_api']:<12.12s} "
              f"{d['inputs']:3d} in {d['outputs']:3d} out  {d['default_samplerate']:g} Hz")
    return 0


def _paths_args(p) -> None:
    p.add_argument("--trust-paths", action="store_true",
                   help="accept a paths file that lacks its metadata (fs, block, positions, "
                        "channel maps), unchecked")
    p.add_argument("--accept-weak-paths", action="store_true",
                   help="accept a paths file that identify marked weak (paths below their "
                        "gates, wiring findings)")


def _service_args(p) -> None:
    p.add_argument("--state-dir", help="checkpoints and the status file go here (overrides "
                                       "service.state_dir)")
    p.add_argument("--warm-start", action="store_true",
                   help="start from the newest checkpoint in the state directory that "
                        "matches this config and paths file")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bpc-rt",
        description="Real-time multichannel Boundary Pressure Control (FXLMS).")
    p.add_argument("--version", action="version", version=f"bpc-rt {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="show tracebacks on errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    pc = sub.add_parser("config", help="configuration files")
    csub = pc.add_subparsers(dest="config_command", metavar="ACTION")
    pv = csub.add_parser("validate", help="check a YAML file; print ok or every error")
    pv.add_argument("file")
    pv.set_defaults(func=_cmd_config_validate)

    ps = sub.add_parser("simulate", help="the paper's simulation studies")
    ssub = ps.add_subparsers(dest="simulate_command", metavar="STUDY")
    pf = ssub.add_parser("freq", help="frequency-domain optimal control (paper section 3.2)")
    pf.add_argument("--config", required=True, help="YAML configuration")
    pf.add_argument("--beta", type=float, help="regularisation (overrides simulate.freq.beta)")
    pf.add_argument("--fmin", type=float, help="Hz")
    pf.add_argument("--fmax", type=float, help="Hz")
    pf.add_argument("--fstep", type=float, help="Hz")
    pf.add_argument("--out", required=True, help="output folder for freq.json and freq.png")
    pf.set_defaults(func=_cmd_simulate_freq)
    pt = ssub.add_parser("time", help="time-domain FXLMS on the loopback engine (paper 3.3)")
    pt.add_argument("--config", required=True, help="YAML configuration")
    pt.add_argument("--signal", choices=("tone", "noise"), required=True,
                    help="tone: a sweep of tones; noise: one broadband run")
    pt.add_argument("--fmin", type=float, help="Hz (overrides simulate.time.fmin)")
    pt.add_argument("--fmax", type=float, help="Hz")
    pt.add_argument("--fstep", type=float, help="Hz")
    pt.add_argument("--workers", type=int, help="local processes (default: every core)")
    pt.add_argument("--dask", metavar="ADDRESS",
                    help="run the sweep on a Dask cluster (scheduler address, or 'local')")
    pt.add_argument("--out", required=True, help="output folder for time.json and time.png")
    pt.set_defaults(func=_cmd_simulate_time)

    pk = sub.add_parser("control", help="run the FXLMS control loop (default: the loopback "
                                         "simulation, configs/loopback.yaml)")
    pk.add_argument("--config", help="YAML configuration (default: the embedded loopback)")
    pk.add_argument("--paths", help="secondary-path file (overrides control.paths)")
    pk.add_argument("--duration", type=float,
                    help="seconds (overrides control.duration_s); 0: until SIGTERM/SIGINT")
    pk.add_argument("--report", help="write the report JSON here (and the weights beside it)")
    _paths_args(pk)
    _service_args(pk)
    pk.add_argument("--force", action="store_true",
                    help="run a grouping whose convergence margin is negative in the signal's "
                         "band (it will diverge)")
    pk.set_defaults(func=_cmd_control)

    pp = sub.add_parser("reproduce", help="drive the boundary pressure to a target (soundfield "
                                          "reproduction)")
    pp.add_argument("--config", help="YAML configuration (default: the embedded loopback)")
    pp.add_argument("--target", help="target file (.wav/.flac with its .json sidecar; "
                                     "overrides reproduce.target)")
    pp.add_argument("--paths", help="secondary-path file (overrides control.paths)")
    pp.add_argument("--duration", type=float, help="seconds; 0: until SIGTERM/SIGINT")
    pp.add_argument("--report", help="write the report JSON here")
    pp.add_argument("--force", action="store_true",
                    help="run a grouping whose convergence margin is negative")
    _paths_args(pp)
    _service_args(pp)
    pp.set_defaults(func=_cmd_reproduce)

    pg2 = sub.add_parser("target", help="synthesise a reproduction target for the geometry")
    pg2.add_argument("--config", help="YAML configuration (default: the embedded loopback)")
    pg2.add_argument("--kind", required=True, choices=["plane-wave", "point-source", "n-wave"])
    pg2.add_argument("--frequency", type=float, help="Hz: a tone (else band noise)")
    pg2.add_argument("--direction", type=float, nargs=2, metavar=("AZ", "EL"),
                     help="where a plane wave comes from, degrees (default: the primary's)")
    pg2.add_argument("--position", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="point source position, m (default: the primary's)")
    pg2.add_argument("--level", type=float, default=0.1,
                     help="peak (tone, N-wave) or rms (noise) at the centre")
    pg2.add_argument("--band", type=float, nargs=2, metavar=("LO", "HI"), help="Hz")
    pg2.add_argument("--duration-ms", type=float, default=100.0, help="N-wave length, ms")
    pg2.add_argument("--seconds", type=float, help="length of the (looped) table, s")
    pg2.add_argument("--latency-samples", type=float,
                     help="the card's loop delay in the target (default: the loopback's)")
    pg2.add_argument("--out", required=True, help="target file (.wav or .flac)")
    pg2.set_defaults(func=_cmd_target)

    pr = sub.add_parser("run", help="run the mode the config names (mode: identify | control "
                                    "| reproduce); the service's ExecStart")
    pr.add_argument("--config", required=True, help="YAML configuration")
    pr.add_argument("--report", help="write the report JSON here")
    pr.add_argument("--force", action="store_true",
                    help="control: run a grouping whose convergence margin is negative")
    _service_args(pr)
    pr.set_defaults(func=_cmd_run)

    pt = sub.add_parser("status", help="what a running controller is doing (its state "
                                       "directory's status file)")
    pt.add_argument("--state-dir", help="the controller's state directory (default: "
                                        "service.state_dir of --config, or $STATE_DIRECTORY)")
    pt.add_argument("--config", help="take the state directory from this config")
    pt.add_argument("--json", action="store_true", help="the status as JSON")
    pt.add_argument("--watch", action="store_true",
                    help="redraw the table about once a second until Ctrl-C")
    pt.add_argument("--serve", nargs="?", const="127.0.0.1:8765", metavar="[HOST:]PORT",
                    help="serve a live read-only page of the status (default "
                         "127.0.0.1:8765; GET/HEAD only) until Ctrl-C")
    pt.set_defaults(func=_cmd_status)

    pi = sub.add_parser("identify", help="measure the secondary paths into FIR filters")
    pi.add_argument("--config", help="YAML configuration (default: the embedded loopback)")
    pi.add_argument("--out", help="paths file (.npz; default identify.out)")
    pi.add_argument("--report", help="write the quality report JSON here")
    pi.add_argument("--strict", action="store_true",
                    help="a path below its gate or a wiring fault is an error (exit 1, "
                         "no paths file)")
    pi.add_argument("--sofa", action="store_true",
                    help="also write the paths as a SOFA file (AES69, GeneralFIR-E)")
    pi.add_argument("--state-dir", help="keep a status file here (overrides "
                                        "service.state_dir)")
    pi.set_defaults(func=_cmd_identify)

    pg = sub.add_parser("groups", help="will a grouping of sub-controllers converge?")
    gsub = pg.add_subparsers(dest="groups_command", metavar="ACTION")
    for name, hlp in (("check", "the convergence margin of a grouping over the band in use"),
                      ("suggest", "search a grouping with the largest worst-case margin")):
        pgc = gsub.add_parser(name, help=hlp)
        pgc.add_argument("--paths", required=True, help="secondary-path file (.npz)")
        pgc.add_argument("--config", help="YAML configuration: its groups, signal band and "
                                          "normalisation (default: the embedded loopback "
                                          "where the paths are of its size, else the paths "
                                          "file's groups over 0-fs/2)")
        pgc.add_argument("--band", type=float, nargs=2, metavar=("LO", "HI"),
                         help="band in Hz (overrides the signal's)")
        pgc.set_defaults(func=_cmd_groups)
    gsub.choices["check"].add_argument("--json", action="store_true")
    gsub.choices["check"].add_argument("--plot", help="PNG of the margin against frequency "
                                                      "(default: beside the paths file)")
    gsub.choices["suggest"].add_argument("--groups", type=int, required=True,
                                         help="how many groups")
    gsub.choices["suggest"].add_argument("--max-size", type=int,
                                         help="at most this many mics and sources per group")

    pl = sub.add_parser("plot", help="draw a control or reproduce report JSON as its PNG")
    pl.add_argument("report", nargs="?", help="report JSON (default: report.json of the "
                                             "state directory)")
    pl.add_argument("--png", help="PNG to write (default: beside the report)")
    pl.add_argument("--state-dir", help="the state directory whose report.json to draw "
                                        "(default: $STATE_DIRECTORY)")
    pl.add_argument("--if-stale", action="store_true",
                    help="only when the PNG is missing or older than the report; no report "
                         "is not an error (the service's ExecStopPost)")
    pl.set_defaults(func=_cmd_plot)

    pdr = sub.add_parser("doctor", help="check this PC for what the config needs, each "
                                        "finding with its fix (exit 0: nothing blocks a run)")
    pdr.add_argument("--config", help="YAML configuration (default: /etc/bpc-rt/lab.yaml if "
                                      "it exists, else the embedded loopback)")
    pdr.add_argument("--unit", help="the installed systemd unit (default: "
                                    "/etc/systemd/system/bpc-rt.service)")
    pdr.set_defaults(func=_cmd_doctor)

    pd = sub.add_parser("devices", help="list audio devices and their channel counts")
    pd.add_argument("--json", action="store_true")
    pd.set_defaults(func=_cmd_devices)

    # listed for --help; main() hands its arguments to the plant's own parser
    sub.add_parser("jack-plant", add_help=False,
                   help="play a config's simulated plant as a JACK client between a "
                        "controller's ports (JACK's dummy driver: a card with no hardware)")
    return p


def terminate_cleanly():
    """SIGTERM becomes SystemExit in the main thread, so that every ``with`` and ``finally``
    runs (the stream stopped, temporary files removed); only if nobody else handles it.

    Returns a function that puts the previous handler back.
    """
    import signal
    import threading
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL):
        return lambda: None

    def _raise(signum, frame):
        raise SystemExit(128 + signum)
    signal.signal(signal.SIGTERM, _raise)
    return lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["jack-plant"]:
        from .audio.jack_plant import main as jack_plant
        return jack_plant(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        sub = {"config": "config", "simulate": "simulate", "groups": "groups"}.get(args.command)
        if sub:
            parser.parse_args([sub, "--help"])
        parser.print_help()
        return 1
    restore = terminate_cleanly()
    try:
        return int(args.func(args) or 0)
    except BpcError as exc:
        if args.verbose:
            traceback.print_exc()
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a bug: say so, with the traceback
        traceback.print_exc()
        print(f"bpc-rt: unexpected error (a bug, please report it with the traceback "
              f"above): {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_SOFTWARE
    finally:
        restore()


def entry() -> None:
    """The ``bpc-rt`` command: :func:`main`, then leave without tearing the interpreter
    down (numba's and matplotlib's modules take about 0.6 s to unload, which a service's
    1 s stop cannot spare). Every file was written and closed by then."""
    import os
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if "bpc_rt.jitcache" in sys.modules:         # a temporary numba cache, if one was made
        sys.modules["bpc_rt.jitcache"].cleanup()
    os._exit(code)


if __name__ == "__main__":
    entry()
