#!/usr/bin/env python3
"""Two `stbooster` binaries' `bench-model`, interleaved (A B A B ...), side by side.

    scripts/bench_ab.py A_BINARY B_BINARY [--rounds 5] [--iters 3] [bench-model args...]

Each round runs `A bench-model ...` then `B bench-model ...`; the table gives each row's median
over the rounds for A and B and the median of the per-round ratios B / A (a ratio taken within
a round survives the drift of a shared machine better than a ratio of medians). Only the
standard library; the binaries are run as they are (build them first, e.g. copy
`target/debug/stbooster` aside before a change).
"""

import argparse
import statistics
import subprocess
import sys


def run(binary, args):
    out = subprocess.run(
        [binary, "bench-model", *args], capture_output=True, text=True, check=True
    ).stdout
    rows = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 2 or cells[0] in ("measurement", "---"):
            continue
        try:
            rows[cells[0]] = float(cells[1].split()[0])
        except ValueError:
            continue
    if not rows:
        sys.exit(f"{binary} bench-model printed no table:\n{out}")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--iters", type=int, default=3)
    o, rest = ap.parse_known_args()
    rest = [x for x in rest if x != "--"]
    args = ["--iters", str(o.iters), *rest]
    ra, rb = [], []
    for k in range(o.rounds):
        ra.append(run(o.a, args))
        rb.append(run(o.b, args))
        print(f"round {k + 1}/{o.rounds} done", file=sys.stderr)
    print(
        f"A = {o.a}, B = {o.b}; `bench-model {' '.join(args)}`, {o.rounds} interleaved rounds\n"
    )
    print("| measurement (ms) | A (median) | B (median) | B ÷ A (median of rounds) |")
    print("| --- | ---: | ---: | ---: |")
    for name in ra[0]:
        if not all(name in r for r in ra + rb):
            continue
        a = [r[name] for r in ra]
        b = [r[name] for r in rb]
        ratios = [y / x for x, y in zip(a, b) if x > 0]
        ratio = f"{statistics.median(ratios):.2f}" if ratios else "—"
        print(
            f"| {name} | {statistics.median(a):.1f} | {statistics.median(b):.1f} | {ratio} |"
        )


if __name__ == "__main__":
    main()
