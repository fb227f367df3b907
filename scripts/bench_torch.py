#!/usr/bin/env python3
"""PyTorch eager replica of `stbooster bench-model`'s model rows, to read candle ÷ PyTorch.

    python scripts/bench_torch.py [--config configs/cpu.toml] [--iters 3] [--threads 2]

Optional: it runs only where `torch` is installed (not a dependency of the repository, never
run in CI); `scripts/bench_vs_torch.py` runs it and `bench-model` interleaved and prints the
ratios. It is an independent replica written from the Rust sources (each shape below names the
file it comes from), with random weights: no checkpoint or pretrained file is read, so only the
timings mean anything. It measures what `bench_model` in `agent/src/cli/bench.rs` measures, on
the same shapes, and prints its table with the same row labels (`| label | ms |`), so the two
tables pair by label; the rows PyTorch cannot have (the bridge's render and controller step,
the maps' update) are printed as absent (`—`). Timing is bench-model's `time()`: one warm-up
run, then the mean of `--iters` runs, in milliseconds.

Where the replica approximates (each also says so where it is done):
- the map building of a decision (`StBooster::update`, `pass_inputs`' bookkeeping, NMS, the
  GAH's polar resampling and fusion: Rust loops with no tensor FLOPs worth timing) is not
  replicated; its outputs (node features, distances, Node2Cell weights, cells) are random
  tensors of the shapes it gives, made once. candle's decision rows include that work: it is
  bench-model's own row "of which: maps update ..." (once per stage);
- the graph's size: a decision "after three earlier ones" at the same pose (bench.rs) has the
  stop node, one visited node (the agent re-localises on it) and the ghosts of one panorama's
  candidates (at most `model.waypoint.max_candidates`, 5; fewer when NMS finds fewer peaks or
  candidates merge or land on the visited node): `--ghosts` (default: the maximum);
- the instruction: bench-model encodes the first val_unseen episode's instruction; its length
  in WordPiece tokens is counted here from the data and the tokenizer when they are present
  (a plain BERT WordPiece, no `tokenizers` package), else 83 (that count on 2026-12-17's data);
  `--text-tokens` overrides it. Tokenising itself (in candle's text row) is not timed here;
- the GAH stage's second pass runs on the same graph as the first (δ = 1e-5, so the fused
  candidates are the predictor's: bench.rs's state gives the same ghosts).

What is trained in the training step is what candle's autograd reaches: every variable of the
agent's VarMap (text encoder, depth encoder, ST-Booster; the RGB encoder is frozen, outside it).
The depth features come from the observation, made once before the step with their graph kept,
so the step runs the depth encoder's backward but not its forward (`retain_graph=True`), as
candle does. No dropout (bench-model's passes hold no training guard). Attention is the same
explicit ops as candle's (`--sdpa`: PyTorch's fused kernel instead); LayerNorm and GELU are
PyTorch's own. The pretraining iteration's rows (`pretrain_iteration`) are the issue's "one cached
rollout": 7 teacher-forced decisions on cached features (no depth encoder, the text encoder
frozen), their views and passes as one batch of 7 (every item on `state`'s graph, so no
padding), one backward, `clip_grad_norm_` and `torch.optim.AdamW` with PyTorch's defaults
over pretraining's variables (ST-Booster without its waypoint predictor).
The "trainable parameters" row counts the replica's variables as the VarMap
holds them (plus the MLM and node heads bench-model counts but never runs): equal to
bench-model's when the replica's widths are the model's. On a machine whose cores are busy,
OpenMP's spinning threads make the 2-thread times several times slower (bench_vs_torch.py).
"""

import argparse
import gzip
import itertools
import json
import math
import os
import sys
import time
import tomllib
import unicodedata
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
ABSENT = "—"

# Row labels, exactly as `bench_model` (agent/src/cli/bench.rs) prints them.
TEXT = "text encoder (one instruction)"
RGB = "RGB encoder (12 views)"
DEPTH = "depth encoder (12 views)"
BOTH = "ST-Booster decision, both stages of Algorithm 1 (GAH on)"
ONE = "ST-Booster decision, one stage (GAH off)"
FULL = "full decision: encoders + both stages"
MAPS = "of which: maps update (topological + grid, all-pairs paths, cells)"
RENDER = "render the panorama (bridge, EGL)"
STEP = "one low-level action through the bridge (controller step)"
TRAIN = (
    "training step forward + backward (text encoder, one pass, HSAP + GAHP + waypoint)"
)
PRE = (
    "pretraining iteration: one cached rollout of 7 decisions (views and passes batched,"
    " HSAP + GAHP), backward, clipping + AdamW"
)
PRE_BACKWARD = "of which: the iteration's backward"
PRE_OPTIM = "of which: the iteration's clipping + AdamW"
PRE_PARAMS = "pretraining's trainable parameters"
PRE_DECISIONS = 7  # bench.rs PRETRAIN_DECISIONS, the number in PRE
PARAMS = "trainable parameters"

VIEWS = 12  # sim/src: stbooster_sim::VIEWS, the panorama's views (30° apart)
ROOM_KINDS = 7  # scenes/src/catalogue.rs RoomKind (7 kinds) = semantic::KINDS
ROOM_FEATURES = 7  # agent/src/model/semantic.rs FEATURES
FALLBACK_TEXT_TOKENS = 83  # the first val_unseen instruction of the 2026-12-17 data


# ---------------------------------------------------------------------------------------------
# Configuration: the TOML file, with the Rust defaults for the keys that have one.


class ConfigError(Exception):
    pass


def need(table, key, where):
    """A key without a serde default in the Rust structs: the file must have it."""
    if key not in table:
        raise ConfigError(
            f"`{where}.{key}` is missing (it has no default in the Rust config)"
        )
    return table[key]


def load_config(path):
    with open(path, "rb") as f:
        c = tomllib.load(f)
    sim, model, enc = (need(c, k, "") for k in ("sim", "model", "encoders"))
    m = {
        k: need(model, k, "model")
        # agent/src/model/mod.rs ModelConfig: required (no serde default)
        for k in (
            "hidden",
            "heads",
            "ffn",
            "layer_norm_eps",
            "pano_layers",
            "tcmt_layers",
            "gcmt_layers",
            "mgaf_passes",
            "max_step_embeddings",
            "rgb_global_dim",
            "rgb_patch_dim",
            "depth_dim",
            "text_dim",
        )
    }
    # agent/src/model/mod.rs: `#[serde(default)]` fields (false / 0 / "text" / the full model)
    m["text_layers"] = model.get("text_layers", 0)
    m["semantic_rooms"] = model.get("semantic_rooms", False)
    m["goal_room"] = model.get("goal_room", False)
    m["landmark"] = model.get("landmark", False)
    m["mlm_context"] = model.get("mlm_context", "text")
    abl = model.get("ablation", {})
    m["mgaf_fuse"] = abl.get("mgaf", True)  # Ablation::default(): mgaf = true
    m["expert"] = abl.get("expert", "hybrid")  # Ablation::default(): expert = hybrid
    # agent/src/model/waypoint.rs WaypointConfig::default() (`#[serde(default)]` per field)
    wp_default = {
        "input_dim": 128,
        "hidden": 768,
        "heads": 12,
        "ffn": 3072,
        "layers": 2,
        "angle_bins": 120,
        "distance_bins": 12,
        "max_candidates": 5,
    }
    wp = {k: model.get("waypoint", {}).get(k, v) for k, v in wp_default.items()}
    # agent/src/model/grid_map.rs GridConfig::default(): 11 × 11 cells of 1 m
    grid = {
        k: model.get("grid", {}).get(k, v) for k, v in {"rows": 11, "cols": 11}.items()
    }
    # agent/src/model/gah.rs GahConfig::default(): sub_cells = 5 (55 × 55 GAH)
    gah_sub = model.get("gah", {}).get("sub_cells", 5)
    # sim/src/sim.rs SimConfig: image sizes required
    s = {
        k: need(sim, k, "sim")
        for k in ("rgb_height", "rgb_width", "depth_height", "depth_width")
    }
    # agent/src/model/encoders/mod.rs RgbEncoderConfig (tag `kind`), efficientnet.rs PatchStage
    # (default `head`); encoders/depth.rs DepthEncoderConfig (all three fields required)
    rgb = need(enc, "rgb", "encoders")
    depth = need(enc, "depth", "encoders")
    text = need(enc, "text", "encoders")
    e = {
        "rgb_kind": need(rgb, "kind", "encoders.rgb"),
        "patch_stage": rgb.get("patch_stage", "head"),
        "depth_stem": need(depth, "stem_patch", "encoders.depth"),
        "depth_channels": need(depth, "channels", "encoders.depth"),
        "depth_out": need(depth, "out_dim", "encoders.depth"),
        "text_config": need(text, "config", "encoders.text"),
        "text_tokenizer": need(text, "tokenizer", "encoders.text"),
        "text_layers_limit": text.get(
            "layers"
        ),  # agent.rs TextEncoderConfig: all when absent
        "max_tokens": need(text, "max_tokens", "encoders.text"),
    }
    # agent/src/train/config.rs TrainConfig / PretrainConfig defaults (`#[serde(default)]`)
    tr = c.get("train", {})
    pre = tr.get("pretrain", {})
    t = {
        "clip_norm": tr.get("clip_norm", 5.0),
        "weight_decay": tr.get("weight_decay", 0.01),
        "lr": pre.get("lr", 1e-4),
        "gahp_with_hsap": pre.get("gahp_with_hsap", 0.0),
    }
    return {
        "model": m,
        "train": t,
        "waypoint": wp,
        "grid": grid,
        "gah_sub": gah_sub,
        "sim": s,
        "enc": e,
    }


def bert_config(cfg):
    """The text encoder's sizes: its config.json (Agent::new), else (bench-model --untrained,
    bench.rs) bert-base's for text_dim 768 (LXMERT's 9 language layers), else MiniLM-L6's
    (agent/src/model/encoders/text.rs minilm_l6 / lxmert_language)."""
    path = REPO / cfg["enc"]["text_config"]
    if path.is_file():
        hf = json.loads(path.read_text())
        layers = hf.get("l_layers") or hf["num_hidden_layers"]
        if isinstance(layers, dict):
            layers = layers["language"]
        b = {
            "vocab": hf["vocab_size"],
            "hidden": hf["hidden_size"],
            "layers": layers,
            "heads": hf["num_attention_heads"],
            "ffn": hf["intermediate_size"],
            "positions": hf.get("max_position_embeddings", 512),
            "types": hf.get("type_vocab_size", 2),
            "eps": hf.get("layer_norm_eps", 1e-12),
        }
    elif cfg["model"]["text_dim"] == 768:
        b = {"vocab": 30522, "hidden": 768, "layers": 9, "heads": 12, "ffn": 3072}
        b |= {"positions": 512, "types": 2, "eps": 1e-12}
    else:
        b = {"vocab": 30522, "hidden": 384, "layers": 6, "heads": 12, "ffn": 1536}
        b |= {"positions": 512, "types": 2, "eps": 1e-12}
    limit = cfg["enc"]["text_layers_limit"]
    if limit is not None:
        b["layers"] = min(limit, b["layers"])
    return b


def instruction_tokens(cfg):
    """WordPiece tokens (with [CLS] and [SEP], truncated to `encoders.text.max_tokens`) of the
    first val_unseen instruction, the one bench-model encodes; None when the data or the
    tokenizer is not here. A plain BERT basic tokenizer + greedy WordPiece (lower case)."""
    data = Path(os.environ.get("STBOOSTER_DATA", REPO / "data"))
    split = data / "episodes" / "val_unseen" / "val_unseen.json.gz"
    tok = REPO / cfg["enc"]["text_tokenizer"]
    if not (split.is_file() and tok.is_file()):
        return None
    with gzip.open(split, "rt") as f:
        text = json.load(f)["episodes"][0]["instruction"]["instruction_text"]
    vocab = json.loads(tok.read_text())["model"]["vocab"]
    text = "".join(
        ch
        for ch in unicodedata.normalize("NFD", text.lower())
        if unicodedata.category(ch) != "Mn"
    )
    words, cur = [], ""
    for ch in text:
        if (
            ch.isspace()
            or unicodedata.category(ch).startswith("P")
            or ch in "$+<=>^`|~"
        ):
            if cur:
                words.append(cur)
            cur = ""
            if not ch.isspace():
                words.append(ch)
        else:
            cur += ch
    if cur:
        words.append(cur)
    n = 0
    for w in words:
        start = 0
        while start < len(w):
            end = len(w)
            while (
                end > start
                and (w[start:end] if start == 0 else "##" + w[start:end]) not in vocab
            ):
                end -= 1
            n += 1
            if end == start:  # [UNK] for the whole word
                break
            start = end
    return min(n, cfg["enc"]["max_tokens"] - 2) + 2


# ---------------------------------------------------------------------------------------------
# The network (torch imported in main: the module must import without it).


def build(torch, cfg, bert, n_ghosts, sdpa):
    nn, F = torch.nn, torch.nn.functional
    m, wpc, grid = cfg["model"], cfg["waypoint"], cfg["grid"]

    class Attention(nn.Module):
        """agent/src/model/nn.rs Attention: Q/K/V linear, softmax(QKᵀ/√d + bias) V."""

        def __init__(self, h, heads):
            super().__init__()
            self.q, self.k, self.v = nn.Linear(h, h), nn.Linear(h, h), nn.Linear(h, h)
            self.heads, self.d = heads, h // heads

        def split(self, x):
            b, n, _ = x.shape
            return x.view(b, n, self.heads, self.d).transpose(1, 2)

        def forward(self, x, kv, bias=None):
            b, nq, _ = x.shape
            q, k, v = (
                self.split(self.q(x)),
                self.split(self.k(kv)),
                self.split(self.v(kv)),
            )
            if sdpa:
                o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
            else:
                logits = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(self.d))
                if bias is not None:
                    logits = logits + bias
                o = torch.softmax(logits, -1) @ v
            return o.transpose(1, 2).reshape(b, nq, self.heads * self.d)

    class AttentionBlock(nn.Module):
        """nn.rs AttentionBlock: attention, output dense, residual LayerNorm."""

        def __init__(self, h, heads, eps):
            super().__init__()
            self.attn, self.dense, self.ln = (
                Attention(h, heads),
                nn.Linear(h, h),
                nn.LayerNorm(h, eps),
            )

        def forward(self, x, kv, bias=None):
            return self.ln(self.dense(self.attn(x, kv, bias)) + x)

    class FeedForward(nn.Module):
        """nn.rs FeedForward: Linear(h→ffn), GELU (erf), Linear(ffn→h), residual LayerNorm."""

        def __init__(self, h, ffn, eps):
            super().__init__()
            self.up, self.down, self.ln = (
                nn.Linear(h, ffn),
                nn.Linear(ffn, h),
                nn.LayerNorm(h, eps),
            )

        def forward(self, x):
            return self.ln(self.down(F.gelu(self.up(x))) + x)

    class BertLayer(nn.Module):
        """nn.rs BertLayer: self-attention block + FFN."""

        def __init__(self, h, heads, ffn, eps):
            super().__init__()
            self.attn, self.ffn = (
                AttentionBlock(h, heads, eps),
                FeedForward(h, ffn, eps),
            )

        def forward(self, x, bias=None):
            return self.ffn(self.attn(x, x, bias))

    class CrossModalLayer(nn.Module):
        """nn.rs CrossModalLayer: cross-attention to the text, self-attention (+ bias), FFN."""

        def __init__(self, h, heads, ffn, eps):
            super().__init__()
            self.cross = AttentionBlock(h, heads, eps)
            self.self_attn = AttentionBlock(h, heads, eps)
            self.ffn = FeedForward(h, ffn, eps)

        def forward(self, x, text, text_mask, self_bias=None):
            x = self.cross(x, text, text_mask)
            return self.ffn(self.self_attn(x, x, self_bias))

    class LinearLn(nn.Sequential):
        """nn.rs LinearLn: Linear + LayerNorm."""

        def __init__(self, din, dout, eps):
            super().__init__(nn.Linear(din, dout), nn.LayerNorm(dout, eps))

    class Head(nn.Sequential):
        """nn.rs Head: Linear → ReLU → LayerNorm → Linear."""

        def __init__(self, din, dhid, dout, eps):
            super().__init__(
                nn.Linear(din, dhid),
                nn.ReLU(),
                nn.LayerNorm(dhid, eps),
                nn.Linear(dhid, dout),
            )

    class TextEncoder(nn.Module):
        """encoders/text.rs TextEncoder: word + position + type embeddings, LN, BERT layers."""

        def __init__(self, b):
            super().__init__()
            h = b["hidden"]
            self.word = nn.Embedding(b["vocab"], h)
            self.pos = nn.Embedding(b["positions"], h)
            self.typ = nn.Embedding(b["types"], h)
            self.ln = nn.LayerNorm(h, b["eps"])
            self.layers = nn.ModuleList(
                BertLayer(h, b["heads"], b["ffn"], b["eps"]) for _ in range(b["layers"])
            )

        def forward(self, ids, types, mask):
            pos = torch.arange(ids.shape[1]).unsqueeze(0)
            x = self.ln(self.word(ids) + self.pos(pos) + self.typ(types))
            bias = additive_mask(mask)
            for layer in self.layers:
                x = layer(x, bias)
            return x

    def additive_mask(mask):
        """nn.rs additive_mask: 0/1 `[b, n]` → `(mask − 1)·1e4` `[b, 1, 1, n]`."""
        return ((mask - 1.0) * 1e4).view(mask.shape[0], 1, 1, mask.shape[1])

    def relu6(x):
        return x.clamp(0.0, 6.0)

    class SameConv(nn.Conv2d):
        """A convolution with TF-"SAME" padding (asymmetric on stride 2), BatchNorm folded into
        its bias (efficientnet.rs same_padding, batch_norm)."""

        def forward(self, x):
            k, s = self.kernel_size[0], self.stride[0]
            pads = []
            for size in (x.shape[3], x.shape[2]):
                out = -(-size // s)
                total = max((out - 1) * s + k - size, 0)
                pads += [total // 2, total - total // 2]
            if any(pads):
                x = F.pad(x, pads)
            return super().forward(x)

    # encoders/efficientnet.rs BLOCKS: (expand ratio, kernel, stride, in, out); STAGE5_LAST = 10
    lite0 = [
        (1, 3, 1, 32, 16),
        (6, 3, 2, 16, 24),
        (6, 3, 1, 24, 24),
        (6, 5, 2, 24, 40),
        (6, 5, 1, 40, 40),
        (6, 3, 2, 40, 80),
        (6, 3, 1, 80, 80),
        (6, 3, 1, 80, 80),
        (6, 5, 1, 80, 112),
        (6, 5, 1, 112, 112),
        (6, 5, 1, 112, 112),
        (6, 5, 2, 112, 192),
        (6, 5, 1, 192, 192),
        (6, 5, 1, 192, 192),
        (6, 5, 1, 192, 192),
        (6, 3, 1, 192, 320),
    ]

    class MbConv(nn.Module):
        """efficientnet.rs MbConv: 1×1 expand + ReLU6 (not in block 0), depthwise k×k/s + ReLU6,
        1×1 project, residual when stride 1 and in = out; no squeeze-excitation."""

        def __init__(self, e, k, s, cin, cout):
            super().__init__()
            mid = cin * e
            self.expand = nn.Conv2d(cin, mid, 1) if e != 1 else None
            pad = (k - 1) // 2 if s == 1 else 0  # stride 1: SAME is symmetric
            conv = SameConv if s != 1 else nn.Conv2d
            self.dw = conv(mid, mid, k, stride=s, padding=pad, groups=mid)
            self.project = nn.Conv2d(mid, cout, 1)
            self.skip = s == 1 and cin == cout

        def forward(self, x):
            h = relu6(self.expand(x)) if self.expand is not None else x
            h = self.project(relu6(self.dw(h)))
            return h + x if self.skip else h

    class EfficientNetLite0(nn.Module):
        """encoders/efficientnet.rs: stem 3×3/2 (32) + ReLU6, 16 MBConv, head 1×1 → 1280 +
        ReLU6; global = mean of the head map, patches = the stage-5 map (stride 16, 112) or the
        head map (`patch_stage`). Frozen. Input: the panorama's u8 `[12, H, W, 3]`."""

        def __init__(self, patch_stage):
            super().__init__()
            self.stem = SameConv(3, 32, 3, stride=2)
            self.blocks = nn.ModuleList(MbConv(*b) for b in lite0)
            self.head = nn.Conv2d(320, 1280, 1)
            self.stage5 = patch_stage == "stride16"

        def forward(self, rgb_u8):
            # encoders/mod.rs Normalisation::INCEPTION_LITE.apply_u8: /255, (x − 127/255)/(128/255)
            x = rgb_u8.to(torch.float32).permute(0, 3, 1, 2) / 255.0
            x = (x - 127.0 / 255.0) / (128.0 / 255.0)
            x = relu6(self.stem(x))
            s5 = None
            for i, b in enumerate(self.blocks):
                x = b(x)
                if i == 10:
                    s5 = x
            head = relu6(self.head(x))
            patches = s5 if self.stage5 else head
            return head.mean((2, 3)), patches.permute(0, 2, 3, 1)

    class ResBlock(nn.Module):
        """encoders/depth.rs ResBlock: 3×3/2 conv → ReLU → 3×3 conv, + 1×1/2 shortcut, ReLU."""

        def __init__(self, cin, cout):
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride=2, padding=1)
            self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
            self.shortcut = nn.Conv2d(cin, cout, 1, stride=2)

        def forward(self, x):
            return F.relu(self.conv2(F.relu(self.conv1(x))) + self.shortcut(x))

    class DepthEncoder(nn.Module):
        """encoders/depth.rs DepthEncoder: p×p/p patchify stem + ReLU, one ResBlock per further
        width, global average pool, Linear → out_dim. Input: metres `[12, H, W]`."""

        def __init__(self, p, channels, out_dim):
            super().__init__()
            self.stem = nn.Conv2d(1, channels[0], p, stride=p)
            self.blocks = nn.ModuleList(
                ResBlock(a, b) for a, b in itertools.pairwise(channels)
            )
            self.proj = nn.Linear(channels[-1], out_dim)

        def forward(self, metres):
            x = F.relu(self.stem((metres.clamp(0.0, 10.0) / 10.0).unsqueeze(1)))
            for b in self.blocks:
                x = b(x)
            return self.proj(x.mean((2, 3)))

    h, eps, heads, ffn = m["hidden"], m["layer_norm_eps"], m["heads"], m["ffn"]
    n_cells = grid["rows"] * grid["cols"]
    sub = cfg["gah_sub"]

    class PanoEncoder(nn.Module):
        """model/pano.rs: LN(Linear(rgb)) + LN(Linear(depth)) + LN(Linear(angle)), then
        `pano_layers` BERT layers across the 12 views."""

        def __init__(self):
            super().__init__()
            self.rgb = LinearLn(m["rgb_global_dim"], h, eps)
            self.depth = LinearLn(m["depth_dim"], h, eps)
            self.angle = LinearLn(4, h, eps)
            self.layers = nn.ModuleList(
                BertLayer(h, heads, ffn, eps) for _ in range(m["pano_layers"])
            )
            t = torch.arange(VIEWS, dtype=torch.float32) * (math.pi / 6)
            ang = torch.stack(
                [t.sin(), t.cos(), torch.zeros(VIEWS), torch.ones(VIEWS)], 1
            )
            self.register_buffer("ang", ang.unsqueeze(0))

        def forward(self, rgb, depth):
            x = (
                self.rgb(rgb)
                + self.depth(depth)
                + self.angle(self.ang.expand(rgb.shape[0], -1, -1))
            )
            for layer in self.layers:
                x = layer(x)
            return x

    class WaypointPredictor(nn.Module):
        """model/waypoint.rs: Linear(input→hidden) + ReLU, BERT layers with the ±1-view circular
        mask, Head(hidden → hidden/2 → 10·12) per view, rolled by 5 angle bins → `[b, 120, 12]`."""

        def __init__(self):
            super().__init__()
            wh = wpc["hidden"]
            self.na, self.nd = wpc["angle_bins"], wpc["distance_bins"]
            self.input = nn.Linear(wpc["input_dim"], wh)
            self.layers = nn.ModuleList(
                BertLayer(wh, wpc["heads"], wpc["ffn"], 1e-12)
                for _ in range(wpc["layers"])
            )
            per_view = self.na // VIEWS
            self.head = Head(wh, max(wh // 2, 1), per_view * self.nd, 1e-12)
            self.off = per_view // 2
            mask = torch.full((VIEWS, VIEWS), -1e4)
            for i in range(VIEWS):
                for j in (i - 1, i, i + 1):
                    mask[i, j % VIEWS] = 0.0
            self.register_buffer("mask", mask.view(1, 1, VIEWS, VIEWS))

        def forward(self, feats):
            x = F.relu(self.input(feats))
            for layer in self.layers:
                x = layer(x, self.mask)
            raw = self.head(x).reshape(feats.shape[0], self.na, self.nd)
            if self.off == 0:
                return raw
            return torch.cat([raw[:, self.off :], raw[:, : self.off]], 1)

    class StBooster(nn.Module):
        """model/booster.rs StBooster with model/mgaf.rs, cell2node.rs, tcmt.rs, gcmt.rs,
        policy.rs, gah.rs (Hffn) and semantic.rs (RoomHead, NE's room term)."""

        def __init__(self):
            super().__init__()
            self.pano = PanoEncoder()
            self.waypoint = WaypointPredictor()
            self.grid_in = LinearLn(m["rgb_patch_dim"], h, eps)
            self.text_proj = nn.Linear(m["text_dim"], h) if m["text_dim"] != h else None
            self.text_layers = nn.ModuleList(
                BertLayer(h, heads, ffn, eps) for _ in range(m["text_layers"])
            )
            self.room = (
                nn.Linear(m["rgb_global_dim"], ROOM_KINDS)
                if m["semantic_rooms"]
                else None
            )
            # mgaf.rs
            self.not_on_grid = nn.Parameter(torch.randn(h) * 0.02)  # cell2node.rs
            self.gf = LinearLn(2 * h, h, eps)
            self.step = nn.Embedding(
                m["max_step_embeddings"], h
            )  # tcmt.rs NodeEmbedding
            self.ne_pos = LinearLn(7, h, eps)
            self.ne_sem = (
                LinearLn(ROOM_FEATURES, h, eps) if m["semantic_rooms"] else None
            )
            self.tcmt = nn.ModuleList(
                CrossModalLayer(h, heads, ffn, eps) for _ in range(m["tcmt_layers"])
            )
            self.dist_w = nn.Parameter(torch.full((1,), -1.0))
            self.dist_b = nn.Parameter(torch.zeros(1))
            self.ce_pos = LinearLn(3, h, eps)  # gcmt.rs CellEmbedding
            self.ce_nav = nn.Embedding(2, h)
            self.gcmt = nn.ModuleList(
                CrossModalLayer(h, heads, ffn, eps) for _ in range(m["gcmt_layers"])
            )
            self.mf = LinearLn(2 * h, h, eps)
            self.hffn = Head(h, h, sub * sub, 1e-12)  # gah.rs Hffn
            self.graph_expert = Head(h, h, 1, eps)  # policy.rs
            self.grid_expert = Head(h, h, 1, eps)
            self.gate = Head(2 * h, h, 1, eps)

        def perceive(self, rgb_global, depth):
            """booster.rs perceive: view embeddings `[12, h]` and P_t (softmax over 1440 bins)."""
            views = self.pano(rgb_global.unsqueeze(0), depth.unsqueeze(0)).squeeze(0)
            logits = self.waypoint(depth.unsqueeze(0))
            return views, torch.softmax(logits.reshape(1, -1), -1)

        def room_probs(self, rgb_global):
            """semantic.rs RoomHead::probs, as `update` calls it (detached)."""
            if self.room is None:
                return None
            return torch.softmax(self.room(rgb_global.detach()), -1)

        def pass_inputs(self, st, views, raw_cells):
            """booster.rs pass_inputs' tensor work: the stored node features with this step's live
            gradients (current node: the views' mean; each current ghost: its view / k), stacked,
            and `grid_in` on the grid's cells. The rest of it (token order, sources, distances,
            Node2Cell weights) is bookkeeping, made once in `state` (see the module doc)."""
            live_mean = views.mean(0)
            rows = []
            for i in range(st["n"]):
                row = st["stored"][i]
                if i == st["cur"]:
                    row = row + (live_mean - live_mean.detach())
                elif i in st["ghost_view"]:
                    lv = views[st["ghost_view"][i]]
                    row = row + (lv - lv.detach()) / st["merged"]
                rows.append(row)
            nodes = torch.stack(rows, 0).unsqueeze(0)
            cells = self.grid_in(raw_cells).unsqueeze(0)
            return nodes, cells

        def pass_inputs_batch(self, st, views, raw_cells):
            """pass_inputs for each of `views` `[B, 12, h]` (a rollout's steps, StBooster::
            step_inputs), stacked: nodes `[B, n, h]`, cells `[B, C, h]`."""
            items = [self.pass_inputs(st, v, raw_cells) for v in views]
            return (
                torch.cat([n for n, _ in items], 0),
                torch.cat([c for _, c in items], 0),
            )

        def cell2node(self, cells, st):
            """cell2node.rs: G' per source (stop zeros, current node the mean of the non-empty
            cells, a ghost its cell or `not_on_grid`)."""
            mean = cells.index_select(0, st["nonempty_idx"]).mean(0)
            rows, current = [], None
            for src in st["sources"]:
                if src == "stop":
                    rows.append(torch.zeros(h))
                elif src == "current":
                    rows.append(mean)
                    current = mean
                elif src is None:
                    rows.append(self.not_on_grid)
                else:
                    rows.append(cells[src])
            return torch.stack(rows, 0), current

        def encode_text(self, text_tokens, text_mask01):
            """booster.rs encode_text: the projection and the trainable text layers, and the
            additive mask (once per episode in a decision, Memory's cache; every pass in the
            training step, which calls StBooster::pass)."""
            t = (
                self.text_proj(text_tokens)
                if self.text_proj is not None
                else text_tokens
            )
            tmask = additive_mask(text_mask01)
            for layer in self.text_layers:
                t = layer(t, tmask)
            return t, tmask

        def forward(self, st, text_tokens, text_mask01, nodes, cells):
            """booster.rs pass: text layers, MGAF (mgaf.rs), the policy's heads and HFFN."""
            return self.forward_encoded(
                st, self.encode_text(text_tokens, text_mask01), nodes, cells
            )

        def forward_encoded(self, st, encoded, nodes, cells):
            """booster.rs pass_encoded (B = 1) and pass_batch (B items on the same graph, so no
            padding): MGAF, the policy's heads and HFFN on encoded text, `nodes` `[B, n, h]`,
            `cells` `[B, C, h]`; the text `[1, L, h]` is every item's (its keys and values once,
            as InstructionEncoding keeps them). Cell2Node runs item by item, as in candle."""
            t, tmask = encoded
            g, mm = nodes, cells
            bias = ((st["distances"] / 30.0) * self.dist_w + self.dist_b).unsqueeze(
                1
            )  # tcmt.rs
            for p in range(max(m["mgaf_passes"], 1)):
                g_prime = torch.stack([self.cell2node(x, st)[0] for x in mm], 0)
                gf = self.gf(torch.cat([g_prime, g], 2)) if m["mgaf_fuse"] else g
                if p == 0:
                    gf = (
                        gf
                        + self.step(st["steps"]).unsqueeze(0)
                        + self.ne_pos(st["positions"])
                    )
                    if self.ne_sem is not None:
                        gf = gf + self.ne_sem(st["semantic"])
                g_tilde = gf
                for layer in self.tcmt:
                    g_tilde = layer(g_tilde, t, tmask, bias)
                me = (
                    mm
                    + (self.ce_pos(st["cell_pos"]) + self.ce_nav(st["nav"])).unsqueeze(
                        0
                    )
                    if p == 0
                    else mm
                )
                m_tilde = me
                for layer in self.gcmt:
                    m_tilde = layer(m_tilde, t, tmask)
                if m["mgaf_fuse"]:
                    projected = st["node_to_cell"] @ g_tilde
                    mm = self.mf(torch.cat([projected, m_tilde], 2))
                else:
                    mm = m_tilde
                g = g_tilde
            # policy.rs Policy::forward, on every item: fused `[B, n]`, γ `[B, 1]`
            b = g.shape[0]
            keep, maskv = st["keep"], st["maskv"]
            a_g = self.graph_expert(g)[:, :, 0] * keep + maskv
            a_m = self.grid_expert(mm)[:, :, 0]
            if m["expert"] == "hybrid":
                gamma = torch.sigmoid(
                    self.gate(torch.cat([g[:, 0], mm[:, st["centre"]]], -1))
                )
            else:
                gamma = torch.full((b, 1), 1.0 if m["expert"] == "graph" else 0.0)
            if st["visited_cells"].numel():
                bw = a_m.index_select(1, st["visited_cells"]).sum(1, keepdim=True)
            else:
                bw = torch.zeros(b, 1)
            local = []
            for i, kind in enumerate(st["kinds"]):
                c = st["cell_of_node"][i]
                if c is not None:
                    local.append(a_m[:, c : c + 1])
                elif kind == "ghost":
                    local.append(bw)
                else:
                    local.append(torch.zeros(b, 1))
            local = torch.cat(local, 1)
            fused = a_g * gamma + local * (1.0 - gamma)
            fused = fused * keep + maskv
            # gah.rs Hffn::forward: [b, U·V, m·n] → [b, U·m, V·n]
            u, v = grid["rows"], grid["cols"]
            gah = (
                self.hffn(mm)
                .reshape(b, u, v, sub, sub)
                .permute(0, 1, 3, 2, 4)
                .reshape(b, u * sub, v * sub)
            )
            return fused, gamma, gah

    def state():
        """What bench.rs's decision "after three earlier ones" at one pose gives the pass
        (booster.rs pass_inputs): tokens [stop, the visited node, the ghosts], every ghost a
        current candidate on the grid, no earlier visited node (so no backtrack cells and
        Node2Cell's one column the current node's), random values where the maps hold data."""
        n = 2 + n_ghosts
        centre = (grid["rows"] // 2) * grid["cols"] + grid["cols"] // 2
        gen = torch.Generator().manual_seed(1)
        ghost_cells = torch.randperm(n_cells, generator=gen)[:n_ghosts].tolist()
        kinds = ["stop", "visited"] + ["ghost"] * n_ghosts
        node_to_cell = torch.zeros(n_cells, n)
        node_to_cell[:, 1] = torch.rand(n_cells)
        nav = torch.zeros(n_cells, dtype=torch.long)
        nav[ghost_cells] = 1
        return {
            "n": n,
            "cur": 1,
            "ghost_view": {2 + g: (2 * g) % VIEWS for g in range(n_ghosts)},
            # a ghost seen by the four earlier decisions and this one (topo_map.rs merge)
            "merged": 5.0,
            "stored": torch.randn(n, h),
            "sources": ["stop", "current"] + ghost_cells,
            "nonempty_idx": torch.arange(0, n_cells, 2),
            "steps": torch.tensor([0, 1] + [0] * n_ghosts),
            "positions": torch.randn(1, n, 7),
            "distances": torch.rand(1, n, n) * 5.0,
            "semantic": torch.rand(1, n, ROOM_FEATURES),
            "cell_pos": torch.randn(n_cells, 3),
            "nav": nav,
            "node_to_cell": node_to_cell,
            "keep": torch.tensor([0.0 if k == "visited" else 1.0 for k in kinds]),
            "maskv": torch.tensor([-1e4 if k == "visited" else 0.0 for k in kinds]),
            "kinds": kinds,
            "cell_of_node": [centre, None] + ghost_cells,
            "visited_cells": torch.zeros(0, dtype=torch.long),
            "centre": centre,
        }

    rgb_enc = (
        EfficientNetLite0(cfg["enc"]["patch_stage"])
        if cfg["enc"]["rgb_kind"] == "efficientnet_lite0"
        else None
    )
    e = cfg["enc"]
    depth_enc = DepthEncoder(e["depth_stem"], e["depth_channels"], e["depth_out"])
    return TextEncoder(bert), rgb_enc, depth_enc, StBooster(), state()


# ---------------------------------------------------------------------------------------------


def pretrain_iteration(
    torch,
    iters,
    cfg,
    net,
    text_enc,
    ids,
    mask01,
    rgb_global,
    depth_feat,
    raw_cells,
    st,
    gah_t,
):
    """bench.rs bench_pretrain_iteration: one rollout of PRE_DECISIONS teacher-forced
    decisions on cached features as train::pretrain::rollout_loss runs it with
    `train.pretrain.batch_passes` (configs/cpu.toml): the instruction through the frozen text
    encoder (no graph: train/pretrain.rs encode_text), the views of every step as one batch,
    their passes as one batch (every step on `state`'s graph), HSAP on the last token and
    GAHP × `train.pretrain.gahp_with_hsap`, the backward, `clip_grad_norm_` to
    `train.clip_norm` and one `torch.optim.AdamW` step (PyTorch's defaults for the
    implementation; β 0.9 / 0.98, eps 1e-8, and weight decay on the weight matrices but not on
    biases, LayerNorm or the embedding tables: train/optim.rs `decays`) over pretraining's
    variables (train/pretrain.rs policy_vars: ST-Booster without the waypoint predictor; the
    MLM and node heads, which no pass reaches, get no gradient and are counted by the caller).
    Returns the mean ms of the whole, the backward and the optimiser, and the parameters."""
    t_cfg, k = cfg["train"], PRE_DECISIONS
    named = [(n, p) for n, p in net.named_parameters() if not n.startswith("waypoint.")]
    params = [p for _, p in named]
    no_decay = ("step.weight", "ce_nav.weight")  # optim.rs EMBEDDING_TABLES
    decay = [p for n, p in named if p.dim() >= 2 and n not in no_decay]
    rest = [p for n, p in named if not (p.dim() >= 2 and n not in no_decay)]
    opt = torch.optim.AdamW(
        [
            {"params": decay, "weight_decay": t_cfg["weight_decay"]},
            {"params": rest, "weight_decay": 0.0},
        ],
        lr=t_cfg["lr"],
        betas=(0.9, 0.98),
        eps=1e-8,
    )
    rgb_k = rgb_global.unsqueeze(0).expand(k, -1, -1)
    depth_k = depth_feat.unsqueeze(0).expand(k, -1, -1)
    target = st["n"] - 1
    w = t_cfg["gahp_with_hsap"]
    total = back = optim = 0.0
    for i in range(iters + 1):  # one warm-up, as bench.rs
        t0 = time.perf_counter()
        for p in params:
            p.grad = None
        with torch.no_grad():
            text = text_enc(ids, torch.zeros_like(ids), mask01)
        views = net.pano(rgb_k, depth_k)
        nodes, cells = net.pass_inputs_batch(st, views, raw_cells)
        encoded = net.encode_text(text, mask01)
        fused, _gamma, gah = net.forward_encoded(st, encoded, nodes, cells)
        hsap = -torch.log_softmax(fused, -1)[:, target].mean()
        gahp = ((gah - gah_t) ** 2).mean((1, 2)).mean()
        loss = hsap + gahp * w
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, t_cfg["clip_norm"])
        opt.step()
        t3 = time.perf_counter()
        if i > 0:
            total, back, optim = total + t3 - t0, back + t2 - t1, optim + t3 - t2
    n = max(iters, 1)
    counted = sum(p.numel() for p in params)
    return total * 1e3 / n, back * 1e3 / n, optim * 1e3 / n, counted


def time_ms(iters, f):
    """bench.rs `time`: one warm-up run, then the mean of `iters` runs, in ms."""
    f()
    t = time.perf_counter()
    for _ in range(iters):
        f()
    return (time.perf_counter() - t) * 1e3 / max(iters, 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/cpu.toml")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--ghosts",
        type=int,
        default=None,
        help="ghost nodes (default: model.waypoint.max_candidates)",
    )
    ap.add_argument(
        "--text-tokens",
        type=int,
        default=None,
        help="instruction length (default: counted)",
    )
    ap.add_argument(
        "--sdpa",
        action="store_true",
        help="attention by F.scaled_dot_product_attention",
    )
    o = ap.parse_args()
    try:
        import torch
    except ImportError:
        sys.exit(
            "bench_torch.py needs PyTorch, which is not installed for "
            f"{sys.executable}: run it with a Python that has torch (pip install torch)"
        )
    try:
        cfg = load_config(o.config)
    except (OSError, ConfigError, tomllib.TOMLDecodeError) as e:
        sys.exit(f"{o.config}: {e}")
    torch.set_num_threads(o.threads)
    torch.manual_seed(0)
    bert = bert_config(cfg)
    n_ghosts = o.ghosts if o.ghosts is not None else cfg["waypoint"]["max_candidates"]
    counted = instruction_tokens(cfg)
    n_text = o.text_tokens or counted or FALLBACK_TEXT_TOKENS
    text_enc, rgb_enc, depth_enc, net, st = build(torch, cfg, bert, n_ghosts, o.sdpa)
    for mod in (text_enc, rgb_enc, depth_enc, net):
        if mod is not None:
            mod.eval()  # no dropout anywhere: bench-model's passes hold no Dropout::train guard
    if rgb_enc is not None:
        rgb_enc.requires_grad_(
            False
        )  # agent.rs: the RGB encoder is frozen, outside the VarMap
    m, s = cfg["model"], cfg["sim"]

    # the panorama bench-model renders: RGB u8 [12, H, W, 3], depth metres [12, H', W']
    rgb_u8 = torch.randint(
        0, 256, (VIEWS, s["rgb_height"], s["rgb_width"], 3), dtype=torch.uint8
    )
    depth_m = torch.rand(VIEWS, s["depth_height"], s["depth_width"]) * 10.0
    ids = torch.randint(1000, bert["vocab"], (1, n_text))
    ids[0, 0], ids[0, -1] = 101, 102  # [CLS] … [SEP]
    types = torch.zeros_like(ids)
    mask01 = torch.ones(1, n_text)
    patch = m["rgb_patch_dim"]
    raw_cells = torch.randn(cfg["grid"]["rows"] * cfg["grid"]["cols"], patch)

    rows = {}
    with torch.inference_mode():
        rows[TEXT] = time_ms(o.iters, lambda: text_enc(ids, types, mask01))
        rows[RGB] = (
            time_ms(o.iters, lambda: rgb_enc(rgb_u8)) if rgb_enc is not None else None
        )
        rows[DEPTH] = time_ms(o.iters, lambda: depth_enc(depth_m))
        text = text_enc(ids, types, mask01)
    # (not inference tensors: the training step's autograd saves them)
    with torch.no_grad():
        if rgb_enc is not None:
            rgb_global = rgb_enc(rgb_u8)[0]
        else:
            rgb_global = torch.randn(VIEWS, m["rgb_global_dim"])

    # the observation, as Agent::observe leaves it: the depth features keep the depth encoder's
    # autograd graph (its variables are trainable, so candle records the ops), and the training
    # step's backward runs through it; its forward is not part of the step (retain_graph below)
    depth_feat = depth_enc(depth_m)

    # bench.rs times a decision after three earlier ones of the episode, so the instruction's
    # text layers ran at the first and every timed pass reads Memory's encoding
    with torch.inference_mode():
        encoded = net.encode_text(text, mask01)

    def decide(gah_on):
        """booster.rs decide_with: perceive, then one pass (GAH off) or two (stage 1, the GAH's
        fusion with P_t and NMS in Rust, not replicated, then stage 2 on the same graph)."""
        d = depth_feat.detach()
        views, _p = net.perceive(rgb_global, d)
        out = None
        for _ in range(2 if gah_on else 1):
            net.room_probs(rgb_global)  # update(): the room head's view probabilities
            nodes, cells = net.pass_inputs(st, views, raw_cells)
            out = net.forward_encoded(st, encoded, nodes, cells)
        fused, gamma, _gah = out
        return torch.softmax(fused[0], -1)[0].item(), gamma[0, 0].item()

    with torch.inference_mode():
        rows[BOTH] = time_ms(o.iters, lambda: decide(True))
        rows[ONE] = time_ms(o.iters, lambda: decide(False))
    rows[FULL] = rows[RGB] + rows[DEPTH] + rows[BOTH] if rows[RGB] is not None else None
    rows[MAPS] = rows[RENDER] = rows[STEP] = None

    # one training step (bench.rs): text encoder, perceive, the predictor again (its logits
    # are the waypoint loss's), one pass, HSAP + GAHP + waypoint losses, backward
    gah_t = (
        torch.rand(
            1,
            cfg["grid"]["rows"] * cfg["gah_sub"],
            cfg["grid"]["cols"] * cfg["gah_sub"],
        )
        * 10.0
    )
    wp_t = (
        torch.rand(1, cfg["waypoint"]["angle_bins"], cfg["waypoint"]["distance_bins"])
        * 10.0
    )
    trained = [p for mod in (text_enc, depth_enc, net) for p in mod.parameters()]
    target = st["n"] - 1  # bench.rs: the last token

    def train_step():
        for p in trained:
            p.grad = None  # candle's backward returns a fresh GradStore
        t = text_enc(ids, types, mask01)
        views, _p = net.perceive(rgb_global, depth_feat)
        logits = net.waypoint(depth_feat.unsqueeze(0))
        torch.softmax(
            logits.reshape(1, -1), -1
        ).detach()  # heatmap_probs for NMS (Rust)
        net.room_probs(rgb_global)
        nodes, cells = net.pass_inputs(st, views, raw_cells)
        fused, _gamma, gah = net(st, t, mask01, nodes, cells)
        hsap = -torch.log_softmax(fused[0], -1)[target]
        loss = hsap + ((gah - gah_t) ** 2).mean() + ((logits - wp_t) ** 2).mean()
        loss.backward(retain_graph=True)

    rows[TRAIN] = time_ms(o.iters, train_step)
    pre = pretrain_iteration(
        torch,
        o.iters,
        cfg,
        net,
        text_enc,
        ids,
        mask01,
        rgb_global,
        depth_feat.detach(),
        raw_cells,
        st,
        gah_t,
    )
    rows[PRE], rows[PRE_BACKWARD], rows[PRE_OPTIM], pre_params = pre

    # agent.rs: the VarMap holds the text encoder, the depth encoder, ST-Booster and the heads
    # beside it: MLM (heads.rs: dense h×h, LayerNorm, a bias per word; its language layers only
    # with model.mlm_context = "maps", not counted here) and the goal-room / landmark NodeHeads
    th = bert["hidden"]
    params = sum(p.numel() for p in trained) + th * th + th + 2 * th + bert["vocab"]
    params += (m["hidden"] + 1) * (int(m["goal_room"]) + int(m["landmark"]))

    note = " (SDPA attention)" if o.sdpa else ""
    print(
        f"\n### {o.config}: hidden {m['hidden']}, TCMT {m['tcmt_layers']} / GCMT "
        f"{m['gcmt_layers']} layers, RGB {s['rgb_height']}², depth {s['depth_height']}²"
        f" (PyTorch {torch.__version__} eager, {o.threads} threads, random weights{note};"
        f" {n_text} text tokens{'' if counted and not o.text_tokens else ' (not counted)'},"
        f" {st['n']} graph tokens, {cfg['grid']['rows'] * cfg['grid']['cols']} cells)"
    )
    print("| measurement | ms |\n| --- | --- |")
    labels = (TEXT, RGB, DEPTH, BOTH, ONE, FULL, MAPS, RENDER, STEP, TRAIN)
    for label in labels + (PRE, PRE_BACKWARD, PRE_OPTIM):
        v = rows[label]
        print(
            f"| {label} | {ABSENT if v is None else f'{v:.3f}' if label == STEP else f'{v:.1f}'} |"
        )
    heads = th * th + th + 2 * th + bert["vocab"]
    heads += (m["hidden"] + 1) * (int(m["goal_room"]) + int(m["landmark"]))
    print(f"| {PRE_PARAMS} | {(pre_params + heads) / 1e6:.1f} M |")
    print(f"| {PARAMS} | {params / 1e6:.1f} M |")


if __name__ == "__main__":
    main()
