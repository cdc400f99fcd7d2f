#!/usr/bin/env bash
# Install racelog with pinned test dependencies into .venv, lint, and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
# rerun's viewer renders headless screenshots with a software GPU (Debian's
# mesa-vulkan-drivers); racelog ui's pages are tested in Debian's chromium
need=()
[ -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ] || need+=(mesa-vulkan-drivers)
command -v chromium > /dev/null || need+=(chromium)
if [ "${#need[@]}" -gt 0 ] && [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
  export DEBIAN_FRONTEND=noninteractive
  (apt-get install -y -qq "${need[@]}" > /dev/null 2>&1 ||
    (apt-get update -qq > /dev/null && apt-get install -y -qq "${need[@]}" > /dev/null)) ||
    echo "warning: could not install ${need[*]}; the viewer screenshot and ui tests will be skipped"
fi
python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -c constraints.txt torch==2.13.0
.venv/bin/pip install -q -c constraints.txt -e '.[test,ray,ui,cli]'
.venv/bin/ruff check racelog tests benchmarks
# the venv's commands (duckdb, rerun) on PATH, as in an activated venv; two workers
# (pytest-xdist), each file's tests on one of them: they share its fixtures
export PATH="$PWD/.venv/bin:$PATH"
.venv/bin/python -m pytest -q -n 2 --dist loadfile --durations=25 "$@"
