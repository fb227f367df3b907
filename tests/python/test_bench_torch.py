"""scripts/bench_torch.py (the PyTorch replica behind issue 17's ratios) without torch: its row
labels are bench-model's, so the two tables pair, and it reads every shipped config."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "scripts"))

import bench_torch  # noqa: E402

LABELS = [
    bench_torch.TEXT,
    bench_torch.RGB,
    bench_torch.DEPTH,
    bench_torch.BOTH,
    bench_torch.ONE,
    bench_torch.FULL,
    bench_torch.MAPS,
    bench_torch.RENDER,
    bench_torch.STEP,
    bench_torch.TRAIN,
    bench_torch.PRE,
    bench_torch.PRE_BACKWARD,
    bench_torch.PRE_OPTIM,
    bench_torch.PRE_PARAMS,
    bench_torch.PARAMS,
]


def test_every_row_label_is_one_bench_model_prints():
    rust = (REPO / "agent/src/cli/bench.rs").read_text()
    for label in LABELS:
        assert f"| {label} |" in rust, label


def test_the_pretraining_rollout_has_the_decisions_its_label_names():
    rust = (REPO / "agent/src/cli/bench.rs").read_text()
    assert f"const PRETRAIN_DECISIONS: usize = {bench_torch.PRE_DECISIONS};" in rust
    assert f"rollout of {bench_torch.PRE_DECISIONS} decisions" in bench_torch.PRE


@pytest.mark.parametrize("name", ["cpu.toml", "tiny.toml"])
def test_the_shipped_configs_are_read(name):
    cfg = bench_torch.load_config(REPO / "configs" / name)
    assert cfg["model"]["hidden"] > 0
    assert bench_torch.bert_config(cfg)["layers"] >= 1


def test_a_config_without_a_required_key_names_it(tmp_path):
    text = (REPO / "configs/cpu.toml").read_text().replace("hidden =", "hidden_x =", 1)
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(bench_torch.ConfigError, match="hidden"):
        bench_torch.load_config(p)
