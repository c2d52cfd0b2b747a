#!/usr/bin/env python3
"""The DTP pipeline in plain PyTorch on the CPU, beside `dtp bench pipeline`.

Per frame at 1280x720, as SPEC.md ("Flow input", "ResNet-18 (DTP)",
"Trajectory maths") and src/ops/image/crop.rs define it, with random weights:
    flow       FlowNet2-CSS (tools/flownet2css_reference.py) on the pair of
               frames t-1, t; it runs at 1280x704 and is resized back
    crop/stack every pedestrian's box: integer bounds (floor/ceil, clamped),
               bilinear to 224x224 (half-pixel, no antialiasing), clipped to
               +-50 px and scaled to 0..1, into a ring of the last 9 crops
               per pedestrian; the stacks [n, 18, 224, 224], oldest first
    resnet18   torchvision ResNet-18, 18 input channels, 30 outputs
               (tools/resnet18_reference.py), batch = pedestrians
    head       the CV-corrected forecast from the 10 past centroids
Pedestrians are the same synthetic boxes as dtp's (a grid over the frame),
all with full 9-flow histories. There is no decode stage: no video decoder
is installed for Python here (no PyAV or OpenCV), so the frames are made in
memory; compare with dtp's frame time less its decode. Nothing is read back:
the tensors already live in host memory.

Everything runs in order in one thread pool (torch.set_num_threads), so the
end-to-end time is the sum of the stages; each is timed on its own. Warm-up:
the first pair's flow at full size (its crops fill every history) and the
ResNet-18 once at each batch size.

    python3 tools/pipeline_reference.py [--pedestrians 1,5,20] [--iters 1]
        [--threads 2] [--json]
"""

import argparse
import json
import math
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from flownet2css_reference import FlowNet2CSS, nearest_multiple_of_64  # noqa: E402
from resnet18_reference import dtp_resnet18  # noqa: E402

W, H = 1280, 720
M = 9
PAST = 10
FUTURE = 15
CROP = 224
CLIP = 50.0
CV_STEPS = 5
# Seconds after which the timed runs of one count stop (after at least one).
BUDGET_S = 30.0


def synthetic_frame(w, h, i):
    """Frame i of dtp's synthetic clip, [3, h, w] float 0..255."""
    x = torch.arange(w, dtype=torch.float32) - 3.0 * i
    y = torch.arange(h, dtype=torch.float32) - float(i)
    cols = torch.stack([torch.sin(x * f) for f in (0.031, 0.017, 0.052)])
    rows = torch.stack([torch.cos(y * f + 1.0) for f in (0.023, 0.041, 0.013)])
    xi = torch.arange(w, dtype=torch.int64)[None, :]
    yi = torch.arange(h, dtype=torch.int64)[:, None]
    noise = (((xi * 73856093) & 0xFFFFFFFF) ^ ((yi * 19349663) & 0xFFFFFFFF)) % 17
    img = 120.0 + 90.0 * cols[:, None, :] * rows[:, :, None] + noise.float()[None]
    return img.clamp(0, 255).floor()


def synthetic_boxes(n, step):
    """dtp's bench boxes: (x1, y1, x2, y2) on a grid, walking right."""
    cols = max(math.ceil(math.sqrt(n * 16.0 / 9.0)), 1)
    rows = -(-n // cols)
    cw, ch = W / cols, H / rows
    bh = min(0.8 * ch, 300.0)
    bw = min(0.4 * bh, 0.8 * cw)
    out = []
    for i in range(n):
        cx = (i % cols + 0.5) * cw + 1.5 * step - 15.0
        cy = (i // cols + 0.5) * ch
        out.append((cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2))
    return out


def crop_region(b, w, h):
    """Integer region [xa, xb) x [ya, yb), clamped; None when empty."""
    def clamp(v, hi):
        return int(min(max(v, 0.0), hi))
    xa, ya = clamp(math.floor(b[0]), w), clamp(math.floor(b[1]), h)
    xb, yb = clamp(math.ceil(b[2]), w), clamp(math.ceil(b[3]), h)
    return (xa, ya, xb, yb) if xb > xa and yb > ya else None


def crop(flow, region):
    """[2, H, W] flow -> [2, 224, 224] network input."""
    xa, ya, xb, yb = region
    d = F.interpolate(flow[None, :, ya:yb, xa:xb], size=(CROP, CROP), mode="bilinear", align_corners=False)[0]
    return (d.clamp(-CLIP, CLIP) + CLIP) / (2 * CLIP)


def cv_head(past, c):
    """past [n, 10, 2], model output c [n, 30] -> forecasts [n, 15, 2]."""
    v = (past[:, -1] - past[:, -1 - CV_STEPS]) / CV_STEPS
    k = torch.arange(1, FUTURE + 1, dtype=past.dtype)
    cv = past[:, -1:, :] + k[None, :, None] * v[:, None, :]
    return cv + torch.stack((c[:, :FUTURE], c[:, FUTURE:]), -1)


def centroids(n, steps):
    """[n, len(steps), 2] box centres."""
    out = torch.empty(n, len(steps), 2)
    for j, s in enumerate(steps):
        for i, b in enumerate(synthetic_boxes(n, s)):
            out[i, j] = torch.tensor([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])
    return out


def bench_count(flownet, resnet, flow0, n, iters):
    ring = torch.zeros(n, M, 2, CROP, CROP)
    # History warm-up: every slot holds a crop of the first pair's flow.
    with torch.no_grad():
        for slot in range(M):
            for i, b in enumerate(synthetic_boxes(n, 0)):
                ring[i, slot] = crop(flow0, crop_region(b, W, H))
        resnet(ring.reshape(n, 2 * M, CROP, CROP))
    times = {k: [] for k in ("flow_s", "crop_stack_s", "resnet18_s", "head_s", "end_to_end_s")}
    start = time.perf_counter()
    step = M + 1
    while len(times["end_to_end_s"]) < max(iters, 1):
        frames = torch.stack((synthetic_frame(W, H, step - M), synthetic_frame(W, H, step - M + 1)), 1)[None]
        with torch.no_grad():
            t0 = time.perf_counter()
            flow = flownet(frames)[0]
            t1 = time.perf_counter()
            slot = step % M
            for i, b in enumerate(synthetic_boxes(n, step)):
                region = crop_region(b, W, H)
                if region is not None:
                    ring[i, slot] = crop(flow, region)
            order = [(slot + 1 + j) % M for j in range(M)]
            stacks = ring[:, order].reshape(n, 2 * M, CROP, CROP)
            t2 = time.perf_counter()
            c = resnet(stacks)
            t3 = time.perf_counter()
            out = cv_head(centroids(n, range(step - PAST + 1, step + 1)), c)
            t4 = time.perf_counter()
        assert out.shape == (n, FUTURE, 2) and torch.isfinite(out).all()
        for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
            times[k].append(v)
        step += 1
        if time.perf_counter() - start > BUDGET_S:
            break
    row = {"pedestrians": n}
    row.update({k: statistics.median(v) for k, v in times.items()})
    row["fps"] = 1.0 / row["end_to_end_s"]
    row["flow_fraction"] = row["flow_s"] / row["end_to_end_s"]
    row["runs"] = len(times["end_to_end_s"])
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pedestrians", default="1,5,20", help="comma-separated counts")
    ap.add_argument("--iters", type=int, default=1, help="timed frames per count (fewer after 30 s)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    counts = [int(c) for c in args.pedestrians.split(",")]
    if not counts or min(counts) < 1:
        ap.error("--pedestrians needs counts of at least 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    flownet = FlowNet2CSS().eval()
    resnet = dtp_resnet18(M)
    print("pipeline_reference: the first pair's flow (history and warm-up)", file=sys.stderr)
    with torch.no_grad():
        flow0 = flownet(torch.stack((synthetic_frame(W, H, 0), synthetic_frame(W, H, 1)), 1)[None])[0]
    rows = []
    for n in counts:
        print(f"pipeline_reference: {n} pedestrians", file=sys.stderr)
        rows.append(bench_count(flownet, resnet, flow0, n, args.iters))
    report = {
        "bench": "pipeline_reference",
        "torch": torch.__version__,
        "threads": args.threads,
        "flow": "flownet2css (random weights)",
        "frame": f"{W}x{H}",
        "flow_run_size": f"{nearest_multiple_of_64(W)}x{nearest_multiple_of_64(H)}",
        "rows": rows,
    }
    if args.json:
        print(json.dumps(report))
        return
    print(f"PyTorch {report['torch']} CPU, {args.threads} threads; flow {report['flow']} at {report['frame']} (runs at {report['flow_run_size']})")
    print(f"{'peds':>5} {'flow ms':>10} {'crop ms':>9} {'resnet ms':>10} {'head ms':>8} {'e2e ms':>10} {'fps':>7} {'flow%':>6}")
    for r in rows:
        print(f"{r['pedestrians']:>5} {1e3 * r['flow_s']:>10.1f} {1e3 * r['crop_stack_s']:>9.1f} {1e3 * r['resnet18_s']:>10.1f} "
              f"{1e3 * r['head_s']:>8.2f} {1e3 * r['end_to_end_s']:>10.1f} {r['fps']:>7.3f} {100 * r['flow_fraction']:>5.1f}%")


if __name__ == "__main__":
    main()
