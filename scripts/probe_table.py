#!/usr/bin/env python3
"""Markdown rows for docs/RESULTS.md from grounding-probe reports (`stbooster probe-instruction
--out P.json`): rollouts compared, the mean log-likelihood ratio of the teacher's actions under
the own instruction against the other (nats, 95% interval over rollouts), the fraction told apart
(Wilson), the fused argmax's teacher agreement under each instruction, and its gap.

usage: scripts/probe_table.py [--vs LABEL] LABEL=P.json [LABEL=P.json ...]

--vs LABEL adds each report's per-rollout ratio difference from report LABEL on the same rollouts
(matched by episode id), with a paired 95% interval.
"""

import json
import sys

from results_table import mean_ci, wilson


def main(argv):
    vs = None
    if len(argv) >= 2 and argv[0] == "--vs":
        vs, argv = argv[1], argv[2:]
    if not argv or any("=" not in a for a in argv):
        sys.exit(__doc__)
    reports = {}
    for a in argv:
        label, path = a.split("=", 1)
        try:
            with open(path) as f:
                reports[label] = json.load(f)
        except (OSError, ValueError) as e:
            sys.exit(f"{path}: {e}")
    if vs is not None and vs not in reports:
        sys.exit(f"--vs {vs}: no report has that label")
    head = "| probe | rollouts | ratio, nats [95% CI] | told apart % [95% CI] | agreement own % | other % | gap pp |"
    sep = "|---|---:|---:|---:|---:|---:|---:|"
    if vs is not None:
        head += f" Δratio vs {vs} [95% CI] |"
        sep += "---:|"
    print(head)
    print(sep)
    for label, r in reports.items():
        rows = r["per_episode"]
        m, lo, hi = mean_ci([e["ratio"] for e in rows])
        told = sum(e["ratio"] > 0 for e in rows)
        _, tlo, thi = wilson(told, len(rows))
        own, other = 100 * r["agreement_own"], 100 * r["agreement_other"]
        line = (
            f"| {label} | {len(rows)} | {m:.2f} [{lo:.2f}, {hi:.2f}] "
            f"| {100 * told / len(rows):.1f} [{100 * tlo:.1f}, {100 * thi:.1f}] "
            f"| {own:.1f} | {other:.1f} | {own - other:+.1f} |"
        )
        if vs is not None:
            if label == vs:
                line += " — |"
            else:
                base = {e["episode_id"]: e["ratio"] for e in reports[vs]["per_episode"]}
                d = [
                    e["ratio"] - base[e["episode_id"]]
                    for e in rows
                    if e["episode_id"] in base
                ]
                dm, dlo, dhi = mean_ci(d)
                line += f" {dm:+.2f} [{dlo:+.2f}, {dhi:+.2f}] ({len(d)}) |"
        print(line)


if __name__ == "__main__":
    main(sys.argv[1:])
