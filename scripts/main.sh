#!/usr/bin/env bash
# Install racelog with pinned dependencies into .venv and run the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -c constraints.txt torch==2.13.0
.venv/bin/pip install -q -c constraints.txt -e .
.venv/bin/racelog record dqn --map barto-big --mode RS-N --episodes 50000 --eval-episodes 2000 --replays 1
.venv/bin/racelog query compare
