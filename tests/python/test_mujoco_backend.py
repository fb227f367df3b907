"""The MuJoCo backend against hand-computed expectations, rendered for real through EGL.

The test room (conftest.room_xml) is a closed square with inner wall faces 2.0 m from the centre,
each wall a distinct colour, a 2.8 m ceiling and the agent's camera at 1.25 m.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import simbridge
from conftest import (
    CEILING_HEIGHT_M,
    CEILING_RGB,
    FLOOR_RGB,
    HALF_ROOM_M,
    WALL_COLOURS,
    make_config,
    room_xml,
    write_scene,
)
from simbridge import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, InvalidPose, SceneError, frames

CAMERA_M = 1.25
RADIUS_M = 0.1
#: Wall hit by a ray at habitat heading a (counter-clockwise from -z), by quadrant.
WALL_BY_QUADRANT = ["minus_z", "minus_x", "plus_z", "plus_x"]


def yaw_quat(deg: float) -> list[float]:
    return [float(v) for v in frames.heading_to_quat(math.radians(deg))]


def panorama(b: simbridge.Backend) -> tuple[np.ndarray, np.ndarray]:
    c = b.config
    rgb = np.zeros((12, c.rgb_height, c.rgb_width, 3), np.uint8)
    depth = np.zeros((12, c.depth_height, c.depth_width), np.float32)
    b.render_panorama(rgb, depth)
    return rgb, depth


def expected_wall_depth(view_heading_deg: float, u: float, half: float = HALF_ROOM_M) -> float:
    """z-depth of the pixel at normalised horizontal image coordinate ``u`` (tan of the angle
    right of the optical axis), from the room centre, against the wall the centre ray hits.

    With the wall normal n, the optical axis f at angle a from n and the right vector r:
    ray = f + u r, f.n = cos a, r.n = sin a, so z = half / (cos a + u sin a) (a folded to the
    nearest wall, in (-45, 45] degrees).
    """
    a = math.radians((view_heading_deg + 45.0) % 90.0 - 45.0)
    return half / (math.cos(a) + u * math.sin(a))


def dominant_colour(px: np.ndarray) -> tuple[float, float, float]:
    """Binarise a pixel's channels relative to its brightest channel."""
    p = px.astype(float)
    return tuple(1.0 if v > 0.6 * p.max() else 0.0 for v in p)


# ---------------------------------------------------------------- depth and colour


def test_centre_depth_and_colour_of_every_view(backend: simbridge.Backend) -> None:
    backend.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))
    rgb, depth = panorama(backend)
    mid = 32  # 65 px: pixel 32's centre is on the optical axis
    for i in range(12):
        view = 30.0 * i
        want = expected_wall_depth(view, 0.0)
        assert abs(depth[i, mid, mid] - want) < 0.02, (i, depth[i, mid, mid], want)
        wall = WALL_BY_QUADRANT[int(((view + 45.0) % 360.0) // 90.0)]
        assert dominant_colour(rgb[i, mid, mid]) == WALL_COLOURS[wall], (i, rgb[i, mid, mid])


def test_depth_is_z_depth_with_the_configured_hfov(backend: simbridge.Backend) -> None:
    """Off-axis pixels: a perpendicular wall has constant z-depth (not ray length), a slanted
    one follows the pinhole model with f = W / (2 tan(HFOV / 2))."""
    backend.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))
    _, depth = panorama(backend)
    mid, half_w = 32, 65 / 2
    for col in (8, 20, 44, 56):
        u = (col + 0.5 - half_w) / half_w  # tan(45 deg) = 1
        # View 0 faces its wall: z-depth is 2.0 m across the row.
        assert abs(depth[0, mid, col] - 2.0) < 0.02
        # View 1 (30 deg left): only the right half of the image sees the -z wall.
        if u >= 0:
            assert abs(depth[1, mid, col] - expected_wall_depth(30.0, u)) < 0.02, col
    # Bottom row sees the floor, top row the ceiling (row 0 is the top).
    v = (64 + 0.5 - half_w) / half_w
    assert abs(depth[0, 64, mid] - CAMERA_M / v) < 0.02
    assert abs(depth[0, 0, mid] - (CEILING_HEIGHT_M - CAMERA_M) / v) < 0.02


def test_rgb_rows_top_is_ceiling_bottom_is_floor(backend: simbridge.Backend) -> None:
    backend.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))
    rgb, _ = panorama(backend)
    assert dominant_colour(rgb[0, 0, 32]) == dominant_colour(np.array(CEILING_RGB) * 255)
    assert dominant_colour(rgb[0, 64, 32]) == dominant_colour(np.array(FLOOR_RGB) * 255)


def test_depth_is_clipped(room_dir: Path) -> None:
    with simbridge.make_backend("mujoco", make_config(depth_max_m=1.5)) as b:
        b.load_scene(str(room_dir))
        b.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))
        _, depth = panorama(b)
    assert depth.max() <= 1.5
    assert depth.min() >= 0.0
    assert depth[0, 32, 32] == pytest.approx(1.5)


def test_rgb_and_depth_of_different_sizes(room_dir: Path) -> None:
    cfg = make_config(rgb_height=49, rgb_width=65, depth_height=33, depth_width=65)
    with simbridge.make_backend("mujoco", cfg) as b:
        b.load_scene(str(room_dir))
        b.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))
        rgb, depth = panorama(b)
    assert rgb.shape == (12, 49, 65, 3) and depth.shape == (12, 33, 65)
    # The HFOV holds for a non-square image: same pinhole model along the row.
    for col in (32, 44, 60):
        u = (col + 0.5 - 32.5) / 32.5
        assert abs(depth[1, 16, col] - expected_wall_depth(30.0, u)) < 0.02, col
    assert dominant_colour(rgb[0, 24, 32]) == WALL_COLOURS["minus_z"]


def test_panorama_buffers_are_checked(backend: simbridge.Backend) -> None:
    backend.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))
    good_rgb = np.zeros((12, 65, 65, 3), np.uint8)
    good_depth = np.zeros((12, 65, 65), np.float32)
    with pytest.raises(ValueError, match="rgb_out"):
        backend.render_panorama(np.zeros((12, 64, 65, 3), np.uint8), good_depth)
    with pytest.raises(ValueError, match="depth_out"):
        backend.render_panorama(good_rgb, np.zeros((12, 65, 65), np.float64))
    with pytest.raises(ValueError, match="C-contiguous"):
        backend.render_panorama(good_rgb, np.zeros((12, 65, 130), np.float32)[:, :, ::2])


# ------------------------------------------------------------------------ turning


def test_full_turn_restores_the_panorama(backend: simbridge.Backend) -> None:
    backend.set_pose([0.3, 0.0, -0.2], yaw_quat(10.0))
    rgb0, depth0 = panorama(backend)
    for _ in range(24):
        assert backend.step(TURN_LEFT) is False
    rgb1, depth1 = panorama(backend)
    assert np.abs(rgb1.astype(int) - rgb0.astype(int)).max() <= 1
    np.testing.assert_allclose(depth1, depth0, atol=1e-3)
    _, q = backend.get_pose()
    assert frames.quat_to_heading(q) == pytest.approx(math.radians(10.0), abs=1e-9)


def test_full_turn_with_30_degree_turns(room_dir: Path) -> None:
    with simbridge.make_backend("mujoco", make_config(turn_angle_deg=30.0)) as b:
        b.load_scene(str(room_dir))
        b.set_pose([0.3, 0.0, -0.2], yaw_quat(0.0))
        rgb0, _ = panorama(b)
        for _ in range(12):
            b.step(TURN_RIGHT)
        rgb1, _ = panorama(b)
    assert np.abs(rgb1.astype(int) - rgb0.astype(int)).max() <= 1


def test_turning_left_30_degrees_shifts_views_by_one(backend: simbridge.Backend) -> None:
    """View i + 1 looks where view i looks after the agent turns 30 deg counter-clockwise."""
    backend.set_pose([0.3, 0.0, -0.2], yaw_quat(0.0))
    rgb0, depth0 = panorama(backend)
    backend.step(TURN_LEFT)
    backend.step(TURN_LEFT)
    rgb1, depth1 = panorama(backend)
    diff = np.abs(rgb1.astype(int) - np.roll(rgb0, -1, axis=0).astype(int))
    assert diff.mean() < 0.5 and diff.max() <= 2
    np.testing.assert_allclose(depth1, np.roll(depth0, -1, axis=0), atol=1e-3)


# ---------------------------------------------------------------------- collision


def test_forward_into_a_wall_stops_at_the_wall(backend: simbridge.Backend) -> None:
    backend.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))  # facing the -z wall, 2.0 m away
    flags = [backend.step(FORWARD) for _ in range(12)]
    (x, y, z), _ = backend.get_pose()
    assert flags[:7] == [False] * 7  # 7 * 0.25 = 1.75 m < 1.9 m
    assert flags[-1] is True
    gap = z + HALF_ROOM_M  # distance from the agent centre to the wall face
    assert gap >= RADIUS_M - 1e-3
    assert gap <= RADIUS_M + 0.01  # it got right up to the wall
    assert abs(x) < 1e-6 and y == 0.0


def test_forward_at_45_degrees_slides_along_the_wall(backend: simbridge.Backend) -> None:
    backend.set_pose([0.0, 0.0, -1.85], yaw_quat(45.0))  # heading between -z and -x
    collided = backend.step(FORWARD)
    (x, _, z), _ = backend.get_pose()
    assert collided is True
    # Free motion would end at z = -1.85 - 0.177 = -2.027, inside the wall: it stops at the
    # wall (centre one radius from the face) ...
    assert z + HALF_ROOM_M >= RADIUS_M - 1e-3
    assert z + HALF_ROOM_M <= RADIUS_M + 0.01
    # ... and keeps the motion along the wall (the tangential part of the step).
    assert x == pytest.approx(-0.25 * math.sin(math.radians(45.0)), abs=2e-3)
    # Next steps slide along the wall the whole way.
    for _ in range(3):
        assert backend.step(FORWARD) is True
    (x2, _, z2), _ = backend.get_pose()
    assert x2 == pytest.approx(x - 3 * 0.25 * math.sin(math.radians(45.0)), abs=5e-3)
    assert z2 + HALF_ROOM_M >= RADIUS_M - 1e-3


def test_random_walks_never_enter_walls_or_corners(backend: simbridge.Backend) -> None:
    """Straight into a corner and random headings: every pose reached is a valid pose."""
    rng = np.random.default_rng(3)
    starts = [(0.0, 45.0)] + [
        (float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-180, 180))) for _ in range(5)
    ]
    for x0, heading in starts:
        backend.set_pose([x0, 0.0, 0.0], yaw_quat(heading))
        for _ in range(14):
            backend.step(FORWARD)
            pos, rot = backend.get_pose()
            backend.set_pose(pos, rot)  # raises InvalidPose if the agent penetrates anything
            assert max(abs(pos[0]), abs(pos[2])) <= HALF_ROOM_M - RADIUS_M + 1e-3
    # The first walk ran into the (-x, -z) corner and stopped there.
    backend.set_pose([0.0, 0.0, 0.0], yaw_quat(45.0))
    for _ in range(14):
        backend.step(FORWARD)
    pos, _ = backend.get_pose()
    corner = -(HALF_ROOM_M - RADIUS_M)
    assert pos[0] == pytest.approx(corner, abs=0.01) and pos[2] == pytest.approx(corner, abs=0.01)


def test_stop_and_turns_never_move_the_agent(backend: simbridge.Backend) -> None:
    backend.set_pose([0.0, 0.0, -1.9], yaw_quat(0.0))  # touching the wall
    before, _ = backend.get_pose()
    assert backend.step(STOP) is False
    assert backend.step(TURN_LEFT) is False
    assert backend.step(TURN_RIGHT) is False
    after, _ = backend.get_pose()
    assert after == before
    with pytest.raises(ValueError, match="action"):
        backend.step(7)


def test_set_pose_inside_a_wall_is_rejected(backend: simbridge.Backend) -> None:
    backend.set_pose([0.5, 0.0, 0.5], yaw_quat(90.0))
    with pytest.raises(InvalidPose, match=r"-1\.95"):
        backend.set_pose([0.0, 0.0, -1.95], yaw_quat(0.0))
    pos, rot = backend.get_pose()  # unchanged
    assert pos == pytest.approx([0.5, 0.0, 0.5])
    assert frames.quat_to_heading(rot) == pytest.approx(math.pi / 2)


def test_set_pose_rejects_a_tilted_rotation(backend: simbridge.Backend) -> None:
    with pytest.raises(InvalidPose, match="yaw"):
        backend.set_pose([0.0, 0.0, 0.0], [0.1, 0.0, 0.0, math.sqrt(0.99)])


def test_pose_round_trip(backend: simbridge.Backend) -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        p = [float(rng.uniform(-1.5, 1.5)), 0.0, float(rng.uniform(-1.5, 1.5))]
        theta = float(rng.uniform(-math.pi, math.pi))
        backend.set_pose(p, list(frames.heading_to_quat(theta)))
        pos, rot = backend.get_pose()
        assert pos == pytest.approx(p, abs=1e-12)
        assert frames.quat_to_heading(rot) == pytest.approx(theta, abs=1e-9)


def test_forward_moves_along_the_heading(backend: simbridge.Backend) -> None:
    backend.set_pose([0.0, 0.0, 0.0], yaw_quat(90.0))  # heading 90 deg looks along -x
    assert backend.step(FORWARD) is False
    pos, _ = backend.get_pose()
    assert pos == pytest.approx([-0.25, 0.0, 0.0], abs=1e-9)


# ------------------------------------------------------------------ scene errors


def test_missing_scene_dir_is_named(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_scene"
    with simbridge.make_backend("mujoco", make_config()) as b:
        with pytest.raises(SceneError, match="no_such_scene"):
            b.load_scene(str(missing))
        (tmp_path / "empty").mkdir()
        with pytest.raises(SceneError, match=r"empty.*house\.xml"):
            b.load_scene(str(tmp_path / "empty"))
        bad = write_scene(tmp_path, "<mujoco><worldbody><geom type='nope'/></worldbody></mujoco>")
        with pytest.raises(SceneError, match="house.xml"):
            b.load_scene(str(bad))


@pytest.mark.parametrize(
    ("xml", "want"),
    [
        # MuJoCo's messages span lines; the error is one line with the line number first
        (
            "<mujoco>\n  <worldbody>\n    <geom type='boxx' size='1 1 1'/>\n  </worldbody>\n"
            "</mujoco>\n",
            ": line 3: XML Error: invalid keyword: 'boxx'; Element 'geom'",
        ),
        (
            "<mujoco>\n  <worldbody>\n    <geom type='box' size='1 1 1'\n  </worldbody>\n"
            "</mujoco>\n",
            ": line 3: XML parse error 6: Error=XML_ERROR_PARSING_ELEMENT",
        ),
    ],
)
def test_a_broken_house_xml_is_one_line_with_file_and_line(
    tmp_path: Path, xml: str, want: str
) -> None:
    bad = write_scene(tmp_path, xml)
    with simbridge.make_backend("mujoco", make_config()) as b:
        with pytest.raises(SceneError) as err:
            b.load_scene(str(bad))
    msg = str(err.value)
    assert msg.startswith(f"cannot parse {bad / 'house.xml'}{want}"), msg
    assert "\n" not in msg


def test_reloading_scenes_reuses_the_backend(tmp_path: Path) -> None:
    small = write_scene(tmp_path, room_xml(half=1.0), name="small")
    big = write_scene(tmp_path, room_xml(half=2.0), name="big")
    with simbridge.make_backend("mujoco", make_config()) as b:
        for scene, half in ((small, 1.0), (big, 2.0), (small, 1.0)):
            b.load_scene(str(scene))
            b.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))
            _, depth = panorama(b)
            assert abs(depth[0, 32, 32] - half) < 0.02


# --------------------------------------------------------------------- top-down


def test_topdown_maps_walls_to_their_pixels(backend: simbridge.Backend) -> None:
    backend.set_pose([0.0, 0.0, 0.0], yaw_quat(0.0))
    img, meta = backend.render_topdown(88)
    mpp = meta["metres_per_pixel"]
    assert img.dtype == np.uint8 and img.shape == (88, 88, 3)  # the room is square
    assert mpp == pytest.approx(2 * (HALF_ROOM_M + 0.2) / 88)

    def pixel(x: float, z: float) -> np.ndarray:
        col = int((x - meta["x_min"]) / mpp)
        row = int((z - meta["z_min"]) / mpp)
        return img[row, col]

    wall_mid = HALF_ROOM_M + 0.1
    assert dominant_colour(pixel(0.0, -wall_mid)) == WALL_COLOURS["minus_z"]
    assert dominant_colour(pixel(0.0, wall_mid)) == WALL_COLOURS["plus_z"]
    assert dominant_colour(pixel(-wall_mid, 0.0)) == WALL_COLOURS["minus_x"]
    assert dominant_colour(pixel(wall_mid, 0.0)) == WALL_COLOURS["plus_x"]
    # Ceiling and agent are hidden: the centre shows the floor.
    centre = pixel(0.0, 0.0)
    assert dominant_colour(centre) == dominant_colour(np.array(FLOOR_RGB) * 255)
    assert dominant_colour(centre) != dominant_colour(np.array(CEILING_RGB) * 255)


def test_topdown_larger_than_the_offscreen_buffer(backend: simbridge.Backend) -> None:
    img, meta = backend.render_topdown(300)
    assert img.shape == (300, 300, 3)
    assert meta["metres_per_pixel"] == pytest.approx(4.4 / 300)


# ------------------------------------------------------------------ determinism


def test_two_backends_render_identical_pixels(room_dir: Path) -> None:
    out = []
    backends = [simbridge.make_backend("mujoco", make_config()) for _ in range(2)]
    try:
        for b in backends:
            b.load_scene(str(room_dir))
        for b in backends:  # interleaved on purpose: each backend owns its GL context
            b.set_pose([0.4, 0.0, 0.7], yaw_quat(37.0))
            out.append(panorama(b))
    finally:
        for b in backends:
            b.close()
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])


def test_closing_a_backend_mid_render_leaves_the_rendering_one_alone(
    room_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A backend dropped on another thread is finalised (closed) wherever Python next runs its
    decref or its cycle collector: possibly on a thread in the middle of another backend's render.
    Closing must hand that thread its current GL context back, or the rest of the render draws and
    reads with no context at all."""
    import mujoco

    a, b = (simbridge.make_backend("mujoco", make_config()) for _ in range(2))
    try:
        for x in (a, b):
            x.load_scene(str(room_dir))
        a.set_pose([0.4, 0.0, 0.7], yaw_quat(37.0))
        want = panorama(a)
        real_render = mujoco.mjr_render
        closed = []

        def render_then_close_b(*args: object) -> None:
            real_render(*args)
            if not closed:
                closed.append(True)
                b.close()

        monkeypatch.setattr(mujoco, "mjr_render", render_then_close_b)
        got = panorama(a)
        assert closed
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    finally:
        a.close()
        b.close()


def test_closed_backend_refuses_calls(room_dir: Path) -> None:
    b = simbridge.make_backend("mujoco", make_config())
    b.load_scene(str(room_dir))
    assert b.has_navigation() is False
    with pytest.raises(NotImplementedError, match="occupancy grid"):
        b.geodesic_distance([0, 0, 0], [1, 0, 0])
    b.close()
    b.close()  # idempotent
    with pytest.raises(simbridge.BridgeError, match="closed"):
        b.get_pose()
