#!/usr/bin/env bash
# How long other requests wait while a whole-frame image of a running job is
# fetched: `serve` with one worker renders an 8192x8192 job (1 spp, direct
# light only); once two units are merged, one client fetches the full PFM
# (805 MB) while another polls the job's status as fast as it can. Prints
# the image GET's time and the status GETs' p50/p99/max latency.
#
#   bash benches/image_stall.sh [BIN] [PORT]
#
# BIN defaults to target/release/portalfarm (build it first). Needs curl and
# python3. Compare two builds by running it on each, alternating.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/release/portalfarm}
PORT=${2:-18431}
DATA=$(mktemp -d)
U=http://127.0.0.1:$PORT
"$BIN" serve --addr "127.0.0.1:$PORT" --data "$DATA" --workers 1 >"$DATA/log" 2>&1 &
SERVE=$!
cleanup() {
    kill "$SERVE" 2>/dev/null || true
    wait "$SERVE" 2>/dev/null || true
    rm -rf "$DATA"
}
trap cleanup EXIT
for _ in $(seq 100); do curl -sf "$U/healthz" >/dev/null && break; sleep 0.1; done
OUT=$("$BIN" submit tests/farm_scene.obj --server "$U" --width 8192 --height 8192 \
    --tile 512 --spp 1 --max-depth 1 2>&1)
ID=$(grep -oE 'job_[0-9a-f]+' <<<"$OUT" | head -1)
[[ -n $ID ]] || { echo "no job id in: $OUT" >&2; exit 1; }
units_done() {
    curl -sf "$U/v1/jobs/$ID" | python3 -c 'import sys, json; print(json.load(sys.stdin)["progress"]["units_done"])'
}
for _ in $(seq 600); do
    (($(units_done) >= 2)) && break
    sleep 0.1
done
(while true; do curl -s -o /dev/null -w '%{time_total}\n' "$U/v1/jobs/$ID"; done) >"$DATA/lat" &
POLL=$!
sleep 1
curl -s -o /dev/null -w 'image GET: %{http_code}, %{size_download} bytes in %{time_total} s\n' \
    "$U/v1/jobs/$ID/image?format=pfm"
sleep 1
kill "$POLL"
wait "$POLL" 2>/dev/null || true
python3 - "$DATA/lat" <<'PY'
import sys
v = sorted(float(x) for x in open(sys.argv[1]) if x.strip())
print(f"status GETs: n={len(v)} p50={v[len(v)//2]*1e3:.1f} ms "
      f"p99={v[int(len(v)*0.99)]*1e3:.1f} ms max={v[-1]*1e3:.1f} ms")
PY
