#!/usr/bin/env bash
# Training samples/s of the DTP ResNet-18 (partial BN, MSE, backward, Adam):
# dtp on the default adapter beside PyTorch on the CPU (2 threads), batch by
# batch in one run, so both see the same machine load.
# Usage: tools/bench_train.sh [DTP] [BATCH...] (DTP defaults to
# target/release/dtp, batches to 8 64; size 224x224, m = 9; ITERS timed
# steps after a warm-up, 3 by default).
set -euo pipefail
cd "$(dirname "$0")/.."
dtp=${1:-target/release/dtp}
shift || true
batches=("$@")
[ ${#batches[@]} -eq 0 ] && batches=(8 64)
iters=${ITERS:-3}
for b in "${batches[@]}"; do
    echo "== batch $b"
    "$dtp" bench train --batch "$b" --iters "$iters" --json
    python3 tools/train_reference.py --bench "$b" --iters "$iters"
done
