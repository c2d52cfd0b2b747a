#!/usr/bin/env bash
# The paper's Tables I-III on your JAAD copy, each printed beside the
# paper's figures (docs/training.md, "The paper's tables").
#
#   scripts/paper-tables.sh --jaad ANNOTATIONS_DIR --videos VIDEOS_DIR \
#       --init imagenet:resnet18_imagenet.safetensors \
#       --flow flownet2css:FlowNet2-CSS.safetensors --out OUT \
#       [--pretrain-samples S.csv --pretrain-videos DIR] \
#       [--tables 1,2,3] [--epochs N] [--dtp PATH] [--dry-run]
#       [--fpl-streams loc,ego,pose] [--poses POSES_DIR] [--fpl-epochs N]
#       [-- EXTRA dtp train ARGS]
#
# Table I:   inputs rgb, flow1, flow5, flow9 (target correction), 5 folds each.
# Table II:  flow9 with the correction target and with raw displacement;
#            FPL (--model fpl over --fpl-streams, default loc,ego; pose
#            needs --poses, a folder of `dtp pose` files) with both targets.
# Table III: flow9 without and with pre-training on machine-annotated
#            samples (`dtp annotate --samples`), split 80/20 by track
#            (--val-fraction 0.2), then fine-tuned on each fold; FPL
#            (correction) the same way.
# Every run is OUT/<table>/<variant>/fold<K>; a finished run (test.json) is
# skipped and a killed one resumed, so the script can be re-run after an
# interruption. Each table is `dtp train summary` over its 5 folds: the test
# mean with a 95% confidence interval, as the paper reports.
set -euo pipefail

dtp=${DTP:-dtp}
jaad="" videos="" init="" flow="farneback" out="" tables="1,2,3" epochs="" dry=0
pre_samples="" pre_videos="" fpl_streams="loc,ego" poses="" fpl_epochs=""
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --jaad) jaad=$2; shift 2 ;;
    --videos) videos=$2; shift 2 ;;
    --init) init=$2; shift 2 ;;
    --flow) flow=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --tables) tables=$2; shift 2 ;;
    --epochs) epochs=$2; shift 2 ;;
    --pretrain-samples) pre_samples=$2; shift 2 ;;
    --pretrain-videos) pre_videos=$2; shift 2 ;;
    --dtp) dtp=$2; shift 2 ;;
    --fpl-streams) fpl_streams=$2; shift 2 ;;
    --poses) poses=$2; shift 2 ;;
    --fpl-epochs) fpl_epochs=$2; shift 2 ;;
    --dry-run) dry=1; shift ;;
    --) shift; extra=("$@"); break ;;
    *) echo "paper-tables.sh: unknown argument $1 (see the header of $0)" >&2; exit 2 ;;
  esac
done
for v in jaad videos init out; do
  if [ -z "${!v}" ]; then echo "paper-tables.sh: --$v is required" >&2; exit 2; fi
done
if [ -n "$pre_samples" ] && [ -z "$pre_videos" ]; then
  echo "paper-tables.sh: --pretrain-samples needs --pretrain-videos" >&2; exit 2
fi
case ",$fpl_streams," in
  *,pose,*) [ -n "$poses" ] || { echo "paper-tables.sh: --fpl-streams with pose needs --poses" >&2; exit 2; } ;;
esac
# FPL's options: its streams, poses and epochs (default --epochs, else dtp's).
fpl=(--model fpl --streams "$fpl_streams")
[ -n "$poses" ] && fpl+=(--poses "$poses")
[ -z "$fpl_epochs" ] && fpl_epochs=$epochs
[ -n "$fpl_epochs" ] && fpl+=(--epochs "$fpl_epochs")

run() {
  echo "+ $*" >&2
  if [ "$dry" = 0 ]; then "$@"; fi
}

# train OUTDIR ARGS...: one `dtp train`, skipped when done, resumed when killed.
train() {
  local dir=$1; shift
  if [ -f "$dir/test.json" ]; then
    echo "done: $dir" >&2; return
  fi
  # A finished run resumed returns at once (pre-training has no test.json).
  local resume=()
  [ -f "$dir/checkpoint.safetensors" ] && resume=(--resume)
  # DTP's --epochs; FPL's come in its own options.
  local ep=()
  case " $* " in *" --model fpl "*) ;; *) [ -n "$epochs" ] && ep=(--epochs "$epochs") ;; esac
  run "$dtp" train --videos "$videos" --flow "$flow" -o "$dir" "${resume[@]}" "$@" "${ep[@]}" "${extra[@]}"
}

# folds DIR ARGS...: the 5 JAAD folds of one variant.
folds() {
  local dir=$1; shift
  for k in 1 2 3 4 5; do
    train "$dir/fold$k" --jaad-annotations "$jaad" --fold "$k" "$@"
  done
}

summary() {
  local label=$1 dir=$2
  echo "== ours: $label"
  if [ "$dry" = 0 ]; then "$dtp" train summary "$dir"/fold1 "$dir"/fold2 "$dir"/fold3 "$dir"/fold4 "$dir"/fold5; fi
}

has() { case ",$tables," in *",$1,"*) return 0 ;; *) return 1 ;; esac; }

if has 1; then
  for input in rgb flow1 flow5 flow9; do
    folds "$out/table1/$input" --input "$input" --init "$init"
  done
  echo
  echo "Table I (paper): input modality, test mean over 5 folds"
  cat <<'EOF'
  CA                     MSE 1426  DE@5 15.3  DE@10 28.3  DE@15 52.8
  CV                     MSE 1148  DE@5 16.0  DE@10 26.4  DE@15 47.5
  RGB frame              MSE 1042  DE@5 11.6  DE@10 24.9  DE@15 45.2
  Optical flow frame     MSE  873  DE@5 11.1  DE@10 23.0  DE@15 41.2
  5 optical flow frames  MSE  651  DE@5  9.4  DE@10 19.3  DE@15 35.6
  9 optical flow frames  MSE  610  DE@5  9.2  DE@10 18.7  DE@15 34.6
EOF
  for input in rgb flow1 flow5 flow9; do summary "input $input" "$out/table1/$input"; done
fi

if has 2; then
  # flow9 with the correction is Table I's run; only displacement is new.
  folds "$out/table1/flow9" --input flow9 --init "$init"
  folds "$out/table2/displacement" --input flow9 --target displacement --init "$init"
  echo
  echo "Table II (paper): DTP with and without the CV correction term"
  cat <<'EOF'
  DTP, displacement      MSE 1404 ± 94   DE@15 54.6 ± 2.6
  DTP, CV correction     MSE  610 ± 21   DE@15 34.6 ± 0.5
EOF
  summary "displacement" "$out/table2/displacement"
  summary "CV correction" "$out/table1/flow9"
  folds "$out/table2/fpl-displacement" "${fpl[@]}" --target displacement
  folds "$out/table2/fpl-correction" "${fpl[@]}" --target correction
  echo
  echo "Table II (paper): FPL with and without the CV correction term"
  cat <<'EOF'
  FPL, displacement      MSE 1405 ± 182  DE@15 49.5 ± 2.9
  FPL, CV correction     MSE  881 ± 44   DE@15 41.3 ± 1.2
EOF
  summary "FPL $fpl_streams, displacement" "$out/table2/fpl-displacement"
  summary "FPL $fpl_streams, CV correction" "$out/table2/fpl-correction"
fi

if has 3; then
  if [ -z "$pre_samples" ]; then
    echo "Table III skipped: no --pretrain-samples (machine-annotated, dtp annotate --samples)" >&2
  else
    folds "$out/table1/flow9" --input flow9 --init "$init"
    # Pre-training: 80/20 by track, validation decides the best epoch.
    videos_jaad=$videos
    videos=$pre_videos
    train "$out/table3/pretrain" --samples "$pre_samples" --val-fraction 0.2 --input flow9 --init "$init"
    videos=$videos_jaad
    folds "$out/table3/finetuned" --input flow9 --init "$out/table3/pretrain/best.safetensors"
    echo
    echo "Table III (paper): pre-training on machine annotation (BDD-10K, YOLOv3)"
    cat <<'EOF'
  DTP, no pre-training   MSE 610 ± 21   DE@15 34.6 ± 0.5
  DTP, pre-trained       MSE 539 ± 13   DE@15 32.7 ± 0.4
EOF
    summary "no pre-training" "$out/table1/flow9"
    summary "pre-trained, fine-tuned" "$out/table3/finetuned"
    # FPL the same way: pre-trained on the machine annotation, fine-tuned
    # on each fold from its best weights (their normalisation kept).
    folds "$out/table2/fpl-correction" "${fpl[@]}" --target correction
    videos=$pre_videos
    train "$out/table3/fpl-pretrain" --samples "$pre_samples" --val-fraction 0.2 \
      "${fpl[@]}" --target correction
    videos=$videos_jaad
    folds "$out/table3/fpl-finetuned" "${fpl[@]}" --target correction \
      --init "$out/table3/fpl-pretrain/best.safetensors"
    echo
    echo "Table III (paper): FPL pre-trained on machine annotation"
    cat <<'EOF'
  FPL, CV correction     MSE 881 ± 44    DE@15 41.3 ± 1.2
  FPL, pre-trained       MSE 805 ± 46    DE@15 40.1 ± 1.2
EOF
    summary "FPL, no pre-training" "$out/table2/fpl-correction"
    summary "FPL, pre-trained, fine-tuned" "$out/table3/fpl-finetuned"
  fi
fi
