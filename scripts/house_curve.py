#!/usr/bin/env python3
"""Issue 16's curve: SR against the number of train houses, one line per optimiser-step count,
with each point's 95% Wilson interval over episodes, as a picture for docs/RESULTS.md.

    scripts/house_curve.py --out docs/img/house-curve.png [--title T] \\
        HOUSES:STEPS:SPLIT[:SERIES]=RUN_DIR [HOUSES:STEPS:SPLIT[:SERIES]=K/N ...]

Each RUN_DIR is an `stbooster eval` output (its `episodes.jsonl`, read as
scripts/results_table.py reads it); `K/N` instead gives a point by its counts (K successes of N
episodes), for a run whose output is gone but whose numbers were recorded. SERIES, when given,
draws its points as a line of their own (e.g. another number of paths per house). One panel per SPLIT (e.g. val_select, val_unseen), in the
order first named; every point prints as a table row too, so the picture's numbers can be
checked. Needs matplotlib (the setup's dev extras install it).
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from results_table import load, wilson


def parse_point(text):
    """`HOUSES:STEPS:SPLIT[:SERIES]=DIR` → (houses, steps, split, dir, series), with a message
    naming the bad part."""
    key, sep, d = text.partition("=")
    parts = key.split(":")
    if not sep or not d or len(parts) not in (3, 4):
        raise ValueError(
            f"{text!r}: expected HOUSES:STEPS:SPLIT[:SERIES]=RUN_DIR or =K/N"
        )
    try:
        houses, steps = int(parts[0]), int(parts[1])
    except ValueError:
        raise ValueError(f"{text!r}: HOUSES and STEPS must be integers") from None
    if houses <= 0 or steps < 0:
        raise ValueError(f"{text!r}: HOUSES must be > 0 and STEPS >= 0")
    return houses, steps, parts[2], d, parts[3] if len(parts) == 4 else ""


def counts(d):
    """`K/N` → (K, N); None for anything else (a run directory)."""
    k, sep, n = d.partition("/")
    if sep and k.isdigit() and n.isdigit():
        if int(n) == 0 or int(k) > int(n):
            raise ValueError(f"{d!r}: K/N needs 0 <= K <= N and N > 0")
        return int(k), int(n)
    return None


def points(specs):
    """(houses, steps, split, SR, low, high, episodes, series) for each spec, SR in percent."""
    out = []
    for houses, steps, split, d, series in specs:
        kn = counts(d)
        if kn is None:
            recs = load(d)
            kn = (sum(1 for r in recs if r["success"]), len(recs))
        p, lo, hi = wilson(*kn)
        out.append((houses, steps, split, 100 * p, 100 * lo, 100 * hi, kn[1], series))
    return out


def draw(pts, out, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    splits = list(dict.fromkeys(p[2] for p in pts))
    # one colour per step count in every panel and series; a series' points sit a little to
    # the right of the main line's, so that points at the same houses do not hide each other
    colours = {
        s: plt.get_cmap("tab10")(i) for i, s in enumerate(sorted({p[1] for p in pts}))
    }
    series_names = [x for x in dict.fromkeys(p[7] for p in pts) if x]
    fig, axes = plt.subplots(
        1, len(splits), figsize=(4.6 * len(splits), 4.4), squeeze=False
    )
    for ax, split in zip(axes[0], splits, strict=True):
        for series, steps in sorted({(p[7], p[1]) for p in pts if p[2] == split}):
            line = sorted(
                p for p in pts if p[2] == split and p[1] == steps and p[7] == series
            )
            shift = 1.0 + 0.07 * (series_names.index(series) + 1) if series else 1.0
            xs = [p[0] * shift for p in line]
            ys = [p[3] for p in line]
            err = [[p[3] - p[4] for p in line], [p[5] - p[3] for p in line]]
            label = f"{steps} steps" + (f", {series}" if series else "")
            ax.errorbar(
                xs,
                ys,
                yerr=err,
                color=colours[steps],
                marker="s" if series else "o",
                linestyle="--" if series else "-",
                capsize=3,
                label=label,
            )
        ax.set_xscale("log")
        houses = sorted({p[0] for p in pts})
        ax.set_xticks(houses, [str(h) for h in houses])
        ax.minorticks_off()
        ax.set_xlabel("train houses")
        ax.set_ylabel("SR % (95% CI)")
        ax.set_title(f"{split} ({line[0][6]} episodes)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(
            loc="upper center",
            bbox_to_anchor=(0.5, -0.16),
            ncol=2,
            fontsize="small",
            frameon=False,
        )
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="the picture (.png or .svg)")
    ap.add_argument("--title", default="")
    ap.add_argument(
        "point", nargs="+", help="HOUSES:STEPS:SPLIT[:SERIES]=RUN_DIR or =K/N"
    )
    a = ap.parse_args(argv)
    try:
        specs = [parse_point(p) for p in a.point]
    except ValueError as e:
        ap.error(str(e))
    try:
        pts = points(specs)
    except ValueError as e:
        ap.error(str(e))
    print("| split | train houses | steps | series | episodes | SR % [95% CI] |")
    print("| --- | ---: | ---: | --- | ---: | ---: |")
    for h, s, split, p, lo, hi, n, series in pts:
        print(
            f"| {split} | {h} | {s} | {series} | {n} | {p:.1f} [{lo:.1f}, {hi:.1f}] |"
        )
    draw(pts, a.out, a.title)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
