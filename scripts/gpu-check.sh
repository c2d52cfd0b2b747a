#!/usr/bin/env bash
# The GPU check: dtp's GPU tests and `dtp bench` on a real GPU, on a Linux
# machine with an NVIDIA GPU and its driver but no network and no Rust.
#
#   scripts/gpu-check.sh --fetch    beforehand, here (network, cargo): one
#       archive, .gpu-check/gpu-check.tar.xz (ignored by git; it travels with
#       the repository, and the carrier takes at most 64 MiB: --fetch fails
#       above that), holding the stripped release `dtp` and the test binaries
#       that need no fixture files, the Vulkan loader's .deb (apt-get
#       download), the shared libraries they link, and an FFmpeg of our own
#       build (Debian's source and sonames, few codecs: Debian's links some
#       200 libraries, 72 MB compressed).
#   scripts/gpu-check.sh            there, in the repository's root: unpacks
#       the archive into target/gpu-check/run (the loader's .deb too), runs
#       the GPU tests on the NVIDIA adapter, `dtp bench
#       resnet18|flownet2css|pipeline|annotate --json`, and
#       tools/cuda_twins.py where PyTorch sees CUDA. Within 8 minutes;
#       everything under $OUT (default gpu-check-out/): summary.txt, one log
#       per step, bench.jsonl (dtp's JSON and PyTorch's, one line each).
#   scripts/gpu-check.sh --dry-run  the same steps, from the same archive, on
#       this machine's adapter (lavapipe) with a shortened test list and
#       benches, to check the script and the bundle.
set -uo pipefail
cd "$(dirname "$0")/.."
bundle=.gpu-check
archive=$bundle/gpu-check.tar.xz
limit=$((64 * 1024 * 1024))
work=target/gpu-check  # fetch's staging and FFmpeg build, the run's unpacking
# The test binaries that use the device, most basic first (run in this
# order while time is left): those that make their data from seeds and
# compare the device with the CPU reference, then pipeline_input (videos it
# encodes itself, through the bundled FFmpeg) and train_cli (`dtp train` on
# assets/demo). None reads tools/out/ (not carried): the *_pytorch, OpenCV
# (farneback, hog) and Faster R-CNN tests would only print SKIPPED there.
tests=(ops gemm_1x1 winograd backward_conv backward_ops crop flownet_ops detection_ops
       resnet18 yolov3 flownet2css train forecaster pipeline_input train_cli)

# FFmpeg from Debian's source of the installed libavcodec-dev (so the ABI
# and symbol versions are what dtp was built against), with only what dtp
# uses: H.264/HEVC/MPEG-4/VP8/VP9/PNG/MJPEG decoders (AAC and PCM for
# videos' sound, which dtp skips), libx264 (as Debian's, so `bench pipeline`
# encodes H.264 as here), MPEG-4 Part 2 and PNG encoders, MP4/AVI/MKV/WAV and
# image files, v4l2. Built once into $work/ffmpeg-*.
ffmpeg_build() {
    local ver dir w
    ver=$(dpkg-query -W -f '${source:Version}' libavcodec-dev) || { echo "no libavcodec-dev" >&2; return 1; }
    dir=$PWD/$work/ffmpeg-${ver#*:}
    [ -f "$dir/prefix/lib/libavcodec.so" ] && { echo "$dir/prefix/lib"; return; }
    command -v nasm >/dev/null && [ -f /usr/include/x264.h ] ||
        { echo "FFmpeg's build needs: apt-get install nasm libx264-dev" >&2; return 1; }
    echo "building FFmpeg $ver into $dir (minutes)" >&2
    rm -rf "$dir" && w=$dir/apt && mkdir -p "$w/parts" "$w/lists/partial" "$w/cache"
    # deb-src twins of the system's sources, in a private apt state.
    for f in /etc/apt/sources.list.d/*.sources; do
        [ -f "$f" ] && sed 's/^Types:.*/Types: deb-src/' "$f" >"$w/parts/$(basename "$f")"
    done
    sed -n 's/^deb /deb-src /p' /etc/apt/sources.list >"$w/parts/list.list" 2>/dev/null
    local o=(-o Dir::Etc::SourceList=/dev/null -o "Dir::Etc::SourceParts=$w/parts"
             -o "Dir::State::Lists=$w/lists" -o "Dir::Cache=$w/cache" -o APT::Sandbox::User=root)
    (cd "$dir" && apt-get "${o[@]}" -q update && apt-get "${o[@]}" -q source "ffmpeg=$ver") >"$dir/build.log" 2>&1 &&
    (cd "$dir"/ffmpeg-*/ && ./configure --prefix="$dir/prefix" --enable-shared --disable-static \
        --disable-programs --disable-doc --disable-debug --disable-autodetect --enable-gpl \
        --enable-libx264 --enable-zlib --disable-avfilter --disable-postproc --disable-swresample \
        --disable-everything \
        --enable-decoder=h264,hevc,mpeg4,mjpeg,png,rawvideo,vp8,vp9,aac,pcm_s16le \
        --enable-encoder=libx264,mpeg4,png,rawvideo,mjpeg \
        --enable-demuxer=mov,avi,matroska,mpegts,h264,hevc,image2,rawvideo,mjpeg,m4v,wav \
        --enable-muxer=mp4,mov,avi,matroska,image2,rawvideo,h264 \
        --enable-parser=h264,hevc,mpeg4video,mjpeg,png,vp8,vp9,aac \
        --enable-bsf=h264_mp4toannexb,hevc_mp4toannexb,extract_extradata,vp9_superframe_split \
        --enable-protocol=file,pipe --enable-indev=v4l2 &&
        make -j"$(nproc)" && make install) >>"$dir/build.log" 2>&1 ||
        { tail -20 "$dir/build.log" >&2; echo "FFmpeg's build failed: $dir/build.log" >&2; return 1; }
    echo "$dir/prefix/lib"
}

fetch() {
    set -e
    local stage=$work/stage ffmpeg
    rm -rf "$bundle" "$stage" && mkdir -p "$bundle" "$stage/debs" "$stage/bin" "$stage/lib"
    (cd "$stage/debs" && apt-get download libvulkan1)
    ffmpeg=$(ffmpeg_build)
    cargo build --release --bin dtp
    # The test executables, as cargo names them (name-hash).
    cargo test --release --no-run --message-format=json "${tests[@]/#/--test=}" |
        python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and "test" in m["target"]["kind"]:
        print(m["target"]["name"], m["executable"])' >"$stage/tests.txt"
    cp target/release/dtp "$stage/bin/"
    while read -r name exe; do cp "$exe" "$stage/bin/$name"; done <"$stage/tests.txt"
    strip "$stage"/bin/*
    # Everything they link but glibc (the machine's own) and the Vulkan
    # loader (from the .deb); FFmpeg's libraries from our build.
    LD_LIBRARY_PATH=$ffmpeg ldd "$stage"/bin/* | awk '$2 == "=>" && $3 ~ /^\// {print $3}' | sort -u |
        grep -Ev '/(libc|libm|libdl|libpthread|librt|libresolv|ld-linux-x86-64)\.so|/libvulkan\.so' |
        xargs -I{} cp -L {} "$stage/lib/"
    strip --strip-unneeded "$stage"/lib/*
    [ -f "$stage/lib/libavcodec.so.59" ] || { echo "no FFmpeg in $stage/lib: a new soname?" >&2; exit 1; }
    # The tests find fixtures and `dtp` through the path they were built in.
    pwd >"$stage/built-in"
    (cd "$stage" && find . -type f -printf '%s\t%P\n' | sort -k2) >"$bundle/contents.txt"
    # One solid archive: the test binaries share most of their code. Of
    # 149 MB here, xz -9 made 33.8 MB, zstd -19 --long=31 35.9 (-22: 35.4),
    # xz with a 192 MiB dictionary 33.7, xz --x86 35.4 (dtp is mostly weights).
    tar -C "$stage" -cf - . | xz -9 -T1 >"$archive"
    set +e
    local size
    size=$(du -sb "$bundle" | cut -f1)
    echo "bundle: $size bytes ($(du -sh "$bundle" | cut -f1)) in $bundle; the carrier takes $limit"
    [ "$size" -le "$limit" ] || { echo "bundle over 64 MiB: drop tests from \$tests in $0" >&2; exit 1; }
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
[ -f "$archive" ] || { note "no $archive: run scripts/gpu-check.sh --fetch first"; exit 1; }

# The archive, afresh (python3's lzma where there is no xz), then the loader
# from its .deb; the bundled libraries first in the search path.
run=$work/run
rm -rf "$run" && mkdir -p "$run/vulkan"
if command -v xz >/dev/null; then xz -dc "$archive"; else
    python3 -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), sys.stdout.buffer)' "$archive"
fi | tar -xf - -C "$run" || { note "cannot unpack $archive"; exit 1; }
for d in "$run"/debs/*.deb; do dpkg-deb -x "$d" "$run/vulkan"; done
export LD_LIBRARY_PATH="$PWD/$run/vulkan/usr/lib/x86_64-linux-gnu:$PWD/$run/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
if ! $dry; then
    # Where the driver's ICD file is not in the loader's search path.
    icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
    [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$icd" ] && export VK_DRIVER_FILES=$icd
    export WGPU_ADAPTER_NAME=${WGPU_ADAPTER_NAME:-nvidia}
fi
# Tests built elsewhere look for the repository (fixtures, target/release/dtp)
# at the path they were built in: point it here.
built=$(cat "$run/built-in")
if [ "$built" != "$PWD" ] && [ ! -e "$built" ]; then
    mkdir -p "$(dirname "$built")" && ln -s "$PWD" "$built"
fi
mkdir -p target/release
[ -x target/release/dtp ] || cp "$run/bin/dtp" target/release/dtp
dtp=$PWD/$run/bin/dtp
export DTP_TEST_SEED=${DTP_TEST_SEED:-1}

note "gpu-check $(date -u +%FT%TZ) on $(uname -n)"
note "bundle $(du -sb "$bundle" | cut -f1) bytes, unpacked in $((SECONDS - start)) s"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader >>"$summary" 2>&1
"$dtp" adapters 2>&1 | tee -a "$summary"

# Seconds left of the 8 minutes, less what the benches may take (4 x 45 s)
# and PyTorch's twins (60 s).
left() { echo $((480 - 240 - (SECONDS - start))); }

# Dry run: one quick device test, and the one that goes through FFmpeg.
$dry && tests=(crop pipeline_input)
for t in "${tests[@]}"; do
    exe=$run/bin/$t
    [ -x "$exe" ] || { note "test $t: not in $archive"; continue; }
    budget=$(left)
    [ "$budget" -gt 10 ] || { note "test $t: not run (out of time)"; continue; }
    t0=$SECONDS
    timeout "$budget" "$exe" --test-threads 4 >"$out/test-$t.log" 2>&1
    rc=$?
    failed=$(grep -E '^test .* FAILED$' "$out/test-$t.log" | sed 's/^test //; s/ \.\.\. FAILED$//' | tr '\n' ' ')
    result=$(grep -E '^test result' "$out/test-$t.log" | tail -1)
    note "test $t: rc $rc, $((SECONDS - t0)) s; ${result:-no result} ${failed:+; failed: $failed}"
done

# The benches, each bounded (longer on lavapipe); JSON lines into bench.jsonl.
btime=45
$dry && btime=120
bench() {
    local name=$1
    shift
    local t0=$SECONDS
    if timeout "$btime" "$dtp" bench "$@" --json >"$out/bench-$name.json" 2>"$out/bench-$name.log"; then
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
    # Through the bundled FFmpeg (libx264 encode, H.264 decode); Farneback,
    # as FlowNet2-CSS at 1280x720 takes minutes on lavapipe.
    bench pipeline pipeline --flow farneback --pedestrians 1 --iters 3
else
    bench resnet18 resnet18
    bench flownet2css flownet2css --size 384x512 --size 704x1280
    bench pipeline pipeline
    bench annotate annotate --frames 5
fi

# PyTorch's twins where it sees CUDA (--device cpu in a dry run, where
# there is torch).
twins=(--device cuda)
has='import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)'
if $dry; then
    twins=(--device cpu --iters 1 --batch 1 --flow-size 64x64 --yolo-size 64)
    has='import torch'
fi
if python3 -c "$has" 2>/dev/null; then
    if timeout 60 python3 tools/cuda_twins.py "${twins[@]}" >>"$out/bench.jsonl" 2>"$out/cuda-twins.log"; then
        note "pytorch twins: ok"
    else
        note "pytorch twins: rc $? (see cuda-twins.log)"
    fi
else
    note "pytorch twins: not run (no torch$($dry || echo ' with CUDA'))"
fi
note "total $((SECONDS - start)) s"
