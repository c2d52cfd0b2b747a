#!/usr/bin/env bash
# The GPU tests on one software driver, or under one engine setting, with
# pass/fail, wall time and peak resident memory per test binary.
#
#   scripts/driver-matrix.sh DRIVER [TEST ...]
#
# DRIVER is one of
#   lavapipe     Mesa lavapipe (Vulkan on llvmpipe), the default adapter
#   swiftshader  Google's SwiftShader (Vulkan), from Debian's chromium package
#   gl           wgpu's GL backend on Mesa llvmpipe (WGPU_BACKEND=gl)
#   webgpu       lavapipe with exactly WebGPU's default limits (DTP_LIMITS)
#   gpu-table    lavapipe running the discrete-GPU kernel table (DTP_KERNEL_TABLE)
# TEST names test binaries (tests/NAME.rs), optionally NAME:FILTER; without
# any, the op tests and the model parity tests. CARGO_TEST (default `cargo
# test`) runs them, so the build profile is the caller's. The table goes to
# stdout and to target/driver-matrix-DRIVER.txt; each binary's log to
# target/driver-matrix-DRIVER/NAME.log. Exit status 1 if any binary failed.
set -uo pipefail
cd "$(dirname "$0")/.."
driver=${1:?usage: scripts/driver-matrix.sh lavapipe|swiftshader|gl|webgpu|gpu-table [TEST ...]}
shift
tests=("$@")
[ ${#tests[@]} -eq 0 ] && tests=(ops gemm_1x1 winograd backward_conv backward_ops crop flownet_ops
    detection_ops farneback hog resnet18_pytorch flownet2css_pytorch yolov3_pytorch
    fasterrcnn_pytorch train_pytorch)
swiftshader_icd=/usr/lib/chromium/vk_swiftshader_icd.json
case $driver in
    lavapipe) ;;
    swiftshader)
        [ -f $swiftshader_icd ] || ./scripts/setup-system.sh chromium
        export VK_ICD_FILENAMES=$swiftshader_icd ;;
    # wgpu's GL backend has one context, locked for every call, and a
    # thread that waits more than 6 s for it panics: tests that share a
    # device run one at a time there (a long llvmpipe compile holds it).
    gl)
        ./scripts/setup-system.sh libegl1 libegl-mesa0 libgl1-mesa-dri
        export WGPU_BACKEND=gl; threads=--test-threads=1 ;;
    webgpu) export DTP_LIMITS=webgpu ;;
    gpu-table) export DTP_KERNEL_TABLE=gpu ;;
    *) echo "unknown driver $driver" >&2; exit 2 ;;
esac
CARGO_TEST=${CARGO_TEST:-cargo test}
threads=${threads:-}
logs=target/driver-matrix-$driver
mkdir -p "$logs"
table=target/driver-matrix-$driver.txt
# The adapter's name, from whichever dtp binary was built last.
bin=$(ls -t target/release/dtp target/debug/dtp 2>/dev/null | head -1)
adapter=$([ -n "$bin" ] && "$bin" adapters 2>/dev/null | head -1)
{
    echo "driver: $driver (${adapter:-no adapter listed})"
    printf '%-30s %-6s %8s %10s  %s\n' test result seconds "peak MB" tests
} | tee "$table"
failed=0
for t in "${tests[@]}"; do
    bin=${t%%:*}; filter=${t#"$bin"}; filter=${filter#:}
    log=$logs/$bin.log
    start=$SECONDS
    # GNU time's peak RSS covers the test binary (the largest child).
    /usr/bin/time -f '%M' -o "$logs/$bin.rss" $CARGO_TEST --test "$bin" -- $threads $filter >"$log" 2>&1
    rc=$?
    secs=$((SECONDS - start))
    rss=$(( $(tail -1 "$logs/$bin.rss" 2>/dev/null || echo 0) / 1024 ))
    summary=$(grep -E '^test result:' "$log" | tail -1 | sed 's/test result: //; s/; finished.*//')
    skipped=$(grep -c '^SKIPPED' "$log")
    [ "$skipped" -gt 0 ] && summary="$summary; $skipped SKIPPED"
    if [ $rc -eq 0 ]; then result=pass; else result=FAIL; failed=1; fi
    printf '%-30s %-6s %8d %10d  %s\n' "$t" $result $secs $rss "$summary" | tee -a "$table"
done
exit $failed
