#!/usr/bin/env bash
# The README's install outside the repository, with the newest versions pyproject allows
# (no constraints file): build the wheel, install it into a fresh venv in a temporary
# folder, then record, replay (an episode, --compare, --training) and query from there.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
pip="$work/venv/bin/pip"
"$pip" install -q --upgrade pip
"$pip" wheel -q --no-deps -w "$work/wheels" "$repo"
"$pip" install -q torch==2.13.0
"$pip" install -q "$work"/wheels/racelog-*.whl
"$pip" list 2>/dev/null | grep -i -E '^(numpy|torch|pyarrow|duckdb|mcap|rerun-sdk) '
cd "$work"
export HOME="$work"  # rerun keeps its settings there, not in the user's home
rl="$work/venv/bin/racelog"
"$rl" record dqn --map barto-small --mode RS-N --episodes 300 --eval-episodes 20 \
  --replays 1 --name fresh --root rec
"$rl" replay fresh --agent best --root rec --setting NS-ZV-D --episode 0 --out ep.rrd
"$rl" replay fresh:best --compare fresh:final --root rec --setting RS-ZV-D --episode 1 \
  --out compare.rrd
"$rl" replay fresh --training --root rec --out training.rrd
"$rl" query success_rate --root rec
"$work/venv/bin/rerun" rrd verify ep.rrd compare.rrd training.rrd
echo "fresh install: record, replay, compare, training and query work"
