#!/usr/bin/env python3
"""How an evaluation's episodes failed (docs/RESULTS.md §10, session 22): for each run directory
written by `stbooster eval --out DIR`, the failures that stopped short of the goal (never within
its radius), that passed it and stopped elsewhere, or never stopped; the decisions an episode;
the stop probability at the last decision of failed and of successful episodes (median); and
where the failures that stopped short stopped: in a room of the goal's kind, or of another kind,
named in the instruction or not (the rooms from each house's `house.json`).

usage: scripts/failure_modes.py [--data DIR] LABEL=RUN_DIR [LABEL=RUN_DIR ...]

--data is the scene set the runs were evaluated on (default data/): its `episodes/<split>/` gives
the goals and instructions, its `scenes/<id>/house.json` the rooms.
"""

import gzip
import json
import re
import statistics
import sys
from pathlib import Path

from feature_probe import KINDS, room_at

# the words instructions use for each room kind (`RoomKind::names`, scenes/src/catalogue.rs)
ROOM_WORDS = {
    "living_room": r"\b(living room|lounge|sitting room)\b",
    "kitchen": r"\bkitchen\b",
    "bedroom": r"\bbedroom\b",
    "bathroom": r"\b(bathroom|washroom)\b",
    "dining_room": r"\bdining room\b",
    "office": r"\b(office|study)\b",
    "hallway": r"\b(hallway|corridor|hall)\b",
}


def load_episodes(data, split):
    p = Path(data) / "episodes" / split / f"{split}.json.gz"
    with gzip.open(p, "rt") as f:
        eps = json.load(f)["episodes"]
    return {str(e["episode_id"]): e for e in eps}


def kind_at(house, pos):
    i = room_at(house, pos[0], pos[2])
    return None if i is None else KINDS[i]


def summarise(run_dir, data):
    run = json.loads((Path(run_dir) / "run.json").read_text())
    split = run["split"]
    eps = load_episodes(data, split)
    houses = {}
    out = {
        "episodes": 0,
        "success": 0,
        "short": 0,
        "passed": 0,
        "no_stop": 0,
        "decisions": [],
        "stop_prob_failed": [],
        "stop_prob_success": [],
        "short_goal_kind": 0,
        "short_other_named": 0,
        "short_other_unnamed": 0,
    }
    with open(Path(run_dir) / "episodes.jsonl") as f:
        for line in f:
            r = json.loads(line)
            e = eps.get(str(r["episode_id"]))
            if e is None or e["scene_id"] != r["scene_id"]:
                sys.exit(
                    f"{run_dir}: episode {r['episode_id']} of {r['scene_id']} is not in {data}'s {split} split: "
                    "pass the --data the run was evaluated on"
                )
            out["episodes"] += 1
            ds = r.get("decisions") or []
            out["decisions"].append(len(ds))
            if ds:
                key = "stop_prob_success" if r["success"] else "stop_prob_failed"
                out[key].append(ds[-1]["stop_prob"])
            if r["success"]:
                out["success"] += 1
                continue
            if not r["stopped"]:
                out["no_stop"] += 1
                continue
            if r["OSR"] >= 1.0:
                out["passed"] += 1
                continue
            out["short"] += 1
            sid = r["scene_id"]
            if sid not in houses:
                houses[sid] = json.loads(
                    (Path(data) / "scenes" / sid / "house.json").read_text()
                )
            h = houses[sid]
            goal = kind_at(h, e["goals"][0]["position"])
            end = kind_at(h, r["trajectory"][-1])
            if end == goal:
                out["short_goal_kind"] += 1
            elif end and re.search(
                ROOM_WORDS[end], e["instruction"]["instruction_text"].lower()
            ):
                out["short_other_named"] += 1
            else:
                out["short_other_unnamed"] += 1
    return out


def median(xs):
    return f"{statistics.median(xs):.2f}" if xs else "—"


def main(argv):
    data = "data"
    if len(argv) >= 2 and argv[0] == "--data":
        data, argv = argv[1], argv[2:]
    if not argv or any("=" not in a for a in argv):
        sys.exit(__doc__)
    print(
        "| run | episodes | SR % | failures: stopped short / passed the goal / no stop "
        "| decisions an episode | stop prob. at the last decision, failed / succeeded (median) "
        "| short stops: goal's room kind / another kind named in the instruction / not named |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for a in argv:
        label, path = a.split("=", 1)
        try:
            s = summarise(path, data)
        except (OSError, KeyError, ValueError) as e:
            sys.exit(f"{path}: {e}")
        n = s["episodes"]
        print(
            f"| {label} | {n} | {100 * s['success'] / max(n, 1):.1f} "
            f"| {s['short']} / {s['passed']} / {s['no_stop']} "
            f"| {sum(s['decisions']) / max(n, 1):.1f} "
            f"| {median(s['stop_prob_failed'])} / {median(s['stop_prob_success'])} "
            f"| {s['short_goal_kind']} / {s['short_other_named']} / {s['short_other_unnamed']} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
