#!/usr/bin/env python3
"""Float64 PyTorch reference for `dtp train step`.

Builds torchvision's ResNet-18 with the DTP changes (conv1 with 2m input
channels and a bias, fc = Linear(512, 30)), random batch-norm statistics and
affine parameters, and a random batch; then runs K full-batch Adam steps in
float64 with each batch-norm mode and writes what `dtp train step` must
reproduce. Into tools/out/train/ (or --out):

  init.safetensors          the initial model (F32 values, torchvision names,
                            num_batches_tracked included as PyTorch saves it)
  batch.safetensors         `input` [N, 2m, H, W] and `target` [N, 30] (F32)
  expected_{bn}_{k}.safetensors   after k steps (k = 1, 3), bn = partial | train:
                            every model tensor, `adam.m.<name>`, `adam.v.<name>`
                            for every trained tensor, and `loss` [k] (each
                            step's loss before its update), all F64
  grads_{bn}.safetensors    `loss` [1] and `grad.<name>` at the initial
                            weights (F64), to locate a parity failure
  meta.json                 lr, weight decay, sizes

Partial BN is TSN's: bn1 trains (batch statistics, running-statistics
update, affine trained); every other BN is in eval mode with its affine
frozen (requires_grad False, so Adam does not see it).

    pip install torch torchvision safetensors
    python3 tools/train_reference.py [--batch 4] [--size 56x40] [--m 2]

With --bench B [B ...], it instead times float32 training steps (the same
step: partial BN, MSE, backward, Adam) at --bench-size with m = 9 on the CPU
with 2 threads and prints JSON, to read beside `dtp bench train`.
"""
import argparse
import json
import os
import time

import torch
import torchvision
from safetensors.torch import save_file


def dtp_resnet18(m: int, seed: int) -> torch.nn.Module:
    """torchvision ResNet-18 with the DTP changes and random BN state, in float32."""
    torch.manual_seed(seed)
    net = torchvision.models.resnet18(weights=None)
    net.conv1 = torch.nn.Conv2d(2 * m, 64, kernel_size=7, stride=2, padding=3, bias=True)
    net.fc = torch.nn.Linear(512, 30)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for mod in net.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                c = mod.num_features
                mod.running_mean.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
                mod.running_var.copy_(torch.rand(c, generator=g) + 0.5)
                mod.weight.copy_(torch.rand(c, generator=g) + 0.5)
                mod.bias.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
    return net


def set_bn_mode(net: torch.nn.Module, mode: str) -> None:
    net.train()
    if mode == "train":
        return
    assert mode == "partial"
    for name, mod in net.named_modules():
        if isinstance(mod, torch.nn.BatchNorm2d) and name != "bn1":
            mod.eval()
            mod.weight.requires_grad_(False)
            mod.bias.requires_grad_(False)


def model_tensors(net):
    return {k: v.detach().clone() for k, v in net.state_dict().items() if not k.endswith("num_batches_tracked")}


def run(init_state, x, target, m, mode, steps, lr, wd):
    net = dtp_resnet18(m, 0).double()
    net.load_state_dict({k: v.double() if v.is_floating_point() else v for k, v in init_state.items()})
    set_bn_mode(net, mode)
    named = [(n, p) for n, p in net.named_parameters() if p.requires_grad]
    opt = torch.optim.Adam([p for _, p in named], lr=lr, betas=(0.9, 0.999), eps=1e-8,
                           weight_decay=wd, foreach=False)
    loss_fn = torch.nn.MSELoss()
    losses, grads = [], {}
    for k in range(steps):
        opt.zero_grad()
        loss = loss_fn(net(x), target)
        loss.backward()
        if k == 0:
            grads = {f"grad.{n}": p.grad.detach().clone() for n, p in named}
            grads["loss"] = loss.detach().reshape(1).clone()
        losses.append(loss.item())
        opt.step()
    out = model_tensors(net)
    for n, p in named:
        st = opt.state[p]
        out[f"adam.m.{n}"] = st["exp_avg"].detach().clone()
        out[f"adam.v.{n}"] = st["exp_avg_sq"].detach().clone()
    out["loss"] = torch.tensor(losses, dtype=torch.float64)
    return out, grads


def bench(batches, size, iters):
    torch.set_num_threads(2)
    h, w = size
    net = dtp_resnet18(9, 0)
    set_bn_mode(net, "partial")
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-5,
                           weight_decay=1e-2)
    loss_fn = torch.nn.MSELoss()
    rows = []
    for batch in batches:
        x = torch.rand(batch, 18, h, w)
        target = torch.rand(batch, 30) * 10 - 5
        times = []
        for k in range(iters + 1):
            t = time.perf_counter()
            opt.zero_grad()
            loss_fn(net(x), target).backward()
            opt.step()
            if k > 0:  # the first step warms up
                times.append(time.perf_counter() - t)
        times.sort()
        med = times[len(times) // 2]
        rows.append({"batch": batch, "median_s": med, "samples_per_s": batch / med})
    print(json.dumps({"model": "dtp resnet18 training step", "backend": "pytorch-cpu", "threads": 2,
                      "bn": "partial", "size": [h, w], "m": 9, "torch": torch.__version__,
                      "rows": rows}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "train"))
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--size", default="56x40", help="HxW of the flow stack")
    ap.add_argument("--m", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-5)
    ap.add_argument("--weight-decay", type=float, default=1e-2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bench", type=int, nargs="+", metavar="BATCH",
                    help="time training steps at these batch sizes instead")
    ap.add_argument("--bench-size", default="224x224")
    ap.add_argument("--iters", type=int, default=3)
    args = ap.parse_args()
    if args.bench:
        bench(args.bench, [int(v) for v in args.bench_size.split("x")], args.iters)
        return
    h, w = (int(v) for v in args.size.split("x"))
    os.makedirs(args.out, exist_ok=True)

    net = dtp_resnet18(args.m, args.seed)
    init_state = {k: v.contiguous() for k, v in net.state_dict().items()}
    save_file(init_state, os.path.join(args.out, "init.safetensors"))
    g = torch.Generator().manual_seed(args.seed + 2)
    x = torch.rand(args.batch, 2 * args.m, h, w, generator=g)
    # Targets of the size DTP's corrections have (pixels), so the loss is far from zero.
    target = (torch.rand(args.batch, 30, generator=g) - 0.5) * 4.0
    save_file({"input": x.contiguous(), "target": target.contiguous()}, os.path.join(args.out, "batch.safetensors"))

    for mode in ["partial", "train"]:
        for steps in [1, 3]:
            out, grads = run(init_state, x.double(), target.double(), args.m, mode, steps, args.lr,
                             args.weight_decay)
            save_file({k: v.contiguous() for k, v in out.items()},
                      os.path.join(args.out, f"expected_{mode}_{steps}.safetensors"))
            if steps == 1:
                save_file({k: v.contiguous() for k, v in grads.items()},
                          os.path.join(args.out, f"grads_{mode}.safetensors"))
            print(f"{mode} x{steps}: losses {out['loss'].tolist()}")
    with open(os.path.join(args.out, "meta.json"), "w") as f:
        json.dump({"lr": args.lr, "weight_decay": args.weight_decay, "batch": args.batch, "size": [h, w],
                   "m": args.m, "seed": args.seed}, f)


if __name__ == "__main__":
    main()
