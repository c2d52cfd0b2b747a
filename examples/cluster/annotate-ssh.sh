#!/bin/bash
# Plain ssh: shard i on host i, all sharing /data (NFS); then merge here.
# Rerunning the script resumes every shard.
set -eu
HOSTS=(gpu01 gpu02 gpu03 gpu04)
N=${#HOSTS[@]}
pids=()
for i in "${!HOSTS[@]}"; do
    ssh "${HOSTS[$i]}" "dtp annotate --videos /data/list.txt \
        --out-dir /data/out/shard-$i --shard $i/$N \
        --detector yolov3:/data/weights/yolov3.safetensors" \
        > "annotate-$i.log" 2>&1 &
    pids+=($!)
done
status=0
for p in "${pids[@]}"; do
    wait "$p" || status=1    # some video failed, or a host: see the logs
done
dtp annotate merge --videos /data/list.txt \
    $(for i in $(seq 0 $((N - 1))); do printf -- '--out-dir /data/out/shard-%s ' "$i"; done) \
    -o /data/out/merged
exit $status
