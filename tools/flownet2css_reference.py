#!/usr/bin/env python3
"""FlowNet2-CSS in plain PyTorch, the reference for dtp's WGSL version.

The network follows SPEC.md ("FlowNet2-CSS") and the public PyTorch port's
module names (so its state dict is what `dtp` loads), but the correlation,
the warp (Resample2d) and the channel norm are written with plain tensor
ops instead of the port's CUDA extensions, so it runs on any CPU.

Fixtures (tools/out/flownet2css/, gitignored), used by
tests/flownet2css_pytorch.rs when present:
    weights.safetensors       random weights, initialised as the public code
                              does (Xavier-uniform weights, uniform [0, 1) biases)
    <H>x<W>/input.safetensors  `input`  [N, 3, 2, H, W] U8 frame pairs
    <H>x<W>/expected.safetensors `output` [N, 2, H, W] f32 flow

    python3 tools/flownet2css_reference.py               # write fixtures
    python3 tools/flownet2css_reference.py --bench 384x512 --threads 2

With --bench it only times the forward pass (random weights) and prints one
JSON line per size.
"""

import argparse
import json
import os
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

DIV_FLOW = 20.0
RGB_MAX = 255.0
MAX_DISP = 20
CORR_STRIDE = 2


def conv(cin, cout, k=3, stride=1):
    """The port's conv(batchNorm=False, ...): Conv2d with bias, LeakyReLU(0.1)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, (k - 1) // 2, bias=True),
        nn.LeakyReLU(0.1),
    )


def deconv(cin, cout):
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=True),
        nn.LeakyReLU(0.1),
    )


def predict_flow(cin):
    return nn.Conv2d(cin, 2, 3, 1, 1, bias=True)


def correlation(a, b):
    """Kernel 1, max displacement 20, stride 2, zero padding 20: 441 channels,
    dy outer, dx inner, each the mean over the feature channels."""
    _, c, h, w = a.shape
    p = MAX_DISP
    bp = F.pad(b, [p, p, p, p])
    out = []
    for dy in range(-p, p + 1, CORR_STRIDE):
        for dx in range(-p, p + 1, CORR_STRIDE):
            shifted = bp[:, :, p + dy : p + dy + h, p + dx : p + dx + w]
            out.append((a * shifted).sum(1) / c)
    return torch.stack(out, 1)


def warp(img, flow):
    """Resample2d(kernel 1): bilinear at (x + u, y + v), each of the four
    neighbour indices clamped to the image, weights from the unclamped
    fraction."""
    n, c, h, w = img.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=img.dtype, device=img.device),
        torch.arange(w, dtype=img.dtype, device=img.device),
        indexing="ij",
    )
    xf = xs + flow[:, 0]
    yf = ys + flow[:, 1]
    x0, y0 = torch.floor(xf), torch.floor(yf)
    ax, ay = (xf - x0).unsqueeze(1), (yf - y0).unsqueeze(1)
    xl = x0.clamp(0, w - 1).long()
    xr = (x0 + 1).clamp(0, w - 1).long()
    yt = y0.clamp(0, h - 1).long()
    yb = (y0 + 1).clamp(0, h - 1).long()
    flat = img.reshape(n, c, h * w)

    def at(yy, xx):
        idx = (yy * w + xx).reshape(n, 1, h * w).expand(n, c, h * w)
        return flat.gather(2, idx).reshape(n, c, h, w)

    return (
        (1 - ax) * (1 - ay) * at(yt, xl)
        + ax * (1 - ay) * at(yt, xr)
        + (1 - ax) * ay * at(yb, xl)
        + ax * ay * at(yb, xr)
    )


def channel_norm(x):
    return x.pow(2).sum(1, keepdim=True).sqrt()


class Decoder:
    """Registers the decoder layers on `owner` under the port's names."""

    @staticmethod
    def add(owner, flow_bias):
        owner.deconv5 = deconv(1024, 512)
        owner.deconv4 = deconv(1026, 256)
        owner.deconv3 = deconv(770, 128)
        owner.deconv2 = deconv(386, 64)
        owner.predict_flow6 = predict_flow(1024)
        owner.predict_flow5 = predict_flow(1026)
        owner.predict_flow4 = predict_flow(770)
        owner.predict_flow3 = predict_flow(386)
        owner.predict_flow2 = predict_flow(194)
        for name in ["6_to_5", "5_to_4", "4_to_3", "3_to_2"]:
            setattr(owner, "upsampled_flow" + name, nn.ConvTranspose2d(2, 2, 4, 2, 1, bias=flow_bias))

    @staticmethod
    def run(m, c2, c3, c4, c5, c6):
        flow6 = m.predict_flow6(c6)
        cat5 = torch.cat((c5, m.deconv5(c6), m.upsampled_flow6_to_5(flow6)), 1)
        flow5 = m.predict_flow5(cat5)
        cat4 = torch.cat((c4, m.deconv4(cat5), m.upsampled_flow5_to_4(flow5)), 1)
        flow4 = m.predict_flow4(cat4)
        cat3 = torch.cat((c3, m.deconv3(cat4), m.upsampled_flow4_to_3(flow4)), 1)
        flow3 = m.predict_flow3(cat3)
        cat2 = torch.cat((c2, m.deconv2(cat3), m.upsampled_flow3_to_2(flow3)), 1)
        return m.predict_flow2(cat2)


class FlowNetC(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = conv(3, 64, 7, 2)
        self.conv2 = conv(64, 128, 5, 2)
        self.conv3 = conv(128, 256, 5, 2)
        self.conv_redir = conv(256, 32, 1, 1)
        self.conv3_1 = conv(473, 256)
        self.conv4 = conv(256, 512, stride=2)
        self.conv4_1 = conv(512, 512)
        self.conv5 = conv(512, 512, stride=2)
        self.conv5_1 = conv(512, 512)
        self.conv6 = conv(512, 1024, stride=2)
        self.conv6_1 = conv(1024, 1024)
        Decoder.add(self, flow_bias=True)

    def forward(self, x):
        c2a = self.conv2(self.conv1(x[:, :3]))
        c3a = self.conv3(c2a)
        c3b = self.conv3(self.conv2(self.conv1(x[:, 3:])))
        corr = F.leaky_relu(correlation(c3a, c3b), 0.1)
        c3 = self.conv3_1(torch.cat((self.conv_redir(c3a), corr), 1))
        c4 = self.conv4_1(self.conv4(c3))
        c5 = self.conv5_1(self.conv5(c4))
        c6 = self.conv6_1(self.conv6(c5))
        return Decoder.run(self, c2a, c3, c4, c5, c6)


class FlowNetS(nn.Module):
    def __init__(self, input_channels=12):
        super().__init__()
        self.conv1 = conv(input_channels, 64, 7, 2)
        self.conv2 = conv(64, 128, 5, 2)
        self.conv3 = conv(128, 256, 5, 2)
        self.conv3_1 = conv(256, 256)
        self.conv4 = conv(256, 512, stride=2)
        self.conv4_1 = conv(512, 512)
        self.conv5 = conv(512, 512, stride=2)
        self.conv5_1 = conv(512, 512)
        self.conv6 = conv(512, 1024, stride=2)
        self.conv6_1 = conv(1024, 1024)
        Decoder.add(self, flow_bias=False)

    def forward(self, x):
        c2 = self.conv2(self.conv1(x))
        c3 = self.conv3_1(self.conv3(c2))
        c4 = self.conv4_1(self.conv4(c3))
        c5 = self.conv5_1(self.conv5(c4))
        c6 = self.conv6_1(self.conv6(c5))
        return Decoder.run(self, c2, c3, c4, c5, c6)


def nearest_multiple_of_64(v):
    return max((v + 32) // 64, 1) * 64


class FlowNet2CSS(nn.Module):
    def __init__(self):
        super().__init__()
        self.flownetc = FlowNetC()
        self.flownets_1 = FlowNetS()
        self.flownets_2 = FlowNetS()
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                if m.bias is not None:
                    nn.init.uniform_(m.bias)
                nn.init.xavier_uniform_(m.weight)

    def forward(self, inputs):
        """[N, 3, 2, H, W] RGB 0..255 -> [N, 2, H, W] flow in pixels."""
        n, _, _, h, w = inputs.shape
        h64, w64 = nearest_multiple_of_64(h), nearest_multiple_of_64(w)
        if (h64, w64) != (h, w):
            planes = inputs.reshape(n, 6, h, w)
            planes = F.interpolate(planes, size=(h64, w64), mode="bilinear", align_corners=False)
            inputs = planes.reshape(n, 3, 2, h64, w64)
        mean = inputs.reshape(n, 3, -1).mean(-1).reshape(n, 3, 1, 1, 1)
        x = (inputs - mean) / RGB_MAX
        x0, x1 = x[:, :, 0], x[:, :, 1]
        x = torch.cat((x0, x1), 1)

        def up(f, mode):
            kw = {"align_corners": False} if mode == "bilinear" else {}
            return F.interpolate(f * DIV_FLOW, scale_factor=4, mode=mode, **kw)

        def stage_input(flow):
            warped = warp(x1, flow)
            return torch.cat((x, warped, flow / DIV_FLOW, channel_norm(x0 - warped)), 1)

        flow = up(self.flownetc(x), "bilinear")
        flow = up(self.flownets_1(stage_input(flow)), "bilinear")
        flow = up(self.flownets_2(stage_input(flow)), "nearest")
        if (h64, w64) != (h, w):
            flow = F.interpolate(flow, size=(h, w), mode="bilinear", align_corners=False)
            flow = flow * torch.tensor([w / w64, h / h64], device=flow.device).reshape(1, 2, 1, 1)
        return flow


def frames(n, h, w, seed):
    """U8 frame pairs with structure: a smooth pattern, the second frame
    shifted by 3 pixels, plus noise."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    out = torch.empty(n, 3, 2, h, w, dtype=torch.float64)
    for b in range(n):
        for c in range(3):
            for f in range(2):
                phase = float(torch.rand(1, generator=g)) * 6.0 + c
                out[b, c, f] = 128 + 80 * torch.sin((xs - 3 * f) * 0.21 + phase) * torch.cos(ys * 0.13)
    out += (torch.rand(out.shape, generator=g, dtype=torch.float64) - 0.5) * 40
    return out.clamp(0, 255).round().to(torch.uint8)


def parse_size(s):
    h, w = s.lower().split("x")
    return int(h), int(w)


def write_fixtures(out_dir, sizes, seed):
    from safetensors.torch import save_file

    torch.manual_seed(seed)
    model = FlowNet2CSS().eval()
    os.makedirs(out_dir, exist_ok=True)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    save_file(state, os.path.join(out_dir, "weights.safetensors"))
    print(f"weights: {sum(v.numel() for v in state.values())} parameters in {len(state)} tensors")
    for i, (h, w) in enumerate(sizes):
        x = frames(1, h, w, seed + 1 + i)
        t = time.perf_counter()
        with torch.no_grad():
            y = model(x.float())
        d = os.path.join(out_dir, f"{h}x{w}")
        os.makedirs(d, exist_ok=True)
        save_file({"input": x.contiguous()}, os.path.join(d, "input.safetensors"))
        save_file({"output": y.contiguous()}, os.path.join(d, "expected.safetensors"))
        print(f"{h}x{w}: output {list(y.shape)}, |flow| max {y.abs().max():.3f}, {time.perf_counter() - t:.2f} s")


def bench(sizes, threads, iters, seed):
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    model = FlowNet2CSS().eval()
    for h, w in sizes:
        x = frames(1, h, w, seed).float()
        with torch.no_grad():
            model(x)
            times = []
            for _ in range(iters):
                t = time.perf_counter()
                model(x)
                times.append(time.perf_counter() - t)
            # The plain-op correlation alone, to show its share.
            h8, w8 = nearest_multiple_of_64(h) // 8, nearest_multiple_of_64(w) // 8
            a, b = torch.randn(1, 256, h8, w8), torch.randn(1, 256, h8, w8)
            t = time.perf_counter()
            correlation(a, b)
            corr_s = time.perf_counter() - t
        print(json.dumps({
            "size": f"{h}x{w}",
            "median_s": statistics.median(times),
            "times_s": times,
            "correlation_s": corr_s,
            "threads": threads,
            "torch": torch.__version__,
        }))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "flownet2css"))
    ap.add_argument("--size", action="append", type=parse_size,
                    help="HEIGHTxWIDTH (repeatable); default 128x192, 192x256 and 120x200")
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--bench", action="append", type=parse_size, help="time the forward pass at HEIGHTxWIDTH")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    args = ap.parse_args()
    if args.bench:
        bench(args.bench, args.threads, args.iters, args.seed)
        return
    torch.set_num_threads(args.threads)
    write_fixtures(args.out, args.size or [(128, 192), (192, 256), (120, 200)], args.seed)


if __name__ == "__main__":
    main()
