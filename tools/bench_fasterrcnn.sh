#!/usr/bin/env bash
# Faster R-CNN speed on one 1280x720 frame (min_size 800, so 800x1344
# padded): `dtp bench annotate --detector fasterrcnn:W` on the default
# adapter, with its stages, beside torchvision on the CPU (2 threads) in the
# same run. W is the random-weight checkpoint of tools/fasterrcnn_reference.py
# (the timing does not depend on the weights' values).
# Usage: tools/bench_fasterrcnn.sh [DTP] [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
dtp=${1:-target/release/dtp}
py=${2:-.venv-references/bin/python}
w=tools/out/fasterrcnn/weights.safetensors
[ -e "$w" ] || "$py" tools/fasterrcnn_reference.py
echo "== dtp, 1280x720 at min_size 800"
"$dtp" bench annotate --detector "fasterrcnn:$w" --size 720x1280 --frames 2 --json
echo "== torchvision CPU, 2 threads"
"$py" tools/fasterrcnn_reference.py --bench
