#!/usr/bin/env bash
# Sets up .venv with skyloc and its test tools. Safe to run again (it only installs what is missing).
set -euo pipefail
cd "$(dirname "$0")"
PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# This machine keeps a CPU wheel of torch 2.13.0 on local disk; plain `torch` would pull a multi-GB CUDA build.
# Elsewhere pyproject's torch range lets pip pick the user's own build.
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
    .venv/bin/python -m pip install -q torch==2.13.0 || .venv/bin/python -m pip install -q "torch>=2.1,<3"
fi
# SKYLOC_EXTRAS adds optional extras, e.g. SKYLOC_EXTRAS=test,ray (CI does, so the Ray tests run there too).
.venv/bin/python -m pip install -q -e ".[${SKYLOC_EXTRAS:-test}]"
echo "skyloc is installed in .venv: .venv/bin/skyloc --help"
