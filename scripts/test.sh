#!/usr/bin/env bash
# Set up a virtual environment (CPU build of torch), lint with ruff, and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/pip install -q torch==2.13.0 2>&1 | grep -v "is ignored" || true
.venv/bin/pip install -q -e ".[sim,export,test]" 2>&1 | grep -v "is ignored" || true
.venv/bin/ruff check src tests
.venv/bin/python -m pytest -q "$@"
