"""scripts/weight_shift.py, behind docs/TRAINING.md rows 46-47: the shift between two
safetensors files, F32 against F16, the text encoder left out."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

import weight_shift  # noqa: E402


def _write(path, tensors, dtype):
    head, blobs, off = {}, [], 0
    for name, a in tensors.items():
        b = np.asarray(a, dtype={"F32": "<f4", "F16": "<f2"}[dtype]).tobytes()
        head[name] = {
            "dtype": dtype,
            "shape": list(np.shape(a)),
            "data_offsets": [off, off + len(b)],
        }
        blobs.append(b)
        off += len(b)
    h = json.dumps(head).encode()
    path.write_bytes(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def test_the_shift_is_the_mean_and_max_absolute_change(tmp_path):
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    _write(a, {"w": [[1.0, 2.0], [3.0, 4.0]], "bias": [0.0, 0.0], "text.x": [5.0]}, "F32")
    _write(b, {"w": [[1.5, 2.0], [3.0, 3.0]], "bias": [0.25, 0.0], "text.x": [9.0]}, "F16")
    rows = weight_shift.shift(weight_shift.load(a), weight_shift.load(b))
    assert rows["matrices"] == (pytest.approx(0.375), pytest.approx(1.0), 4)
    assert rows["one-dimensional (LayerNorm, biases)"] == (pytest.approx(0.125), 0.25, 2)
    assert rows["all"][2] == 6, "the text encoder is left out"


def test_a_bad_dtype_is_named(tmp_path):
    p = tmp_path / "i.safetensors"
    h = json.dumps({"n": {"dtype": "I64", "shape": [1], "data_offsets": [0, 8]}}).encode()
    p.write_bytes(struct.pack("<Q", len(h)) + h + bytes(8))
    with pytest.raises(SystemExit) as e:
        weight_shift.load(p)
    assert "I64" in str(e.value) and "i.safetensors" in str(e.value)
