#!/usr/bin/env python3
"""PyTorch checkpoints written by torch.save, for dtp's native .pth reader.

Each model is written three times from one state dict: `NAME_zip.pth`
(torch.save's zip format), `NAME_legacy.pth` (`_use_new_zipfile_serialization
=False`, the format of checkpoints older than PyTorch 1.6) and
`NAME.safetensors` (safetensors.torch, the same tensors under the same keys;
for FlowNet2-CSS and Faster R-CNN, their own fixtures' files).
dtp must read the three bit-identically. Into tools/out/pth/ (or --out):

  resnet18_*       torchvision ResNet-18 (ImageNet shape: 3 inputs, fc 1000)
  dtp_*            the DTP ResNet-18 (18 flow channels, 30 outputs) as the
                   authors' training code saves it: {'state_dict': {'module.' +
                   key: ...}, 'epoch': 12, 'best_loss': 0.5}
  flownet2css_*    FlowNet2-CSS in the public key names, as NVIDIA's
                   checkpoints hold it: {'arch', 'epoch', 'state_dict', 'best_EPE'};
                   the tensors of tools/out/flownet2css/weights.safetensors
  fasterrcnn_*     torchvision fasterrcnn_resnet50_fpn (about 167 MB), the
                   tensors of tools/out/fasterrcnn/weights.safetensors
  dtypes_*         F16, BF16, F64 and I64 tensors, a transposed view, two
                   slices sharing one storage (the .safetensors holds their
                   contiguous copies)
  inputs: resnet18_input, dtp_input, flownet2css_input, fasterrcnn_input
          (.safetensors, tensor `input`)

and the files dtp must refuse, each with a clear error:

  refuse_os_system_{zip,legacy}.pth   a dict whose value reduces to os.system
  refuse_eval.pth                     a zip whose data.pkl names builtins.eval
  refuse_short_storage.pth            a storage entry shorter than its tensor
  refuse_huge_size.pth                a storage claiming 2^62 elements
  refuse_huge_view.pth                a tensor of 2^62 elements in a 4-element storage
  refuse_zip_bomb.pth                 data.pkl and a 256 MB storage deflated
  refuse_no_tensors_{zip,legacy}.pth  {'epoch': 3, 'state_dict': {}}

    pip install torch torchvision safetensors
    python3 tools/pth_reference.py
"""
import argparse
import collections
import io
import os
import pickle
import sys
import zipfile

import torch
from safetensors.torch import load_file, save_file

tools = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, tools)
from flownet2css_reference import frames  # noqa: E402
from resnet18_reference import dtp_resnet18  # noqa: E402


def save_two(out, name, obj):
    """obj via torch.save in both formats."""
    torch.save(obj, os.path.join(out, f"{name}_zip.pth"))
    torch.save(obj, os.path.join(out, f"{name}_legacy.pth"), _use_new_zipfile_serialization=False)


def save_three(out, name, obj, flat):
    """obj via torch.save in both formats; flat (the state dict) as safetensors."""
    save_two(out, name, obj)
    save_file({k: v.contiguous().clone() for k, v in flat.items()}, os.path.join(out, f"{name}.safetensors"))
    print(f"{name}: {len(flat)} tensors, {sum(v.numel() * v.element_size() for v in flat.values())} bytes")


def plain(state):
    return collections.OrderedDict((k, v.detach()) for k, v in state.items())


class Evil:
    """Unpickling this runs `touch MARKER` in Python: dtp must refuse it unrun."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class Reduce:
    def __init__(self, func, args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


class FakeStorage:
    """Stands for a storage in a hand-made pickle (persistent_id below)."""

    def __init__(self, key, numel):
        self.key, self.numel = key, numel


def handmade_zip(path, obj, storages, compress=False):
    """A zip laid out as torch.save lays it out, with a pickle of our own."""
    buf = io.BytesIO()

    class P(pickle.Pickler):
        def persistent_id(self, o):
            if isinstance(o, FakeStorage):
                return ("storage", torch.FloatStorage, o.key, "cpu", o.numel)
            return None

    P(buf, protocol=2).dump(obj)
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=method) as z:
        z.writestr("archive/data.pkl", buf.getvalue())
        z.writestr("archive/byteorder", "little")
        for key, data in storages.items():
            z.writestr(f"archive/data/{key}", data)


def rebuild(storage, offset, size, stride):
    return Reduce(torch._utils._rebuild_tensor_v2,
                  (storage, offset, size, stride, False, collections.OrderedDict()))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "pth"))
    args = ap.parse_args()
    out = args.out
    os.makedirs(out, exist_ok=True)

    torch.manual_seed(0)
    import torchvision
    r18 = torchvision.models.resnet18(weights=None).eval()
    sd = plain(r18.state_dict())
    save_three(out, "resnet18", sd, sd)
    save_file({"input": torch.rand(2, 3, 67, 45)}, os.path.join(out, "resnet18_input.safetensors"))

    dtp = dtp_resnet18(9)
    sd = collections.OrderedDict(("module." + k, v) for k, v in plain(dtp.state_dict()).items())
    save_three(out, "dtp", {"state_dict": sd, "epoch": 12, "best_loss": 0.5}, sd)
    save_file({"input": torch.rand(2, 18, 61, 70)}, os.path.join(out, "dtp_input.safetensors"))

    # The two large models come from their own fixtures' safetensors, which
    # are then the files to match (466 and 167 MB not written twice).
    sd = load_file(os.path.join(tools, "out", "flownet2css", "weights.safetensors"))
    sd = collections.OrderedDict(sorted(sd.items()))
    save_two(out, "flownet2css",
             {"arch": "FlowNet2CSS", "epoch": 40, "state_dict": sd, "best_EPE": 1.9})
    save_file({"input": frames(1, 64, 64, 2).contiguous()},
              os.path.join(out, "flownet2css_input.safetensors"))

    sd = load_file(os.path.join(tools, "out", "fasterrcnn", "weights.safetensors"))
    save_two(out, "fasterrcnn", collections.OrderedDict(sorted(sd.items())))
    save_file({"image": torch.rand(3, 64, 80)}, os.path.join(out, "fasterrcnn_input.safetensors"))

    g = torch.Generator().manual_seed(5)
    base = torch.randn(10, generator=g)
    square = torch.randn(5, 7, generator=g, dtype=torch.float64)
    views = collections.OrderedDict([
        ("f16", torch.randn(3, 4, generator=g).half()),
        ("bf16", torch.randn(2, 5, generator=g).bfloat16()),
        ("f64", square),
        ("i64", torch.arange(-3, 9, dtype=torch.int64).reshape(3, 4)),
        ("transposed", square.float().t()),
        ("shared_a", base[1:4]),
        ("shared_b", base[3:9].view(2, 3)),
        ("strided", base[::3]),
        ("scalar", torch.tensor(2.5)),
        ("empty", torch.zeros(0, 3)),
    ])
    assert views["shared_a"].untyped_storage().data_ptr() == views["shared_b"].untyped_storage().data_ptr()
    assert not views["transposed"].is_contiguous()
    save_three(out, "dtypes", views, views)

    marker = os.path.join(out, "pwned")
    evil = {"conv1.weight": torch.zeros(1), "x": Evil(marker)}
    torch.save(evil, os.path.join(out, "refuse_os_system_zip.pth"))
    torch.save(evil, os.path.join(out, "refuse_os_system_legacy.pth"),
               _use_new_zipfile_serialization=False)
    handmade_zip(os.path.join(out, "refuse_eval.pth"),
                 {"w": rebuild(FakeStorage("0", 4), 0, (4,), (1,)),
                  "x": Reduce(eval, ("print('ran')",))},
                 {"0": bytes(16)})
    handmade_zip(os.path.join(out, "refuse_short_storage.pth"),
                 {"w": rebuild(FakeStorage("0", 64), 0, (8, 8), (8, 1))},
                 {"0": bytes(100)})
    handmade_zip(os.path.join(out, "refuse_huge_size.pth"),
                 {"w": rebuild(FakeStorage("0", 1 << 62), 0, (1 << 31, 1 << 31), (1 << 31, 1))},
                 {"0": bytes(16)})
    handmade_zip(os.path.join(out, "refuse_huge_view.pth"),
                 {"w": rebuild(FakeStorage("0", 4), 0, (1 << 31, 1 << 31), (1 << 31, 1))},
                 {"0": bytes(16)})
    handmade_zip(os.path.join(out, "refuse_zip_bomb.pth"),
                 {"w": rebuild(FakeStorage("0", 1 << 26), 0, (1 << 26,), (1,))},
                 {"0": bytes(1 << 28)}, compress=True)
    empty = {"epoch": 3, "state_dict": {}}
    torch.save(empty, os.path.join(out, "refuse_no_tensors_zip.pth"))
    torch.save(empty, os.path.join(out, "refuse_no_tensors_legacy.pth"),
               _use_new_zipfile_serialization=False)
    assert not os.path.exists(marker)
    print(f"refusals written; {sorted(os.listdir(out))}")


if __name__ == "__main__":
    main()
