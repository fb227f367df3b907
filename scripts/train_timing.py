#!/usr/bin/env python3
"""Iterations/s and the time split of a training run, from its train.jsonl (the steady state:
the first 10 iterations are left out).

usage: scripts/train_timing.py RUN_DIR [RUN_DIR ...]
"""

import json
import sys

PARTS = ["sim_s", "encode_s", "forward_s", "backward_s", "optim_s"]


def main(dirs):
    print("| run | iterations | s / iteration | it/s | " + " | ".join(PARTS) + " |")
    print("|---|---:|---:|---:|" + "---:|" * len(PARTS))
    for d in dirs:
        with open(f"{d}/train.jsonl") as f:
            recs = [json.loads(line) for line in f if line.strip()][10:]
        n = max(len(recs), 1)
        per = sum(1 / r["it_s"] for r in recs) / n
        parts = []
        for p in PARTS:
            v = sum(r.get(p, 0.0) for r in recs) / n
            parts.append(f"{v:.3f} ({100 * v / per:.0f}%)")
        print(
            f"| {d} | {len(recs)} | {per:.2f} | {1 / per:.3f} | "
            + " | ".join(parts)
            + " |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
