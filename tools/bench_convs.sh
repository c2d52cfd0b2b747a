#!/usr/bin/env bash
# The conv core against the adapter and against PyTorch CPU, in one
# run so that all see the same machine load: the engine's GEMMs at 1024^3
# (the 8x8-tile "Large" matmul is the plain yardstick), ResNet-18 at batch 1
# and 8, FlowNet2-CSS at 384x512 and YOLOv3 at 416, each with the per-layer
# kernel table (Winograd where it pays) and with DTP_WINOGRAD=off, then the
# same networks in PyTorch on the CPU with 2 threads.
# Usage: tools/bench_convs.sh [DTP] [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
dtp=${1:-target/release/dtp}
py=${2:-.venv-references/bin/python}
echo "== matmul"
"$dtp" bench matmul --iters 3 --json
for wino in on off; do
    echo "== DTP_WINOGRAD=$wino: resnet18"
    DTP_WINOGRAD=$wino "$dtp" bench resnet18 --batch 1 --batch 8 --iters 3 --json
    echo "== DTP_WINOGRAD=$wino: flownet2css 384x512"
    DTP_WINOGRAD=$wino "$dtp" bench flownet2css --size 384x512 --iters 3 --json
    echo "== DTP_WINOGRAD=$wino: yolov3 416 (bench annotate)"
    DTP_WINOGRAD=$wino "$dtp" bench annotate --input-size 416 --frames 2 --json
done
echo "== PyTorch CPU, 2 threads"
"$py" tools/resnet18_reference.py --bench
"$py" tools/flownet2css_reference.py --bench 384x512 --threads 2 --iters 3
"$py" tools/yolov3_reference.py --bench 416 --threads 2 --iters 3
