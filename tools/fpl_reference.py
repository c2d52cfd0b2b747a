#!/usr/bin/env python3
"""PyTorch reference for dtp's FPL network (docs/fpl.md): a port of the
network as dtp builds it, run in float64 (the reference) and in float32
(PyTorch's own error, the bar dtp is held to), for tests/fpl_pytorch.rs.

The network: per stream 4 x [Conv1d k3 -> BN -> ReLU] (D -> 32 -> 64 -> 128
-> 128, length 10 -> 2), the streams concatenated along channels, 2 x [1x1
Conv1d -> BN -> ReLU] (128 S -> 256 -> 256), 4 x [ConvTranspose1d -> BN ->
ReLU] (256 -> 128 -> 64 -> 32 -> 32, kernels 4, 4, 4, 5: length 2 -> 15),
a 1x1 Conv1d 32 -> 3. BN eps 2e-5, momentum 0.1 (Chainer's defaults). Adam
lr 1e-3, betas 0.9/0.999, eps 1e-8, weight_decay 1e-4 (coupled L2); loss
MSE over all N x 2 x 15 elements; every BN in training mode during steps.

For each case (`all`: loc, ego, pose; `loc`: loc alone), N = 13, into
tools/out/fpl/<case>/ (or --out):

  init.safetensors     the initial model as dtp reads it (F32, metadata
                       model=fpl, streams, target; norm.* tensors)
  batch.safetensors    `input.<stream>` [N, D, 10] and `target` [N, 2, 15] (F32)
  eval_f64.safetensors / eval_f32.safetensors
                       `output` [N, 2, 15]: the eval-mode forward
  steps{k}_f64.safetensors / steps{k}_f32.safetensors (k = 1, 3)
                       every model tensor after k steps and `loss` [k]
                       (each step's loss before its update)
  grads_f64.safetensors / grads_f32.safetensors
                       `loss` [1] and `grad.<name>` of every parameter at the
                       initial weights (training mode), to locate a failure

    python3 tools/fpl_reference.py [--batch 13]
"""
import argparse
import json
import os

import torch
from safetensors.torch import save_file

STREAMS = {"loc": 3, "ego": 24, "pose": 36}
ENC = [32, 64, 128, 128]
FUSION = [256, 256]
DEC = [128, 64, 32, 32]
DEC_K = [4, 4, 4, 5]
EPS = 2e-5
OBS, PRED = 10, 15


class Stage(torch.nn.Module):
    """Conv1d (or ConvTranspose1d) -> BatchNorm1d -> ReLU."""

    def __init__(self, layer, name, c):
        super().__init__()
        setattr(self, name, layer)
        self.layer_name = name
        self.bn = torch.nn.BatchNorm1d(c, eps=EPS, momentum=0.1)

    def forward(self, x):
        return torch.relu(self.bn(getattr(self, self.layer_name)(x)))


class Fpl(torch.nn.Module):
    def __init__(self, streams):
        super().__init__()
        self.streams = streams
        enc = {}
        for s in streams:
            chans = [STREAMS[s]] + ENC
            enc[s] = torch.nn.Sequential(*[
                Stage(torch.nn.Conv1d(a, b, 3), "conv", b) for a, b in zip(chans[:-1], chans[1:])])
        self.encoders = torch.nn.ModuleDict(enc)
        chans = [ENC[-1] * len(streams)] + FUSION
        self.fusion = torch.nn.Sequential(*[
            Stage(torch.nn.Conv1d(a, b, 1), "conv", b) for a, b in zip(chans[:-1], chans[1:])])
        chans = [FUSION[-1]] + DEC
        self.decoder = torch.nn.Sequential(*[
            Stage(torch.nn.ConvTranspose1d(a, b, k), "deconv", b)
            for a, b, k in zip(chans[:-1], chans[1:], DEC_K)])
        self.head = torch.nn.Conv1d(DEC[-1], 2, 1)

    def forward(self, xs):
        h = torch.cat([self.encoders[s](x) for s, x in zip(self.streams, xs)], dim=1)
        return self.head(self.decoder(self.fusion(h)))


def random_fpl(streams, seed):
    """PyTorch's default init, then batch norms and biases away from their
    defaults so that every term of the forward and backward shows."""
    torch.manual_seed(seed)
    net = Fpl(streams)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for mod in net.modules():
            if isinstance(mod, torch.nn.BatchNorm1d):
                c = mod.num_features
                mod.running_mean.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
                mod.running_var.copy_(torch.rand(c, generator=g) + 0.5)
                mod.weight.copy_(torch.rand(c, generator=g) + 0.5)
                mod.bias.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
    return net


def model_tensors(net):
    return {k: v.detach().clone() for k, v in net.state_dict().items()
            if not k.endswith("num_batches_tracked")}


def run_steps(init_state, streams, xs, target, steps, dtype):
    net = Fpl(streams).to(dtype)
    net.load_state_dict({k: v.to(dtype) if v.is_floating_point() else v for k, v in init_state.items()})
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, betas=(0.9, 0.999), eps=1e-8,
                           weight_decay=1e-4, foreach=False)
    xs = [x.to(dtype) for x in xs]
    target = target.to(dtype)
    losses, grads = [], {}
    for k in range(steps):
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(net(xs), target)
        loss.backward()
        if k == 0:
            grads = {f"grad.{n}": p.grad.detach().clone() for n, p in net.named_parameters()}
            grads["loss"] = loss.detach().reshape(1).clone()
        losses.append(loss.item())
        opt.step()
    out = model_tensors(net)
    out["loss"] = torch.tensor(losses, dtype=dtype)
    return out, grads


def eval_forward(init_state, streams, xs, dtype):
    net = Fpl(streams).to(dtype)
    net.load_state_dict({k: v.to(dtype) if v.is_floating_point() else v for k, v in init_state.items()})
    net.eval()
    with torch.no_grad():
        return {"output": net([x.to(dtype) for x in xs])}


def write_case(out, streams, batch, seed):
    os.makedirs(out, exist_ok=True)
    net = random_fpl(streams, seed)
    init_state = {k: v.contiguous() for k, v in net.state_dict().items()}
    files = dict(init_state)
    # The normalisation dtp carries (identity here: the net does not apply it).
    for s in streams:
        files[f"norm.{s}.mean"] = torch.zeros(STREAMS[s])
        files[f"norm.{s}.std"] = torch.ones(STREAMS[s])
    files["norm.target.mean"] = torch.zeros(2)
    files["norm.target.std"] = torch.ones(2)
    save_file(files, os.path.join(out, "init.safetensors"),
              metadata={"model": "fpl", "streams": ",".join(streams), "target": "correction"})
    g = torch.Generator().manual_seed(seed + 2)
    xs = [torch.randn(batch, STREAMS[s], OBS, generator=g) for s in streams]
    target = torch.randn(batch, 2, PRED, generator=g)
    tensors = {f"input.{s}": x.contiguous() for s, x in zip(streams, xs)}
    tensors["target"] = target.contiguous()
    save_file(tensors, os.path.join(out, "batch.safetensors"))
    for name, dtype in [("f64", torch.float64), ("f32", torch.float32)]:
        save_file(eval_forward(init_state, streams, xs, dtype),
                  os.path.join(out, f"eval_{name}.safetensors"))
        for steps in [1, 3]:
            res, grads = run_steps(init_state, streams, xs, target, steps, dtype)
            save_file({k: v.contiguous() for k, v in res.items()},
                      os.path.join(out, f"steps{steps}_{name}.safetensors"))
            if steps == 1:
                save_file({k: v.contiguous() for k, v in grads.items()},
                          os.path.join(out, f"grads_{name}.safetensors"))
            print(f"{','.join(streams)} {name} x{steps}: losses {res['loss'].tolist()}")
    with open(os.path.join(out, "meta.json"), "w") as f:
        json.dump({"streams": streams, "batch": batch, "seed": seed, "lr": 1e-3,
                   "weight_decay": 1e-4, "torch": torch.__version__}, f)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "fpl"))
    ap.add_argument("--batch", type=int, default=13)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for case, streams in [("all", ["loc", "ego", "pose"]), ("loc", ["loc"])]:
        write_case(os.path.join(args.out, case), streams, args.batch, args.seed)


if __name__ == "__main__":
    main()
