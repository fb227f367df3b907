"""scripts/house_curve.py: its point syntax, its SR and interval per run, and the picture."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

import house_curve  # noqa: E402


def run_dir(tmp_path, name, successes):
    d = tmp_path / name
    d.mkdir()
    with open(d / "episodes.jsonl", "w") as f:
        for i, s in enumerate(successes):
            f.write(json.dumps({"episode_id": str(i), "success": s}) + "\n")
        # an episode that failed to run is left out, as results_table.py does
        f.write(json.dumps({"episode_id": "x", "success": False, "error": "bad"}) + "\n")
    return d


@pytest.mark.parametrize(
    "bad",
    ["48:90=d", "48:90:val", "x:90:val=d", "48:y:val=d", "0:90:val=d", "48:90:val="],
)
def test_a_bad_point_is_named(bad):
    with pytest.raises(ValueError, match="HOUSES"):
        house_curve.parse_point(bad)


def test_points_and_picture(tmp_path, capsys):
    a = run_dir(tmp_path, "a", [True, False, True, True])
    b = run_dir(tmp_path, "b", [False, False, True, False])
    out = tmp_path / "img" / "curve.png"
    house_curve.main(["--out", str(out), f"48:90:val_unseen={a}", f"250:90:val_unseen={b}"])
    text = capsys.readouterr().out
    assert "| val_unseen | 48 | 90 |  | 4 | 75.0 [" in text
    assert "| val_unseen | 250 | 90 |  | 4 | 25.0 [" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_point_by_its_counts_and_a_series_of_its_own(tmp_path, capsys):
    a = run_dir(tmp_path, "a", [True, False, True, True])
    out = tmp_path / "curve.png"
    house_curve.main(
        [
            "--out",
            str(out),
            f"48:90:val_select={a}",
            "250:90:val_select=55/120",
            "1000:90:val_select:2 paths a house=87/120",
        ]
    )
    text = capsys.readouterr().out
    assert "| val_select | 250 | 90 |  | 120 | 45.8 [37.2, 54.7] |" in text
    assert "| val_select | 1000 | 90 | 2 paths a house | 120 | 72.5 [63.9, 79.7] |" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("bad", ["5/0", "6/5"])
def test_impossible_counts_are_named(tmp_path, bad):
    with pytest.raises(SystemExit):
        house_curve.main(["--out", str(tmp_path / "c.png"), f"48:90:val={bad}"])
