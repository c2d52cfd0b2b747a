#!/usr/bin/env bash
# Online forecasting's per-frame latency at 1280x720: `dtp forecast
# --detector builtin` (HOG) with Farneback flow on the embedded held-out clip
# scaled to 1280x720, without and with DTP weights, from a file (every frame
# processed), then live over loopback UDP at the clip's real rate with
# --realtime (frames that arrive during a step are dropped; the clip looped 4
# times, 16 s). Each run prints
# its latency table (median, p95, max by stage).
# Usage: tools/latency_online.sh [DTP] [FRAMES]   (FRAMES: source frames, 40)
set -euo pipefail
cd "$(dirname "$0")/.."
dtp=${1:-target/release/dtp}
frames=${2:-40}
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
clip=$dir/clip720.mp4
ffmpeg -v error -y -i assets/demo/vtest_heldout.mp4 -vf scale=1280:720 \
    -c:v libx264 -crf 18 -g 10 "$clip"
echo "== file, no DTP weights"
"$dtp" forecast --video "$clip" --detector builtin --frames "$frames" -o "$dir/a.csv"
echo "== file, DTP weights (models/dtp_vtest.safetensors)"
"$dtp" forecast --video "$clip" --detector builtin --frames "$frames" \
    --dtp-weights models/dtp_vtest.safetensors -o "$dir/b.csv"
echo "== live: UDP at the clip's rate, --realtime, DTP weights"
port=$((20000 + RANDOM % 20000))
"$dtp" forecast --video "udp://127.0.0.1:$port" --detector builtin --realtime \
    --dtp-weights models/dtp_vtest.safetensors -o "$dir/c.csv" &
receiver=$!
sleep 3   # the receiver binds the port before the first packet
ffmpeg -v error -re -stream_loop 3 -i "$clip" -c copy -f mpegts "udp://127.0.0.1:$port?pkt_size=1316"
wait "$receiver"
