#!/usr/bin/env bash
# FlowNet2-CSS latency: dtp on the default adapter beside the plain-PyTorch
# reference on the CPU (2 threads), size by size in one run, so both see the
# same machine load. Usage: tools/bench_flownet2css.sh [DTP] [SIZE...]
# (DTP defaults to target/release/dtp, sizes to 384x512 704x1280).
set -euo pipefail
cd "$(dirname "$0")/.."
dtp=${1:-target/release/dtp}
shift || true
sizes=("$@")
[ ${#sizes[@]} -eq 0 ] && sizes=(384x512 704x1280)
for s in "${sizes[@]}"; do
    echo "== $s"
    "$dtp" bench flownet2css --size "$s" --iters 3 --json
    python3 tools/flownet2css_reference.py --bench "$s" --threads 2 --iters 3
done
