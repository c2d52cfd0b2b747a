#!/usr/bin/env bash
# Machine-annotation speed: `dtp bench annotate` (YOLOv3 at 416 letterboxed
# from 1280x720, then DeepSORT) on the default adapter beside the PyTorch
# YOLOv3 network on the CPU (2 threads) at the same input, in one run, so
# both see the same machine load. Usage: tools/bench_annotate.sh [DTP] [SIZE]
# (DTP defaults to target/release/dtp, SIZE, the network input, to 416).
set -euo pipefail
cd "$(dirname "$0")/.."
dtp=${1:-target/release/dtp}
size=${2:-416}
echo "== dtp, ${size}x${size} from 1280x720"
"$dtp" bench annotate --input-size "$size" --frames 2 --json
echo "== PyTorch CPU, ${size}x${size}"
python3 tools/yolov3_reference.py --bench "$size" --threads 2 --iters 3
