"""The analysis scripts behind docs/RESULTS.md §7: the feature probe's cache reading, room
lookup and linear probe, and the probe table's numbers."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

import feature_probe  # noqa: E402
import probe_table  # noqa: E402


def test_pose_keys_round_as_rust_does():
    # Rust's f64::round rounds half away from zero; Python's round() would give 2 and -2
    assert feature_probe.rust_round(2.5) == 3
    assert feature_probe.rust_round(-2.5) == -3
    assert feature_probe.rust_round(1.49) == 1
    assert feature_probe.pose_key([1.5, 0.0, -2.25], -0.5) == "1500_-2250_-5000"


def test_rgb_global_is_read_from_a_safetensors_file(tmp_path):
    g = np.arange(12 * 4, dtype="<f4").reshape(12, 4)
    other = np.zeros((2, 3), dtype="<f4")
    head = {
        "other": {"dtype": "F32", "shape": [2, 3], "data_offsets": [0, other.nbytes]},
        "rgb_global": {
            "dtype": "F32",
            "shape": [12, 4],
            "data_offsets": [other.nbytes, other.nbytes + g.nbytes],
        },
    }
    h = json.dumps(head).encode()
    p = tmp_path / "f.safetensors"
    p.write_bytes(struct.pack("<Q", len(h)) + h + other.tobytes() + g.tobytes())
    assert np.array_equal(feature_probe.read_rgb_global(str(p)), g)


def test_rooms_are_looked_up_by_rectangle():
    house = {
        "rooms": [
            {"kind": "kitchen", "rect": {"x0": 0, "z0": 0, "x1": 4, "z1": 4}},
            {"kind": "bedroom", "rect": {"x0": 4, "z0": 0, "x1": 8, "z1": 4}},
        ]
    }
    assert feature_probe.room_at(house, 1.0, 2.0) == feature_probe.KINDS.index("kitchen")
    assert feature_probe.room_at(house, 6.0, 2.0) == feature_probe.KINDS.index("bedroom")
    assert feature_probe.room_at(house, 9.0, 2.0) is None


def test_the_linear_probe_separates_separable_classes():
    rng = np.random.default_rng(1)
    y = rng.integers(0, len(feature_probe.KINDS), 700)
    x = rng.normal(0, 1, (700, 16)).astype(np.float32)
    x[np.arange(700), y] += 4.0  # class k lights up feature k
    predict = feature_probe.fit(x[:500], y[:500])
    assert (predict(x[500:]) == y[500:]).mean() > 0.95
    # labels unrelated to the features: the held-out accuracy stays near chance
    shuffled = rng.permutation(y)
    predict = feature_probe.fit(x[:500], shuffled[:500])
    assert (predict(x[500:]) == shuffled[500:]).mean() < 0.4


def test_the_probe_table_reports_ratios_and_paired_differences(tmp_path, capsys):
    def report(name, ratios, own, other):
        rows = [
            {"episode_id": str(i), "ratio": r, "decisions": 5, "agree_own": 3, "agree_other": 2}
            for i, r in enumerate(ratios)
        ]
        p = tmp_path / f"{name}.json"
        p.write_text(
            json.dumps({"per_episode": rows, "agreement_own": own, "agreement_other": other})
        )
        return f"{name}={p}"

    probe_table.main(
        [
            "--vs",
            "a",
            report("a", [1.0, -1.0, 0.5, 0.5], 0.6, 0.5),
            report("b", [2.0, 0.0, 1.5, 1.5], 0.7, 0.4),
        ]
    )
    out = capsys.readouterr().out.splitlines()
    a, b = out[2], out[3]
    assert (
        a.startswith("| a | 4 | 0.25 ")
        and "| 75.0 [" in a
        and "| +10.0 |" in a
        and a.endswith("— |")
    )
    # b − a = +1 on every rollout: zero spread
    assert b.startswith("| b | 4 | 1.25 ") and b.endswith("+1.00 [+1.00, +1.00] (4) |")
