#!/usr/bin/env python3
"""Means of a training log's curves over its first and last N iterations (records), each over
the records of the window that hold the key (a record that lacks it, or holds null, is skipped:
an HSAP curve over a window of mixed tasks is the mean over its HSAP iterations), from
RUN_DIR/train.jsonl.

usage: scripts/train_windows.py RUN_DIR [RUN_DIR ...] --keys K [K ...] [--window N]
"""

import argparse
import json
import math


def windows(path, keys, n):
    """{key: (mean over the first n records, mean over the last n, records holding it)}."""
    with open(path) as f:
        recs = [json.loads(line) for line in f if line.strip()]

    def held(rs, k):
        return [r[k] for r in rs if isinstance(r.get(k), (int, float))]

    def mean(v):
        return sum(v) / len(v) if v else math.nan

    return {
        k: (mean(held(recs[:n], k)), mean(held(recs[-n:], k)), len(held(recs, k)))
        for k in keys
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--keys", nargs="+", required=True)
    ap.add_argument("--window", type=int, default=400)
    a = ap.parse_args()
    if a.window < 1:
        ap.error(f"--window {a.window}: must be ≥ 1")
    print(f"| run | key | records with it | first {a.window} | last {a.window} |")
    print("|---|---|---:|---:|---:|")
    for d in a.runs:
        for k, (f, l, n) in windows(f"{d}/train.jsonl", a.keys, a.window).items():
            print(f"| {d} | {k} | {n} | {f:.3f} | {l:.3f} |")


if __name__ == "__main__":
    main()
