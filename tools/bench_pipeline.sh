#!/usr/bin/env bash
# The main job's frame latency at 1280x720: `dtp bench pipeline` on the
# default adapter beside the plain-PyTorch pipeline on the CPU (2 threads),
# count by count in one run, so both see the same machine load.
# Usage: tools/bench_pipeline.sh [DTP] [FLOW] [COUNT...]
# (DTP defaults to target/release/dtp, FLOW to flownet2css, counts to 1 5 20).
# The PyTorch side always runs FlowNet2-CSS (no Farneback there): with
# farneback compare its stages after the flow, not the frame rate.
# FlowNet2-CSS at 1280x704 takes minutes per pair on lavapipe: one timed
# frame per measurement (ITERS, default 1).
set -euo pipefail
cd "$(dirname "$0")/.."
dtp=${1:-target/release/dtp}
flow=${2:-flownet2css}
shift 2 || shift $# || true
counts=("$@")
[ ${#counts[@]} -eq 0 ] && counts=(1 5 20)
iters=${ITERS:-1}
for n in "${counts[@]}"; do
    echo "== $n pedestrians"
    "$dtp" bench pipeline --flow "$flow" --pedestrians "$n" --iters "$iters" --json
    python3 tools/pipeline_reference.py --pedestrians "$n" --threads 2 --iters "$iters" --json
done
