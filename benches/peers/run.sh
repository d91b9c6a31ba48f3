#!/usr/bin/env bash
# portalfarm beside Mitsuba 3 (scalar_rgb and llvm_ad_rgb) on scenes/spheres.obj.
#
#   bash benches/peers/run.sh [compare.py options, e.g. --spp 16,64 --ref-spp 256]
#
# Makes a virtual environment with a pinned Mitsuba from PyPI (in
# target/peers-venv, override with PEERS_VENV), installs Debian's libllvm19
# for llvm_ad_rgb when it is missing (needs root and apt), builds portalfarm
# in release mode, and runs compare.py from the repository root. Results go
# to benches/results/peers/ (results.md, results.json, EXR images).
set -euo pipefail

MITSUBA_VERSION=3.9.1
NUMPY_VERSION=2.4.6

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$ROOT"
VENV="${PEERS_VENV:-$ROOT/target/peers-venv}"

if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c "import mitsuba, sys; sys.exit(mitsuba.__version__ != '$MITSUBA_VERSION')" 2>/dev/null; then
    "$VENV/bin/pip" install --quiet "mitsuba==$MITSUBA_VERSION" "numpy==$NUMPY_VERSION"
fi

# llvm_ad_rgb loads LLVM at run time.
# (`ls` fails when a pattern matches nothing, which under pipefail ended the
# script silently before the message below.)
find_llvm() { { ls /usr/lib/x86_64-linux-gnu/libLLVM-19.so* /usr/lib/*/libLLVM.so.19* 2>/dev/null || true; } | head -n 1; }
if [ -z "${DRJIT_LIBLLVM_PATH:-}" ]; then
    if [ -z "$(find_llvm)" ] && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
        apt-get install -y -qq libllvm19 >/dev/null || { apt-get update -qq && apt-get install -y -qq libllvm19 >/dev/null; }
    fi
    DRJIT_LIBLLVM_PATH="$(find_llvm)"
    export DRJIT_LIBLLVM_PATH
fi
if [ -z "$DRJIT_LIBLLVM_PATH" ]; then
    echo "libLLVM 19 not found: llvm_ad_rgb will fail (install Debian's libllvm19 or set DRJIT_LIBLLVM_PATH)" >&2
fi

cargo build --release --quiet --bin portalfarm
# The binary just built, wherever CARGO_TARGET_DIR puts it (compare.py's
# default, target/release, may hold an older one); a --portalfarm given
# below comes later and wins.
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"

exec "$VENV/bin/python" benches/peers/compare.py --portalfarm "$TARGET/release/portalfarm" "$@"
