"""scripts/train_windows.py: the first/last-window means behind docs/RESULTS.md §8 and
docs/TRAINING.md rows 20–23."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

import train_windows  # noqa: E402


def test_windows_average_the_records_of_each_window_that_hold_the_key(tmp_path):
    recs = [
        {"task": "hsap", "hsap_acc": 0.5, "goal_room_bce": 0.8},
        {"task": "gahp", "hsap_acc": None, "loss_gahp": 0.4},
        {"task": "hsap", "hsap_acc": 1.0, "goal_room_bce": 0.6},
        {"task": "hsap", "hsap_acc": 0.0, "goal_room_bce": 0.2},
        {"task": "gahp", "loss_gahp": 0.3},
    ]
    p = tmp_path / "train.jsonl"
    p.write_text("".join(json.dumps(r) + "\n" for r in recs))
    w = train_windows.windows(p, ["hsap_acc", "goal_room_bce", "landmark_bce"], 2)
    # first 2 records: one HSAP; last 2: one HSAP
    assert w["hsap_acc"] == (0.5, 0.0, 3)
    assert w["goal_room_bce"] == (0.8, 0.2, 3)
    first, last, n = w["landmark_bce"]
    assert math.isnan(first) and math.isnan(last) and n == 0
