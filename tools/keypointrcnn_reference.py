#!/usr/bin/env python3
"""Reference tensors for `dtp infer keypointrcnn` (and so `dtp pose`), from
torchvision's keypointrcnn_resnet50_fpn with random, seeded weights.

Writes into tools/out/keypointrcnn/ (or --out):
  weights.safetensors               the state dict, torchvision names, F32
  <case>/input.safetensors          `image` [3, H, W] in 0..1
  <case>/input_boxes.safetensors    `image` and `boxes` [K, 4] (input pixels):
                                    the keypoint head on given boxes
  <case>/expected.safetensors       the whole model: boxes [D, 4], scores [D],
                                    labels [D] (int64), keypoints [D, 17, 3]
                                    (x, y, 1) and keypoints_scores [D, 17] in
                                    the input image's pixels, heatmaps
                                    [D, 17, 56, 56] (the head's output on the
                                    detections, as roi_heads computes it);
                                    given.heatmaps, given.keypoints,
                                    given.keypoints_scores for `boxes`
  <case>/meta.json                  min_size, max_size and the sizes on the way
for the cases 240x320 and 237x311 (min_size 240, max_size 400).

Making random weights meaningful: as tools/fasterrcnn_reference.py, the
batch-norm statistics are random, the RPN head is widened and the class
logits spread, with the person logit (class 1) set so that about 20 detections pass
the score threshold. The keypoint head keeps torchvision's Kaiming init, whose
heatmaps have distinct maxima; the given boxes span every FPN level the
level mapper picks at these sizes, fractional corners, and boxes smaller
than a heatmap pixel per image pixel and larger.

    python3 tools/keypointrcnn_reference.py [--bench]
"""
import argparse
import json
import os
import time

import torch
import torchvision
from safetensors.torch import save_file
from torchvision.models.detection.roi_heads import keypointrcnn_inference
from torchvision.models.detection.transform import resize_boxes, resize_keypoints

MIN_SIZE, MAX_SIZE = 240, 400
CASES = {"240x320": (240, 320), "237x311": (237, 311)}
# Given boxes as fractions of the image (x1, y1, x2, y2).
GIVEN = [
    (0.031, 0.086, 0.188, 0.629),
    (0.314, 0.126, 0.938, 0.962),
    (0.016, 0.021, 0.078, 0.167),
    (0.469, 0.336, 0.720, 0.979),
    (0.0, 0.0, 1.0, 1.0),
    (0.52, 0.05, 0.61, 0.31),
]


def build(min_size: int, max_size: int, seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    net = torchvision.models.detection.keypointrcnn_resnet50_fpn(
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
        head.bbox_pred.weight.mul_(0.2)
        net.roi_heads.box_predictor.cls_score.weight.mul_(4.0)
        # With two classes the person scores of random weights lie close
        # together: lowered so that about 20 boxes pass the 0.05 threshold, a
        # cut far from any score, rather than 100 near ties at the top-100 cut.
        net.roi_heads.box_predictor.cls_score.bias[1] -= 2.3
        # Random biases in the keypoint head (torchvision's init zeroes them),
        # so that they are exercised too.
        for m in list(net.roi_heads.keypoint_head) + [net.roi_heads.keypoint_predictor.kps_score_lowres]:
            if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                m.bias.uniform_(-0.1, 0.1, generator=g)
    return net.eval()


def state(net):
    return {k: v.detach().to(torch.float32).contiguous()
            for k, v in net.state_dict().items() if not k.endswith("num_batches_tracked")}


@torch.no_grad()
def heatmaps(net, features, boxes, image_sizes):
    rh = net.roi_heads
    x = rh.keypoint_roi_pool(features, [boxes], image_sizes)
    return rh.keypoint_predictor(rh.keypoint_head(x))


@torch.no_grad()
def run(net, image, given):
    original = [tuple(image.shape[-2:])]
    images, _ = net.transform([image])
    sizes = images.image_sizes
    features = net.backbone(images.tensors)
    proposals, _ = net.rpn(images, features)
    detections, _ = net.roi_heads(features, proposals, sizes)
    # The detections in the resized image, for the heatmaps the head made.
    det_boxes = detections[0]["boxes"]
    final = net.transform.postprocess(detections, sizes, original)[0]
    out = {
        "boxes": final["boxes"],
        "scores": final["scores"],
        "labels": final["labels"].to(torch.int64),
        "keypoints": final["keypoints"],
        "keypoints_scores": final["keypoints_scores"],
        "heatmaps": heatmaps(net, features, det_boxes, sizes),
    }
    # The head on given boxes, as `dtp pose` runs it: boxes scaled to the
    # resized image, keypoints scaled back.
    resized = resize_boxes(given, original[0], sizes[0])
    maps = heatmaps(net, features, resized, sizes)
    kps, kp_scores = keypointrcnn_inference(maps, [resized])
    out["given.heatmaps"] = maps
    out["given.keypoints"] = resize_keypoints(kps[0], sizes[0], original[0])
    out["given.keypoints_scores"] = kp_scores[0]
    meta = {
        "input": list(image.shape[-2:]),
        "resized": list(sizes[0]),
        "padded": list(images.tensors.shape[-2:]),
    }
    return {k: v.contiguous() for k, v in out.items()}, meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "keypointrcnn"))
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
        given = torch.tensor([[x1 * w, y1 * h, x2 * w, y2 * h] for x1, y1, x2, y2 in GIVEN],
                             dtype=torch.float32)
        expected, meta = run(net, image, given)
        meta.update(min_size=MIN_SIZE, max_size=MAX_SIZE)
        save_file({"image": image.contiguous()}, os.path.join(d, "input.safetensors"))
        save_file({"image": image.contiguous(), "boxes": given},
                  os.path.join(d, "input_boxes.safetensors"))
        save_file(expected, os.path.join(d, "expected.safetensors"))
        with open(os.path.join(d, "meta.json"), "w") as f:
            json.dump(meta, f)
        print(f"wrote {d}: {meta}, {len(expected['boxes'])} detections, "
              f"scores {expected['scores'][:5].tolist()}")

    if args.bench:
        # The whole model, and backbone + FPN + keypoint branch on the four
        # boxes of tools/bench_keypointrcnn.sh (what `dtp pose` runs).
        big = build(800, 1333, args.seed)
        g = torch.Generator().manual_seed(7)
        image = torch.rand(3, 720, 1280, generator=g)
        boxes = torch.tensor([[100., 200., 180., 420.], [500., 150., 620., 560.],
                              [900., 300., 960., 450.], [20., 10., 400., 710.]])
        times, head_times, counts = [], [], []
        with torch.no_grad():
            big([image])
            for _ in range(3):
                t0 = time.perf_counter()
                out = big([image])
                t1 = time.perf_counter()
                images, _ = big.transform([image])
                features = big.backbone(images.tensors)
                resized = resize_boxes(boxes, (720, 1280), images.image_sizes[0])
                maps = heatmaps(big, features, resized, images.image_sizes)
                keypointrcnn_inference(maps, [resized])
                t2 = time.perf_counter()
                times.append(t1 - t0)
                head_times.append(t2 - t1)
                counts.append(len(out[0]["boxes"]))
        print(json.dumps({"model": "keypointrcnn_resnet50_fpn", "backend": "pytorch-cpu",
                          "threads": torch.get_num_threads(), "torch": torch.__version__,
                          "size": [720, 1280], "min_size": 800, "detections": counts,
                          "median_s": sorted(times)[1],
                          "given_4_boxes_median_s": sorted(head_times)[1]}))

if __name__ == "__main__":
    main()
