#!/usr/bin/env python3
"""Reference tensors for YOLOv3, from a PyTorch network built from the Darknet cfg.

Writes into tools/out/yolov3/ (or --out), with random weights and batch-norm
statistics:
  yolov3.weights        a Darknet weights file (header v0.2, then per
                        convolution BN beta, gamma, mean, var or the bias,
                        then the weights), for `dtp convert darknet`
  state.safetensors     the same parameters as the PyTorch state dict
                        (module_list.{i}.conv_{i}.weight, ...batch_norm_{i}...)
  input.safetensors     tensor `input` [N, 3, H, W] in 0..1
  expected.safetensors  raw heads `head0` (stride 32), `head1`, `head2`
and, with --bench, times the network on the CPU (torch.set_num_threads) at
SIZE x SIZE and prints JSON, to read beside `dtp bench annotate`.

    python3 tools/yolov3_reference.py [--size 64x96] [--cfg models/yolov3.cfg]
    python3 tools/yolov3_reference.py --bench 416 --threads 2
"""
import argparse
import json
import os
import time

import numpy as np
import torch
from safetensors.torch import save_file

HERE = os.path.dirname(os.path.abspath(__file__))


def parse_cfg(path):
    """Sections as Darknet reads them: whitespace removed, # and ; comments."""
    sections = []
    for raw in open(path):
        line = "".join(raw.split())
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            sections.append({"type": line[1:-1]})
        else:
            k, v = line.split("=", 1)
            sections[-1][k] = v
    return sections[0], sections[1:]


class Yolo(torch.nn.Module):
    def __init__(self, cfg):
        super().__init__()
        net, self.blocks = parse_cfg(cfg)
        self.module_list = torch.nn.ModuleList()
        channels, out_ch = int(net.get("channels", 3)), []
        for i, b in enumerate(self.blocks):
            m = torch.nn.Sequential()
            t = b["type"]
            if t == "convolutional":
                bn = int(b.get("batch_normalize", 0))
                f, k = int(b["filters"]), int(b["size"])
                pad = k // 2 if int(b.get("pad", 0)) else 0
                m.add_module(f"conv_{i}", torch.nn.Conv2d(
                    channels, f, k, int(b.get("stride", 1)), pad, bias=not bn))
                if bn:
                    m.add_module(f"batch_norm_{i}", torch.nn.BatchNorm2d(f, eps=1e-5))
                if b["activation"] == "leaky":
                    m.add_module(f"leaky_{i}", torch.nn.LeakyReLU(0.1))
                channels = f
            elif t == "route":
                refs = [int(v) for v in b["layers"].split(",")]
                b["refs"] = [r if r >= 0 else i + r for r in refs]
                channels = sum(out_ch[r] for r in b["refs"])
            elif t == "shortcut":
                b["ref"] = i + int(b["from"])
            self.module_list.append(m)
            out_ch.append(channels)

    def forward(self, x):
        outs, heads = [], []
        for i, (b, m) in enumerate(zip(self.blocks, self.module_list)):
            t = b["type"]
            if t == "convolutional":
                x = m(x)
            elif t == "upsample":
                x = torch.nn.functional.interpolate(x, scale_factor=int(b["stride"]), mode="nearest")
            elif t == "route":
                x = torch.cat([outs[r] for r in b["refs"]], 1)
            elif t == "shortcut":
                x = outs[-1] + outs[b["ref"]]
            elif t == "yolo":
                heads.append(x)
            outs.append(x)
        return heads


def randomise(net, seed):
    g = torch.Generator().manual_seed(seed)
    u = lambda shape, lo, hi: torch.rand(shape, generator=g) * (hi - lo) + lo
    for mod in net.modules():
        if isinstance(mod, torch.nn.Conv2d):
            b = (3.0 / (mod.in_channels * mod.kernel_size[0] * mod.kernel_size[1])) ** 0.5
            mod.weight.data.copy_(u(mod.weight.shape, -b, b))
            if mod.bias is not None:
                mod.bias.data.copy_(u(mod.bias.shape, -0.1, 0.1))
        elif isinstance(mod, torch.nn.BatchNorm2d):
            c = mod.num_features
            mod.running_mean.copy_(u(c, -0.1, 0.1))
            mod.running_var.copy_(u(c, 0.5, 1.5))
            mod.weight.data.copy_(u(c, 0.5, 1.0))
            mod.bias.data.copy_(u(c, -0.1, 0.1))
    return net.eval()


def write_darknet(net, path):
    """Header major 0, minor 2, revision 0, seen (int64); then per conv."""
    with open(path, "wb") as f:
        np.array([0, 2, 0], dtype="<i4").tofile(f)
        np.array([0], dtype="<i8").tofile(f)
        for i, m in enumerate(net.module_list):
            conv = getattr(m, f"conv_{i}", None)
            if conv is None:
                continue
            bn = getattr(m, f"batch_norm_{i}", None)
            parts = [bn.bias, bn.weight, bn.running_mean, bn.running_var] if bn else [conv.bias]
            for p in parts + [conv.weight]:
                p.detach().numpy().astype("<f4").ravel().tofile(f)


def bench(net, size, threads, iters):
    torch.set_num_threads(threads)
    x = torch.rand(1, 3, size, size)
    with torch.no_grad():
        net(x)
        times = []
        for _ in range(iters):
            t = time.perf_counter()
            net(x)
            times.append(time.perf_counter() - t)
    macs = 0
    hooks = []

    def count(mod, _inp, out):
        nonlocal macs
        k = mod.in_channels * mod.kernel_size[0] * mod.kernel_size[1]
        macs += out.numel() * k

    for mod in net.modules():
        if isinstance(mod, torch.nn.Conv2d):
            hooks.append(mod.register_forward_hook(count))
    with torch.no_grad():
        net(x)
    median = sorted(times)[len(times) // 2]
    print(json.dumps({
        "model": "yolov3 (PyTorch CPU)",
        "input": f"{size}x{size}",
        "threads": threads,
        "median_s": median,
        "gflop": 2 * macs / 1e9,
        "gflops": 2 * macs / median / 1e9,
        "torch": torch.__version__,
    }, indent=2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cfg", default=os.path.join(HERE, "..", "models", "yolov3.cfg"))
    ap.add_argument("--out", default=os.path.join(HERE, "out", "yolov3"))
    ap.add_argument("--size", default="64x96", help="HxW of the input (multiples of 32)")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bench", type=int, metavar="SIZE", help="time the network at SIZExSIZE")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3)
    a = ap.parse_args()
    net = randomise(Yolo(a.cfg), a.seed)
    if a.bench:
        bench(net, a.bench, a.threads, a.iters)
        return
    h, w = (int(v) for v in a.size.split("x"))
    os.makedirs(a.out, exist_ok=True)
    write_darknet(net, os.path.join(a.out, "yolov3.weights"))
    state = {k: v.detach().contiguous() for k, v in net.state_dict().items()
             if not k.endswith("num_batches_tracked")}
    save_file(state, os.path.join(a.out, "state.safetensors"))
    g = torch.Generator().manual_seed(a.seed + 1)
    x = torch.rand(a.batch, 3, h, w, generator=g)
    with torch.no_grad():
        heads = net(x)
    save_file({"input": x.contiguous()}, os.path.join(a.out, "input.safetensors"))
    save_file({f"head{i}": t.contiguous() for i, t in enumerate(heads)},
              os.path.join(a.out, "expected.safetensors"))
    print(f"wrote {a.out}: input {list(x.shape)}, heads {[list(t.shape) for t in heads]}")


if __name__ == "__main__":
    main()
