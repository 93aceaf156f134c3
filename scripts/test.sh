#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Tests build splatfacto models, whose LPIPS metric loads AlexNet weights through torch.hub: offline,
# a random-weight stub in the repository's own private folder (never the user's torch cache).
export TORCH_HOME=$PWD/.cache/torch_home
.venv/bin/python -m cagegs_ns.offline_weights "$TORCH_HOME"
.venv/bin/python -m pytest tests -q -rs "$@"
