#!/usr/bin/env bash
# The mutation score of one module against the tests that guard it: mutmut in a clone of
# the repository at COMMIT, with .venv's packages (bash scripts/test.sh makes .venv).
#   bash scripts/mutation.sh COMMIT racelog/model/physics.py tests/test_physics.py ...
# MUTMUT_CHILDREN sets mutmut's parallel test processes (2).
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
commit="$1"
module="$2"
shift 2
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
git clone -q "$repo" "$work/r"
cd "$work/r"
git checkout -q "$commit"
cp -r maps racelog/_maps  # the packages the wheel maps maps/ and queries/ to
cp -r queries racelog/_queries
tests=$(printf '    %s\n' "$@")
cat > setup.cfg <<CFG
[mutmut]
source_paths = racelog/
only_mutate = $module
pytest_add_cli_args_test_selection =
$tests
timeout_multiplier = 5
pytest_add_cli_args =
    -p
    no:cacheprovider
    -p
    no:xdist
CFG
"$repo/.venv/bin/pip" install -q mutmut==3.8.1 2> /dev/null
"$repo/.venv/bin/mutmut" run --max-children "${MUTMUT_CHILDREN:-2}" > mutmut.log 2>&1 ||
  { tail -30 mutmut.log; exit 1; }
"$repo/.venv/bin/mutmut" results --all true > results.txt 2>&1 || true
# a mutant that makes a test hang (timeout) counts as caught, as in mutmut's own score
killed=$(grep -c -E ": (killed|timeout)$" results.txt || true)
survived=$(grep -c ": survived" results.txt || true)
other=$(grep -v -c -E ": (killed|timeout|survived)$" results.txt || true)
timeouts=$(grep -c ": timeout$" results.txt || true)
echo "$module at $(git rev-parse --short HEAD) with $*: $killed killed ($timeouts by a timeout), $survived survived, $other not run (no test reaches them)"
python3 -c "k, s = $killed, $survived; print(f'mutation score {k / (k + s):.3f} ({k} of {k + s})')"
grep ": survived" results.txt | head -40
