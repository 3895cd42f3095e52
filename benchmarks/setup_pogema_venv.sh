#!/usr/bin/env bash
# Create a stand-alone virtual environment with POGEMA 1.4.0 for the
# side-by-side throughput benchmark (benchmarks/pogema_throughput.py).
#
# This venv is deliberately kept out of CI and out of the project's own
# environment: POGEMA 1.4.0 pins gymnasium==0.28.1 (it breaks on gymnasium
# 1.x), numpy<=1.26.4 and pydantic<=1.9.1.
#
# Usage: bash benchmarks/setup_pogema_venv.sh [VENV_PATH]   (default .pogema-venv in the repository root)
set -euo pipefail

VENV="${1:-$(cd "$(dirname "$0")/.." && pwd)/.pogema-venv}"
PYTHON="${PYTHON:-python3}"

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi

"$VENV/bin/python" -m pip install --upgrade pip
# No torch: POGEMA itself does not need it and the benchmark uses random actions.
"$VENV/bin/python" -m pip install \
    "pogema==1.4.0" \
    "gymnasium==0.28.1" \
    "numpy<2" \
    "pydantic>=1.8.2,<=1.9.1"

"$VENV/bin/python" -c "import pogema, gymnasium, numpy; print('pogema', pogema.__version__, '| gymnasium', gymnasium.__version__, '| numpy', numpy.__version__)"
echo "POGEMA venv ready: $VENV"
echo "Run: $VENV/bin/python benchmarks/pogema_throughput.py --json benchmarks/results/pogema.json"
