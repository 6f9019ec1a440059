#!/usr/bin/env python3
"""Regenerates the PyTorch checkpoint fixtures of crates/fusion-net/tests/ffb6d_pth.rs.

Needs PyTorch (any version >= 1.6, CPU is enough); not needed by the build or the tests.

  cargo run -p fusion-net --example ffb6d_export_formula -- target/micro.safetensors
  python3 scripts/make_pth_fixture.py target/micro.safetensors crates/fusion-net/tests/data

Writes, with torch.save (zip format):
  ffb6d_micro.pth  the micro network's state_dict laid out as FFB6D's train_ycb.py saves
                   it: {'epoch', 'it', 'best_prec', 'model_state', 'optimizer_state'},
                   DataParallel 'module.' prefixes, int64 num_batches_tracked counters.
  evil.pth         a pickle whose loading would run a shell command (touch a marker
                   file) if a loader executed pickle code.
"""
import collections
import json
import os
import struct
import sys

import torch

DTYPES = {"F32": torch.float32, "F64": torch.float64, "I64": torch.int64, "U32": torch.int32}


def read_safetensors(path):
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    out = collections.OrderedDict()
    for name, info in header.items():
        if name == "__metadata__":
            continue
        a, b = info["data_offsets"]
        t = torch.frombuffer(bytearray(data[a:b]), dtype=DTYPES[info["dtype"]])
        out[name] = t.reshape(info["shape"]).clone()
    return out


class Evil:
    def __reduce__(self):
        return (os.system, ("touch /tmp/dkspose_pickle_was_executed",))


def main():
    src, out_dir = sys.argv[1], sys.argv[2]
    tensors = read_safetensors(src)
    sd = collections.OrderedDict()
    for name in sorted(tensors):
        sd["module." + name] = tensors[name]
        if name.endswith(".running_var"):
            sd["module." + name[: -len("running_var")] + "num_batches_tracked"] = torch.tensor(
                1200, dtype=torch.int64
            )
    ckpt = {"epoch": 3, "it": 1200, "best_prec": 0.5, "model_state": sd, "optimizer_state": None}
    torch.save(ckpt, os.path.join(out_dir, "ffb6d_micro.pth"))
    torch.save({"model_state": Evil()}, os.path.join(out_dir, "evil.pth"))
    print(f"{len(sd)} entries written (torch {torch.__version__})")


if __name__ == "__main__":
    main()
