#!/usr/bin/env bash
# Regenerate the pictures of docs/quickstart.md (docs/img/*.png) by running its commands:
# the loopback identify and control runs (tone, broadband, a tripped one), the same loop
# on JACK's dummy driver, and the live status page in headless chromium.
#   bash docs/gen/quickstart_images.sh [STEP...]   (after `make run`; about 5-10 minutes)
# STEP: 1 (loopback), 2 (JACK dummy), 3 (live page); default all.
# The JACK step needs jackd2 (tools/install-system-deps.sh) and JACK-Client (the jack or
# test extra); the live-page step needs chromium (apt-get install -y chromium). A step
# whose tool is missing is skipped with a message, and its old picture is kept.
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN=${BIN:-.venv/bin}
OUT=${OUT:-out/quickstart}
IMG=docs/img
mkdir -p "$OUT" "$IMG"
STEPS=" ${*:-1 2 3} "
step() { [[ "$STEPS" == *" $1 "* ]]; }

if step 1; then
echo "== 1. loopback: identify, then control the 300 Hz tone with the identified paths"
"$BIN/bpc-rt" identify --out "$OUT/paths.npz" --report "$OUT/identify.json"
"$BIN/bpc-rt" control --paths "$OUT/paths.npz" --report "$OUT/control.json"
cp "$OUT/paths.png" "$IMG/identify.png"
cp "$OUT/control.png" "$IMG/control-tone.png"

echo "== 1b. loopback: broadband noise"
"$BIN/bpc-rt" control --config configs/loopback-broadband.yaml --report "$OUT/broadband.json"
cp "$OUT/broadband.png" "$IMG/control-broadband.png"

echo "== 1c. loopback: a step far too large trips (exit 3 is expected)"
sed 's/^\(\s*\)step: .*/\1step: 3/' configs/loopback.yaml > "$OUT/step3.yaml"
rc=0
"$BIN/bpc-rt" control --config "$OUT/step3.yaml" --report "$OUT/tripped.json" || rc=$?
[ "$rc" -eq 3 ] || { echo "expected exit 3 (tripped), got $rc" >&2; exit 1; }
cp "$OUT/tripped.png" "$IMG/control-tripped.png"
fi

if step 2; then
echo "== 2. JACK dummy driver: a real audio server, no sound card"
if command -v jackd >/dev/null && "$BIN/python" -c "import jack" 2>/dev/null; then
  NAME="bpcqs$$"
  jackd -n "$NAME" -d dummy -r 2048 -p 32 -C 34 -P 31 >"$OUT/jackd.log" 2>&1 &
  JACKD=$!
  PLANT=""
  trap '[ -n "$PLANT" ] && kill "$PLANT" 2>/dev/null; kill "$JACKD" 2>/dev/null; true' EXIT
  sleep 2
  JACK_DEFAULT_SERVER=$NAME "$BIN/bpc-rt" jack-plant --server "$NAME" \
      --config configs/jack-loopback.yaml --ready-file "$OUT/plant.ready" \
      >"$OUT/jack_plant.log" 2>&1 &
  PLANT=$!
  for _ in $(seq 100); do [ -e "$OUT/plant.ready" ] && break; sleep 0.2; done
  JACK_DEFAULT_SERVER=$NAME "$BIN/bpc-rt" identify --config configs/jack-loopback.yaml \
      --out "$OUT/jack-paths.npz" --report "$OUT/jack-identify.json"
  JACK_DEFAULT_SERVER=$NAME "$BIN/bpc-rt" control --config configs/jack-loopback.yaml \
      --paths "$OUT/jack-paths.npz" --report "$OUT/jack.json"
  cp "$OUT/jack.png" "$IMG/control-jack.png"
  kill "$PLANT" "$JACKD" 2>/dev/null || true
  wait 2>/dev/null || true
  trap - EXIT
else
  echo "skipped: no jackd or no JACK-Client (pip install 'bpc-rt[jack]'); $IMG/control-jack.png kept"
fi
fi

if step 3; then
echo "== 3. the live status page, in headless chromium, while a controller runs"
if command -v chromium >/dev/null; then
  "$BIN/python" tools/check_live_page.py --out "$OUT/live"
  cp "$OUT/live/live-page-2.png" "$IMG/live-page.png"
else
  echo "skipped: no chromium (apt-get install -y chromium); $IMG/live-page.png kept"
fi
fi
echo "pictures in $IMG:"
ls -l "$IMG"
