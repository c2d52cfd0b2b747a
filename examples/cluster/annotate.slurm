#!/bin/bash
# Slurm array: task i of N runs `dtp annotate --shard i/N`; the merge job
# waits for the whole array:
#   jid=$(sbatch --parsable examples/cluster/annotate.slurm)
#   sbatch --dependency=afterany:$jid --wrap "dtp annotate merge --videos list.txt \
#       $(for i in $(seq 0 7); do printf -- '--out-dir out/shard-%s ' $i; done) -o out/merged"
# A resubmitted task resumes where it stopped (finished videos are skipped).
#SBATCH --job-name=dtp-annotate
#SBATCH --array=0-7
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=4
#SBATCH --time=24:00:00
#SBATCH --output=logs/annotate-%a.log
set -eu
N=8
dtp annotate --videos list.txt \
    --out-dir "out/shard-$SLURM_ARRAY_TASK_ID" \
    --shard "$SLURM_ARRAY_TASK_ID/$N" \
    --detector yolov3:weights/yolov3.safetensors
