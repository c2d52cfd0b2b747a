#!/usr/bin/env python3
"""Reference tensors for the DTP ResNet-18, from torchvision.

Writes into tools/out/resnet18/ (or --out):
  weights.safetensors                 torchvision names, F32
  weights_module_prefix.safetensors   the same under `module.resnet18.`, F32
  weights_f16.safetensors             F16
  weights_module_prefix_f16.safetensors
  input.safetensors                   tensor `input`  [N, 2m, H, W] in 0..1
  expected.safetensors                tensor `output` [N, 30] from model.eval()
  expected_f16.safetensors            output of the F16-rounded weights, in f32
and, with --bench, times the same model on the CPU (torch.set_num_threads(2))
and prints JSON, so `dtp bench resnet18` can be read beside it.

    pip install torch torchvision safetensors
    python3 tools/resnet18_reference.py [--batch 3] [--size 224x224] [--bench]
"""
import argparse
import json
import os
import time

import torch
import torchvision
from safetensors.torch import save_file


def dtp_resnet18(m: int) -> torch.nn.Module:
    """torchvision ResNet-18 with the DTP changes: 2m input channels with bias, 30 outputs."""
    net = torchvision.models.resnet18(weights=None)
    net.conv1 = torch.nn.Conv2d(2 * m, 64, kernel_size=7, stride=2, padding=3, bias=True)
    net.fc = torch.nn.Linear(512, 30)
    # Non-trivial batch-norm statistics, so that folding them is exercised.
    g = torch.Generator().manual_seed(1)
    for mod in net.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            c = mod.num_features
            mod.running_mean.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
            mod.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            mod.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            mod.bias.data.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
    return net.eval()


def state(net, prefix="", dtype=torch.float32):
    return {
        prefix + k: v.detach().to(dtype).contiguous()
        for k, v in net.state_dict().items()
        if not k.endswith("num_batches_tracked") or prefix  # keep one file with the counters too
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "resnet18"))
    ap.add_argument("--batch", type=int, default=3)
    ap.add_argument("--size", default="224x224", help="HxW of the flow stack")
    ap.add_argument("--m", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bench", action="store_true", help="time batch 1, 8, 32 at 224x224")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    os.makedirs(args.out, exist_ok=True)
    h, w = (int(v) for v in args.size.split("x"))

    net = dtp_resnet18(args.m)
    x = torch.rand(args.batch, 2 * args.m, h, w)
    with torch.no_grad():
        y = net(x)
    save_file(state(net), os.path.join(args.out, "weights.safetensors"))
    save_file(state(net, "module.resnet18."), os.path.join(args.out, "weights_module_prefix.safetensors"))
    save_file(state(net, "", torch.float16), os.path.join(args.out, "weights_f16.safetensors"))
    save_file(state(net, "module.resnet18.", torch.float16),
              os.path.join(args.out, "weights_module_prefix_f16.safetensors"))
    save_file({"input": x.contiguous()}, os.path.join(args.out, "input.safetensors"))
    save_file({"output": y.contiguous()}, os.path.join(args.out, "expected.safetensors"))
    # The F16 files hold rounded weights: their own expected output.
    net16 = dtp_resnet18(args.m)
    net16.load_state_dict({k: v.to(torch.float16).to(torch.float32) for k, v in net.state_dict().items()})
    with torch.no_grad():
        y16 = net16.eval()(x)
    save_file({"output": y16.contiguous()}, os.path.join(args.out, "expected_f16.safetensors"))
    print(f"wrote {args.out}: input {list(x.shape)}, output {list(y.shape)}")

    if args.bench:
        rows = []
        for batch in (1, 8, 32):
            xb = torch.rand(batch, 2 * args.m, 224, 224)
            times = []
            with torch.no_grad():
                net(xb)
                for _ in range(7 if batch < 32 else 3):
                    t = time.perf_counter()
                    net(xb)
                    times.append(time.perf_counter() - t)
            times.sort()
            rows.append({"batch": batch, "median_s": times[len(times) // 2]})
        print(json.dumps({"model": "resnet18", "backend": "pytorch-cpu", "threads": 2,
                          "torch": torch.__version__, "rows": rows}))


if __name__ == "__main__":
    main()
