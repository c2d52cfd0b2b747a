#!/usr/bin/env bash
# The GPU check: dtp's GPU tests and `dtp bench` on a real GPU, on a Linux
# machine with an NVIDIA GPU and its driver but no network and no Rust.
#
#   scripts/gpu-check.sh --fetch    beforehand, here (network, cargo): the
#       Vulkan loader's .deb (apt-get download), the release `dtp` and test
#       binaries, and the shared libraries they link (FFmpeg's) into
#       .gpu-check/ (ignored by git). It travels with the repository.
#   scripts/gpu-check.sh            there, in the repository's root: unpacks
#       the loader into .gpu-check/vulkan, runs the GPU tests on the NVIDIA
#       adapter, `dtp bench resnet18|flownet2css|pipeline|annotate --json`,
#       and tools/cuda_twins.py where PyTorch sees CUDA. Within 8 minutes;
#       everything under $OUT (default gpu-check-out/): summary.txt, one log
#       per step, bench.jsonl (dtp's JSON and PyTorch's, one line each).
#   scripts/gpu-check.sh --dry-run  the same steps on this machine's adapter
#       (lavapipe) with a shortened test list, to check the script itself.
set -uo pipefail
cd "$(dirname "$0")/.."
bundle=.gpu-check
# The test binaries that use the device, most basic first (run in this
# order while time is left). The *_pytorch ones need tools/out/ beside them.
tests=(ops backward_conv backward_ops crop flownet_ops resnet18 yolov3 farneback hog
       flownet2css train forecaster pipeline_input resnet18_pytorch yolov3_pytorch
       flownet2css_pytorch train_pytorch train_cli)

fetch() {
    set -e
    rm -rf "$bundle" && mkdir -p "$bundle/debs" "$bundle/bin" "$bundle/lib"
    (cd "$bundle/debs" && apt-get download libvulkan1)
    cargo build --release --bin dtp
    # The test executables, as cargo names them (name-hash).
    cargo test --release --no-run --message-format=json "${tests[@]/#/--test=}" |
        python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and "test" in m["target"]["kind"]:
        print(m["target"]["name"], m["executable"])' >"$bundle/tests.txt"
    cp target/release/dtp "$bundle/bin/"
    while read -r name exe; do cp "$exe" "$bundle/bin/$name"; done <"$bundle/tests.txt"
    strip "$bundle"/bin/*
    # Everything they link but glibc (the machine's own) and the Vulkan
    # loader (from the .deb).
    ldd "$bundle"/bin/* | awk '$2 == "=>" && $3 ~ /^\// {print $3}' | sort -u |
        grep -Ev '/(libc|libm|libdl|libpthread|librt|libresolv|ld-linux-x86-64)\.so|/libvulkan\.so' |
        xargs -I{} cp -L {} "$bundle/lib/"
    # The tests find fixtures and `dtp` through the path they were built in.
    pwd >"$bundle/built-in"
    du -sh "$bundle"
}

[ "${1:-}" = --fetch ] && { fetch; exit; }
dry=false
[ "${1:-}" = --dry-run ] && dry=true
out=${OUT:-gpu-check-out}
mkdir -p "$out"
out=$(cd "$out" && pwd)
summary=$out/summary.txt
: >"$summary"
start=$SECONDS
note() { echo "$*" | tee -a "$summary"; }
[ -f "$bundle/built-in" ] || { note "no $bundle/: run scripts/gpu-check.sh --fetch first"; exit 1; }

# The loader from its .deb, and the bundled libraries.
mkdir -p "$bundle/vulkan"
for d in "$bundle"/debs/*.deb; do dpkg-deb -x "$d" "$bundle/vulkan"; done
export LD_LIBRARY_PATH="$PWD/$bundle/vulkan/usr/lib/x86_64-linux-gnu:$PWD/$bundle/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
if ! $dry; then
    # Where the driver's ICD file is not in the loader's search path.
    icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
    [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$icd" ] && export VK_DRIVER_FILES=$icd
    export WGPU_ADAPTER_NAME=${WGPU_ADAPTER_NAME:-nvidia}
fi
# Tests built elsewhere look for the repository (fixtures, target/release/dtp)
# at the path they were built in: point it here.
built=$(cat "$bundle/built-in")
if [ "$built" != "$PWD" ] && [ ! -e "$built" ]; then
    mkdir -p "$(dirname "$built")" && ln -s "$PWD" "$built"
fi
mkdir -p target/release
[ -x target/release/dtp ] || cp "$bundle/bin/dtp" target/release/dtp
dtp=$PWD/$bundle/bin/dtp
export DTP_TEST_SEED=${DTP_TEST_SEED:-1}

note "gpu-check $(date -u +%FT%TZ) on $(uname -n)"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader >>"$summary" 2>&1
"$dtp" adapters 2>&1 | tee -a "$summary"

# Seconds left of the 8 minutes, less what the benches may take (4 x 45 s)
# and PyTorch's twins (60 s).
left() { echo $((480 - 240 - (SECONDS - start))); }

$dry && tests=(crop)
for t in "${tests[@]}"; do
    exe=$bundle/bin/$t
    [ -x "$exe" ] || { note "test $t: not in $bundle"; continue; }
    budget=$(left)
    [ "$budget" -gt 10 ] || { note "test $t: not run (out of time)"; continue; }
    t0=$SECONDS
    timeout "$budget" "$exe" --test-threads 4 >"$out/test-$t.log" 2>&1
    rc=$?
    failed=$(grep -E '^test .* FAILED$' "$out/test-$t.log" | sed 's/^test //; s/ \.\.\. FAILED$//' | tr '\n' ' ')
    result=$(grep -E '^test result' "$out/test-$t.log" | tail -1)
    note "test $t: rc $rc, $((SECONDS - t0)) s; ${result:-no result} ${failed:+; failed: $failed}"
done

# The benches, each bounded; JSON lines into bench.jsonl.
bench() {
    local name=$1
    shift
    local t0=$SECONDS
    if timeout 45 "$dtp" bench "$@" --json >"$out/bench-$name.json" 2>"$out/bench-$name.log"; then
        python3 -c 'import json, sys; print(json.dumps({"bench": sys.argv[1], "dtp": json.load(open(sys.argv[2]))}))' \
            "$name" "$out/bench-$name.json" >>"$out/bench.jsonl" || cat "$out/bench-$name.json" >>"$out/bench.jsonl"
        note "bench $name: ok, $((SECONDS - t0)) s"
    else
        note "bench $name: rc $?, $((SECONDS - t0)) s (see bench-$name.log)"
    fi
}
: >"$out/bench.jsonl"
if $dry; then
    bench resnet18 resnet18 --batch 1 --iters 3
else
    bench resnet18 resnet18
    bench flownet2css flownet2css --size 384x512 --size 704x1280
    bench pipeline pipeline
    bench annotate annotate --frames 5
fi

# PyTorch's twins where it sees CUDA (--device cpu in a dry run).
twins=(--device cuda)
$dry && twins=(--device cpu --iters 1 --batch 1 --flow-size 64x64 --yolo-size 64)
if python3 -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null || $dry; then
    if timeout 60 python3 tools/cuda_twins.py "${twins[@]}" >>"$out/bench.jsonl" 2>"$out/cuda-twins.log"; then
        note "pytorch twins: ok"
    else
        note "pytorch twins: rc $? (see cuda-twins.log)"
    fi
else
    note "pytorch twins: not run (no torch with CUDA)"
fi
note "total $((SECONDS - start)) s"
