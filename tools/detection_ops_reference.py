#!/usr/bin/env python3
"""Reference cases for the detection ops (src/ops/detect/boxes.rs, nms.rs,
roi_align.rs), from torchvision.ops and torchvision.models.detection.

Writes into tools/out/detection_ops/ (or --out), one file per op; index
outputs (kept indices) are stored as F32, exact below 2^24:
  anchors.safetensors     AnchorGenerator of fasterrcnn_resnet50_fpn on a
                          padded 224x352 image with five FPN-sized maps
                          (`anchors` [sum, 4], `image_hw`, `feature_hw` [5, 2])
  decode.safetensors      BoxCoder((10, 10, 5, 5)) on [N, 4 * 91] deltas and
                          BoxCoder((1, 1, 1, 1)) on [N, 4], both unclipped and
                          clipped by clip_boxes_to_image (`clip_hw`); an RPN
                          head's [1, 12, 13, 17] bbox_pred flattened as the
                          RPN does (`head`, `head_anchors`, `head_decoded`)
  remove_small.safetensors  remove_small_boxes(boxes, 1e-2)
  nms.safetensors         nms at 0.7 and 0.5 (tied scores included) and
                          batched_nms on 300 boxes (the coordinate trick) and
                          1500 (per category)
  roi_align.safetensors   roi_align 7x7, scale 1/4, sampling 2, aligned False,
                          and 5x5, sampling 0, aligned True
  multiscale.safetensors  MultiScaleRoIAlign(["0".."3"], 7, 2) on an image of
                          100x130 padded to 128x160

    pip install torch torchvision safetensors
    python3 tools/detection_ops_reference.py [--out DIR]
"""
import argparse
import os
from collections import OrderedDict

import torch
import torchvision
from safetensors.torch import save_file
from torchvision.models.detection._utils import BoxCoder
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.rpn import concat_box_prediction_layers
from torchvision.ops import boxes as box_ops

G = torch.Generator().manual_seed(13)


def rand(*shape, lo=0.0, hi=1.0):
    return torch.rand(*shape, generator=G) * (hi - lo) + lo


def random_boxes(n, lo, hi, side_lo, side_hi):
    xy = rand(n, 2, lo=lo, hi=hi)
    wh = rand(n, 2, lo=side_lo, hi=side_hi)
    return torch.cat([xy, xy + wh], dim=1)


def clustered_boxes(n):
    """Half spread out, half jittered around 20 centres: many IoUs near 0.5-0.9."""
    spread = random_boxes(n // 2, 0, 400, 5, 120)
    centres = torch.cat([rand(20, 2, hi=400), rand(20, 2, lo=20, hi=80)], dim=1)
    pick = centres[torch.randint(0, 20, (n - n // 2,), generator=G)]
    jit = rand(n - n // 2, 4, lo=-6, hi=6)
    x1y1 = pick[:, :2] + jit[:, :2]
    x2y2 = x1y1 + pick[:, 2:] + jit[:, 2:]
    return torch.cat([spread, torch.cat([x1y1, x2y2], dim=1)])


def anchors_case():
    gen = AnchorGenerator(((32,), (64,), (128,), (256,), (512,)), ((0.5, 1.0, 2.0),) * 5)
    hp, wp = 224, 352
    # FPN maps of a 224x352 padded image; pool is 4x6 (stride 56 x 58 by
    # torchvision's integer division).
    sizes = [(56, 88), (28, 44), (14, 22), (7, 11), (4, 6)]
    images = ImageList(torch.zeros(1, 3, hp, wp), [(200, 350)])
    feats = [torch.zeros(1, 1, h, w) for h, w in sizes]
    a = gen(images, feats)[0]
    return {
        "anchors": a.contiguous(),
        "image_hw": torch.tensor([hp, wp], dtype=torch.float32),
        "feature_hw": torch.tensor(sizes, dtype=torch.float32),
    }


def decode_case():
    n, classes, clip_hw = 203, 91, (237, 311)
    boxes = random_boxes(n, -20, 300, 1, 150)
    deltas = rand(n, 4 * classes, lo=-3, hi=3)
    deltas[::7, 2::4] = 30.0  # past the clamp at log(1000 / 16)
    roi = BoxCoder((10.0, 10.0, 5.0, 5.0)).decode(deltas, [boxes]).reshape(n, -1)
    rpn_deltas = rand(n, 4, lo=-2, hi=2)
    rpn = BoxCoder((1.0, 1.0, 1.0, 1.0)).decode(rpn_deltas, [boxes]).reshape(n, 4)

    # An RPN head's bbox_pred [1, A * 4, H, W], flattened as the RPN does.
    a, h, w = 3, 13, 17
    head = rand(1, a * 4, h, w, lo=-1, hi=1)
    _, head_rows = concat_box_prediction_layers([torch.zeros(1, a, h, w)], [head])
    head_anchors = random_boxes(h * w * a, 0, 200, 8, 90)
    head_decoded = BoxCoder((1.0, 1.0, 1.0, 1.0)).decode(head_rows, [head_anchors]).reshape(-1, 4)

    def clip(b):
        return box_ops.clip_boxes_to_image(b.reshape(-1, 4), clip_hw).reshape(b.shape)

    return {
        "boxes": boxes,
        "deltas": deltas,
        "roi_heads": roi.contiguous(),
        "roi_heads_clipped": clip(roi).contiguous(),
        "rpn_deltas": rpn_deltas,
        "rpn": rpn.contiguous(),
        "rpn_clipped": clip(rpn).contiguous(),
        "clip_hw": torch.tensor(clip_hw, dtype=torch.float32),
        "head": head,
        "head_anchors": head_anchors,
        "head_decoded": head_decoded.contiguous(),
    }


def remove_small_case():
    boxes = random_boxes(500, 0, 100, 0, 0.03)
    keep = box_ops.remove_small_boxes(boxes, 1e-2)
    return {"boxes": boxes, "keep": keep.float()}


def nms_case():
    out = {}
    for name, n, thr, tied in [("a", 777, 0.7, True), ("b", 1301, 0.5, True)]:
        boxes = clustered_boxes(n)
        scores = torch.randint(0, 16, (n,), generator=G).float() / 16 if tied else rand(n)
        out[f"nms_{name}.boxes"] = boxes
        out[f"nms_{name}.scores"] = scores
        out[f"nms_{name}.iou"] = torch.tensor([thr])
        out[f"nms_{name}.keep"] = torchvision.ops.nms(boxes, scores, thr).float()
    # 300 boxes: torchvision's coordinate trick; 1500: its per-category loop.
    for name, n in [("small", 300), ("large", 1500)]:
        boxes = clustered_boxes(n)
        scores = rand(n)
        idxs = torch.randint(0, 5, (n,), generator=G)
        out[f"batched_{name}.boxes"] = boxes
        out[f"batched_{name}.scores"] = scores
        out[f"batched_{name}.idxs"] = idxs.float()
        out[f"batched_{name}.keep"] = torchvision.ops.batched_nms(boxes, scores, idxs, 0.5).float()
    return out


def roi_boxes(k, ih, iw, scale):
    rows = []
    for i in range(k):
        side = 0.5 / scale if i % 5 == 0 else float(rand(1, lo=1, hi=iw))
        x = float(rand(1, lo=-0.3 * iw, hi=1.1 * iw))
        y = float(rand(1, lo=-0.3 * ih, hi=1.1 * ih))
        rows.append([x, y, x + side, y + side * float(rand(1, lo=0.3, hi=2.0))])
    return torch.tensor(rows)


def roi_align_case():
    c, h, w, scale = 5, 23, 29, 0.25
    feature = rand(1, c, h, w, lo=-1, hi=1)
    boxes = roi_boxes(37, h / scale, w / scale, scale)
    a = torchvision.ops.roi_align(feature, [boxes], 7, scale, 2, False)
    b = torchvision.ops.roi_align(feature, [boxes], 5, scale, 0, True)
    return {"feature": feature[0], "boxes": boxes, "out_7_2": a, "out_5_0_aligned": b}


def multiscale_case():
    c = 3
    sizes = [(32, 40), (16, 20), (8, 10), (4, 5)]
    feats = OrderedDict((str(i), rand(1, c, h, w, lo=-1, hi=1)) for i, (h, w) in enumerate(sizes))
    k = 61
    rows = []
    for i in range(k):
        side = 4.0 * 150 ** (i / (k - 1))
        x, y = float(rand(1, lo=-10, hi=120)), float(rand(1, lo=-10, hi=90))
        rows.append([x, y, x + side, y + side * float(rand(1, lo=0.7, hi=1.4))])
    boxes = torch.tensor(rows)
    pool = torchvision.ops.MultiScaleRoIAlign(["0", "1", "2", "3"], 7, 2)
    out = pool(feats, [boxes], [(100, 130)])
    t = {f"features.{i}": f[0] for i, f in enumerate(feats.values())}
    t.update({"boxes": boxes, "image_hw": torch.tensor([100.0, 130.0]), "out": out})
    return t


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "out", "detection_ops"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.set_num_threads(1)
    for name, case in [
        ("anchors", anchors_case),
        ("decode", decode_case),
        ("remove_small", remove_small_case),
        ("nms", nms_case),
        ("roi_align", roi_align_case),
        ("multiscale", multiscale_case),
    ]:
        tensors = {k: v.contiguous() for k, v in case().items()}
        path = os.path.join(args.out, f"{name}.safetensors")
        save_file(tensors, path)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
