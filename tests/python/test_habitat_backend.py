"""The habitat-sim backend without habitat-sim (it cannot be installed here).

Every ``habitat_sim`` name, attribute and call in ``simbridge/habitat_backend.py`` is checked,
by reading the module's syntax tree, against habitat-sim 0.3.4's API as recorded from its source
in ``habitat_sim_api.json``; the depth, follower-radius, start-snapping and version rules are pure
functions, tested here by value.
"""

from __future__ import annotations

import ast
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import simbridge
from conftest import make_config
from simbridge import BackendConfig, BackendUnavailable, InvalidPose
from simbridge import habitat_backend as hb

API = json.loads((Path(__file__).parent / "habitat_sim_api.json").read_text())
SOURCE = Path(hb.__file__)

Type = tuple[str, Any]  # ("module", name) | ("class", name) | ("instance", name) | ("call", spec)


class ApiChecker:
    """Resolves expressions of the backend module to habitat_sim types and checks each use."""

    def __init__(self, tree: ast.Module) -> None:
        self.tree = tree
        self.errors: set[str] = set()
        self.uses: set[str] = set()
        self.self_types: dict[str, Type] = {}
        self.env: dict[str, Type] = {"habitat_sim": ("module", "habitat_sim")}

    # ---------------------------------------------------------------- lookup

    def _entry(self, entry: Any, owner: str, name: str) -> Type | None:
        if isinstance(entry, dict):
            return ("call", (f"{owner}.{name}", entry))
        if entry.startswith("module "):
            return ("module", entry.split(" ", 1)[1])
        if entry.startswith("class "):
            return ("class", entry.split(" ", 1)[1])
        if entry in API["classes"]:
            return ("instance", entry)
        return None  # a plain attribute: not followed further

    def member(self, t: Type, name: str, line: int) -> Type | None:
        kind, what = t
        if kind == "module":
            members = API["modules"].get(what, {})
            owner = what
        elif kind in ("class", "instance"):
            members = API["classes"][what]["members"]
            owner = what
        else:
            return None
        if name not in members:
            self.errors.add(f"line {line}: {owner}.{name} is not in habitat-sim 0.3.4's API")
            return None
        self.uses.add(f"{owner}.{name}")
        return self._entry(members[name], owner, name)

    def check_call(self, qual: str, spec: dict, node: ast.Call) -> None:
        params: list[str] = spec["params"]
        kwonly: list[str] = spec.get("keyword_only", [])
        if any(isinstance(a, ast.Starred) for a in node.args):
            self.errors.add(f"line {node.lineno}: *args to {qual} cannot be checked")
            return
        npos = len(node.args)
        given = set(params[:npos])
        if npos > len(params):
            self.errors.add(
                f"line {node.lineno}: {qual} takes at most {len(params)} positional "
                f"arguments ({params}), got {npos}"
            )
        for kw in node.keywords:
            names = [kw.arg] if kw.arg is not None else self.splat_keys(kw.value, node.lineno)
            for n in names:
                if n not in params and n not in kwonly:
                    self.errors.add(f"line {node.lineno}: {qual} has no parameter {n!r}")
                given.add(n)
        missing = [p for p in params[: spec["required"]] if p not in given]
        if missing:
            self.errors.add(f"line {node.lineno}: {qual} misses required {missing}")
        self.uses.add(f"{qual}()")

    def splat_keys(self, value: ast.expr, line: int) -> list[str]:
        """``**f(config)`` of a module-level helper: its real keys on a real config."""
        if isinstance(value, ast.Call) and isinstance(value.func, ast.Name):
            fn = getattr(hb, value.func.id, None)
            if callable(fn):
                return list(fn(BackendConfig.from_dict(make_config())))
        self.errors.add(f"line {line}: a ** argument that cannot be checked")
        return []

    # ------------------------------------------------------------- resolving

    def resolve(self, e: ast.expr) -> Type | None:
        if isinstance(e, ast.Name):
            return self.env.get(e.id)
        if isinstance(e, ast.Attribute):
            if isinstance(e.value, ast.Name) and e.value.id == "self":
                return self.self_types.get(e.attr)
            t = self.resolve(e.value)
            return self.member(t, e.attr, e.lineno) if t else None
        if isinstance(e, ast.Call):
            f = e.func
            if isinstance(f, ast.Name) and f.id in ("getattr", "hasattr") and len(e.args) >= 2:
                t = self.resolve(e.args[0])
                key = e.args[1]
                if t and isinstance(key, ast.Constant) and isinstance(key.value, str):
                    found = self.member(t, key.value, e.lineno)
                    return found if f.id == "getattr" else None
                return None
            if isinstance(f, ast.Name) and f.id == "import_habitat_sim":
                return ("module", "habitat_sim")
            t = self.resolve(f)
            if t is None:
                return None
            if t[0] == "class":
                spec = API["classes"][t[1]].get("init")
                if spec is None:
                    self.errors.add(f"line {e.lineno}: {t[1]} is not constructible")
                else:
                    self.check_call(t[1], spec, e)
                return ("instance", t[1])
            if t[0] == "call":
                qual, spec = t[1]
                self.check_call(qual, spec, e)
                ret = spec.get("returns")
                return ("instance", ret) if ret else None
            self.errors.add(f"line {e.lineno}: calling {t} which is not callable")
        return None

    def bind(self, target: ast.expr, value: ast.expr, env: dict[str, Type]) -> None:
        if isinstance(target, ast.Tuple) and isinstance(value, ast.Tuple):
            for t, v in zip(target.elts, value.elts, strict=False):
                self.bind(t, v, env)
            return
        t = self.resolve(value)
        if t is None:
            return
        if isinstance(target, ast.Name):
            env[target.id] = t
        elif (
            isinstance(target, ast.Attribute)
            and isinstance(target.value, ast.Name)
            and target.value.id == "self"
        ):
            self.self_types[target.attr] = t

    # ----------------------------------------------------------------- run

    def functions(self) -> list[ast.FunctionDef]:
        return [n for n in ast.walk(self.tree) if isinstance(n, ast.FunctionDef)]

    def run(self) -> None:
        for node in ast.walk(self.tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] != "habitat_sim":
                        continue
                    parts = alias.name.split(".")
                    for k in range(1, len(parts) + 1):
                        if ".".join(parts[:k]) not in API["modules"]:
                            self.errors.add(f"line {node.lineno}: no module {alias.name}")
        # attribute types of `self` first (assigned in one method, used in others)
        for _ in range(3):
            for fn in self.functions():
                self.env = {"habitat_sim": ("module", "habitat_sim")}
                for node in ast.walk(fn):
                    if isinstance(node, ast.Assign):
                        for target in node.targets:
                            self.bind(target, node.value, self.env)
        self.errors.clear()
        self.uses.clear()
        for fn in self.functions():
            self.env = {"habitat_sim": ("module", "habitat_sim")}
            assigns = sorted(
                (n for n in ast.walk(fn) if isinstance(n, ast.Assign)), key=lambda n: n.lineno
            )
            for node in assigns:
                for target in node.targets:
                    self.bind(target, node.value, self.env)
            for node in ast.walk(fn):
                if isinstance(node, ast.Attribute | ast.Call):
                    self.resolve(node)


def check(source: str) -> ApiChecker:
    c = ApiChecker(ast.parse(source))
    c.run()
    return c


def test_every_habitat_sim_use_is_in_the_recorded_0_3_4_api() -> None:
    c = check(SOURCE.read_text())
    assert not c.errors, "\n".join(sorted(c.errors))
    # the resolver followed the module's objects (it would pass vacuously otherwise)
    for use in (
        "Simulator()",
        "Simulator.initialize_agent()",
        "Agent.act()",
        "Agent.set_state()",
        "PathFinder.is_navigable()",
        "PathFinder.snap_point()",
        "PathFinder.find_path()",
        "GreedyGeodesicFollower()",
        "GreedyGeodesicFollower.next_action_along()",
        "habitat_sim.utils.common.quat_from_coeffs()",
        "CameraSensorSpec.hfov",
        "ShortestPath.geodesic_distance",
        "Simulator.render_sensors",
        "habitat_sim.__version__",
    ):
        assert use in c.uses, f"{use} not seen; seen: {sorted(c.uses)}"


def test_the_checker_catches_what_habitat_sim_does_not_have() -> None:
    # the old collision read: a habitat-lab wrapper property, not habitat-sim's
    bad = """
class B:
    def __init__(self):
        self._hs = import_habitat_sim()
    def load(self, cfg):
        self._sim = self._hs.Simulator(cfg)
        self._agent = self._sim.initialize_agent(0)
    def step(self, key):
        self._sim.step(key)
        return self._sim.previous_step_collided
    def follow(self, pf):
        return self._hs.GreedyGeodesicFollower(pf, self._agent, goal_radiuss=1.0)
    def pose(self):
        return self._agent.set_state(self._agent.get_state(), reset_sensor=True)
"""
    errors = "\n".join(sorted(check(bad).errors))
    assert "Simulator.previous_step_collided" in errors
    assert "'goal_radiuss'" in errors
    assert "'reset_sensor'" in errors


# ------------------------------------------------------------------ depth


def test_empty_depth_pixels_read_depth_max_and_the_rest_is_clipped() -> None:
    raw = np.array([[0.0, 0.5, 12.0], [np.nan, np.inf, 9.99]], dtype=np.float32)
    out = np.full((2, 3), -1.0, dtype=np.float32)
    hb.depth_to_bridge(raw[..., None], 10.0, out)  # habitat's [H, W, 1] image
    np.testing.assert_array_equal(
        out, np.array([[10.0, 0.5, 10.0], [10.0, 10.0, 9.99]], dtype=np.float32)
    )


# ----------------------------------------------------------------- radius


def test_the_follower_gets_the_configured_goal_radius() -> None:
    cfg = BackendConfig.from_dict(make_config(follower_goal_radius_m=0.4))
    kw = hb.follower_kwargs(cfg)
    assert kw["goal_radius"] == 0.4  # not habitat's default, 0.75 x forward step
    spec = API["classes"]["GreedyGeodesicFollower"]["init"]
    assert set(kw) <= set(spec["params"]) | set(spec["keyword_only"])
    assert kw["stop_key"] == "stop" and kw["forward_key"] == hb.ACTION_KEYS[simbridge.FORWARD]


# ----------------------------------------------------------- start snapping


def test_a_start_near_the_navmesh_is_snapped_onto_it() -> None:
    want = np.array([1.0, 0.1, 2.0], dtype=np.float32)
    got = hb.snapped_start(np.array([1.15, 0.0, 2.1], dtype=np.float32), want, "s.glb")
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize(
    ("snapped", "words"),
    [
        ([1.3, 0.0, 2.0], "0.30 m away horizontally"),
        ([1.0, 0.8, 2.0], "0.80 m vertically"),
        ([float("nan")] * 3, "no navigable point is near"),
    ],
)
def test_a_start_far_from_the_navmesh_is_refused(snapped: list[float], words: str) -> None:
    with pytest.raises(InvalidPose, match=words) as err:
        hb.snapped_start(np.array([1.0, 0.0, 2.0], dtype=np.float32), snapped, "s.glb")
    assert "s.glb" in str(err.value) and "[1.0, 0.0, 2.0]" in str(err.value)


# ---------------------------------------------------------------- version


@pytest.mark.parametrize(
    ("version", "registry", "ok"),
    [
        ("0.3.4", True, True),
        ("0.3.5.dev20260101", True, True),
        ("0.4.0", False, True),
        ("0.3.3", True, True),  # v0.3.4 as released: it still says 0.3.3
        ("0.3.3", False, False),  # the real 0.3.3 (conda, Python 3.9 only)
        ("0.3.2", False, False),
        ("0.2.5", False, False),
        ("0.1.7", False, False),  # VLN-CE's pin: no CameraSensorSpec
        ("unknown", True, False),
    ],
)
def test_habitat_sim_older_than_0_3_4_is_refused(version: str, registry: bool, ok: bool) -> None:
    if ok:
        hb.check_version(version, registry)
        return
    with pytest.raises(BackendUnavailable) as err:
        hb.check_version(version, registry)
    msg = str(err.value)
    assert f"found habitat-sim {version!r}" in msg
    assert "habitat-sim >= 0.3.4" in msg and "PYTHON=$CONDA_PREFIX/bin/python" in msg


def test_the_import_quiets_magnum_first(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MAGNUM_LOG", raising=False)
    monkeypatch.delenv("HABITAT_SIM_LOG", raising=False)
    monkeypatch.setitem(sys.modules, "habitat_sim", None)  # import fails even where installed
    with pytest.raises(BackendUnavailable):
        hb.import_habitat_sim()
    assert os.environ["MAGNUM_LOG"] == "quiet" and os.environ["HABITAT_SIM_LOG"] == "quiet"
