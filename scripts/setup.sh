#!/usr/bin/env bash
# One-time (and idempotent) set-up: a virtual environment in .venv with physhead-mi installed
# editable, and a libLLVM that Dr.Jit 1.5 can use (libllvm19 from apt when root on Debian).
# Every Makefile target runs it first; it prints what it did.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}

# 1. libLLVM >= 16 (Dr.Jit 1.5 aborts with Debian 12's LLVM 15). Stdlib only: runs before pip.
"$PYTHON" physhead_mi/llvm.py --install

# 2. virtual environment + packages (re-installed only when pyproject.toml changes)
if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating virtual environment $VENV (with $("$PYTHON" --version))"
    "$PYTHON" -m venv "$VENV"
fi
stamp="$VENV/.physhead-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "setup: installing physhead-mi and its pinned dependencies into $VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q -e ".[test]"
    touch "$stamp"
else
    echo "setup: $VENV is up to date"
fi
