"""Conversions between the habitat frame (the bridge's frame) and MuJoCo's z-up frame.

habitat: y up, right-handed, heading 0 looks along -z, quaternions ``[x, y, z, w]``.
MuJoCo:  Z up, right-handed, quaternions ``[w, x, y, z]``.

Positions: habitat ``(x, y, z)`` <-> MuJoCo ``(X, Y, Z) = (x, -z, y)``; inverse
``(x, y, z) = (X, Z, -Y)``. The map is a proper rotation (+90 deg about x), so a rotation about
habitat +y by theta is a rotation about MuJoCo +Z by the same theta.

Headings: a habitat heading theta (about +y, counter-clockwise seen from above) is the agent body's
MuJoCo yaw ``psi = theta + 90 deg`` about +Z, because the body's +X axis is its forward direction
and habitat's heading-0 direction -z is MuJoCo's +Y.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .errors import InvalidPose

#: Largest accepted non-yaw component (|x|, |z| of a unit habitat quaternion).
NON_YAW_TOLERANCE = 1e-3
#: Largest accepted deviation of a rotation quaternion's norm from 1.
NORM_TOLERANCE = 1e-3

_HALF_PI = 0.5 * math.pi


def _vec3(v: Sequence[float], what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InvalidPose(f"{what} must be 3 finite numbers, got {v!r}")
    return a


def habitat_to_mujoco_position(p: Sequence[float]) -> np.ndarray:
    """habitat ``(x, y, z)`` -> MuJoCo ``(x, -z, y)``."""
    x, y, z = _vec3(p, "position")
    return np.array([x, -z, y])


def mujoco_to_habitat_position(p: Sequence[float]) -> np.ndarray:
    """MuJoCo ``(X, Y, Z)`` -> habitat ``(X, Z, -Y)``."""
    x, y, z = _vec3(p, "position")
    return np.array([x, z, -y])


def wrap_angle(a: float) -> float:
    """Wrap an angle in radians to ``(-pi, pi]``."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def heading_to_yaw(theta: float) -> float:
    """habitat heading (rad) -> MuJoCo yaw of the agent body (rad), wrapped to (-pi, pi]."""
    return wrap_angle(theta + _HALF_PI)


def yaw_to_heading(psi: float) -> float:
    """MuJoCo yaw of the agent body (rad) -> habitat heading (rad), wrapped to (-pi, pi]."""
    return wrap_angle(psi - _HALF_PI)


def heading_to_quat(theta: float) -> np.ndarray:
    """habitat heading (rad) -> habitat quaternion ``[0, sin(theta/2), 0, cos(theta/2)]``.

    The heading is wrapped to (-pi, pi] first, so ``w >= 0``.
    """
    t = wrap_angle(theta)
    return np.array([0.0, math.sin(0.5 * t), 0.0, math.cos(0.5 * t)])


def quat_to_heading(q: Sequence[float]) -> float:
    """habitat quaternion ``[x, y, z, w]`` -> heading (rad) in (-pi, pi].

    Raises:
        InvalidPose: the quaternion is not (close to) unit, or it rotates about a non-vertical
            axis by more than :data:`NON_YAW_TOLERANCE` (agents only ever yaw).
    """
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise InvalidPose(f"rotation must be 4 finite numbers [x, y, z, w], got {q!r}")
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > NORM_TOLERANCE:
        raise InvalidPose(f"rotation {list(a)} is not a unit quaternion (norm {n:.6f})")
    x, y, z, w = a / n
    if max(abs(x), abs(z)) > NON_YAW_TOLERANCE:
        raise InvalidPose(
            f"rotation {list(a)} is not a pure yaw: non-yaw components x={x:.3g}, z={z:.3g} "
            f"exceed {NON_YAW_TOLERANCE} (agents only rotate about the vertical axis)"
        )
    return wrap_angle(2.0 * math.atan2(y, w))


def habitat_to_mujoco_quat(q: Sequence[float]) -> np.ndarray:
    """Any rotation: habitat ``[x, y, z, w]`` -> MuJoCo ``[w, x, -z, y]`` (same rotation)."""
    x, y, z, w = np.asarray(q, dtype=np.float64)
    return np.array([w, x, -z, y])


def mujoco_to_habitat_quat(q: Sequence[float]) -> np.ndarray:
    """Any rotation: MuJoCo ``[w, X, Y, Z]`` -> habitat ``[X, Z, -Y, w]`` (same rotation)."""
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array([x, z, -y, w])


def yaw_to_mujoco_quat(psi: float) -> np.ndarray:
    """MuJoCo yaw (rad) -> MuJoCo quaternion ``[cos(psi/2), 0, 0, sin(psi/2)]``."""
    return np.array([math.cos(0.5 * psi), 0.0, 0.0, math.sin(0.5 * psi)])
