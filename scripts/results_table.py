#!/usr/bin/env python3
"""Markdown rows for docs/RESULTS.md from eval run directories: SR, SPL, NE, OSR, nDTW with 95%
confidence intervals over episodes (Wilson for the rates SR and OSR, normal for the means).

usage: scripts/results_table.py LABEL=DIR [LABEL=DIR ...]
"""

import json
import math
import sys


def wilson(k, n, z=1.96):
    if n == 0:
        return (float("nan"),) * 3
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return p, c - h, c + h


def mean_ci(xs, z=1.96):
    n = len(xs)
    if n == 0:
        return (float("nan"),) * 3
    m = sum(xs) / n
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / max(n - 1, 1))
    h = z * sd / math.sqrt(n)
    return m, m - h, m + h


def pct(t):
    return f"{100 * t[0]:.1f} [{100 * t[1]:.1f}, {100 * t[2]:.1f}]"


def main(args):
    print("| run | episodes | SR % [95% CI] | SPL % [95% CI] | OSR % | NE m | nDTW % |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for a in args:
        label, d = a.split("=", 1)
        with open(f"{d}/episodes.jsonl") as f:
            recs = [json.loads(line) for line in f if line.strip()]
        recs = [r for r in recs if r.get("error") is None]
        n = len(recs)
        sr = wilson(sum(1 for r in recs if r["success"]), n)
        spl = mean_ci([r["SPL"] for r in recs])
        osr = sum(r["OSR"] for r in recs) / max(n, 1)
        ne = sum(r["NE"] for r in recs) / max(n, 1)
        ndtw = sum(r["nDTW"] for r in recs) / max(n, 1)
        print(
            f"| {label} | {n} | {pct(sr)} | {pct(spl)} | {100 * osr:.1f} | {ne:.2f} | {100 * ndtw:.1f} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
