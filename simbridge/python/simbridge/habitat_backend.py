"""habitat-sim backend: real R2R-CE / Matterport3D scenes (``.glb``) with habitat's navmesh.

habitat-sim already works in the bridge's frame (y up, heading 0 looks along -z), so poses pass
through unchanged. ``habitat_sim`` is imported when the backend is created, never at package
import, and a missing install raises :class:`~simbridge.BackendUnavailable` saying what to install.

The agent carries one RGB and one depth pinhole sensor at the camera height; a panorama turns the
agent to each of the twelve view headings in turn and restores its pose afterwards; depth pixels
that see nothing (habitat writes 0) read ``depth_max_m``. Actions go through ``Agent.act``, which
returns the collided flag and renders nothing. A start just off the navmesh is snapped onto it
(within :data:`START_SNAP_M`). Navigation queries use habitat's pathfinder (``find_path`` on the
navmesh) and ``GreedyGeodesicFollower`` with the bridge's ``follower_goal_radius_m``.

Written for habitat-sim >= 0.3.4 (:func:`check_version`); every habitat_sim name used here is
checked against that version's API by ``tests/python/test_habitat_backend.py``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from . import frames
from .backend import (
    FORWARD,
    NUM_VIEWS,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    VIEW_STEP_DEG,
    Backend,
    BackendConfig,
    Position,
    Rotation,
    check_action,
)
from .errors import BackendUnavailable, BridgeError, InvalidPose, SceneError

#: The oldest habitat-sim this module is written for (its API: tests/python/habitat_sim_api.json).
MIN_VERSION = (0, 3, 4)

INSTALL_HINT = (
    "the habitat backend needs habitat-sim >= 0.3.4 in the Python this binary embeds (the "
    "Python .venv was made from). It is not on PyPI, and its conda builds stop at 0.3.3 for "
    "Python 3.9: make a conda env with Python 3.10-3.12 (`conda create -n stb-habitat -c "
    "conda-forge python=3.12 cmake=3.27`), build habitat-sim v0.3.4 into it "
    "(`git clone --branch v0.3.4 https://github.com/facebookresearch/habitat-sim`, then in it "
    "`pip install -r requirements.txt && HABITAT_BUILD_GUI_VIEWERS=OFF pip install . "
    "--no-build-isolation`), then point the setup at that env's Python (`rm -rf .venv && "
    "PYTHON=$CONDA_PREFIX/bin/python ./scripts/setup`; README, Troubleshooting); or use the "
    "'mujoco' backend"
)

#: A start that habitat's navmesh does not hold is moved to the nearest navigable point when
#: that is at most this far away horizontally (VLN-CE places the agent where the episode
#: says; R2R-CE starts sit on the navmesh up to rounding), metres.
START_SNAP_M = 0.2
#: ... and at most this far vertically (``PathFinder.is_navigable``'s own ``max_y_delta``).
START_SNAP_DY_M = 0.5

RGB_UUID = "rgb"
DEPTH_UUID = "depth"
ACTION_KEYS = {
    FORWARD: "move_forward",
    TURN_LEFT: "turn_left",
    TURN_RIGHT: "turn_right",
}
_KEY_TO_ACTION = {v: k for k, v in ACTION_KEYS.items()}
_STOP_KEY = "stop"

#: Free / blocked colours of the top-down navigability map.
TOPDOWN_FREE = (255, 255, 255)
TOPDOWN_BLOCKED = (40, 40, 40)


def parse_version(version: str) -> tuple[int, ...]:
    """``"0.3.4"``, ``"0.3.4.dev2024"``, ``"0.3.4+abc"`` -> ``(0, 3, 4)``; unparsable -> ``()``."""
    parts = []
    for p in str(version).split("+")[0].split(".")[:3]:
        digits = "".join(ch for ch in p if ch.isdigit()) if p[:1].isdigit() else ""
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def check_version(version: str, has_sensor_registry: bool) -> None:
    """Refuse a habitat-sim older than :data:`MIN_VERSION` with :data:`INSTALL_HINT`.

    habitat-sim v0.3.4 still reports ``__version__ == "0.3.3"`` (its ``__init__.py`` and
    ``pyproject.toml`` were not bumped), so a "0.3.3" counts as 0.3.4 when it has 0.3.4's
    sensor registry (``Simulator.render_sensors``, from "Decouple Agents and Sensors").

    Raises:
        BackendUnavailable: naming the version found and how to install a newer one.
    """
    v = parse_version(version)
    if v >= MIN_VERSION or (v == (0, 3, 3) and has_sensor_registry):
        return
    raise BackendUnavailable(f"{INSTALL_HINT} (found habitat-sim {version!r})")


def depth_to_bridge(raw: Any, depth_max_m: float, out: np.ndarray) -> None:
    """habitat's depth image -> the bridge's (docs/BRIDGE.md, "Panorama"), into ``out``.

    habitat-sim writes 0 where a ray hits nothing (a hole in the scan, beyond the far plane);
    the bridge promises ``depth_max_m`` there, as MuJoCo gives, and clips the rest to
    ``[0, depth_max_m]``. Non-finite values count as nothing hit as well.
    """
    d = np.asarray(raw, dtype=np.float32).reshape(out.shape)
    empty = ~np.isfinite(d) | (d <= 0.0)
    np.clip(d, 0.0, depth_max_m, out=out, where=~empty)
    out[empty] = depth_max_m


def follower_kwargs(config: BackendConfig) -> dict[str, Any]:
    """Keyword arguments of ``GreedyGeodesicFollower`` (after the pathfinder and the agent):
    the action keys, and the goal radius the Rust follower uses (``follower_goal_radius_m``)
    instead of habitat's default of 0.75 forward steps."""
    return {
        "goal_radius": config.follower_goal_radius_m,
        "stop_key": _STOP_KEY,
        "forward_key": ACTION_KEYS[FORWARD],
        "left_key": ACTION_KEYS[TURN_LEFT],
        "right_key": ACTION_KEYS[TURN_RIGHT],
    }


def snapped_start(requested: np.ndarray, snapped: Any, scene: str | None) -> np.ndarray:
    """The start to use for ``requested`` when the navmesh does not hold it: ``snapped``
    (``PathFinder.snap_point``'s answer) if it is within :data:`START_SNAP_M` horizontally and
    :data:`START_SNAP_DY_M` vertically.

    Raises:
        InvalidPose: no navigable point (habitat answers NaN) or the nearest one is too far.
    """
    s = np.asarray(snapped, dtype=np.float64).reshape(-1)
    where = f"habitat position {[float(v) for v in requested]} of {scene!r}"
    if s.shape != (3,) or not np.all(np.isfinite(s)):
        raise InvalidPose(f"agent at {where} is off the navmesh and no navigable point is near")
    dxz = float(np.hypot(s[0] - requested[0], s[2] - requested[2]))
    dy = abs(float(s[1] - requested[1]))
    if dxz > START_SNAP_M or dy > START_SNAP_DY_M:
        raise InvalidPose(
            f"agent at {where} is off the navmesh: the nearest navigable point "
            f"{[round(float(v), 3) for v in s]} is {dxz:.2f} m away horizontally and {dy:.2f} m "
            f"vertically (at most {START_SNAP_M} m and {START_SNAP_DY_M} m are snapped)"
        )
    return s.astype(np.float32)


def import_habitat_sim() -> Any:
    """Import ``habitat_sim`` or raise :class:`BackendUnavailable` with the install hint.

    Magnum and habitat-sim log to stdout (``Renderer: …`` when the GL context starts); they are
    told to be quiet first (a user's own setting wins). The evaluation workers keep their
    protocol off stdout anyway (docs/BRIDGE.md, "Standard output").
    """
    os.environ.setdefault("MAGNUM_LOG", "quiet")
    os.environ.setdefault("HABITAT_SIM_LOG", "quiet")
    try:
        import habitat_sim
        import habitat_sim.utils.common  # noqa: F401  (quat helpers)
    except ImportError as e:
        raise BackendUnavailable(f"{INSTALL_HINT} (import error: {e})") from e
    check_version(
        getattr(habitat_sim, "__version__", "unknown"),
        hasattr(getattr(habitat_sim, "Simulator", None), "render_sensors"),
    )
    return habitat_sim


class HabitatBackend(Backend):
    """The bridge's habitat-sim backend (docs/BRIDGE.md); ``has_navigation()`` is True."""

    def __init__(self, config: BackendConfig) -> None:
        super().__init__(config)
        self._hs = import_habitat_sim()
        self._sim: Any = None
        self._agent: Any = None
        self._follower: Any = None
        self._scene: str | None = None
        self._closed = False

    # ------------------------------------------------------------------ scene

    def _configuration(self, scene_path: str) -> Any:
        hs, c = self._hs, self.config
        sim_cfg = hs.SimulatorConfiguration()
        sim_cfg.scene_id = scene_path
        sim_cfg.enable_physics = False
        sim_cfg.allow_sliding = True  # R2R-CE: slide along walls on collision
        sim_cfg.random_seed = 0

        sensors = []
        for uuid, kind, (h, w) in (
            (RGB_UUID, hs.SensorType.COLOR, (c.rgb_height, c.rgb_width)),
            (DEPTH_UUID, hs.SensorType.DEPTH, (c.depth_height, c.depth_width)),
        ):
            spec = hs.CameraSensorSpec()
            spec.uuid = uuid
            spec.sensor_type = kind
            spec.sensor_subtype = hs.SensorSubType.PINHOLE
            spec.resolution = [h, w]
            spec.position = [0.0, c.camera_height_m, 0.0]
            spec.hfov = c.hfov_deg
            sensors.append(spec)

        agent_cfg = hs.agent.AgentConfiguration()
        agent_cfg.height = c.agent_height_m
        agent_cfg.radius = c.agent_radius_m
        agent_cfg.sensor_specifications = sensors
        agent_cfg.action_space = {
            "move_forward": hs.agent.ActionSpec(
                "move_forward", hs.agent.ActuationSpec(amount=c.forward_step_m)
            ),
            "turn_left": hs.agent.ActionSpec(
                "turn_left", hs.agent.ActuationSpec(amount=c.turn_angle_deg)
            ),
            "turn_right": hs.agent.ActionSpec(
                "turn_right", hs.agent.ActuationSpec(amount=c.turn_angle_deg)
            ),
        }
        return hs.Configuration(sim_cfg, [agent_cfg])

    def load_scene(self, path: str) -> None:
        self._check_open()
        scene = Path(path)
        if not scene.is_file():
            raise SceneError(f"scene file {str(scene)!r} does not exist")
        cfg = self._configuration(str(scene))
        try:
            if self._sim is None:
                self._sim = self._hs.Simulator(cfg)  # creates the GL context once
            else:
                self._sim.reconfigure(cfg)  # reuses it
        except Exception as e:
            raise SceneError(f"habitat-sim cannot load {str(scene)!r}: {e}") from e
        self._agent = self._sim.initialize_agent(0)
        pf = self._sim.pathfinder
        if not pf.is_loaded:
            settings = self._hs.NavMeshSettings()
            settings.set_defaults()
            settings.agent_radius = self.config.agent_radius_m
            settings.agent_height = self.config.agent_height_m
            if not self._sim.recompute_navmesh(pf, settings):
                raise SceneError(f"{str(scene)!r} has no navmesh and none could be computed")
        self._follower = self._hs.GreedyGeodesicFollower(
            pf, self._agent, **follower_kwargs(self.config)
        )
        self._scene = str(scene)

    # ------------------------------------------------------------------- pose

    def _agent_state(self, position: np.ndarray, heading: float) -> Any:
        state = self._hs.AgentState()
        state.position = np.asarray(position, dtype=np.float32)
        state.rotation = self._hs.utils.common.quat_from_coeffs(frames.heading_to_quat(heading))
        return state

    def set_pose(self, position: Position, rotation: Rotation) -> None:
        self._check_scene()
        theta = frames.quat_to_heading(rotation)
        p = np.asarray(position, dtype=np.float32)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InvalidPose(f"position must be 3 finite numbers, got {position!r}")
        pf = self._sim.pathfinder
        if not pf.is_navigable(p):
            p = snapped_start(p, pf.snap_point(p), self._scene)
        self._agent.set_state(self._agent_state(p, theta), reset_sensors=True)

    def get_pose(self) -> tuple[list[float], list[float]]:
        self._check_scene()
        state = self._agent.get_state()
        q = np.asarray(self._hs.utils.common.quat_to_coeffs(state.rotation), dtype=np.float64)
        if q[3] < 0.0:
            q = -q
        return [float(v) for v in state.position], [float(v) for v in q]

    def _heading(self) -> float:
        _, q = self.get_pose()
        return frames.quat_to_heading(q)

    # ---------------------------------------------------------------- actions

    def step(self, action: int) -> bool:
        self._check_scene()
        a = check_action(action)
        if a == STOP:
            return False
        # the agent's own act: returns whether the move collided, and renders nothing
        # (Simulator.step would render every sensor after each action)
        return bool(self._agent.act(ACTION_KEYS[a]))

    # -------------------------------------------------------------- rendering

    def render_panorama(self, rgb_out: np.ndarray, depth_out: np.ndarray) -> None:
        self._check_scene()
        self._check_panorama_buffers(rgb_out, depth_out)
        saved = self._agent.get_state()
        position = np.asarray(saved.position, dtype=np.float32)
        heading = self._heading()
        try:
            for i in range(NUM_VIEWS):
                view_heading = heading + math.radians(VIEW_STEP_DEG * i)
                self._agent.set_state(self._agent_state(position, view_heading), reset_sensors=True)
                obs = self._sim.get_sensor_observations()
                np.copyto(rgb_out[i], np.asarray(obs[RGB_UUID])[..., :3])
                depth_to_bridge(obs[DEPTH_UUID], self.config.depth_max_m, depth_out[i])
        finally:
            self._agent.set_state(saved, reset_sensors=True)

    def render_topdown(self, width_px: int) -> tuple[np.ndarray, dict[str, float]]:
        """The navmesh's navigable area at the agent's floor height (white free, dark blocked).

        Real scans have no separable ceiling, so habitat returns the pathfinder's top-down
        navigability map rather than a rendered image; the meta has the same meaning.
        """
        self._check_scene()
        if isinstance(width_px, bool) or not isinstance(width_px, int | np.integer):
            raise ValueError(f"width_px must be an integer, got {width_px!r}")
        w = int(width_px)
        if not 1 <= w <= 8192:
            raise ValueError(f"width_px must be in [1, 8192], got {w}")
        pf = self._sim.pathfinder
        lower, upper = (np.asarray(b, dtype=np.float64) for b in pf.get_bounds())
        mpp = float(upper[0] - lower[0]) / w
        floor_y = float(self._agent.get_state().position[1])
        nav = np.asarray(pf.get_topdown_view(mpp, floor_y), dtype=bool)  # [rows = z, cols = x]
        h = max(1, nav.shape[0])
        fitted = np.zeros((h, w), dtype=bool)
        cols = min(w, nav.shape[1])
        fitted[: nav.shape[0], :cols] = nav[:, :cols]
        rgb = np.empty((h, w, 3), dtype=np.uint8)
        rgb[...] = TOPDOWN_BLOCKED
        rgb[fitted] = TOPDOWN_FREE
        meta = {"x_min": float(lower[0]), "z_min": float(lower[2]), "metres_per_pixel": mpp}
        return rgb, meta

    # ------------------------------------------------------------- navigation

    def has_navigation(self) -> bool:
        return True

    def geodesic_distance(self, a: Position, b: Position) -> float:
        self._check_scene()
        path = self._hs.ShortestPath()
        path.requested_start = np.asarray(a, dtype=np.float32)
        path.requested_end = np.asarray(b, dtype=np.float32)
        if not self._sim.pathfinder.find_path(path):
            return math.inf
        return float(path.geodesic_distance)

    def next_action(self, goal: Position) -> int:
        self._check_scene()
        try:
            key = self._follower.next_action_along(np.asarray(goal, dtype=np.float32))
        except self._hs.errors.GreedyFollowerError as e:
            raise BridgeError(f"no navigable path from the agent to goal {list(goal)}") from e
        if key is None or key == _STOP_KEY:
            return STOP
        return _KEY_TO_ACTION[key]

    # ----------------------------------------------------------------- the rest

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._sim is not None:
            self._sim.close()
        self._sim = self._agent = self._follower = None

    def _check_open(self) -> None:
        if self._closed:
            raise BridgeError("the habitat backend is closed")

    def _check_scene(self) -> None:
        self._check_open()
        if self._sim is None:
            raise BridgeError("no scene loaded: call load_scene(path_to_glb) first")
