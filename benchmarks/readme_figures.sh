#!/usr/bin/env bash
# Re-measures the durations the README quotes, at the current commit, into a fresh root:
# the main job's training and evaluation (scripts/main.sh's record command) and the
# tour's small sample run. Prints each command's wall time and the lines it printed.
#   bash benchmarks/readme_figures.sh   (with .venv made by scripts/main.sh or test.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
rl="$PWD/.venv/bin/racelog"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
echo "commit $(git rev-parse --short HEAD), $(nproc) cores, $(date -u +%Y-%m-%d)"
run() {
  local t0=$SECONDS
  "$rl" "$@" --root "$work/rec" > "$work/out.txt" 2> /dev/null
  echo "$((SECONDS - t0)) s: racelog $*"
  sed -n '1,3p' "$work/out.txt"
}
run record dqn --map barto-big --mode RS-N --episodes 50000 --eval-episodes 2000 --replays 1
run record dqn --map barto-small --mode RS-N --episodes 10000 --eval-episodes 1000 \
  --settings NS-ZV-D,NS-ZV-N
