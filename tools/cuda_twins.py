#!/usr/bin/env python3
"""PyTorch CUDA twins of `dtp bench resnet18`, `dtp bench flownet2css` and the
detector of `dtp bench annotate`: the networks of resnet18_reference.py,
flownet2css_reference.py and yolov3_reference.py with random weights, timed
on the GPU (float32, torch.cuda.synchronize around each run), one JSON line
per row, so scripts/gpu-check.sh can set them beside dtp's figures.

    python3 tools/cuda_twins.py [--iters 7] [--device cuda]

`--device cpu` runs the same code on the CPU (a check of this script on a
machine without CUDA).
"""

import argparse
import json
import os
import statistics
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from flownet2css_reference import FlowNet2CSS, frames  # noqa: E402
from resnet18_reference import dtp_resnet18  # noqa: E402
from yolov3_reference import Yolo, randomise  # noqa: E402


def median_s(net, x, iters, device):
    """Median seconds of `net(x)` after one warm-up run."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times = []
    with torch.no_grad():
        net(x)
        sync()
        for _ in range(iters):
            t = time.perf_counter()
            net(x)
            sync()
            times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--iters", type=int, default=7)
    ap.add_argument("--batch", type=int, action="append", help="ResNet-18 batch sizes (default 1 8 32)")
    ap.add_argument("--flow-size", default="384x512", help="FlowNet2-CSS frame size, HEIGHTxWIDTH")
    ap.add_argument("--yolo-size", type=int, default=416, help="YOLOv3 input side")
    args = ap.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    common = {"backend": f"pytorch-{device.type}", "device": name, "torch": torch.__version__}

    m = 9
    resnet = dtp_resnet18(m).eval().to(device)
    for batch in args.batch or [1, 8, 32]:
        x = torch.rand(batch, 2 * m, 224, 224, device=device)
        print(json.dumps({"model": "resnet18", "batch": batch,
                          "median_s": median_s(resnet, x, args.iters, device), **common}), flush=True)

    h, w = (int(v) for v in args.flow_size.split("x"))
    flownet = FlowNet2CSS().eval().to(device)
    x = frames(1, h, w, 1234).float().to(device)
    print(json.dumps({"model": "flownet2css", "size": f"{h}x{w}",
                      "median_s": median_s(flownet, x, args.iters, device), **common}), flush=True)

    s = args.yolo_size
    yolo = randomise(Yolo(os.path.join(HERE, "..", "models", "yolov3.cfg")), 0).eval().to(device)
    x = torch.rand(1, 3, s, s, device=device)
    print(json.dumps({"model": "yolov3", "input": f"{s}x{s}",
                      "median_s": median_s(yolo, x, args.iters, device), **common}), flush=True)


if __name__ == "__main__":
    main()
