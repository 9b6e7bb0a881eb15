#!/usr/bin/env python3
"""Writes the real-PyTorch fixtures of weights_convert's tests (run by a maintainer, not by CI).

    /work/venv-mm/bin/python weights_convert/tests/make_fixture.py   # torch 2.1.2, numpy 1.26

Outputs, in weights_convert/tests/fixtures/:
- tiny_pointpillars_keys.tsv   the PointPillars contract with reduced channels (64->4, 128->6,
                               256->8, 384->18; same key names as mmdet3d's checkpoint)
- tiny_pointpillars.pth        torch.save (zip format) of an mmdet3d-style checkpoint
                               {"meta", "state_dict", "optimizer"} for that contract, with a
                               non-contiguous tensor, a storage offset, two tensors sharing one
                               storage, and numpy / bytes / set / dtype values in meta
- tiny_pointpillars_legacy.pth the same object, _use_new_zipfile_serialization=False (the legacy
                               format that mmdet's publish_model.py writes)
- tiny_dtypes.pth              a bare state_dict with float16 / bfloat16 / float64 / int32 / bool
                               tensors, a 0-d and an empty tensor
- tiny_expected.json           every tensor's shape, dtype and the sha256 of its row-major values
                               (float32 / int64 little-endian), and the values of a few keys
"""
import collections
import hashlib
import json
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "fixtures")
CONTRACT = os.path.join(HERE, "..", "contracts", "mmdet3d_pointpillars_kitti3class_keys.tsv")
SHRINK = {64: 4, 128: 6, 256: 8, 384: 18}


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(20240611)
    keys = []
    for line in open(CONTRACT):
        k, s = line.rstrip("\n").split("\t")
        shape = [int(d) for d in s.strip("[]").split(",") if d.strip()]
        keys.append((k, [SHRINK.get(d, d) for d in shape]))
    with open(os.path.join(OUT, "tiny_pointpillars_keys.tsv"), "w") as f:
        for k, s in keys:
            f.write(f"{k}\t[{', '.join(str(d) for d in s)}]\n")

    sd = collections.OrderedDict()
    shared = torch.randn(60)
    for k, s in keys:
        if k.endswith("num_batches_tracked"):
            sd[k] = torch.tensor(37120 + len(sd), dtype=torch.int64)
        elif k.endswith("running_var"):
            sd[k] = torch.rand(s) + 0.5
        elif k == "voxel_encoder.pfn_layers.0.linear.weight":
            sd[k] = torch.randn(s[1], s[0]).t()  # non-contiguous: stride (1, 4)
        elif k == "bbox_head.conv_cls.bias":
            sd[k] = torch.randn(30)[5 : 5 + s[0]]  # storage offset 5 in a larger storage
        elif k == "bbox_head.conv_reg.bias":
            sd[k] = shared[0 : s[0]]  # these two share one storage
        elif k == "bbox_head.conv_dir_cls.bias":
            sd[k] = shared[42 : 42 + s[0]]
        else:
            sd[k] = torch.randn(s)
    assert not sd["voxel_encoder.pfn_layers.0.linear.weight"].is_contiguous()

    meta = {
        "mmdet3d_version": "1.4.0",
        "CLASSES": ("Pedestrian", "Cyclist", "Car"),
        "epoch": 160,
        "iter": 37120,
        "seed": 0,
        "lr": 0.001,
        "config": "model = dict(type='VoxelNet')\n",
        "hook_msgs": {"last_ckpt": "work_dirs/epoch_160.pth"},
        "dataset_meta": {"classes": ["Pedestrian", "Cyclist", "Car"]},
        "best_score": np.float64(0.5),
        "history": np.arange(4, dtype=np.float32),
        "digest": b"\x00\xffab",
        "tags": {"kitti"},
        "dtype": torch.float32,
    }
    p0 = sd["backbone.blocks.0.0.weight"]
    optimizer = {
        "state": {0: {"step": torch.tensor(10.0), "exp_avg": torch.zeros_like(p0), "exp_avg_sq": torch.ones_like(p0)}},
        "param_groups": [{"lr": 0.001, "betas": (0.95, 0.99), "weight_decay": 0.01, "params": [0]}],
    }
    ckpt = {"meta": meta, "state_dict": sd, "optimizer": optimizer}
    torch.save(ckpt, os.path.join(OUT, "tiny_pointpillars.pth"))
    torch.save(ckpt, os.path.join(OUT, "tiny_pointpillars_legacy.pth"), _use_new_zipfile_serialization=False)

    dt = collections.OrderedDict()
    dt["half"] = torch.randn(2, 3).half()
    dt["bf16"] = torch.randn(5).bfloat16()
    dt["double"] = torch.randn(3, 2).double()
    dt["int32"] = torch.tensor([[1, -2], [3, 2147483647]], dtype=torch.int32)
    dt["bool"] = torch.tensor([True, False, True])
    dt["scalar"] = torch.tensor(3.25)
    dt["empty"] = torch.zeros(0, 4)
    dt["half_t"] = torch.randn(3, 2).half().t()  # non-contiguous half
    torch.save(dt, os.path.join(OUT, "tiny_dtypes.pth"))

    full_values = {
        "voxel_encoder.pfn_layers.0.linear.weight",
        "bbox_head.conv_cls.bias",
        "bbox_head.conv_reg.bias",
        "bbox_head.conv_dir_cls.bias",
        "backbone.blocks.0.1.num_batches_tracked",
        "neck.deblocks.2.0.weight",
    }

    def describe(t, with_values):
        flat = t.contiguous().reshape(-1)
        flat = flat.float() if t.is_floating_point() else flat.long()
        d = {
            "shape": list(t.shape),
            "dtype": str(t.dtype).replace("torch.", ""),
            # sha256 of the row-major values as little-endian float32 (floats) or int64 (ints)
            "sha256": hashlib.sha256(flat.numpy().astype("<f4" if t.is_floating_point() else "<i8").tobytes()).hexdigest(),
        }
        if with_values:
            d["values"] = flat.tolist()
        return d

    expected = {
        "torch_version": torch.__version__,
        "tiny_pointpillars": {k: describe(v, k in full_values) for k, v in sd.items()},
        "tiny_dtypes": {k: describe(v, True) for k, v in dt.items()},
    }
    with open(os.path.join(OUT, "tiny_expected.json"), "w") as f:
        json.dump(expected, f, indent=1)
        f.write("\n")
    for n in sorted(os.listdir(OUT)):
        print(n, os.path.getsize(os.path.join(OUT, n)))


if __name__ == "__main__":
    sys.exit(main())
