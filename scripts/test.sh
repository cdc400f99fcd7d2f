#!/usr/bin/env bash
# Install racelog with pinned test dependencies into .venv, lint, and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
# rerun's viewer renders headless screenshots with a software GPU (Debian's mesa-vulkan-drivers)
if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null && [ ! -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ]; then
  (apt-get install -y -qq mesa-vulkan-drivers > /dev/null 2>&1 ||
    (apt-get update -qq > /dev/null && apt-get install -y -qq mesa-vulkan-drivers > /dev/null)) ||
    echo "warning: could not install mesa-vulkan-drivers; the viewer screenshot test will be skipped"
fi
python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -c constraints.txt torch==2.13.0
.venv/bin/pip install -q -c constraints.txt -e '.[test,ray]'
.venv/bin/ruff check racelog tests benchmarks
# two workers (pytest-xdist), each file's tests on one of them: they share its fixtures
.venv/bin/python -m pytest -q -n 2 --dist loadfile --durations=25 "$@"
