"""``bpc-rt doctor``: what a lab PC lacks for the config it is to run, each with its fix.

Every check gives one :class:`Finding`: ``ok``, ``warn`` (a run works, but worse)
or ``FAIL`` (a run would not start, or would not hold on a real card). The
command exits 0 only when nothing fails. It changes nothing: SCHED_FIFO is
tried and undone, nothing is written (a folder's rights are read, not tried).
"""

from __future__ import annotations

import grp
import os
import pwd
import stat
from dataclasses import dataclass
from pathlib import Path

from .. import __version__
from ..errors import BpcError

__all__ = ["Finding", "diagnose", "format_findings", "read_unit", "UNIT_PATH", "LAB_CONFIG"]

UNIT_PATH = Path("/etc/systemd/system/bpc-rt.service")
LAB_CONFIG = Path("/etc/bpc-rt/lab.yaml")


@dataclass(frozen=True)
class Finding:
    level: str          # "ok", "warn" or "FAIL"
    topic: str
    text: str
    fix: str = ""


_SHOWN = ("User", "LimitRTPRIO", "LimitMEMLOCK", "RestrictRealtime", "Environment",
          "CacheDirectory", "StateDirectory", "MainPID")


def _systemctl_show(name: str = "bpc-rt.service") -> dict[str, list[str]] | None:
    """The loaded unit's settings as systemd applies them (drop-ins included), or None
    (no systemd running here, or no such unit loaded)."""
    import shutil
    import subprocess
    if shutil.which("systemctl") is None or not Path("/run/systemd/system").is_dir():
        return None
    try:
        r = subprocess.run(["systemctl", "show", name, "-p", "LoadState",
                            *[a for k in _SHOWN for a in ("-p", k)]],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    out = {}
    for ln in r.stdout.splitlines():
        k, _, v = ln.partition("=")
        if v:
            out[k] = [v]
    return out if out.get("LoadState") == ["loaded"] else None


def read_unit(path, *, loaded: bool = False) -> dict[str, list[str]] | None:
    """A systemd unit's ``Key=value`` lines (every value of a repeated key, in order),
    or None when there is no such file. With ``loaded``, what a running systemd has
    loaded for it (drop-ins included) where it can say."""
    if loaded:
        shown = _systemctl_show(Path(path).name)
        if shown is not None:
            return shown
    try:
        lines = Path(path).read_text().splitlines()
    except OSError:
        return None
    out: dict[str, list[str]] = {}
    for ln in lines:
        ln = ln.strip()
        if not ln or ln[0] in "#;[" or "=" not in ln:
            continue
        k, v = ln.split("=", 1)
        out.setdefault(k.strip(), []).append(v.strip())
    return out


def _unit_env(unit) -> dict[str, str]:
    env = {}
    for v in (unit or {}).get("Environment", []):
        for item in v.split():
            if "=" in item:
                k, x = item.split("=", 1)
                env[k] = x.strip('"')
    return env


def _who_may(path: Path) -> str:
    """``owner:group mode`` of a file or folder, and who may read it."""
    st = path.stat()
    try:
        owner = pwd.getpwuid(st.st_uid).pw_name
    except KeyError:
        owner = str(st.st_uid)
    try:
        group = grp.getgrgid(st.st_gid).gr_name
    except KeyError:
        group = str(st.st_gid)
    mode = stat.S_IMODE(st.st_mode)
    readers = "anyone" if mode & 0o004 else f"group {group}" if mode & 0o040 else "its owner"
    return f"{owner}:{group} {mode:04o} (readable by {readers})"


# -- the checks --------------------------------------------------------------------------

def _config(path):
    from ..config import load_config
    from .state import config_digest
    try:
        cfg = load_config(path)
    except BpcError as exc:
        return None, [Finding("FAIL", "config", str(exc), "edit the file; "
                              "`bpc-rt config validate FILE` lists every error")]
    return cfg, [Finding("ok", "config", f"{path} is valid: mode {cfg.mode}, "
                         f"{cfg.audio.backend} backend, fs {cfg.fs:g} Hz (card "
                         f"{cfg.card_fs:g} Hz), block {cfg.audio.block}; config digest "
                         f"{config_digest(cfg)[:12]}")]


def _versions():
    from importlib.metadata import PackageNotFoundError, version
    have = []
    for name in ("numpy", "numba", "llvmlite", "scipy", "sounddevice"):
        try:
            have.append(f"{name} {version(name)}")
        except PackageNotFoundError:
            have.append(f"{name} missing")
    missing = [h for h in have if h.endswith("missing")]
    return [Finding("FAIL" if missing else "ok", "versions",
                    f"bpc-rt {__version__}; " + ", ".join(have),
                    "reinstall: make .venv/bin/.installed-run" if missing else "")]


def _realtime(cfg, unit, user):
    from .realtime import limit_text, probe
    out = []
    device = cfg is not None and cfg.audio.backend == "device"
    bad = "FAIL" if device else "warn"
    p = probe()
    if p["fifo"]:
        out.append(Finding("ok", "real-time (this process)",
                           f"SCHED_FIFO allowed (RLIMIT_RTPRIO {limit_text(p['rtprio'])}"
                           + (", CAP_SYS_NICE" if p["rtprio"] == 0 else "") + "); "
                           f"RLIMIT_MEMLOCK {limit_text(p['memlock'], size=True)}"))
    else:
        out.append(Finding("warn", "real-time (this process)",
                           f"SCHED_FIFO refused ({p['fifo_error']}; RLIMIT_RTPRIO "
                           f"{limit_text(p['rtprio'])}); RLIMIT_MEMLOCK "
                           f"{limit_text(p['memlock'], size=True)}",
                           "for runs outside the service: `@audio - rtprio 95` and "
                           "`@audio - memlock unlimited` in /etc/security/limits.d/"
                           "audio.conf, then log in again"))
    if unit is None:
        out.append(Finding(bad, f"real-time ({user})",
                           f"no unit {UNIT_PATH}: nothing grants the service real-time "
                           f"scheduling or the memory lock",
                           "install configs/systemd/bpc-rt.service (docs/service.md)"))
        return out
    rt = (unit.get("LimitRTPRIO") or [""])[-1]
    ml = (unit.get("LimitMEMLOCK") or [""])[-1]
    restrict = (unit.get("RestrictRealtime") or ["no"])[-1].lower() in ("yes", "true", "1")
    if rt in ("0", "") or restrict:
        why = "RestrictRealtime=yes" if restrict else f"LimitRTPRIO={rt or 'unset'}"
        out.append(Finding(bad, f"real-time ({user})", f"the unit gives no real-time "
                           f"priority ({why}): the audio thread can be pre-empted (xruns)",
                           "LimitRTPRIO=95 and no RestrictRealtime= in the unit"))
    else:
        out.append(Finding("ok", f"real-time ({user})", f"the unit gives LimitRTPRIO={rt}"))
    running = _running_limits(unit)
    if running is not None:
        pid, rt_now, ml_now = running
        short = rt_now in ("0", "") or ml_now != "unlimited"
        out.append(Finding(bad if short else "ok", f"real-time ({user}, running)",
                           f"the running service (pid {pid}) has RLIMIT_RTPRIO {rt_now or '?'}"
                           f", RLIMIT_MEMLOCK {ml_now or '?'}"
                           + (" although the unit asks for more (a container that may not "
                              "raise them, or a manager that could not)" if short else ""),
                           "run it where systemd may raise the limits (CAP_SYS_RESOURCE)"
                           if short else ""))
    if ml != "infinity":
        out.append(Finding(bad, f"memory lock ({user})", f"LimitMEMLOCK={ml or 'unset'}: "
                           f"bpc-rt locks its memory only when the limit is unlimited",
                           "LimitMEMLOCK=infinity in the unit"))
    else:
        out.append(Finding("ok", f"memory lock ({user})", "the unit gives "
                           "LimitMEMLOCK=infinity"))
    return out


def _running_limits(unit):
    """(pid, RLIMIT_RTPRIO, RLIMIT_MEMLOCK) of the running service, soft limits as
    /proc prints them, or None when it does not run (or /proc does not say)."""
    pid = (unit.get("MainPID") or ["0"])[-1]
    if pid in ("", "0"):
        return None
    try:
        lines = Path(f"/proc/{pid}/limits").read_text().splitlines()
    except OSError:
        return None
    soft = {ln[:26].strip(): ln[26:].split()[0] for ln in lines[1:] if len(ln) > 26}
    ml = soft.get("Max locked memory", "")
    return (pid, soft.get("Max realtime priority", ""),
            f"{int(ml) / 2 ** 20:g} MiB" if ml.isdigit() else ml)


def _audio_group(cfg, user):
    device = cfg is not None and cfg.audio.backend == "device"
    try:
        g = grp.getgrnam("audio")
    except KeyError:
        return [Finding("FAIL" if device else "warn", "audio group", "no group audio",
                        "install the sound packages (alsa-utils), or groupadd --system "
                        "audio")]
    out = []
    try:
        pw = pwd.getpwnam(user)
        member = user in g.gr_mem or pw.pw_gid == g.gr_gid
        out.append(Finding("ok" if member else ("FAIL" if device else "warn"), "audio group",
                           f"user {user} is " + ("" if member else "not ")
                           + "in group audio",
                           "" if member else f"usermod -aG audio {user}"))
    except KeyError:
        out.append(Finding("warn", "audio group", f"no user {user} (the service's)",
                           f"useradd --system --no-create-home --groups audio {user}"))
    snd = sorted(Path("/dev/snd").glob("*")) if Path("/dev/snd").is_dir() else []
    if device and not snd:
        out.append(Finding("warn", "sound devices", "no /dev/snd here (a container "
                           "without the card, or a JACK server elsewhere)",
                           "podman/docker run --device /dev/snd, or the JACK server's "
                           "socket"))
    elif snd:
        foreign = [p.name for p in snd if p.stat().st_gid != g.gr_gid]
        out.append(Finding("warn" if foreign else "ok", "sound devices",
                           f"{len(snd)} in /dev/snd" + (f", not of group audio: "
                                                        f"{', '.join(foreign[:4])}"
                                                        if foreign else ", group audio")))
    return out


def _governor():
    govs = {}
    for f in sorted(Path("/sys/devices/system/cpu").glob("cpu[0-9]*/cpufreq/scaling_governor")):
        try:
            govs.setdefault(f.read_text().strip(), []).append(f.parts[-3])
        except OSError:
            pass
    if not govs:
        return [Finding("ok", "CPU frequency", "no cpufreq governor (a virtual machine, or a "
                        "fixed clock)")]
    slow = {k: v for k, v in govs.items() if k != "performance"}
    text = ", ".join(f"{k} on {len(v)} CPU(s)" for k, v in govs.items())
    return [Finding("warn" if slow else "ok", "CPU frequency", f"governor {text}",
                    "cpupower frequency-set -g performance (a CPU that clocks down "
                    "between callbacks takes longer to run each)" if slow else "")]


def _uses_jack(cfg) -> bool:
    a = cfg.audio
    return a.backend == "device" and "jack" in str(a.host_api or "").lower()


def _jack(cfg, unit):
    if cfg is None or not _uses_jack(cfg):
        return []
    try:
        import jack
    except (ImportError, OSError) as exc:
        return [Finding("FAIL", "JACK server", f"the JACK-Client package or libjack is "
                        f"missing ({exc})", "make .venv/bin/.installed-run; apt-get install "
                        "jackd2")]
    env = _unit_env(unit)
    name = os.environ.get("JACK_DEFAULT_SERVER") or env.get("JACK_DEFAULT_SERVER")
    jack.set_error_function(lambda msg: None)
    jack.set_info_function(lambda msg: None)
    try:
        client = jack.Client("bpc_rt_doctor", no_start_server=True, servername=name)
    except jack.JackOpenError:
        return [Finding("FAIL", "JACK server", f"no JACK server {name or 'default'} "
                        f"running (or not reachable by this user)",
                        "start it (configs/systemd/jackd.service); a server of another user "
                        "needs JACK_PROMISCUOUS_SERVER in both units (docs/service.md)")]
    try:
        fs, period, rt = client.samplerate, client.blocksize, client.realtime
    finally:
        client.close()
    want, key = cfg.card_fs, ("audio.fs" if cfg.audio.fs else "fs")
    out = [Finding("ok" if fs == want else "FAIL", "JACK server",
                   f"{name or 'default'} runs at {fs} Hz, period {period}, "
                   f"{'real-time' if rt else 'NOT real-time'}; the config wants the card at "
                   f"{want:g} Hz, block {cfg.audio.block}",
                   "" if fs == want else f"jackd -r {want:g} (or {key}: {fs} in the config)")]
    if period != cfg.audio.block:
        out.append(Finding("warn", "JACK period", f"period {period} against audio.block "
                           f"{cfg.audio.block}: PortAudio adapts the blocks, adding a "
                           f"period of latency to every path",
                           f"jackd -p {cfg.audio.block}, or audio.block: {period} (then "
                           f"identify again)"))
    if not rt:
        out.append(Finding("warn", "JACK real-time", "the server runs without real-time "
                           "scheduling: every client's thread can be pre-empted",
                           "LimitRTPRIO=95 in the JACK server's unit, jackd -R"))
    return out


def _card(cfg):
    if cfg is None or cfg.audio.backend != "device":
        return [Finding("ok", "card", f"none needed ({cfg.audio.backend} backend)")] \
            if cfg is not None else []
    from ..audio.device import find_device, list_devices
    from ..errors import DeviceError
    from ..geometry import build_geometry
    from ..plan import make_plan
    try:
        plan = make_plan(cfg, build_geometry(cfg.geometry))
        idx = find_device(cfg.audio.device, cfg.audio.host_api, plan.n_in, plan.n_out)
        d = list_devices()[idx]
    except BpcError as exc:
        fix = ("`bpc-rt devices` lists the cards; name one in audio.device (a substring)"
               if isinstance(exc, DeviceError) else "")
        return [Finding("FAIL", "card", str(exc), fix)]
    return [Finding("ok", "card", f"{d['name']!r} ({d['host_api']}): {d['inputs']} in / "
                    f"{d['outputs']} out; the channel maps use {plan.n_in} / {plan.n_out}")]


def _writable_dir(topic, folder: Path, who: str, *, fix: str, level_missing="warn"):
    if not folder.exists():
        return Finding(level_missing, topic, f"{folder} does not exist yet ({who})", fix)
    if not folder.is_dir():
        return Finding("FAIL", topic, f"{folder} is not a folder", fix)
    w = os.access(folder, os.W_OK | os.X_OK)
    return Finding("ok" if w else "warn", topic, f"{folder}: {_who_may(folder)}; "
                   + ("writable" if w else "not writable") + " by this user", "" if w else fix)


def _cache(unit):
    from ..jitcache import choose
    out = []
    env = _unit_env(unit)
    if unit is not None:
        d = env.get("NUMBA_CACHE_DIR")
        cache = (unit.get("CacheDirectory") or [None])[-1]
        if not d:
            out.append(Finding("warn", "numba cache (service)", "the unit sets no "
                               "NUMBA_CACHE_DIR: every start compiles (tens of seconds)",
                               "CacheDirectory=bpc-rt and Environment=NUMBA_CACHE_DIR="
                               "/var/cache/bpc-rt/numba"))
        else:
            managed = cache and d.startswith(f"/var/cache/{cache}")
            out.append(Finding("ok" if managed else "warn", "numba cache (service)",
                               f"NUMBA_CACHE_DIR={d}"
                               + (f" (the unit's CacheDirectory={cache}: systemd makes it "
                                  f"the service's)" if managed else ""),
                               "" if managed else "a folder under the unit's "
                                                  "CacheDirectory="))
    folder, persistent, why = choose()
    if not persistent:
        out.append(Finding("warn", "numba cache (this user)", f"{why}: commands that need "
                           f"the kernels compile into a temporary folder at every start",
                           "set NUMBA_CACHE_DIR to a writable folder"))
    else:
        out.append(Finding("ok", "numba cache (this user)", f"{folder}: {_who_may(folder)}"))
    return out


def _state(cfg, unit):
    sd = (cfg.service.state_dir if cfg is not None else None) or (
        f"/var/lib/{(unit.get('StateDirectory') or ['bpc-rt'])[-1]}" if unit else None)
    if not sd:
        return [Finding("warn", "state directory", "none configured: no checkpoints, no "
                        "status, no warm start", "service.state_dir: /var/lib/bpc-rt")]
    folder = Path(sd)
    out = [_writable_dir("state directory", folder, "systemd's StateDirectory= makes it at "
                         "the first start", fix="the service writes it: run doctor as the "
                         "service user to check its rights (sudo -u bpc-rt bpc-rt doctor)",
                         level_missing="ok" if unit else "warn")]
    status = folder / "status.json"
    if status.exists():
        r = os.access(status, os.R_OK)
        out.append(Finding("ok" if r else "warn", "status file", f"{status}: "
                           f"{_who_may(status)}; " + ("readable" if r else "not readable")
                           + " by this user (bpc-rt status)",
                           "" if r else "add this user to group audio (the unit's Group= "
                                        "and UMask=0027 let the group read)"))
    if cfg is not None and cfg.mode == "control" and cfg.control.paths != "from-plant":
        p = Path(cfg.control.paths)
        out.append(Finding("ok" if p.is_file() else "FAIL", "paths file",
                           f"{p} " + ("exists" if p.is_file() else "is missing: control "
                                                                     "cannot start"),
                           "" if p.is_file() else "run identification first (mode: "
                                                  "identify, then restart)"))
    return out


def diagnose(config_path=None, *, unit_path=UNIT_PATH) -> tuple[list[Finding], str]:
    """Every finding, and the config file the checks used."""
    if config_path is None:
        config_path = LAB_CONFIG if LAB_CONFIG.is_file() else (
            Path(__file__).resolve().parents[1] / "configs" / "loopback.yaml")
    unit = read_unit(unit_path, loaded=Path(unit_path) == UNIT_PATH)
    user = (unit.get("User") or ["bpc-rt"])[-1] if unit else "bpc-rt"
    cfg, found = _config(config_path)
    found += _versions()
    found += _realtime(cfg, unit, user)
    found += _audio_group(cfg, user)
    found += _governor()
    found += _jack(cfg, unit)
    found += _card(cfg)
    found += _cache(unit)
    found += _state(cfg, unit)
    return found, str(config_path)


def format_findings(found: list[Finding], config_path: str) -> str:
    w = max(len(f.topic) for f in found)
    lines = [f"bpc-rt doctor: {config_path} (bpc-rt {__version__})"]
    for f in found:
        lines.append(f"  {f.level:<4}  {f.topic:<{w}}  {f.text}"
                     + (f"\n  {'':<4}  {'':<{w}}  fix: {f.fix}" if f.fix and f.level != "ok"
                        else ""))
    n_fail = sum(f.level == "FAIL" for f in found)
    n_warn = sum(f.level == "warn" for f in found)
    lines.append(f"doctor: {n_fail} problem(s) that block a run, {n_warn} warning(s)"
                 + ("" if n_fail else "; nothing blocks a run"))
    return "\n".join(lines)
