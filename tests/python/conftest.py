"""Shared fixtures: a backend config and inline MJCF scenes written to ``tmp_path``."""

from __future__ import annotations

import os
from pathlib import Path

# mujoco reads MUJOCO_GL at its first import; a test module may import mujoco before simbridge.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

#: Inner wall faces are this far from the room centre (habitat and MuJoCo origin).
HALF_ROOM_M = 2.0
WALL_THICKNESS_M = 0.2
CEILING_HEIGHT_M = 2.8

#: Wall colours (MuJoCo rgba) and where they are, in habitat terms.
WALL_COLOURS = {
    "minus_z": (0.0, 0.0, 1.0),  # habitat -z = MuJoCo +Y: straight ahead at heading 0 (blue)
    "minus_x": (0.0, 1.0, 0.0),  # habitat -x = MuJoCo -X: to the left at heading 0 (green)
    "plus_z": (1.0, 1.0, 0.0),  # habitat +z = MuJoCo -Y: behind (yellow)
    "plus_x": (1.0, 0.0, 0.0),  # habitat +x = MuJoCo +X: to the right (red)
}
FLOOR_RGB = (0.6, 0.4, 0.2)
CEILING_RGB = (0.1, 0.9, 0.9)
AGENT_COLOUR_CHECK = (1.0, 0.0, 1.0)


def room_xml(half: float = HALF_ROOM_M) -> str:
    """A closed square room centred at the origin; inner wall faces at +-``half``."""
    t = WALL_THICKNESS_M
    c = half + t / 2  # wall centre
    span = half + t  # half length of a wall
    hz = CEILING_HEIGHT_M / 2

    def rgba(c3: tuple[float, float, float]) -> str:
        return f"{c3[0]} {c3[1]} {c3[2]} 1"

    obstacle = 'contype="0" conaffinity="2"'
    walls = {
        "minus_z": (f"0 {c} {hz}", f"{span} {t / 2} {hz}"),
        "plus_z": (f"0 {-c} {hz}", f"{span} {t / 2} {hz}"),
        "minus_x": (f"{-c} 0 {hz}", f"{t / 2} {span} {hz}"),
        "plus_x": (f"{c} 0 {hz}", f"{t / 2} {span} {hz}"),
    }
    wall_geoms = "\n".join(
        f'    <geom name="wall_{k}" type="box" pos="{p}" size="{s}" '
        f'rgba="{rgba(WALL_COLOURS[k])}" {obstacle}/>'
        for k, (p, s) in walls.items()
    )
    return f"""<mujoco model="test_room">
  <visual>
    <headlight ambient="0.6 0.6 0.6" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <worldbody>
    <geom name="floor" type="box" pos="0 0 -0.01" size="{span} {span} 0.01"
          rgba="{rgba(FLOOR_RGB)}" contype="0" conaffinity="0"/>
    <geom name="ceiling" type="box" pos="0 0 {CEILING_HEIGHT_M + 0.01}"
          size="{span} {span} 0.01" rgba="{rgba(CEILING_RGB)}" contype="0" conaffinity="0"
          group="3"/>
{wall_geoms}
  </worldbody>
</mujoco>
"""


def write_scene(root: Path, xml: str, name: str = "scene") -> Path:
    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "house.xml").write_text(xml)
    return d


def make_config(**overrides: object) -> dict:
    cfg = {
        "rgb_height": 65,
        "rgb_width": 65,
        "depth_height": 65,
        "depth_width": 65,
        "hfov_deg": 90.0,
        "camera_height_m": 1.25,
        "agent_radius_m": 0.1,
        "agent_height_m": 1.5,
        "forward_step_m": 0.25,
        "turn_angle_deg": 15.0,
        "depth_max_m": 10.0,
        "follower_goal_radius_m": 0.25,
    }
    cfg.update(overrides)
    return cfg


@pytest.fixture
def room_dir(tmp_path: Path) -> Path:
    return write_scene(tmp_path, room_xml())


@pytest.fixture
def backend(room_dir: Path):
    import simbridge

    b = simbridge.make_backend("mujoco", make_config())
    b.load_scene(str(room_dir))
    yield b
    b.close()
