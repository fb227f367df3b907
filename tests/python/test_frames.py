"""habitat <-> MuJoCo frame conversions (docs/BRIDGE.md, "Frames")."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from simbridge import InvalidPose, frames

RNG = np.random.default_rng(1234)


def test_position_round_trip_many_values() -> None:
    for p in RNG.uniform(-50.0, 50.0, size=(500, 3)):
        m = frames.habitat_to_mujoco_position(p)
        np.testing.assert_allclose(frames.mujoco_to_habitat_position(m), p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            frames.habitat_to_mujoco_position(frames.mujoco_to_habitat_position(p)), p, atol=1e-12
        )


def test_position_axes() -> None:
    # habitat up (+y) is MuJoCo up (+Z); habitat forward at heading 0 (-z) is MuJoCo +Y.
    np.testing.assert_array_equal(frames.habitat_to_mujoco_position([0, 1, 0]), [0, 0, 1])
    np.testing.assert_array_equal(frames.habitat_to_mujoco_position([0, 0, -1]), [0, 1, 0])
    np.testing.assert_array_equal(frames.habitat_to_mujoco_position([1, 0, 0]), [1, 0, 0])


def test_heading_round_trip_many_values() -> None:
    for theta in RNG.uniform(-math.pi, math.pi, size=500):
        psi = frames.heading_to_yaw(theta)
        assert math.isclose(frames.yaw_to_heading(psi), theta, abs_tol=1e-12)
        q = frames.heading_to_quat(theta)
        assert math.isclose(frames.quat_to_heading(q), theta, abs_tol=1e-12)
        # The same rotation, both quaternion signs.
        assert math.isclose(frames.quat_to_heading(-q), theta, abs_tol=1e-12) or math.isclose(
            abs(frames.quat_to_heading(-q) - theta), 2 * math.pi, abs_tol=1e-9
        )


def test_heading_matches_body_forward_axis() -> None:
    """The body's +X (its forward axis) at yaw psi must point where habitat heading theta looks."""
    for theta in RNG.uniform(-math.pi, math.pi, size=100):
        psi = frames.heading_to_yaw(theta)
        body_forward_mj = np.array([math.cos(psi), math.sin(psi), 0.0])
        # habitat: heading theta rotates -z counter-clockwise about +y.
        forward_hab = np.array([-math.sin(theta), 0.0, -math.cos(theta)])
        np.testing.assert_allclose(
            frames.mujoco_to_habitat_position(body_forward_mj), forward_hab, atol=1e-12
        )


def test_quaternion_round_trip_and_rotation_agreement() -> None:
    for _ in range(200):
        q = RNG.normal(size=4)
        q /= np.linalg.norm(q)
        qm = frames.habitat_to_mujoco_quat(q)
        np.testing.assert_allclose(frames.mujoco_to_habitat_quat(qm), q, atol=1e-12)
        # Rotating a habitat vector then converting equals converting then rotating in MuJoCo.
        v = RNG.normal(size=3)
        mat_h = np.zeros(9)
        # habitat [x, y, z, w] is the same algebra as MuJoCo's [w, x, y, z] in habitat axes.
        mujoco.mju_quat2Mat(mat_h, np.array([q[3], q[0], q[1], q[2]]))
        mat_m = np.zeros(9)
        mujoco.mju_quat2Mat(mat_m, qm)
        lhs = frames.habitat_to_mujoco_position(mat_h.reshape(3, 3) @ v)
        rhs = mat_m.reshape(3, 3) @ frames.habitat_to_mujoco_position(v)
        np.testing.assert_allclose(lhs, rhs, atol=1e-12)


def test_yaw_quat_is_rotation_about_z() -> None:
    q = frames.yaw_to_mujoco_quat(math.pi / 2)
    np.testing.assert_allclose(q, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-12)


@pytest.mark.parametrize(
    "q",
    [
        [0.01, math.sin(0.3), 0.0, math.cos(0.3)],  # tilt about x
        [0.0, math.sin(0.3), 0.002, math.cos(0.3)],  # tilt about z
        [0.0, 0.0, 0.0, 2.0],  # not unit
        [0.0, 0.0, 0.0],  # wrong length
    ],
)
def test_non_yaw_or_malformed_rotation_rejected(q: list[float]) -> None:
    with pytest.raises(InvalidPose):
        frames.quat_to_heading(q)


def test_tiny_non_yaw_component_accepted() -> None:
    q = np.array([5e-4, math.sin(0.3), -5e-4, math.cos(0.3)])
    assert math.isclose(frames.quat_to_heading(q / np.linalg.norm(q)), 0.6, abs_tol=1e-3)
