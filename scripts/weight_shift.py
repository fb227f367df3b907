#!/usr/bin/env python3
"""How far a training run moved the weights (docs/TRAINING.md rows 46-47): the mean and the
largest |w_b - w_a| between two checkpoints (`stbooster` safetensors, F32 or F16), over the
tensors both hold outside the frozen text encoder (`text.`), for the one-dimensional ones
(LayerNorm gains, biases) and the rest.

usage: scripts/weight_shift.py A.safetensors B.safetensors
"""

import json
import struct
import sys

import numpy as np

DTYPES = {"F32": "<f4", "F16": "<f2"}


def load(path):
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    head = json.loads(raw[8 : 8 + n])
    out = {}
    for name, meta in head.items():
        if name == "__metadata__":
            continue
        if meta["dtype"] not in DTYPES:
            sys.exit(
                f"{path}: tensor {name} has dtype {meta['dtype']}, expected F32 or F16"
            )
        a, b = meta["data_offsets"]
        t = np.frombuffer(raw[8 + n + a : 8 + n + b], dtype=DTYPES[meta["dtype"]])
        out[name] = t.astype(np.float32).reshape(meta["shape"])
    return out


def shift(a, b):
    groups = {"one-dimensional (LayerNorm, biases)": [], "matrices": [], "all": []}
    for name, x in a.items():
        if name.startswith("text.") or name not in b or b[name].shape != x.shape:
            continue
        d = np.abs(b[name] - x).ravel()
        groups["all"].append(d)
        groups[
            "one-dimensional (LayerNorm, biases)" if x.ndim == 1 else "matrices"
        ].append(d)
    return {
        g: (
            float(np.concatenate(ds).mean()),
            float(np.concatenate(ds).max()),
            int(sum(map(len, ds))),
        )
        for g, ds in groups.items()
        if ds
    }


def main(argv):
    if len(argv) != 2:
        sys.exit(__doc__)
    try:
        a, b = load(argv[0]), load(argv[1])
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"{e}")
    rows = shift(a, b)
    if not rows:
        sys.exit(f"{argv[0]} and {argv[1]} share no tensor of the same shape")
    for g, (mean, mx, n) in rows.items():
        print(f"{g}: mean |dw| {mean:.2e}, max {mx:.2e}, over {n} values")


if __name__ == "__main__":
    main(sys.argv[1:])
