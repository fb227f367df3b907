"""scripts/failure_modes.py, behind docs/RESULTS.md §10 (session 22): each failed episode is put
in the right class, on a scene set and an evaluation written here."""

from __future__ import annotations

import gzip
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

import failure_modes  # noqa: E402


def _setup(tmp_path):
    data = tmp_path / "data"
    (data / "episodes" / "val_select").mkdir(parents=True)
    (data / "scenes" / "h").mkdir(parents=True)
    house = {
        "rooms": [
            {"kind": "kitchen", "rect": {"x0": 0, "z0": 0, "x1": 4, "z1": 4}},
            {"kind": "bedroom", "rect": {"x0": 4, "z0": 0, "x1": 8, "z1": 4}},
            {"kind": "bathroom", "rect": {"x0": 8, "z0": 0, "x1": 12, "z1": 4}},
        ]
    }
    (data / "scenes" / "h" / "house.json").write_text(json.dumps(house))
    text = "Leave the kitchen, walk through the bedroom and stop in the washroom."
    eps = [
        {
            "episode_id": i,
            "scene_id": "h",
            "goals": [{"position": [10.0, 0.0, 2.0], "radius": 3.0}],
            "instruction": {"instruction_text": text},
        }
        for i in range(1, 7)
    ]
    with gzip.open(data / "episodes" / "val_select" / "val_select.json.gz", "wt") as f:
        json.dump({"episodes": eps}, f)
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"split": "val_select"}))

    def ep(i, success, stopped, osr, end, stop_prob):
        return {
            "episode_id": str(i),
            "scene_id": "h",
            "success": success,
            "stopped": stopped,
            "OSR": osr,
            "trajectory": [[1.0, 0.0, 2.0], end],
            "decisions": [{"stop_prob": 0.01}, {"stop_prob": stop_prob}],
        }

    rows = [
        ep(1, True, True, 1.0, [10.0, 0.0, 2.0], 0.9),  # success
        ep(2, False, True, 0.0, [6.0, 0.0, 2.0], 0.6),  # short, in the bedroom (named)
        ep(3, False, True, 0.0, [1.0, 0.0, 1.0], 0.5),  # short, in the kitchen (named)
        ep(4, False, True, 0.0, [11.9, 0.0, 3.9], 0.4),  # short, in a room of the goal's kind
        ep(5, False, True, 1.0, [6.0, 0.0, 2.0], 0.3),  # passed the goal, stopped elsewhere
        ep(6, False, False, 0.0, [6.0, 0.0, 2.0], 0.2),  # never stopped
    ]
    (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return data, run


def test_failures_are_classified(tmp_path):
    data, run = _setup(tmp_path)
    s = failure_modes.summarise(run, data)
    assert s["episodes"] == 6 and s["success"] == 1
    assert (s["short"], s["passed"], s["no_stop"]) == (3, 1, 1)
    assert (s["short_goal_kind"], s["short_other_named"], s["short_other_unnamed"]) == (1, 2, 0)
    assert s["stop_prob_success"] == [0.9]
    assert sorted(s["stop_prob_failed"]) == [0.2, 0.3, 0.4, 0.5, 0.6]
    assert s["decisions"] == [2] * 6


def test_a_room_not_named_is_told_apart(tmp_path):
    data, run = _setup(tmp_path)
    p = data / "episodes" / "val_select" / "val_select.json.gz"
    with gzip.open(p, "rt") as f:
        eps = json.load(f)
    for e in eps["episodes"]:
        e["instruction"]["instruction_text"] = "Go to the washroom and stop."
    with gzip.open(p, "wt") as f:
        json.dump(eps, f)
    s = failure_modes.summarise(run, data)
    assert (s["short_goal_kind"], s["short_other_named"], s["short_other_unnamed"]) == (1, 0, 2)


def test_the_table_names_a_missing_run(tmp_path, capsys):
    data, _ = _setup(tmp_path)
    try:
        failure_modes.main(["--data", str(data), f"x={tmp_path / 'nope'}"])
    except SystemExit as e:
        assert "nope" in str(e)
    else:
        raise AssertionError("a missing run directory must stop the script")
