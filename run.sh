#!/usr/bin/env bash
# Set up everything the project needs (idempotent), then run the demo or the tests.
#   ./run.sh demo            `bliss demo`: the template, the small synthetic collection in data/demo, and BLiSS
#                            rounds on it (embedded Prefect, no server to start); prints where the results are
#   ./run.sh test [ARGS]     run the test suite (ARGS go to pytest)
#   ./run.sh setup           only set up
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$PWD
export ANNY_CACHE_DIR="${ANNY_CACHE_DIR:-$ROOT/data/cache/anny}"   # anny's ~1 GB cache, built on first use
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$ROOT/data/cache/warp}"
export PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1
PY=${PYTHON:-$(command -v python3.11 || command -v python3)}

setup() {
  # open3d needs the system library libusb-1.0 to import.
  if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then
    echo "installing libusb-1.0 (needed by open3d)"
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  fi
  [ -x .venv/bin/python ] || "$PY" -m venv .venv
  local want; want=$(cat pyproject.toml run.sh | sha256sum | cut -c1-16)
  if [ "$(cat .venv/.bliss-installed 2>/dev/null)" != "$want" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    # torch first, the CPU build of 2.13.0 (a bare `torch` would pull a multi-GB CUDA build). Where the default
    # index serves the CUDA build (plain PyPI, e.g. in a Docker build), set TORCH_INDEX_URL to PyTorch's CPU index.
    .venv/bin/python -c "import torch" 2>/dev/null ||
      .venv/bin/python -m pip install -q ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.13.0
    .venv/bin/python -m pip install -q -e ".[test]"
    echo "$want" > .venv/.bliss-installed
  fi
}

test_tools() {
  # tests/ops drive Debian's Chromium headless (the Prefect UI) and a throwaway PostgreSQL cluster (the Prefect
  # server's database): install them if missing (about a minute the first time).
  local need=()
  command -v chromium >/dev/null 2>&1 || need+=(chromium)
  compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || need+=(postgresql)
  if [ ${#need[@]} -gt 0 ]; then
    echo "installing ${need[*]} (for tests/ops)"
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
    $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
  fi
}

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
  setup) setup ;;
  demo)
    setup
    .venv/bin/bliss demo "$@"
    ;;
  test)
    setup
    test_tools
    .venv/bin/python -m pytest "$@"
    ;;
  *) echo "usage: ./run.sh demo | test [pytest args] | setup" >&2; exit 2 ;;
esac
