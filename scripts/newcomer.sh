#!/usr/bin/env bash
# What a newcomer does: clone the repository fresh, run the README's first command (install and the
# main job) with the smoke preset so that it fits CI, and check that the table, the report and its
# plots are there. The full main job's time is measured by perf/main_job.py.
# Usage: bash scripts/newcomer.sh            (clones this checkout's committed HEAD)
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
git clone --quiet "$repo" "$work/fleetmerge"
cd "$work/fleetmerge"
# the README's first command, as written there, with the smoke preset added to its fleetmerge run
first=$(grep -m1 -E '^python3 -m venv .* && fleetmerge run' README.md)
echo "README's first command: $first --preset smoke --out runs/newcomer"
start=$(date +%s)
eval "$first --preset smoke --out runs/newcomer" >table.txt 2>progress.txt || {
  tail -40 progress.txt >&2
  exit 1
}
echo "installed and ran in $(($(date +%s) - start)) s"
cat table.txt
fail() { echo "newcomer check failed: $*" >&2; exit 1; }
grep -q '^method ' table.txt || fail "no table in the terminal"
grep -q '^score: ' table.txt || fail "the table does not say what its score is"
grep -q '^fleetmerge run: ' progress.txt || fail "no banner before the run"
tr '\r' '\n' <progress.txt | grep -q '^seed 0 ' || fail "no score line as a method finished"
for f in report.md summary.json plots/scores.png; do
  [ -s "runs/newcomer/$f" ] || fail "runs/newcomer/$f is missing"
done
grep -q '^score: ' runs/newcomer/report.md || fail "report.md does not say what its score is"
echo "newcomer check passed"
