#!/usr/bin/env bash
# The README's install outside the repository, with the newest versions pyproject allows
# (no constraints file) and no extra: build the wheel, install it into a fresh venv in a
# temporary folder, then run the tour's base commands there (record, replay an episode,
# --compare and --training, query, a smoke study and its report), and check that a command
# needing an extra says so in one line.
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
"$rl" maps > /dev/null
"$rl" map barto-small --setting NS-ZV-D > /dev/null
"$rl" runs --root rec
"$rl" show fresh --root rec > /dev/null
"$rl" study --scale smoke --map barto-small --root rec --name st --jobs 2
"$rl" report st --root rec --out report > /dev/null
test -s report/report.md
# a command that needs an extra: one line naming it, exit 2, before any work
set +e
err="$("$rl" study --scale smoke --method x=sb3:PPO --root rec 2>&1)"
code=$?
set -e
if [ "$code" != 2 ] || [ "$(printf '%s\n' "$err" | wc -l)" != 1 ] || [[ "$err" != *"racelog[sb3]"* ]]; then
  echo "expected one line naming racelog[sb3] and exit 2, got exit $code: $err"
  exit 1
fi
"$work/venv/bin/rerun" rrd verify ep.rrd compare.rrd training.rrd
echo "fresh install: record, replay, compare, training, query, study and report work with no extra"
# racelog[ui]: the page over the same root, each page fetched once
"$pip" install -q "$(ls "$work"/wheels/racelog-*.whl)[ui]"
port="$("$work/venv/bin/python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
RACELOG_CACHE="$work/cache" "$rl" ui --root rec --port "$port" > ui.log 2>&1 &
ui=$!
trap 'kill "$ui" 2> /dev/null; rm -rf "$work"' EXIT
for _ in $(seq 120); do curl -s -o /dev/null "http://127.0.0.1:$port/" && break; sleep 0.5; done
for path in / /run/fresh /run/st-eval "/compare?run=st-eval&run=fresh" /studies /study/st \
  "/sql?query=success_rate" "/api/curves?run=fresh" \
  "/replay?view=episode&run=fresh&agent=expert&setting=NS-ZV-D&episode=0" \
  /viewer/index.html /static/plotly.min.js; do
  code="$(curl -s -o /dev/null -w '%{http_code}' "http://127.0.0.1:$port$path")"
  [ "$code" = 200 ] || { echo "racelog ui: $path answered $code"; cat ui.log; exit 1; }
done
echo "fresh install: racelog[ui] serves every page"
