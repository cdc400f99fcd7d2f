#!/usr/bin/env bash
# Install racelog with pinned test dependencies into .venv, lint, and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -c constraints.txt torch==2.13.0
.venv/bin/pip install -q -c constraints.txt -e '.[test]'
.venv/bin/ruff check racelog tests benchmarks
.venv/bin/python -m pytest -q "$@"
