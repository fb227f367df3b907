"""Backend config validation and backend selection."""

from __future__ import annotations

import sys

import numpy as np
import pytest

import simbridge
from conftest import make_config
from simbridge import BackendConfig, BackendUnavailable, ConfigError


def test_valid_config() -> None:
    cfg = BackendConfig.from_dict(make_config(rgb_width=np.int64(7), hfov_deg=90))
    assert cfg.rgb_width == 7 and type(cfg.rgb_width) is int
    assert type(cfg.hfov_deg) is float and cfg.as_dict()["hfov_deg"] == 90.0


def test_unknown_key_is_named() -> None:
    raw = make_config(rgb_hieght=64)
    with pytest.raises(ConfigError, match="rgb_hieght"):
        BackendConfig.from_dict(raw)


def test_missing_key_is_named() -> None:
    raw = make_config()
    del raw["depth_max_m"]
    with pytest.raises(ConfigError, match="depth_max_m"):
        BackendConfig.from_dict(raw)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("rgb_height", 0),
        ("rgb_width", 64.0),
        ("depth_width", True),
        ("hfov_deg", 180.0),
        ("hfov_deg", "90"),
        ("agent_radius_m", -0.1),
        ("forward_step_m", float("nan")),
        ("depth_max_m", 0.0),
    ],
)
def test_bad_values_are_named(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=key):
        BackendConfig.from_dict(make_config(**{key: value}))


def test_unknown_backend_name() -> None:
    with pytest.raises(ConfigError, match="isaac"):
        simbridge.make_backend("isaac", make_config())


def test_habitat_unavailable_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    # A None entry makes `import habitat_sim` raise ImportError even where it is installed.
    monkeypatch.setitem(sys.modules, "habitat_sim", None)
    with pytest.raises(BackendUnavailable) as err:
        simbridge.make_backend("habitat", make_config())
    msg = str(err.value)
    # a recipe that can work: a conda env with Python 3.10-3.12, habitat-sim >= 0.3.4 built
    # headless into it, the setup pointed at that env's Python
    assert "habitat-sim >= 0.3.4" in msg
    assert "python=3.12" in msg and "Python 3.10-3.12" in msg
    assert "HABITAT_BUILD_GUI_VIEWERS=OFF" in msg and "--branch v0.3.4" in msg
    assert "PYTHON=$CONDA_PREFIX/bin/python ./scripts/setup" in msg
    assert isinstance(err.value, simbridge.BridgeError)


def test_the_follower_radius_is_a_required_positive_key() -> None:
    raw = make_config()
    del raw["follower_goal_radius_m"]
    with pytest.raises(ConfigError, match="follower_goal_radius_m"):
        BackendConfig.from_dict(raw)
    with pytest.raises(ConfigError, match="follower_goal_radius_m"):
        BackendConfig.from_dict(make_config(follower_goal_radius_m=-0.5))
