#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export TORCH_HOME=${TORCH_HOME:-$PWD/.cache/torch_home}
.venv/bin/python -m pytest tests -q -rs "$@"
