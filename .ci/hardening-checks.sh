#!/usr/bin/env bash
# Hardening checks (issue 6) that need more than `cargo test`:
#  1. schemathesis (PyPI, pinned, in a venv under target/) against a live
#     `portalfarm coordinator` on 127.0.0.1 with a temporary --data folder and
#     both bearer tokens, for the client (`jobs`) and worker endpoints, with
#     the checks not_a_server_error and response_schema_conformance;
#  2. with HARDENING_FUZZ_SECONDS=N > 0, the three cargo-fuzz targets run N
#     seconds each (stable toolchain with RUSTC_BOOTSTRAP=1; cargo-fuzz must
#     be installed by hand, see the fuzz section).
# Bounded: schemathesis runs under `timeout`, few examples per operation.
# Environment: HARDENING_MAX_EXAMPLES (default 15), HARDENING_TIMEOUT
# (seconds, default 300), HARDENING_FUZZ_SECONDS (default 0: no fuzzing).
set -euo pipefail
cd "$(dirname "$0")/.."

SCHEMATHESIS_VERSION=4.32.5
MAX_EXAMPLES=${HARDENING_MAX_EXAMPLES:-15}
TIMEOUT=${HARDENING_TIMEOUT:-300}
FUZZ_SECONDS=${HARDENING_FUZZ_SECONDS:-0}

# curl seeds a job and waits for health below (a slim image has none).
if ! command -v curl >/dev/null 2>&1; then
  echo "== curl (apt)"
  [ "$(id -u)" = 0 ] || { echo "curl is needed: install it (apt-get install curl)" >&2; exit 1; }
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends curl ca-certificates >/dev/null
fi

VENV=target/hardening-venv
if ! "$VENV/bin/schemathesis" --version 2>/dev/null | grep -q "$SCHEMATHESIS_VERSION"; then
  echo "== schemathesis $SCHEMATHESIS_VERSION into $VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet "schemathesis==$SCHEMATHESIS_VERSION"
fi

echo "== build portalfarm"
# The binary `cargo test` builds for the integration tests: after the
# README's test command, nothing to do. (`cargo build` would compile the
# library again, without the dev-dependencies' features: two minutes.)
cargo test --locked --quiet --no-run
BIN="${CARGO_TARGET_DIR:-target}/debug/portalfarm"

DATA=$(mktemp -d)
LOG="$DATA/coordinator.log"
CLIENT_TOKEN="client-$RANDOM$RANDOM"
WORKER_TOKEN="worker-$RANDOM$RANDOM"
PORT=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
URL="http://127.0.0.1:$PORT"

# Short lease poll and event-stream life so neither a generated lease
# request nor the event stream of the seeded job (which never ends: there
# are no workers) holds the run up; schemathesis would cut a stream at
# --request-timeout without a failure, but 10 s per call adds up.
"$BIN" coordinator --addr "127.0.0.1:$PORT" --data "$DATA/db" \
  --token "$CLIENT_TOKEN" --worker-token "$WORKER_TOKEN" \
  --poll-wait-ms 200 --events-max-secs 1 >"$LOG" 2>&1 &
COORD=$!
cleanup() {
  kill "$COORD" 2>/dev/null || true
  wait "$COORD" 2>/dev/null || true
  rm -rf "$DATA"
}
trap cleanup EXIT

for _ in $(seq 1 100); do
  curl -fsS "$URL/healthz" >/dev/null 2>&1 && break
  sleep 0.1
done
curl -fsS "$URL/healthz" >/dev/null

# One real job so ids, images and leases exist for the stateful links.
curl -fsS -H "Authorization: Bearer $CLIENT_TOKEN" -H 'content-type: application/json' \
  -d "$(python3 -c 'import json,sys; print(json.dumps({"scene": open("tests/farm_scene.obj").read(), "settings": {"width": 8, "height": 8, "spp": 1}}))')" \
  "$URL/v1/jobs" >/dev/null || echo "note: seeding a job failed (the API shape may have changed)"

status=0
# Every operation of each tag is tested; the event stream's events are
# checked one by one, each `data` against JobEvent (contentSchema).
run_st() {
  local tag=$1 token=$2
  echo "== schemathesis: $tag endpoints (max $MAX_EXAMPLES examples per operation, timeout ${TIMEOUT}s)"
  timeout "$TIMEOUT" "$VENV/bin/schemathesis" run api/openapi.yaml \
    --url "$URL" \
    --include-tag "$tag" \
    --header "Authorization: Bearer $token" \
    --checks not_a_server_error,response_schema_conformance \
    --max-examples "$MAX_EXAMPLES" \
    --request-timeout 10 \
    --seed 6 \
    --no-color \
    || status=$?
}
run_st jobs "$CLIENT_TOKEN"
run_st worker "$WORKER_TOKEN"
run_st health "$CLIENT_TOKEN"

if ! kill -0 "$COORD" 2>/dev/null; then
  echo "coordinator died during the run; its log:"
  cat "$LOG"
  status=1
fi

echo "== fuzz target"
# cargo-fuzz needs nightly flags (-Zsanitizer); the stable toolchain accepts
# them with RUSTC_BOOTSTRAP=1, so no nightly is needed. CI does not install
# cargo-fuzz (minutes of build); to run the fuzzers by hand:
#   cargo install cargo-fuzz --version 0.13.2 --locked
#   cd fuzz && mkdir -p corpus/parse_scene corpus/decode_tile corpus/decode_result_batch
#   RUSTC_BOOTSTRAP=1 cargo fuzz run parse_scene corpus/parse_scene seeds/parse_scene \
#     ../scenes ../scenes/hard -- -max_len=65536 -rss_limit_mb=2048 -max_total_time=600
#   RUSTC_BOOTSTRAP=1 cargo fuzz run decode_tile corpus/decode_tile seeds/decode_tile -- \
#     -max_len=65536 -rss_limit_mb=2048 -max_total_time=600
#   RUSTC_BOOTSTRAP=1 cargo fuzz run decode_result_batch corpus/decode_result_batch \
#     seeds/decode_result_batch -- -max_len=65536 -rss_limit_mb=2048 -max_total_time=600
# With HARDENING_FUZZ_SECONDS=N each target runs N seconds here.
# The sanitizer build of every dependency takes 20+ CPU minutes, so nothing
# is built unless a run is asked for.
if [ "$FUZZ_SECONDS" -le 0 ]; then
  echo "fuzzing skipped (HARDENING_FUZZ_SECONDS=N runs each target N seconds)"
elif cargo fuzz --version >/dev/null 2>&1; then
  export RUSTC_BOOTSTRAP=1
  (cd fuzz && mkdir -p corpus/parse_scene corpus/decode_tile corpus/decode_result_batch &&
    cargo fuzz run parse_scene corpus/parse_scene seeds/parse_scene ../scenes ../scenes/hard -- \
      -max_total_time="$FUZZ_SECONDS" -max_len=65536 -rss_limit_mb=2048 &&
    cargo fuzz run decode_tile corpus/decode_tile seeds/decode_tile -- \
      -max_total_time="$FUZZ_SECONDS" -max_len=65536 -rss_limit_mb=2048 &&
    cargo fuzz run decode_result_batch corpus/decode_result_batch seeds/decode_result_batch -- \
      -max_total_time="$FUZZ_SECONDS" -max_len=65536 -rss_limit_mb=2048) || status=$?
else
  echo "cargo-fuzz not installed (cargo install cargo-fuzz --version 0.13.2 --locked)"
  status=1
fi

exit "$status"
