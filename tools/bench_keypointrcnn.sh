#!/usr/bin/env bash
# Keypoint R-CNN speed on one 1280x720 frame (min_size 800: 750x1333,
# padded 768x1344): `dtp infer keypointrcnn` on the default adapter (the
# whole model, then the keypoint head alone on 4 given boxes, as `dtp pose`
# runs it), then torchvision on the CPU (2 threads). W is the random-weight
# checkpoint of tools/keypointrcnn_reference.py; the frame is random, so
# the detection count (printed by both) is what these weights make of it.
# Usage: tools/bench_keypointrcnn.sh [DTP] [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
dtp=${1:-target/release/dtp}
py=${2:-.venv-references/bin/python}
w=tools/out/keypointrcnn/weights.safetensors
[ -e "$w" ] || "$py" tools/keypointrcnn_reference.py
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$py" - "$tmp" <<'PY'
import sys, torch
from safetensors.torch import save_file
g = torch.Generator().manual_seed(7)
image = torch.rand(3, 720, 1280, generator=g)
boxes = torch.tensor([[100., 200., 180., 420.], [500., 150., 620., 560.],
                      [900., 300., 960., 450.], [20., 10., 400., 710.]])
save_file({"image": image}, f"{sys.argv[1]}/frame.safetensors")
save_file({"image": image, "boxes": boxes}, f"{sys.argv[1]}/frame_boxes.safetensors")
PY
for input in frame frame_boxes; do
  echo "== dtp infer keypointrcnn, $input, 1280x720 at min_size 800"
  /usr/bin/time -f "wall %e s" "$dtp" infer keypointrcnn --weights "$w" \
    --input "$tmp/$input.safetensors" --output "$tmp/out.safetensors"
done
echo "== torchvision CPU, 2 threads"
"$py" tools/keypointrcnn_reference.py --bench --out "$tmp/ref"
