#!/usr/bin/env python3
"""Markdown rows for docs/RESULTS.md from eval run directories: SR, SPL, NE, OSR, nDTW with 95%
confidence intervals over episodes (Wilson for the rates SR and OSR, normal for the means).

usage: scripts/results_table.py [--vs LABEL] LABEL=DIR [LABEL=DIR ...]

--vs LABEL adds each run's SR difference from run LABEL on the same episodes (matched by id), in
percentage points with a paired 95% interval (normal, over the per-episode differences), and the
discordant pairs (episodes only this run reaches : episodes only LABEL reaches).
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


def load(d):
    path = f"{d}/episodes.jsonl"
    try:
        with open(path) as f:
            recs = [json.loads(line) for line in f if line.strip()]
    except (OSError, json.JSONDecodeError) as e:
        sys.exit(f"{path}: {e}")
    return [r for r in recs if r.get("error") is None]


def paired(recs, base):
    """SR difference from `base` over the episodes both ran: mean, interval, discordant pairs."""
    b = {r["episode_id"]: r["success"] for r in base}
    d = [
        int(r["success"]) - int(b[r["episode_id"]])
        for r in recs
        if r["episode_id"] in b
    ]
    m, lo, hi = mean_ci(d)
    return f"{100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] ({d.count(1)}:{d.count(-1)})"


def main(args):
    usage = __doc__.split("usage: ")[1].split("\n")[0]
    if not args or args[0] in ("-h", "--help"):
        sys.exit(f"usage: {usage}\n\n{__doc__.split(chr(10) * 2, 1)[0]}")
    vs = None
    if args[:1] == ["--vs"]:
        if len(args) < 2:
            sys.exit(f"--vs needs a LABEL\nusage: {usage}")
        vs, args = args[1], args[2:]
    bad = [a for a in args if "=" not in a]
    if bad or not args:
        sys.exit(
            f"expected LABEL=DIR, got {bad[0] if bad else 'nothing'}\nusage: {usage}"
        )
    runs = [(a.split("=", 1)[0], load(a.split("=", 1)[1])) for a in args]
    base = dict(runs).get(vs) if vs else None
    if vs and base is None:
        sys.exit(f"--vs {vs}: no run labelled {vs!r}")
    extra = f" ΔSR pp vs {vs} [95% CI] (+:−) |" if vs else ""
    print(
        f"| run | episodes | SR % [95% CI] | SPL % [95% CI] | OSR % | NE m | nDTW % |{extra}"
    )
    print("|---|---:|---:|---:|---:|---:|---:|" + ("---:|" if vs else ""))
    for label, recs in runs:
        n = len(recs)
        sr = wilson(sum(1 for r in recs if r["success"]), n)
        spl = mean_ci([r["SPL"] for r in recs])
        osr = sum(r["OSR"] for r in recs) / max(n, 1)
        ne = sum(r["NE"] for r in recs) / max(n, 1)
        ndtw = sum(r["nDTW"] for r in recs) / max(n, 1)
        col = (
            ""
            if base is None
            else (" — |" if label == vs else f" {paired(recs, base)} |")
        )
        print(
            f"| {label} | {n} | {pct(sr)} | {pct(spl)} | {100 * osr:.1f} | {ne:.2f} | {100 * ndtw:.1f} |{col}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
