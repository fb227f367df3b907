#!/usr/bin/env python3
"""`stbooster bench-model` against its PyTorch eager replica (`scripts/bench_torch.py`), A B A B.

    scripts/bench_vs_torch.py [--bin target/debug/stbooster ...] [--python PYTHON] [--rounds 5]
        [--iters 3] [--threads 2] [--config configs/cpu.toml] [-- bench-model args...]

Each round runs `BIN bench-model --config C --iters N ...` (candle; `RAYON_NUM_THREADS` set to
`--threads`, the thread count candle and gemm read) then `PYTHON scripts/bench_torch.py --config
C --iters N --threads T` (`torch.set_num_threads`; `OMP_NUM_THREADS` too). The table gives, for
each row both print, the median over the rounds of each and the median of the per-round ratios
candle ÷ PyTorch (a ratio within a round survives a shared machine's drift better than a ratio
of medians). `--bin` may be given more than once (say, a build before and after a change): each
round then runs every binary in turn before PyTorch, and the table has a median and a ratio
column per binary, all from the same rounds. The binary defaults to `$STBOOSTER_BIN`, else
target/debug/stbooster; PYTHON to
this interpreter (it needs torch: bench_torch.py says so when it is missing). Only the standard
library. Run from the repository root (bench-model reads configs/, models/ and data/ there).

Read the ratios only from a quiet machine: with both cores taken by another process, PyTorch's
OpenMP threads spin at their barriers and its 2-thread times grow several-fold (2026-12-17, a
training run holding both cores: an 83×384×1536 matmul took 16 ms on 2 threads, 1.8 ms on 1),
far more than candle's rayon pool suffers. `OMP_WAIT_POLICY=PASSIVE` in the environment reaches
the PyTorch child, and `--threads 1` compares one core with one core.
"""

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

TORCH_SCRIPT = Path(__file__).resolve().parent / "bench_torch.py"
MAPS = "of which: maps update (topological + grid, all-pairs paths, cells)"
PARAMS = "trainable parameters"
PRE_PARAMS = "pretraining's trainable parameters"
COUNTS = (PARAMS, PRE_PARAMS)


def parse(out, what):
    """The `| label | value |` rows of a bench-model table (as scripts/bench_ab.py reads them);
    rows without a number (`—`) are left out; the kernel table (4 columns) is not read."""
    rows, units = {}, {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 2 or cells[0] in ("measurement", "---"):
            continue
        parts = cells[1].split()
        try:
            rows[cells[0]] = float(parts[0])
        except (ValueError, IndexError):
            continue
        units[cells[0]] = " ".join(parts[1:])
    if not rows:
        sys.exit(f"{what} printed no table:\n{out}")
    return rows, units


def run(cmd, env, what):
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
    except subprocess.CalledProcessError as e:
        sys.exit(
            f"{what} failed ({e.returncode}): {' '.join(cmd)}\n{e.stdout}\n{e.stderr}"
        )
    except OSError as e:
        sys.exit(f"{what}: cannot run {cmd[0]}: {e}")
    return parse(p.stdout, what)


def machine():
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    usable = (
        len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else os.cpu_count()
    )
    return f"{model}, nproc {usable} (of {os.cpu_count()})"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", action="append", default=None)
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--config", default="configs/cpu.toml")
    o, rest = ap.parse_known_args()
    rest = [x for x in rest if x != "--"]
    bins = o.bin or [os.environ.get("STBOOSTER_BIN", "target/debug/stbooster")]
    t = str(o.threads)
    args = ["bench-model", "--config", o.config, "--iters", str(o.iters), *rest]
    candles = [[b, *args] for b in bins]
    torch = [o.python, str(TORCH_SCRIPT), "--config", o.config, "--iters", str(o.iters)]
    torch += ["--threads", t]
    env_c = {**os.environ, "RAYON_NUM_THREADS": t}
    env_t = {**os.environ, "OMP_NUM_THREADS": t, "MKL_NUM_THREADS": t}
    rcs, rt = [[] for _ in bins], []
    units = {}
    for k in range(o.rounds):
        for cmd, rc in zip(candles, rcs):
            rows, units = run(cmd, env_c, "bench-model")
            rc.append(rows)
        rt.append(run(torch, env_t, "bench_torch.py")[0])
        print(f"round {k + 1}/{o.rounds} done", file=sys.stderr)
    print(f"machine: {machine()}")
    for cmd in candles:
        print(f"candle:  RAYON_NUM_THREADS={t} {' '.join(cmd)}")
    print(f"PyTorch: OMP_NUM_THREADS={t} {' '.join(torch)}")
    order = ", ".join(["candle"] * len(bins) if len(bins) == 1 else bins)
    print(f"{o.rounds} interleaved rounds ({order}, PyTorch, ...)\n")
    if len(bins) == 1:
        heads = [
            "candle (median)",
            "PyTorch (median)",
            "candle ÷ PyTorch (median of rounds)",
        ]
    else:
        heads = [f"{b} (median)" for b in bins] + ["PyTorch (median)"]
        heads += [f"{b} ÷ PyTorch (median of rounds)" for b in bins]
    print(f"| measurement (ms) | {' | '.join(heads)} |")
    print("| --- |" + " ---: |" * len(heads))
    rc = rcs[0]
    for name in rc[0]:
        if name in COUNTS or not all(name in r for rc_ in rcs for r in rc_ + rt):
            continue
        p = [r[name] for r in rt]
        medians, ratios = [], []
        for rc_ in rcs:
            c = [r[name] for r in rc_]
            medians.append(f"{statistics.median(c):.1f}")
            q = [x / y for x, y in zip(c, p) if y > 0]
            ratios.append(f"{statistics.median(q):.2f}" if q else "—")
        cells = medians + [f"{statistics.median(p):.1f}"] + ratios
        print(f"| {name} | {' | '.join(cells)} |")
    for count in COUNTS:
        if all(count in r for r in rc[:1] + rt[:1]):
            print(
                f"\n{count}: candle {rc[0][count]:.1f} {units.get(count, '')}, "
                f"PyTorch replica {rt[0][count]:.1f} {units.get(count, '')} (equal when the "
                "replica's widths are the model's)"
            )
    if all(MAPS in r for r in rc):
        print(
            f"\ncandle's decision rows include its maps update ({statistics.median(r[MAPS] for r in rc):.1f} ms"
            " median, once per stage), which the replica does not time (bench_torch.py's doc)."
        )


if __name__ == "__main__":
    main()
