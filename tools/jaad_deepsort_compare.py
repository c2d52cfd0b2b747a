#!/usr/bin/env python3
"""Compares `dtp`'s DeepSORT with the Python reference (tools/deepsort_reference.py,
DeepSORT without appearance features) on identical detections, and checks the
crate's MOT metrics against py-motmetrics.

    cargo run --example jaad_tracking -- --write tools/out/jaad
    tools/jaad_deepsort_compare.py tools/out/jaad

For every video_NNNN/ under the folder (gt.txt, det.txt and dtp's gate.txt,
iou.txt, constant.txt), runs the reference on det.txt (writing reference.txt)
and prints py-motmetrics' MOTA, IDF1 and ID switches over all videos for each
tracker. Needs numpy, scipy, motmetrics (pip install scipy motmetrics).
"""
import os
import subprocess
import sys

import numpy as np

# py-motmetrics 1.4 still calls np.asfarray, gone in numpy 2.
if not hasattr(np, "asfarray"):
    np.asfarray = lambda a, dtype=float: np.asarray(a, dtype=dtype)
import motmetrics as mm  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
TRACKERS = ["gate", "iou", "constant", "reference"]


def main():
    root = sys.argv[1]
    videos = sorted(d for d in os.listdir(root) if d.startswith("video_"))
    accs = {t: [] for t in TRACKERS}
    for v in videos:
        d = os.path.join(root, v)
        ref = os.path.join(d, "reference.txt")
        subprocess.run([sys.executable, os.path.join(HERE, "deepsort_reference.py"),
                        os.path.join(d, "det.txt"), ref, "--min-confidence", "0"], check=True)
        gt = mm.io.loadtxt(os.path.join(d, "gt.txt"), fmt="mot15-2D", min_confidence=-1)
        for t in TRACKERS:
            path = os.path.join(d, t + ".txt")
            if os.path.getsize(path) == 0:
                hyp = mm.io.loadtxt(os.path.join(d, "gt.txt"), fmt="mot15-2D").iloc[0:0]
            else:
                hyp = mm.io.loadtxt(path, fmt="mot15-2D")
            accs[t].append(mm.utils.compare_to_groundtruth(gt, hyp, "iou", distth=0.5))
    mh = mm.metrics.create()
    names = ["mota", "idf1", "num_switches", "num_false_positives", "num_misses"]
    print(f"{len(videos)} videos (py-motmetrics {mm.__version__})")
    for t in TRACKERS:
        s = mh.compute_many(accs[t], metrics=names, names=videos, generate_overall=True)
        o = s.loc["OVERALL"]
        print(f"{t:10s} MOTA {100 * o['mota']:.1f}%  IDF1 {100 * o['idf1']:.1f}%  "
              f"IDsw {int(o['num_switches'])}  FP {int(o['num_false_positives'])}  "
              f"FN {int(o['num_misses'])}")


if __name__ == "__main__":
    main()
