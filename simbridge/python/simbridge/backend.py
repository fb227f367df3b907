"""The backend interface the Rust agent drives (docs/BRIDGE.md, "Backend interface").

Everything crossing this interface is in the habitat frame (y up, heading 0 looks along -z,
quaternions ``[x, y, z, w]``). A backend converts to its engine's frame at its own boundary.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .errors import ConfigError

#: VLN-CE's low-level actions.
STOP, FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
ACTIONS = {STOP: "STOP", FORWARD: "FORWARD", TURN_LEFT: "TURN_LEFT", TURN_RIGHT: "TURN_RIGHT"}

#: Views per panorama; view ``i`` looks at heading ``theta + 30 deg * i`` (counter-clockwise).
NUM_VIEWS = 12
VIEW_STEP_DEG = 360.0 / NUM_VIEWS


@dataclasses.dataclass(frozen=True)
class BackendConfig:
    """Backend settings; every key is required (the Rust side sends all of them)."""

    rgb_height: int
    """RGB image height, pixels."""
    rgb_width: int
    """RGB image width, pixels."""
    depth_height: int
    """Depth image height, pixels."""
    depth_width: int
    """Depth image width, pixels."""
    hfov_deg: float
    """Horizontal field of view of every view (RGB and depth), degrees, in (0, 180)."""
    camera_height_m: float
    """Camera height above the agent's base (the floor), metres."""
    agent_radius_m: float
    """Radius of the agent's collision cylinder, metres."""
    agent_height_m: float
    """Height of the agent's collision cylinder, metres."""
    forward_step_m: float
    """Distance of one FORWARD action, metres."""
    turn_angle_deg: float
    """Angle of one TURN_LEFT / TURN_RIGHT action, degrees."""
    depth_max_m: float
    """Depth is clipped to ``[0, depth_max_m]``, metres; a pixel that sees nothing reads it."""
    follower_goal_radius_m: float
    """The shortest-path follower (``next_action``) stops within this distance of its goal,
    metres (habitat; MuJoCo's follower runs in Rust with the same value)."""

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> BackendConfig:
        """Validate a config dict: exactly the documented keys, each with a sensible value.

        Raises:
            ConfigError: naming every unknown and missing key, or the first bad value.
        """
        if not isinstance(raw, Mapping):
            raise ConfigError(f"backend config must be a dict, got {type(raw).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in raw if k not in fields)
        missing = sorted(k for k in fields if k not in raw)
        if unknown or missing:
            parts = []
            if unknown:
                parts.append(f"unknown key(s) {unknown}")
            if missing:
                parts.append(f"missing key(s) {missing}")
            raise ConfigError(
                f"backend config: {'; '.join(parts)} (expected exactly {sorted(fields)})"
            )
        values: dict[str, Any] = {}
        for name, f in fields.items():
            v = raw[name]
            if f.type in (int, "int"):
                if isinstance(v, bool) or not isinstance(v, int | np.integer):
                    raise ConfigError(f"backend config: {name} must be an integer, got {v!r}")
                values[name] = int(v)
            else:
                if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
                    raise ConfigError(f"backend config: {name} must be a number, got {v!r}")
                values[name] = float(v)
                if not math.isfinite(values[name]):
                    raise ConfigError(f"backend config: {name} must be finite, got {v!r}")
        cfg = cls(**values)
        cfg._check_ranges()
        return cfg

    def _check_ranges(self) -> None:
        for name in ("rgb_height", "rgb_width", "depth_height", "depth_width"):
            v = getattr(self, name)
            if not 1 <= v <= 8192:
                raise ConfigError(f"backend config: {name} must be in [1, 8192] pixels, got {v}")
        if not 0.0 < self.hfov_deg < 180.0:
            raise ConfigError(f"backend config: hfov_deg must be in (0, 180), got {self.hfov_deg}")
        for name in (
            "agent_radius_m",
            "agent_height_m",
            "camera_height_m",
            "forward_step_m",
            "turn_angle_deg",
            "depth_max_m",
            "follower_goal_radius_m",
        ):
            v = getattr(self, name)
            if not v > 0.0:
                raise ConfigError(f"backend config: {name} must be > 0, got {v}")
        if self.turn_angle_deg > 180.0:
            raise ConfigError(
                f"backend config: turn_angle_deg must be <= 180, got {self.turn_angle_deg}"
            )

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def vfov_rad(self, height: int, width: int) -> float:
        """Vertical field of view of a ``height x width`` image with this HFOV (pinhole)."""
        half_h = math.tan(math.radians(self.hfov_deg) / 2.0) * height / width
        return 2.0 * math.atan(half_h)


Position = Sequence[float]
Rotation = Sequence[float]


class Backend(abc.ABC):
    """One simulator instance driven by the Rust agent. All poses are in the habitat frame."""

    def __init__(self, config: BackendConfig) -> None:
        self._config = config

    @property
    def config(self) -> BackendConfig:
        return self._config

    @abc.abstractmethod
    def load_scene(self, path: str) -> None:
        """Load a scene (MuJoCo: a scene directory; habitat: a ``.glb`` path).

        Raises:
            SceneError: the scene is missing or invalid; the message names the path.
        """

    @abc.abstractmethod
    def set_pose(self, position: Position, rotation: Rotation) -> None:
        """Place the agent at ``position [x, y, z]`` with ``rotation [x, y, z, w]`` (a yaw).

        Raises:
            InvalidPose: the agent would be in collision there, or the rotation is not a yaw.
        """

    @abc.abstractmethod
    def get_pose(self) -> tuple[list[float], list[float]]:
        """Current ``(position [x, y, z], rotation [x, y, z, w])``."""

    @abc.abstractmethod
    def step(self, action: int) -> bool:
        """Execute one low-level action (0 STOP, 1 FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT).

        Returns ``collided``: the FORWARD move was blocked or slid along an obstacle.
        """

    @abc.abstractmethod
    def render_panorama(self, rgb_out: np.ndarray, depth_out: np.ndarray) -> None:
        """Fill ``rgb_out u8 [12, H, W, 3]`` and ``depth_out f32 [12, H', W']`` in place."""

    @abc.abstractmethod
    def render_topdown(self, width_px: int) -> tuple[np.ndarray, dict[str, float]]:
        """Orthographic view from above: ``(rgb u8 [h, w, 3], {"x_min", "z_min",
        "metres_per_pixel"})``; pixel ``(row, col)`` centre is at habitat
        ``x = x_min + (col + 0.5) * mpp``, ``z = z_min + (row + 0.5) * mpp``."""

    @abc.abstractmethod
    def has_navigation(self) -> bool:
        """True where the backend answers :meth:`geodesic_distance` and :meth:`next_action`."""

    def geodesic_distance(self, a: Position, b: Position) -> float:
        """Shortest navigable distance from ``a`` to ``b`` (metres; ``inf`` if unreachable)."""
        raise NotImplementedError(
            f"{type(self).__name__} has no navigation (has_navigation() is False): "
            "use the scene's occupancy grid"
        )

    def next_action(self, goal: Position) -> int:
        """The shortest-path follower's next low-level action toward ``goal``."""
        raise NotImplementedError(
            f"{type(self).__name__} has no navigation (has_navigation() is False): "
            "use the scene's occupancy grid"
        )

    @abc.abstractmethod
    def close(self) -> None:
        """Free the simulator and its GL context. Idempotent."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # Helpers shared by the backends.

    def _check_panorama_buffers(self, rgb_out: np.ndarray, depth_out: np.ndarray) -> None:
        c = self._config
        want_rgb = (NUM_VIEWS, c.rgb_height, c.rgb_width, 3)
        want_depth = (NUM_VIEWS, c.depth_height, c.depth_width)
        for name, arr, shape, dtype in (
            ("rgb_out", rgb_out, want_rgb, np.uint8),
            ("depth_out", depth_out, want_depth, np.float32),
        ):
            if not isinstance(arr, np.ndarray):
                raise TypeError(f"{name} must be a numpy array, got {type(arr).__name__}")
            if arr.shape != shape or arr.dtype != dtype:
                raise ValueError(
                    f"{name} must be {np.dtype(dtype).name} {list(shape)}, "
                    f"got {arr.dtype.name} {list(arr.shape)}"
                )
            if not arr.flags.c_contiguous or not arr.flags.writeable:
                raise ValueError(f"{name} must be a writeable C-contiguous array")


def check_action(action: Any) -> int:
    """Validate a low-level action id (accepts Python and numpy integers)."""
    if isinstance(action, bool) or not isinstance(action, int | np.integer):
        raise ValueError(f"action must be an integer in {sorted(ACTIONS)}, got {action!r}")
    a = int(action)
    if a not in ACTIONS:
        raise ValueError(f"unknown action {a}: expected one of {ACTIONS}")
    return a


def make_backend(name: str, config: Mapping[str, Any]) -> Backend:
    """Create the backend ``name`` (``"mujoco"`` or ``"habitat"``) from a config dict.

    Raises:
        ConfigError: an unknown backend name, or a bad config (see :meth:`BackendConfig.from_dict`).
        BackendUnavailable: the simulator's Python package is not installed.
    """
    cfg = BackendConfig.from_dict(config)
    if name == "mujoco":
        from .mujoco_backend import MujocoBackend

        return MujocoBackend(cfg)
    if name == "habitat":
        from .habitat_backend import HabitatBackend

        return HabitatBackend(cfg)
    raise ConfigError(f"unknown backend {name!r}: expected 'mujoco' or 'habitat'")
