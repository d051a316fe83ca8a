#!/usr/bin/env bash
# Creates ./.venv and installs torchrl-srpo with the exact, CI-tested dependency set.
# Usage: bash scripts/bootstrap.sh [extra ...]   (extras: test, bench, video; default: test)
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${*:-test}"
extras="${extras// /,}"
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -c constraints/ci.txt -e ".[${extras}]"
echo "torchrl-srpo installed in .venv ($(.venv/bin/python -c 'import torch, torchrl; print(f"torch {torch.__version__}, torchrl {torchrl.__version__}")'))"
