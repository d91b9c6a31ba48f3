#!/usr/bin/env bash
# How much disk a running job takes, and how long it renders: a coordinator
# and one 2-thread worker render a 1024x1024 job of scenes/spheres.obj at
# 64 one-sample passes of 64x64 tiles (16 384 units, about 2.3 GB of
# results) to its end, while the database file and its WAL are sampled
# every 0.25 s. Prints the wall time, the peak sizes, both processes' CPU
# time, the units folded and the image's SHA-256.
#
#   bash benches/store_growth.sh [BIN] [coordinator options...]
#
# BIN defaults to target/release/portalfarm (build it first). Needs curl and
# python3. `--fold-bytes 1000000000000` turns folding off; compare two
# settings or builds by running each, alternating.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/release/portalfarm}
shift || true
PORT=18557
U=http://127.0.0.1:$PORT
DATA=$(mktemp -d)
"$BIN" coordinator --addr "127.0.0.1:$PORT" --data "$DATA" "$@" >"$DATA/coordinator.log" 2>&1 &
C=$!
"$BIN" worker --coordinator "$U" --threads 2 >"$DATA/worker.log" 2>&1 &
W=$!
cleanup() {
    kill "$C" "$W" 2>/dev/null || true
    wait "$C" "$W" 2>/dev/null || true
    rm -rf "$DATA"
}
trap cleanup EXIT
for _ in $(seq 100); do curl -sf "$U/healthz" >/dev/null && break; sleep 0.1; done
t0=$(date +%s.%N)
OUT=$("$BIN" submit --server "$U" scenes/spheres.obj --width 1024 --height 1024 --spp 64 \
    --samples-per-pass 1 --tile 64 --integrator path 2>&1)
ID=$(grep -oE 'job_[0-9a-f]+' <<<"$OUT" | head -1)
[[ -n $ID ]] || { echo "no job id in: $OUT" >&2; exit 1; }
size() { stat -c %s "$1" 2>/dev/null || echo 0; }
pdb=0 pwal=0 pall=0
while true; do
    db=$(size "$DATA/farm.sqlite3") wal=$(size "$DATA/farm.sqlite3-wal")
    ((db > pdb)) && pdb=$db
    ((wal > pwal)) && pwal=$wal
    ((db + wal > pall)) && pall=$((db + wal))
    state=$(curl -s "$U/v1/jobs/$ID" | python3 -c 'import sys, json; print(json.load(sys.stdin)["state"])')
    [[ $state == running || $state == queued ]] || break
    sleep 0.25
done
t1=$(date +%s.%N)
cpu() { awk '{printf "%.1f", ($14 + $15) / 100}' "/proc/$1/stat"; }
folded=$(curl -s "$U/metrics" | awk '/^portalfarm_units_folded_total/ {print $2}')
sha=$(curl -s "$U/v1/jobs/$ID/image?format=pfm" | sha256sum | cut -c1-16)
echo "$state in $(python3 -c "print(round($t1 - $t0, 1))") s; peak database $((pdb >> 20)) MiB," \
    "WAL $((pwal >> 20)) MiB, both $((pall >> 20)) MiB; CPU coordinator $(cpu $C) s," \
    "worker $(cpu $W) s; units folded $folded; image sha256 $sha..."
