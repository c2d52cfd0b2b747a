#!/usr/bin/env python3
"""OpenCV reference outputs for dtp's HOG detector and Farneback flow.

Decodes the first frames of a video with the `ffmpeg` command line into PNGs
(so OpenCV and dtp read the same pixels; OpenCV's bundled decoder differs by a
level or two), then writes, under --out (default tools/out/opencv/):

  frames/000001.png ...          the decoded frames (1-based names)
  hog_frame1.safetensors         descriptors of chosen windows of frame 1 at
                                 level 0 and at pyramid level 5 (tensors
                                 desc_l0 [N,3780], loc_l0 [N,2] (x,y),
                                 desc_l5, loc_l5), the level-0 scores of every
                                 window of frame 1 (scores_l0 [rows, cols]),
                                 the level-0 raw hits (hits_l0 [M,2] x,y)
  hog_det.txt                    detectMultiScale on every frame, MOT format
                                 frame,-1,x,y,w,h,score,-1,-1,-1 (1-based)
  farneback_A_B.flo              calcOpticalFlowFarneback(A, B) for each pair
  gray_A.png                     cv2.cvtColor(BGR2GRAY) of the pair frames
  timing.json                    OpenCV's time per frame for both

Requires: ffmpeg on PATH, `pip install "opencv-python-headless<5" numpy`.
"""

import argparse
import json
import os
import struct
import subprocess
import sys
import time

import numpy as np

try:
    import cv2
except ImportError:
    sys.exit('needs OpenCV: pip install "opencv-python-headless<5" numpy')

DEFAULT_VIDEO = "/usr/share/doc/opencv-doc/examples/data/vtest.avi"
HERE = os.path.dirname(os.path.abspath(__file__))


def save_safetensors(path, tensors):
    """A minimal safetensors writer (F32), so no extra package is needed."""
    header, blobs, offset = {}, [], 0
    for name, arr in tensors.items():
        arr = np.ascontiguousarray(arr)
        dtype = {np.float32: "F32"}[arr.dtype.type]
        raw = arr.tobytes()
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


def write_flo(path, flow):
    h, w = flow.shape[:2]
    with open(path, "wb") as f:
        f.write(struct.pack("<fii", 202021.25, w, h))
        f.write(np.ascontiguousarray(flow, dtype="<f4").tobytes())


def decode(video, frames_dir, count):
    os.makedirs(frames_dir, exist_ok=True)
    want = [os.path.join(frames_dir, "%06d.png" % i) for i in range(1, count + 1)]
    if all(os.path.exists(p) for p in want):
        return want
    cmd = ["ffmpeg", "-v", "error", "-y", "-i", video, "-frames:v", str(count),
           "-fps_mode", "passthrough", "-pix_fmt", "rgb24", os.path.join(frames_dir, "%06d.png")]
    subprocess.run(cmd, check=True)
    missing = [p for p in want if not os.path.exists(p)]
    if missing:
        sys.exit("ffmpeg wrote fewer than %d frames (first missing: %s)" % (count, missing[0]))
    return want


def hog():
    h = cv2.HOGDescriptor()  # 64x128, 16x16 blocks, stride 8, 8x8 cells, 9 bins, L2Hys 0.2
    h.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
    return h


def window_grid(w, h, step_x, step_y):
    xs = list(range(0, w - 64 + 1, 8))[::step_x] + [((w - 64) // 8) * 8]
    ys = list(range(0, h - 128 + 1, 8))[::step_y] + [((h - 128) // 8) * 8]
    return [(x, y) for y in sorted(set(ys)) for x in sorted(set(xs))]


def hog_frame1(img, out_path):
    d = hog()
    svm = cv2.HOGDescriptor_getDefaultPeopleDetector().reshape(-1).astype(np.float64)
    t = {}
    h, w = img.shape[:2]
    locs0 = window_grid(w, h, 11, 9)
    desc0 = d.compute(img, winStride=(8, 8), padding=(0, 0), locations=locs0).reshape(len(locs0), -1)
    s = 1.05 ** 5
    small = cv2.resize(img, (int(round(w / s)), int(round(h / s))), interpolation=cv2.INTER_LINEAR_EXACT)
    locs5 = window_grid(small.shape[1], small.shape[0], 9, 7)
    desc5 = d.compute(small, winStride=(8, 8), padding=(0, 0), locations=locs5).reshape(len(locs5), -1)
    # Every level-0 window, row-major (x fastest), scored in float64 like OpenCV.
    all_desc = d.compute(img, winStride=(8, 8), padding=(0, 0)).reshape(-1, 3780).astype(np.float64)
    rows, cols = (h - 128) // 8 + 1, (w - 64) // 8 + 1
    scores = (all_desc @ svm[:3780] + svm[3780]).reshape(rows, cols)
    hits, _ = d.detect(img, hitThreshold=0, winStride=(8, 8), padding=(0, 0))
    hits = np.array(hits, dtype=np.int32).reshape(-1, 2)
    save_safetensors(out_path, {
        "desc_l0": desc0.astype(np.float32), "loc_l0": np.array(locs0, dtype=np.float32),
        "desc_l5": desc5.astype(np.float32), "loc_l5": np.array(locs5, dtype=np.float32),
        "scores_l0": scores.astype(np.float32), "hits_l0": hits.astype(np.float32),
    })
    return t


def detect_all(paths, out_path):
    d = hog()
    times, lines, total = [], [], 0
    for i, p in enumerate(paths, start=1):
        img = cv2.imread(p)  # BGR, as OpenCV's detector expects
        t0 = time.perf_counter()
        rects, weights = d.detectMultiScale(img, hitThreshold=0, winStride=(8, 8), padding=(0, 0),
                                            scale=1.05, groupThreshold=2, useMeanshiftGrouping=False)
        times.append(time.perf_counter() - t0)
        weights = np.array(weights).reshape(-1)
        for (x, y, w, h), s in zip(np.array(rects).reshape(-1, 4), weights):
            lines.append("%d,-1,%d,%d,%d,%d,%.4f,-1,-1,-1" % (i, x, y, w, h, s))
        total += len(weights)
    with open(out_path, "w") as f:
        f.write("\n".join(lines) + ("\n" if lines else ""))
    return times, total


def farneback_pairs(frames_dir, out_dir, pairs):
    times = []
    for a, b in pairs:
        ga = cv2.cvtColor(cv2.imread(os.path.join(frames_dir, "%06d.png" % a)), cv2.COLOR_BGR2GRAY)
        gb = cv2.cvtColor(cv2.imread(os.path.join(frames_dir, "%06d.png" % b)), cv2.COLOR_BGR2GRAY)
        cv2.imwrite(os.path.join(out_dir, "gray_%06d.png" % a), ga)
        cv2.imwrite(os.path.join(out_dir, "gray_%06d.png" % b), gb)
        t0 = time.perf_counter()
        flow = cv2.calcOpticalFlowFarneback(ga, gb, None, 0.5, 3, 15, 3, 5, 1.2, 0)
        times.append(time.perf_counter() - t0)
        write_flo(os.path.join(out_dir, "farneback_%06d_%06d.flo" % (a, b)), flow)
    return times


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", default=DEFAULT_VIDEO)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", default=os.path.join(HERE, "out", "opencv"))
    ap.add_argument("--pairs", default="1-2,50-51", help="Farneback frame pairs, 1-based")
    args = ap.parse_args()
    if not os.path.exists(args.video):
        sys.exit("%s: no such video (apt-get install opencv-doc)" % args.video)
    pairs = [tuple(int(v) for v in p.split("-")) for p in args.pairs.split(",") if p]
    need = max([args.frames] + [max(p) for p in pairs])
    os.makedirs(args.out, exist_ok=True)
    frames_dir = os.path.join(args.out, "frames")
    paths = decode(args.video, frames_dir, need)
    cv2.setNumThreads(os.cpu_count() or 1)

    hog_frame1(cv2.imread(paths[0]), os.path.join(args.out, "hog_frame1.safetensors"))
    det_times, total = detect_all(paths[: args.frames], os.path.join(args.out, "hog_det.txt"))
    flow_times = farneback_pairs(frames_dir, args.out, pairs)
    timing = {
        "opencv": cv2.__version__,
        "threads": cv2.getNumThreads(),
        "hog_ms_per_frame_mean": 1000 * float(np.mean(det_times)),
        "hog_ms_per_frame_median": 1000 * float(np.median(det_times)),
        "hog_detections": total,
        "farneback_ms_per_pair": [1000 * t for t in flow_times],
    }
    with open(os.path.join(args.out, "timing.json"), "w") as f:
        json.dump(timing, f, indent=1)
    print(json.dumps(timing))


if __name__ == "__main__":
    main()
