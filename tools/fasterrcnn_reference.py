#!/usr/bin/env python3
"""Reference tensors for `dtp infer fasterrcnn`, from torchvision's
fasterrcnn_resnet50_fpn (v1) with random weights.

Writes into tools/out/fasterrcnn/ (or --out):
  weights.safetensors          the state dict, torchvision names, F32
  <case>/input.safetensors     `image` [3, H, W] in 0..1
  <case>/expected.safetensors  features.0..3, features.pool (batch dim dropped),
                               rpn.objectness.L, rpn.deltas.L (L = 0..4),
                               proposals [K, 4] (resized image's pixels),
                               boxes [D, 4], scores [D], labels [D] (int64)
                               in the input image's pixels
  <case>/meta.json             min_size, max_size and the sizes on the way
for the cases 240x320 and 237x311 (min_size 240, max_size 400).

The batch-norm statistics are random (so folding them is exercised), the RPN
head's weights are widened so the objectness has no ties, and the person
logit (class 1) of cls_score is lifted so the last stage keeps boxes.

    pip install torch torchvision safetensors
    python3 tools/fasterrcnn_reference.py [--bench]
"""
import argparse
import json
import os
import time

import torch
import torchvision
from safetensors.torch import save_file

MIN_SIZE, MAX_SIZE = 240, 400
CASES = {"240x320": (240, 320), "237x311": (237, 311)}


def build(min_size: int, max_size: int, seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    net = torchvision.models.detection.fasterrcnn_resnet50_fpn(
        weights=None, weights_backbone=None, min_size=min_size, max_size=max_size)
    g = torch.Generator().manual_seed(seed + 1)
    for mod in net.modules():
        # Without backbone weights torchvision uses BatchNorm2d, which in eval
        # mode is FrozenBatchNorm2d's arithmetic (eps 1e-5 both).
        if isinstance(mod, (torch.nn.BatchNorm2d, torchvision.ops.FrozenBatchNorm2d)):
            c = mod.weight.shape[0]
            mod.running_mean.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
            mod.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            mod.weight.data.copy_(torch.rand(c, generator=g) * 0.5 + 0.5)
            mod.bias.data.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
    head = net.rpn.head
    with torch.no_grad():
        for conv in (head.conv[0][0], head.cls_logits, head.bbox_pred):
            fan_in = conv.weight[0].numel()
            conv.weight.normal_(0.0, (1.0 / fan_in) ** 0.5, generator=g)
            conv.bias.uniform_(-0.1, 0.1, generator=g)
        # Small box deltas: proposals stay near their anchors, as trained ones do.
        head.bbox_pred.weight.mul_(0.2)
        # Spread the class logits, so that scores (and NMS orders) have no near ties.
        net.roi_heads.box_predictor.cls_score.weight.mul_(4.0)
        net.roi_heads.box_predictor.cls_score.bias[1] += 4.0
    return net.eval()


def state(net):
    # The real COCO checkpoint has FrozenBatchNorm2d: no num_batches_tracked.
    return {k: v.detach().to(torch.float32).contiguous()
            for k, v in net.state_dict().items() if not k.endswith("num_batches_tracked")}


@torch.no_grad()
def run(net, image):
    """The stages of GeneralizedRCNN.forward, each output kept."""
    original = [tuple(image.shape[-2:])]
    images, _ = net.transform([image])
    features = net.backbone(images.tensors)
    objectness, deltas = net.rpn.head(list(features.values()))
    proposals, _ = net.rpn(images, features)
    detections, _ = net.roi_heads(features, proposals, images.image_sizes)
    final = net.transform.postprocess(detections, images.image_sizes, original)[0]
    out = {f"features.{k}": v[0] for k, v in features.items()}
    for i, (o, d) in enumerate(zip(objectness, deltas)):
        out[f"rpn.objectness.{i}"] = o[0]
        out[f"rpn.deltas.{i}"] = d[0]
    out["proposals"] = proposals[0]
    out["boxes"] = final["boxes"]
    out["scores"] = final["scores"]
    out["labels"] = final["labels"].to(torch.int64)
    meta = {
        "input": list(image.shape[-2:]),
        "resized": list(images.image_sizes[0]),
        "padded": list(images.tensors.shape[-2:]),
    }
    return {k: v.contiguous() for k, v in out.items()}, meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "fasterrcnn"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bench", action="store_true",
                    help="time one 720x1280 frame at min_size 800 on the CPU, 2 threads")
    args = ap.parse_args()
    torch.set_num_threads(2)
    os.makedirs(args.out, exist_ok=True)
    net = build(MIN_SIZE, MAX_SIZE, args.seed)
    save_file(state(net), os.path.join(args.out, "weights.safetensors"))
    g = torch.Generator().manual_seed(args.seed + 2)
    for name, (h, w) in CASES.items():
        d = os.path.join(args.out, name)
        os.makedirs(d, exist_ok=True)
        image = torch.rand(3, h, w, generator=g)
        expected, meta = run(net, image)
        meta.update(min_size=MIN_SIZE, max_size=MAX_SIZE)
        save_file({"image": image.contiguous()}, os.path.join(d, "input.safetensors"))
        save_file(expected, os.path.join(d, "expected.safetensors"))
        with open(os.path.join(d, "meta.json"), "w") as f:
            json.dump(meta, f)
        print(f"wrote {d}: {meta}, {len(expected['proposals'])} proposals, "
              f"{len(expected['boxes'])} detections")

    if args.bench:
        # The stages of GeneralizedRCNN.forward timed one by one, as dtp's
        # StageTimes splits them (torchvision's rpn holds the head and the
        # proposals together; the head alone is timed on the side).
        big = build(800, 1333, args.seed)
        image = torch.rand(3, 720, 1280, generator=g)
        stages = {k: [] for k in ("transform", "backbone_fpn", "rpn_head", "rpn",
                                  "roi_heads", "postprocess", "total")}
        with torch.no_grad():
            big([image])
            for _ in range(3):
                t0 = time.perf_counter()
                images, _ = big.transform([image])
                t1 = time.perf_counter()
                features = big.backbone(images.tensors)
                t2 = time.perf_counter()
                proposals, _ = big.rpn(images, features)
                t3 = time.perf_counter()
                dets, _ = big.roi_heads(features, proposals, images.image_sizes)
                t4 = time.perf_counter()
                big.transform.postprocess(dets, images.image_sizes, [(720, 1280)])
                t5 = time.perf_counter()
                big.rpn.head(list(features.values()))
                t6 = time.perf_counter()
                for k, v in zip(stages, (t1 - t0, t2 - t1, t6 - t5, t3 - t2, t4 - t3,
                                         t5 - t4, t5 - t0)):
                    stages[k].append(v)
        median = {k: sorted(v)[len(v) // 2] for k, v in stages.items()}
        print(json.dumps({"model": "fasterrcnn_resnet50_fpn", "backend": "pytorch-cpu",
                          "threads": torch.get_num_threads(), "torch": torch.__version__,
                          "size": [720, 1280], "min_size": 800,
                          "padded": list(images.tensors.shape[-2:]),
                          "median_s": median}))

if __name__ == "__main__":
    main()
