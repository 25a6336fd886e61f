#!/usr/bin/env bash
# Install fleetmerge with its test and simulator extras into ./.venv, then lint, type-check and test.
# Usage: bash scripts/test.sh            (fast tier; CI=true also runs the slow tier)
#        FLEETMERGE_TEST_TIER=all bash scripts/test.sh
#        FLEETMERGE_TEST_WORKERS=0 bash scripts/test.sh   (fast tier in one process; default: a
#                                                      pytest worker per core, at most 4)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# shellcheck disable=SC1091
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet -e ".[test,tools,metaworld,flower,rl,log,lerobot]"

ruff check src tests perf examples
ruff format --check src tests perf examples
mypy

tier=${FLEETMERGE_TEST_TIER:-$([ "${CI:-}" = "true" ] && echo all || echo fast)}
# pytest exits 5 when it collects no tests: a failure for the main tier (something is broken),
# an empty tier for the optional slow one.
run_pytest() {
  local empty_ok=$1
  shift
  set +e
  python -m pytest "$@"
  local rc=$?
  set -e
  if [ "$rc" -eq 5 ]; then
    if [ "$empty_ok" = yes ]; then
      echo "no tests in this tier: $*"
      return 0
    fi
    echo "pytest collected no tests for: $*" >&2
    return 1
  fi
  return "$rc"
}
# One pytest worker process per usable core (at most 4; FLEETMERGE_TEST_WORKERS=0 runs in this
# process): each test runs on one torch thread (tests/conftest.py), so two workers use a 2-core
# machine as two seeds' processes do, and the fast tier takes about half its one-process time.
workers=${FLEETMERGE_TEST_WORKERS:-$(python -c 'import os; n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(); print(min(4, n or 1))')}
run_pytest no -q -m "not slow" --timeout=900 -n "$workers"
if [ "$tier" = "all" ]; then
  run_pytest yes -q -m "slow" --timeout=1800
fi
