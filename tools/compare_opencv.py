#!/usr/bin/env python3
"""Compare dtp's HOG detector and Farneback flow with OpenCV's, and time both
on this machine in the same run.

Needs tools/opencv_reference.py's output (default tools/out/opencv/) and a
built dtp binary (--dtp, default target/release/dtp or $CARGO_TARGET_DIR).

  1. `dtp detect --video V --frames N -o det.txt` against hog_det.txt:
     one-to-one greedy matching per frame at IoU >= 0.5, both ways.
  2. `dtp flow --method farneback A.png B.png -o out.flo` for each pair
     against OpenCV's .flo: relative L2, mean endpoint difference over all
     pixels and over pixels where OpenCV's flow exceeds 1 px.
  3. Timings: OpenCV's detectMultiScale and calcOpticalFlowFarneback on the
     same frames, and dtp's own per-frame numbers, one after the other.
"""

import argparse
import json
import os
import re
import struct
import subprocess
import sys
import time

import numpy as np

import cv2

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def read_det(path):
    out = {}
    for line in open(path):
        v = line.strip().split(",")
        if len(v) < 7:
            continue
        out.setdefault(int(v[0]), []).append([float(x) for x in v[2:7]])
    return out


def iou(a, b):
    ax2, ay2, bx2, by2 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw = max(0.0, min(ax2, bx2) - max(a[0], b[0]))
    ih = max(0.0, min(ay2, by2) - max(a[1], b[1]))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def match(ours, theirs, frames, thr=0.5):
    """Greedy one-to-one matching by IoU per frame; returns (matches, n_ours, n_theirs, ious, identical)."""
    m, no, nt, ious, same = 0, 0, 0, [], 0
    for f in frames:
        a, b = ours.get(f, []), theirs.get(f, [])
        no += len(a)
        nt += len(b)
        pairs = sorted(((iou(x, y), i, j) for i, x in enumerate(a) for j, y in enumerate(b)), reverse=True)
        ua, ub = set(), set()
        for v, i, j in pairs:
            if v < thr or i in ua or j in ub:
                continue
            ua.add(i)
            ub.add(j)
            m += 1
            ious.append(v)
            same += a[i][:4] == b[j][:4]
    return m, no, nt, ious, same


def read_flo(path):
    with open(path, "rb") as f:
        magic, w, h = struct.unpack("<fii", f.read(12))
        assert magic == 202021.25, path
        return np.frombuffer(f.read(), dtype="<f4").reshape(h, w, 2)


def flow_errors(ours, cv):
    d = ours.astype(np.float64) - cv
    rel = np.sqrt((d ** 2).sum() / (cv.astype(np.float64) ** 2).sum())
    e = np.sqrt((d ** 2).sum(-1))
    mag = np.sqrt((cv.astype(np.float64) ** 2).sum(-1))
    big = mag > 1.0
    return {
        "rel_l2": float(rel),
        "epe_all": float(e.mean()),
        "epe_moving": float(e[big].mean()) if big.any() else 0.0,
        "moving_pixels": int(big.sum()),
        "opencv_mean_magnitude": float(mag.mean()),
        "opencv_mean_magnitude_moving": float(mag[big].mean()) if big.any() else 0.0,
        "opencv_max_magnitude": float(mag.max()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    ap.add_argument("--dtp", default=os.path.join(target, "release", "dtp"))
    ap.add_argument("--video", default="/usr/share/doc/opencv-doc/examples/data/vtest.avi")
    ap.add_argument("--ref", default=os.path.join(HERE, "out", "opencv"))
    ap.add_argument("--out", default=os.path.join(HERE, "out", "compare"))
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--pairs", default="1-2,50-51")
    ap.add_argument("--timing-frames", type=int, default=10, help="frames OpenCV's HOG is timed on")
    ap.add_argument("--backend", default="gpu")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    report = {"dtp": args.dtp, "backend": args.backend}

    # 1. Detection.
    det = os.path.join(args.out, "det.txt")
    t0 = time.perf_counter()
    p = subprocess.run([args.dtp, "detect", "--video", args.video, "--frames", str(args.frames), "-o", det,
                        "--backend", args.backend], capture_output=True, text=True)
    if p.returncode:
        sys.exit(p.stderr)
    wall = time.perf_counter() - t0
    print(p.stderr.strip())
    m = re.search(r"([\d.]+) ms/frame \(([\d.]+) ms/frame after the first\)", p.stderr)
    ours, theirs = read_det(det), read_det(os.path.join(args.ref, "hog_det.txt"))
    frames = range(1, args.frames + 1)
    n, no, nt, ious, same = match(ours, theirs, frames)
    report["detect"] = {
        "frames": args.frames, "ours": no, "opencv": nt, "matched": n,
        "opencv_matched_pct": 100.0 * n / max(nt, 1), "ours_matched_pct": 100.0 * n / max(no, 1),
        "mean_iou_of_matches": float(np.mean(ious)) if ious else 0.0, "identical_boxes": same,
        "frames_identical": sum(1 for f in frames if sorted(b[:4] for b in ours.get(f, [])) ==
                                sorted(b[:4] for b in theirs.get(f, []))),
        "dtp_ms_per_frame": float(m.group(1)) if m else None,
        "dtp_ms_per_frame_after_first": float(m.group(2)) if m else None,
        "dtp_wall_s_including_decode_and_startup": wall,
    }

    # 2. Flow.
    pairs = [tuple(int(v) for v in s.split("-")) for s in args.pairs.split(",") if s]
    report["flow"] = {}
    for a, b in pairs:
        fa = os.path.join(args.ref, "frames", "%06d.png" % a)
        fb = os.path.join(args.ref, "frames", "%06d.png" % b)
        out = os.path.join(args.out, "farneback_%06d_%06d.flo" % (a, b))
        viz = os.path.join(args.out, "farneback_%06d_%06d.png" % (a, b))
        p = subprocess.run([args.dtp, "flow", "--method", "farneback", fa, fb, "-o", out, "--viz", viz,
                            "--backend", args.backend, "--repeat", "3"], capture_output=True, text=True)
        if p.returncode:
            sys.exit(p.stderr)
        print(p.stderr.strip())
        m = re.search(r"([\d.]+) ms first, ([\d.]+) ms median", p.stderr)
        e = flow_errors(read_flo(out), read_flo(os.path.join(args.ref, "farneback_%06d_%06d.flo" % (a, b))))
        e["dtp_ms_first"] = float(m.group(1)) if m else None
        e["dtp_ms_median"] = float(m.group(2)) if m else None
        zero = flow_errors(np.zeros_like(read_flo(out)), read_flo(os.path.join(args.ref, "farneback_%06d_%06d.flo" % (a, b))))
        e["zero_field"] = {k: zero[k] for k in ("rel_l2", "epe_all", "epe_moving")}
        report["flow"]["%d-%d" % (a, b)] = e

    # 3. OpenCV timings, right after dtp's, on the same machine.
    cv2.setNumThreads(os.cpu_count() or 1)
    hog = cv2.HOGDescriptor()
    hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
    ts = []
    for f in range(1, args.timing_frames + 1):
        img = cv2.imread(os.path.join(args.ref, "frames", "%06d.png" % f))
        t0 = time.perf_counter()
        hog.detectMultiScale(img, hitThreshold=0, winStride=(8, 8), padding=(0, 0), scale=1.05, groupThreshold=2)
        ts.append(time.perf_counter() - t0)
    fts = []
    ga = cv2.cvtColor(cv2.imread(os.path.join(args.ref, "frames", "000001.png")), cv2.COLOR_BGR2GRAY)
    gb = cv2.cvtColor(cv2.imread(os.path.join(args.ref, "frames", "000002.png")), cv2.COLOR_BGR2GRAY)
    for _ in range(5):
        t0 = time.perf_counter()
        cv2.calcOpticalFlowFarneback(ga, gb, None, 0.5, 3, 15, 3, 5, 1.2, 0)
        fts.append(time.perf_counter() - t0)
    report["opencv"] = {
        "version": cv2.__version__, "threads": cv2.getNumThreads(),
        "hog_ms_per_frame_median": 1000 * float(np.median(ts)),
        "farneback_ms_per_pair_median": 1000 * float(np.median(fts)),
    }
    with open(os.path.join(args.out, "report.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
