#!/usr/bin/env bash
# Set up a virtual environment (CPU build of torch), lint with ruff, and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip >/dev/null 2>&1 || true
# TORCH_INDEX_URL (e.g. https://download.pytorch.org/whl/cpu): where to take torch from. Public PyPI's Linux
# x86_64 torch==2.13.0 is the CUDA build (GBs); the machines this project is built on take a CPU wheel from disk.
.venv/bin/pip install -q torch==2.13.0 ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} 2>&1 | grep -v "is ignored" || true
.venv/bin/pip install -q -e ".[sim,export,test]" 2>&1 | grep -v "is ignored" || true
.venv/bin/ruff check src tests
.venv/bin/python -m pytest -q "$@"
