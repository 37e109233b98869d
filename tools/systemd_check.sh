#!/usr/bin/env bash
# Boot bpc-rt under a real systemd in a container and check the lab install of
# docs/service.md, one line per check (PASS/FAIL with its figure). A tool, not CI:
# it needs root, debootstrap, systemd-container (and podman for the image check), and
# takes about 15 minutes (--quick: about 8).
#
#   sudo bash tools/systemd_check.sh [--quick] [--keep] [--no-image] [--work DIR]
#
# What it does:
# 1. a minimal Debian root (debootstrap, from the package source this machine's apt
#    names; kept as a tarball in the work folder for the next run), with the host's
#    extra CA certificates (an intercepting proxy's) so that pip works inside;
# 2. boots it with systemd-nspawn (--keep-unit --register=no, after moving this shell
#    into cgroups of its own: the host runs no systemd) and installs bpc-rt in it as
#    docs/service.md says: git clone of this repository, make, useradd, the config, the
#    unit, `systemctl enable --now`; the config is the embedded loopback, paced (a
#    simulated card in real time) in place of the card;
# 3. runs the checks of issue 28 against the real systemd, and on the host builds the
#    Dockerfile with podman after a `make run` in the same tree.
# Exit status: the number of failed checks (0: all passed).
set -uo pipefail

QUICK=0 KEEP=0 IMAGE=1
WORK=/var/tmp/bpc-rt-systemd-check
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) QUICK=1 ;;
    --keep) KEEP=1 ;;
    --no-image) IMAGE=0 ;;
    --work) WORK=$2; shift ;;
    -h|--help) sed -n 2,22p "$0"; exit 0 ;;
    *) echo "systemd_check: unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
[ "$(id -u)" -eq 0 ] || { echo "systemd_check: run as root (sudo)" >&2; exit 2; }
for c in debootstrap systemd-nspawn nsenter; do
  command -v "$c" >/dev/null || { echo "systemd_check: $c is missing (apt-get install" \
    "debootstrap systemd-container)" >&2; exit 2; }
done
REPO=$(cd "$(dirname "$0")/.." && pwd)
ROOT=$WORK/root
SETTLE=180; [ $QUICK -eq 1 ] && SETTLE=45
FAILS=0
NSPAWN=""
PID1=""

log() { echo "== $*" >&2; }
pass() { echo "PASS  $*"; }
fail() { echo "FAIL  $*"; FAILS=$((FAILS + 1)); }
check() { if [ "$1" = 0 ]; then pass "$2"; else fail "$2"; fi; }   # check STATUS TEXT
ct() { nsenter -t "$PID1" -a -- "$@"; }            # a command inside the container
ctsh() { nsenter -t "$PID1" -a -- /bin/sh -c "$1"; }
now() { date +%s.%N; }
show() { ct systemctl show bpc-rt -p "$1" --value; }
usec_diff() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", (b - a) / 1e6 }'; }

# -- the root file system -----------------------------------------------------------
mirror() {        # the first Debian package source this machine's apt configuration names
  local f
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] && awk '/^URIs:/ { print $2; exit }' "$f" && return
  done
  awk '$1 == "deb" { print $2; exit }' /etc/apt/sources.list 2>/dev/null
}

make_root() {
  mkdir -p "$WORK"
  if [ ! -f "$WORK/root-base.tar" ]; then
    log "debootstrap bookworm from $(mirror)"
    rm -rf "$WORK/build"
    debootstrap --variant=minbase --include=systemd,systemd-sysv,dbus,python3,python3-venv,\
python3-pip,make,git,ca-certificates,libportaudio2,jackd2,libsndfile1,procps,iproute2,sudo \
      bookworm "$WORK/build" "$(mirror)" > "$WORK/debootstrap.log" 2>&1 \
      || { echo "systemd_check: debootstrap failed, see $WORK/debootstrap.log" >&2; exit 2; }
    cp /usr/local/share/ca-certificates/*.crt "$WORK/build/usr/local/share/ca-certificates/" \
      2>/dev/null || true
    chroot "$WORK/build" update-ca-certificates > /dev/null 2>&1
    tar -C "$WORK/build" -cf "$WORK/root-base.tar" . && rm -rf "$WORK/build"
  fi
  rm -rf "$ROOT" && mkdir -p "$ROOT" && tar -C "$ROOT" -xf "$WORK/root-base.tar"
  echo "bpc-check" > "$ROOT/etc/hostname"
}

# -- boot and power off -------------------------------------------------------------
boot() {
  local cg="bpc-rt-check-$$" h t0
  rm -f "$WORK/nspawn.pid"
  # systemd-nspawn with no systemd on the host: a cgroup of its own in both hierarchies
  ( for h in systemd unified; do
      [ -d "/sys/fs/cgroup/$h" ] || continue
      mkdir -p "/sys/fs/cgroup/$h/$cg" && echo $BASHPID > "/sys/fs/cgroup/$h/$cg/cgroup.procs"
    done
    echo $BASHPID > "$WORK/nspawn.pid"
    exec setsid systemd-nspawn --keep-unit --register=no -D "$ROOT" --console=pipe \
      --bind-ro="$REPO:/src" -b > "$WORK/console.log" 2>&1 < /dev/null ) &
  t0=$(date +%s)
  while :; do
    NSPAWN=$(cat "$WORK/nspawn.pid" 2>/dev/null)
    PID1=$([ -n "$NSPAWN" ] && pgrep -P "$NSPAWN" | head -n 1)
    if [ -n "$PID1" ]; then
      case "$(ct systemctl is-system-running 2>/dev/null)" in
        running|degraded) return 0 ;;
      esac
    fi
    [ $(( $(date +%s) - t0 )) -gt 120 ] && { echo "systemd_check: no boot in 120 s" \
      "($WORK/console.log)" >&2; exit 2; }
    sleep 1
  done
}

poweroff() {
  [ -n "$PID1" ] || return 0
  ct systemctl poweroff >/dev/null 2>&1 || true
  local i
  for i in $(seq 60); do kill -0 "$NSPAWN" 2>/dev/null || break; sleep 1; done
  kill -0 "$NSPAWN" 2>/dev/null && kill -9 "$NSPAWN"
  PID1=""
}
trap 'poweroff; [ $KEEP -eq 1 ] || rm -rf "$ROOT"' EXIT

# the unit's state: wait until it is one of the given ActiveStates (or time out)
wait_state() {          # wait_state SECONDS STATE...
  local limit=$1 t0 s; shift
  t0=$(date +%s)
  while :; do
    s=$(show ActiveState)
    for w in "$@"; do [ "$s" = "$w" ] && return 0; done
    [ $(( $(date +%s) - t0 )) -ge "$limit" ] && return 1
    sleep 0.5
  done
}
journal_since() { ct journalctl -u bpc-rt -o cat --no-pager --since "@$1"; }   # SECONDS

# -- the configs the check installs in place of the lab's ------------------------------
write_lab_config() {    # write_lab_config BASE OUT [KEY=VALUE...]: the loopback, paced
  local base=$1 out=$2; shift 2
  ct /opt/bpc-rt/.venv/bin/python - "$base" "$out" "$@" <<'PY'
import sys, yaml
base, out, *kv = sys.argv[1:]
d = yaml.safe_load(open(base))
d["mode"] = "identify"
d.setdefault("loopback", {})["paced"] = True
d.setdefault("identify", {})["out"] = "/var/lib/bpc-rt/paths.npz"
c = d.setdefault("control", {})
c.update(paths="/var/lib/bpc-rt/paths.npz", duration_s=0)
d["service"] = {"state_dir": "/var/lib/bpc-rt", "warm_start": True, "checkpoint_s": 30}
for item in kv:
    k, v = item.split("=", 1)
    sec, key = k.split(".")
    d.setdefault(sec, {})[key] = yaml.safe_load(v)
yaml.safe_dump(d, open(out, "w"), sort_keys=False)
PY
}

identify_checks() {     # identify_checks LABEL SINCE
  local label=$1 since=$2 j res st nr
  j=$(journal_since "$since")
  res=$(show Result); st=$(show ExecMainStatus); nr=$(show NRestarts)
  echo "$j" | grep -q "^identify: .*sources x" && ! echo "$j" | grep -q "Watchdog timeout"
  check $? "$label: measured under the unit, no watchdog kill (Result=$res, exit $st)"
  [ "$res" = success ] && [ "$st" = 0 ] && [ "$nr" = 0 ]
  check $? "$label: exit 0, no restart (NRestarts=$nr)"
  echo "$j" | grep -q "all paths pass their gates" && ! echo "$j" | grep -qi "lost\|WEAK"
  check $? "$label: every path passes its gates, no block lost ($(echo "$j" \
    | grep -o 'misalignment[^;]*worst [^,]*' | head -n 1))"
}

# ====================================================================================
make_root
log "boot"
boot
log "install as docs/service.md says"
t0=$(now)
ctsh "git clone -q /src /opt/bpc-rt && cd /opt/bpc-rt && make .venv/bin/.installed-run" \
  > "$WORK/install.log" 2>&1
check $? "install: git clone + make .venv/bin/.installed-run in $(awk -v a="$t0" -v b="$(now)" \
  'BEGIN { printf "%.0f", b - a }') s"
ct useradd --system --no-create-home --groups audio bpc-rt
ct install -m 644 /opt/bpc-rt/configs/systemd/bpc-rt.service /etc/systemd/system/
ct mkdir -p /etc/bpc-rt
# the 48 kHz identification first, then the 2048 Hz set-up (its record is the last)
write_lab_config /opt/bpc-rt/configs/loopback-48k.yaml /etc/bpc-rt/lab.yaml
ct chmod 644 /etc/bpc-rt/lab.yaml
ct systemctl daemon-reload

log "identify at 48 kHz, cold numba cache (enable --now)"
since=$(date +%s)
ct systemctl enable --now bpc-rt > /dev/null 2>&1
check $? "48 kHz identify: enable --now returned (READY=1 reached) in $(awk -v a="$since" \
  -v b="$(date +%s)" 'BEGIN { print b - a }') s"
wait_state 600 inactive failed
identify_checks "48 kHz identify" "$since"
ct journalctl -u bpc-rt -o cat --no-pager --since "@$since" > "$WORK/identify-48k.log"

log "identify at 2048 Hz, cold numba cache"
write_lab_config /opt/bpc-rt/configs/loopback.yaml /etc/bpc-rt/lab.yaml
ct rm -rf /var/cache/bpc-rt/numba
since=$(date +%s)
ct systemctl start bpc-rt
wait_state 300 inactive failed
identify_checks "2048 Hz identify" "$since"
ct test -f /var/lib/bpc-rt/paths.npz -a -f /var/lib/bpc-rt/identify.json
check $? "2048 Hz identify: paths.npz and identify.json in /var/lib/bpc-rt"
ct journalctl -u bpc-rt -o cat --no-pager --since "@$since" > "$WORK/identify.log"

log "reboot with mode: identify still in the config"
stamp=$(ct stat -c %Y /var/lib/bpc-rt/identify.json)
poweroff
boot
wait_state 120 inactive failed
j=$(ct journalctl -b -u bpc-rt -o cat --no-pager)
echo "$j" | grep -q "nothing played" && ! echo "$j" | grep -q "^identify: .*sources x" \
  && [ "$(ct stat -c %Y /var/lib/bpc-rt/identify.json)" = "$stamp" ] \
  && [ "$(show ExecMainStatus)" = 0 ]
check $? "reboot, mode: identify: no identification noise played, exit 0 ($(echo "$j" \
  | grep -o 'identification done[^;]*' | head -n 1))"

log "switch to mode: control, warm_start: true, no checkpoint yet"
ct sed -i 's/^mode: identify/mode: control/' /etc/bpc-rt/lab.yaml
t0=$(now); since=$(date +%s)
ct systemctl restart bpc-rt
ready=$(awk -v a="$t0" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }')
[ "$(show ActiveState)" = active ] && awk -v r="$ready" 'BEGIN { exit !(r < 40) }'
check $? "control: running ${ready} s after the restart (< 40), on a cold cache for control"
journal_since "$since" | grep -q "no checkpoint yet"
check $? "control: warm start with no checkpoint starts from zero weights, said in one line"
log "settle for $SETTLE s"
sleep "$SETTLE"
nr=$(show NRestarts)
[ "$(show ActiveState)" = active ] && [ "$nr" = 0 ]
check $? "control: NRestarts=$nr and active after $SETTLE s"

log "systemctl restart: warm start"
since=$(date +%s)
ct systemctl restart bpc-rt
a=$(show ExecMainStartTimestampMonotonic); b=$(show ActiveEnterTimestampMonotonic)
r=$(usec_diff "$a" "$b")
journal_since "$since" | grep -q "^warm start from" && awk -v r="$r" 'BEGIN { exit !(r < 3) }'
check $? "restart: warm-started, READY $r s after the process started (< 3)"

log "systemctl stop"
sleep 5
t0=$(now)
ct systemctl stop bpc-rt
t_ret=$(now)
# from the stop (the unit left "active") to the main process's exit, on systemd's clock
stop_s=$(usec_diff "$(show ActiveExitTimestampMonotonic)" \
  "$(show ExecMainExitTimestampMonotonic)")
st=$(show ExecMainStatus)
[ "$st" = 0 ] && awk -v s="$stop_s" 'BEGIN { exit !(s < 1.0) }'
check $? "stop: the process exited $st ${stop_s} s after systemctl stop (< 1)"
ct test -f /var/lib/bpc-rt/report.json && ct test /var/lib/bpc-rt/report.png -nt \
  /var/lib/bpc-rt/report.json
check $? "stop: report.json and its report.png in /var/lib/bpc-rt when systemctl stop returned\
 ($(awk -v a="$t0" -v b="$t_ret" 'BEGIN { printf "%.1f", b - a }') s)"
ct cp /var/lib/bpc-rt/report.png /var/lib/bpc-rt/report.json /tmp/ 2>/dev/null
cp "$ROOT/var/lib/bpc-rt/report.png" "$WORK/report.png" 2>/dev/null || true

log "SIGSTOP beyond WatchdogSec"
ct systemctl start bpc-rt
old=$(show MainPID); nr0=$(show NRestarts); since=$(date +%s)
ct kill -STOP "$old"
t_kill=$(date +%s)
ok=1
for i in $(seq 60); do
  sleep 1
  new=$(show MainPID)
  if [ "$(show NRestarts)" -gt "$nr0" ] && [ "$new" != "$old" ] && [ "$new" != 0 ] \
     && [ "$(show ActiveState)" = active ]; then ok=0; break; fi
done
journal_since "$since" >/dev/null
ct journalctl -u bpc-rt --no-pager --since "@$since" | grep -q "Watchdog timeout" || ok=1
check $ok "watchdog: SIGSTOP'd process killed and restarted in $(( $(date +%s) - t_kill )) s"

log "a typo in the config, then systemctl restart"
ct cp /etc/bpc-rt/lab.yaml /etc/bpc-rt/lab.yaml.good
ct sed -i 's/^  step:/  stpe:/' /etc/bpc-rt/lab.yaml
# the steps above started the unit 5 times within a minute: clear systemd's start count
# (StartLimitBurst=5), as a person would, so that the restart meets the config, not the limit
ct systemctl reset-failed bpc-rt
nr0=$(show NRestarts); since=$(date +%s)
ct systemctl restart bpc-rt 2>/dev/null
sleep 15
errs=$(journal_since "$since" | grep -c "Error:")
line=$(journal_since "$since" | grep "Error:" | head -n 1)
[ "$(show ActiveState)" = failed ] && [ "$(show NRestarts)" = "$nr0" ] && [ "$errs" = 1 ]
check $? "typo: failed with exit $(show ExecMainStatus), no restart, $errs error line: $line"
ct mv /etc/bpc-rt/lab.yaml.good /etc/bpc-rt/lab.yaml
ct systemctl reset-failed bpc-rt
ct systemctl start bpc-rt

log "bpc-rt status as a member of group audio, no environment"
ct useradd --create-home --groups audio labuser 2>/dev/null
sleep 3
t0=$(now)
out=$(ct runuser -u labuser -- env -i /opt/bpc-rt/.venv/bin/bpc-rt status --state-dir \
  /var/lib/bpc-rt 2>&1); rc=$?
dt=$(awk -v a="$t0" -v b="$(now)" 'BEGIN { printf "%.2f", b - a }')
best=$dt
for i in 1 2 3 4; do
  t0=$(now); ct runuser -u labuser -- env -i /opt/bpc-rt/.venv/bin/bpc-rt status \
    --state-dir /var/lib/bpc-rt > /dev/null 2>&1
  d=$(awk -v a="$t0" -v b="$(now)" 'BEGIN { printf "%.2f", b - a }')
  best=$(awk -v a="$best" -v b="$d" 'BEGIN { print (b < a ? b : a) }')
done
[ $rc = 0 ] && echo "$out" | grep -q "adapting\|holding" && awk -v d="$best" \
  'BEGIN { exit !(d < 0.5) }'
check $? "status as labuser with env -i: exit $rc, first ${dt} s, best of 5 ${best} s (< 0.5)"
echo "$out" > "$WORK/status.txt"

log "doctor on this container, then with the real-time limit taken away"
ct /opt/bpc-rt/.venv/bin/bpc-rt doctor > "$WORK/doctor-good.txt" 2>&1; rc=$?
check $rc "doctor on the installed container: exit $rc ($(tail -n 1 "$WORK/doctor-good.txt"))"
ct runuser -u bpc-rt -- /opt/bpc-rt/.venv/bin/bpc-rt doctor > "$WORK/doctor-service-user.txt" \
  2>&1; rc=$?
check $rc "doctor as the service user: exit $rc: $(grep 'real-time (this' \
  "$WORK/doctor-service-user.txt" | sed 's/  */ /g')"
ct mkdir -p /etc/systemd/system/bpc-rt.service.d
ctsh 'printf "[Service]\nLimitRTPRIO=0\n" > /etc/systemd/system/bpc-rt.service.d/no-rt.conf'
ct systemctl daemon-reload
ct /opt/bpc-rt/.venv/bin/bpc-rt doctor > "$WORK/doctor-no-rt.txt" 2>&1; rc=$?
grep -q "FAIL\|warn" "$WORK/doctor-no-rt.txt" && grep "real-time (bpc-rt)" \
  "$WORK/doctor-no-rt.txt" | grep -q "LimitRTPRIO=0"
check $? "doctor without LimitRTPRIO: names it (exit $rc): $(grep 'real-time (bpc-rt)' \
  "$WORK/doctor-no-rt.txt" | sed 's/  */ /g')"
ct rm -rf /etc/systemd/system/bpc-rt.service.d
ct systemctl daemon-reload
ct systemctl stop bpc-rt
ct journalctl -u bpc-rt -o short-precise --no-pager > "$WORK/journal.txt"
poweroff

# -- the image, on the host -----------------------------------------------------------
if [ $IMAGE -eq 1 ] && command -v podman >/dev/null; then
  log "podman build after make run in the same tree"
  rm -rf "$WORK/tree" && git clone -q "$REPO" "$WORK/tree"
  ( cd "$WORK/tree" && make run > "$WORK/make-run.log" 2>&1 )
  check $? "make run in a fresh clone ($(grep -o 'attenuation: error mics [0-9.]* dB' \
    "$WORK/make-run.log" | head -n 1))"
  touch "$WORK/tree/.venv/HOST-VENV-MARKER" "$WORK/tree/out/HOST-OUT-MARKER"
  # no registry here: the debootstrap root (python3, make, the CA certificates) as the base
  podman image exists localhost/python:3.11-slim-bookworm || \
    podman import "$WORK/root-base.tar" localhost/python:3.11-slim-bookworm > /dev/null
  t0=$(date +%s)
  ( cd "$WORK/tree" && podman build --pull=never --runtime runc -t bpc-rt-check . ) \
    > "$WORK/podman-build.log" 2>&1
  check $? "podman build in $(( $(date +%s) - t0 )) s"
  out=$(podman run --rm --runtime runc --ulimit nofile=20000:20000 --ulimit \
    nproc=8192:8192 bpc-rt-check sh -c 'ls -a /opt/bpc-rt; test -e \
    /opt/bpc-rt/.venv/HOST-VENV-MARKER && echo HOST-VENV; test -e /opt/bpc-rt/out && \
    echo HOST-OUT; test -d /opt/bpc-rt/.git && echo GIT; /opt/bpc-rt/.venv/bin/pip list \
    2>/dev/null | grep -ci pytest' 2>&1)
  ! echo "$out" | grep -q "HOST-VENV\|HOST-OUT\|GIT" && [ "$(echo "$out" | tail -n 1)" = 0 ]
  check $? "the image holds no host .venv, out/ or .git, and no test extras"
  if [ $QUICK -eq 0 ]; then
    out=$(podman run --rm --runtime runc --ulimit nofile=20000:20000 --ulimit \
      nproc=8192:8192 bpc-rt-check 2>&1)
    echo "$out" > "$WORK/image-make-run.log"
    echo "$out" | grep -q "OUTCOME: converged"
    check $? "make run in the image: $(echo "$out" | grep -o 'attenuation: error mics [0-9.]* dB' \
      | head -n 1)"
  fi
fi
echo "systemd_check: $FAILS check(s) failed; logs in $WORK"
exit $FAILS
