#!/usr/bin/env bash
# Creates .venv in the checkout and installs locokit with its pinned dependencies into it.
# Idempotent: reinstalls only when pyproject.toml changed since the last install.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
if ! command -v "$PY" >/dev/null 2>&1; then
  echo "setup: $PY not found; locokit needs Python 3.11 (set PYTHON=/path/to/python3.11)" >&2
  exit 2
fi
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.locokit-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing locokit and its pinned dependencies into .venv (log: .venv/install.log)"
  if ! .venv/bin/python -m pip install -e '.[test]' \
      > .venv/install.log 2>&1; then
    tail -n 30 .venv/install.log >&2
    echo "setup: pip install failed; the whole log is .venv/install.log" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi
# out/ (ignored by git) is where the docs' examples write their logs and JSON: `--log` and `--json` refuse a
# folder that does not exist rather than lose a run's results at its end.
mkdir -p out
