#!/usr/bin/env python3
"""Can the frozen RGB encoder's features tell what the instructions name? A linear probe
(softmax regression, numpy) of the room kind from the cached per-view global features of the
teacher-forced rollouts (`cache/<key>/`, built by `stbooster pretrain` / `probe-instruction`),
fitted on one split's houses and scored on another's (val_unseen: houses never seen).

Two targets, both from each house's layout (`data/scenes/<id>/house.json`):
- `view`: the kind of the room a view looks into, at `--reach` metres along its centre ray (views
  whose point lies in no room are left out);
- `here`: the kind of the room the agent stands in, from the mean of its 12 views.

usage: scripts/feature_probe.py --cache cache/<key> [--data data] [--fit train] [--score val_unseen]
       [--reach 1.5] [--max-fit 40000] [--out P.json]
"""

import argparse
import json
import math
import os
import struct
import sys

import numpy as np

KINDS = [
    "living_room",
    "kitchen",
    "bedroom",
    "bathroom",
    "dining_room",
    "office",
    "hallway",
]


def rust_round(x):
    # Rust's f64::round: half away from zero
    return math.floor(abs(x) + 0.5) * (1 if x >= 0 else -1)


def pose_key(pos, heading):
    return f"{rust_round(pos[0] * 1000)}_{rust_round(pos[2] * 1000)}_{rust_round(heading * 1e4)}"


def read_rgb_global(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        head = json.loads(f.read(n))
        meta = head["rgb_global"]
        if meta["dtype"] != "F32":
            sys.exit(f"{path}: rgb_global is {meta['dtype']}, expected F32")
        a, b = meta["data_offsets"]
        f.seek(8 + n + a)
        return np.frombuffer(f.read(b - a), dtype="<f4").reshape(meta["shape"])


def room_at(house, x, z):
    for r in house["rooms"]:
        q = r["rect"]
        if q["x0"] <= x <= q["x1"] and q["z0"] <= z <= q["z1"]:
            return KINDS.index(r["kind"])
    return None


def load(split, cache, data, reach):
    path = os.path.join(cache, "rollouts", f"{split}.jsonl")
    if not os.path.isfile(path):
        sys.exit(
            f"{path}: no cached rollouts of {split} (run `stbooster probe-instruction --split {split}` once)"
        )
    houses, xv, yv, xh, yh, hv, hh = {}, [], [], [], [], [], []
    seen = set()
    with open(path) as f:
        for line in f:
            r = json.loads(line)
            sid = r["scene_id"]
            if sid not in houses:
                with open(os.path.join(data, "scenes", sid, "house.json")) as h:
                    houses[sid] = json.load(h)
            house = houses[sid]
            for s in r["steps"]:
                pos, heading = s["position"], s["heading"]
                key = (sid, pose_key(pos, heading))
                if key in seen:
                    continue
                seen.add(key)
                feat = os.path.join(cache, "features", sid, key[1] + ".safetensors")
                if not os.path.isfile(feat):
                    sys.exit(f"{feat}: a cached step's features are missing")
                g = read_rgb_global(feat)
                here = room_at(house, pos[0], pos[2])
                if here is not None:
                    xh.append(g.mean(axis=0))
                    yh.append(here)
                    hh.append(sid)
                for i in range(12):
                    t = heading + math.radians(30 * i)
                    x, z = pos[0] - reach * math.sin(t), pos[2] - reach * math.cos(t)
                    k = room_at(house, x, z)
                    if k is not None:
                        xv.append(g[i])
                        yv.append(k)
                        hv.append(sid)
    return (np.array(xv), np.array(yv), hv), (np.array(xh), np.array(yh), hh)


def fit(x, y, iters=400, lr=0.05, l2=1e-3, seed=0):
    mu, sd = x.mean(0), x.std(0) + 1e-6
    z = (x - mu) / sd
    k = len(KINDS)
    rng = np.random.default_rng(seed)
    w = rng.normal(0, 0.01, (z.shape[1], k)).astype(np.float32)
    b = np.zeros(k, np.float32)
    onehot = np.eye(k, dtype=np.float32)[y]
    m1w, m2w, m1b, m2b = 0 * w, 0 * w, 0 * b, 0 * b
    for t in range(1, iters + 1):
        logits = z @ w + b
        logits -= logits.max(1, keepdims=True)
        p = np.exp(logits)
        p /= p.sum(1, keepdims=True)
        gl = (p - onehot) / len(y)
        gw, gb = z.T @ gl + l2 * w, gl.sum(0)
        m1w, m2w = 0.9 * m1w + 0.1 * gw, 0.999 * m2w + 0.001 * gw * gw
        m1b, m2b = 0.9 * m1b + 0.1 * gb, 0.999 * m2b + 0.001 * gb * gb
        c1, c2 = 1 - 0.9**t, 1 - 0.999**t
        w -= lr * (m1w / c1) / (np.sqrt(m2w / c2) + 1e-8)
        b -= lr * (m1b / c1) / (np.sqrt(m2b / c2) + 1e-8)
    return lambda q: (((q - mu) / sd) @ w + b).argmax(1)


def wilson(k, n, z=1.96):
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return [c - h, c + h]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--data", default="data")
    ap.add_argument("--fit", default="train")
    ap.add_argument("--score", default="val_unseen")
    ap.add_argument("--reach", type=float, default=1.5)
    ap.add_argument("--max-fit", type=int, default=40000)
    ap.add_argument("--out")
    a = ap.parse_args()
    fv, fh = load(a.fit, a.cache, a.data, a.reach)
    sv, sh = load(a.score, a.cache, a.data, a.reach)
    report = {"fit": a.fit, "score": a.score, "reach_m": a.reach}
    rng = np.random.default_rng(0)
    for name, (xf, yf, _), (xs, ys, _) in [("view", fv, sv), ("here", fh, sh)]:
        idx = rng.permutation(len(yf))[: a.max_fit]
        predict = fit(xf[idx], yf[idx])
        acc_fit = float((predict(xf[idx]) == yf[idx]).mean())
        right = int((predict(xs) == ys).sum())
        majority = int(np.bincount(yf, minlength=len(KINDS)).argmax())
        base = float((ys == majority).mean())
        report[name] = {
            "fitted_on": len(idx),
            "accuracy_fit": acc_fit,
            "scored_on": len(ys),
            "accuracy": right / len(ys),
            "accuracy_ci": wilson(right, len(ys)),
            "majority_class": KINDS[majority],
            "majority_accuracy": base,
        }
        print(
            f"{name}: fitted on {len(idx)} ({a.fit}) {100 * acc_fit:.1f}%; on {len(ys)} of {a.score} "
            f"{100 * right / len(ys):.1f}% [{100 * report[name]['accuracy_ci'][0]:.1f}, "
            f"{100 * report[name]['accuracy_ci'][1]:.1f}] (always {KINDS[majority]}: {100 * base:.1f}%)"
        )
    if a.out:
        tmp = a.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(report, f, indent=1)
        os.replace(tmp, a.out)


if __name__ == "__main__":
    main()
