"""MuJoCo backend: procedural houses (``house.xml``) rendered offscreen through EGL.

The scene file holds no agent; :meth:`MujocoBackend.load_scene` adds one (docs/BRIDGE.md,
"Collision and sliding"): a body on two slide joints (X, Y) and a hinge (Z) carrying a collision
cylinder (geom group 4, never rendered) and the twelve panorama cameras ``view_00 .. view_11``.
Poses cross the boundary in the habitat frame and are converted with :mod:`simbridge.frames`.

Rendering uses MuJoCo's low-level API: one ``GLContext`` per backend (reused across scenes), one
``MjrContext``/``MjvScene`` per scene, and each view is rendered once with RGB and depth read back
from the same render when their sizes are equal.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path

#: mujoco picks its GL platform from MUJOCO_GL at its first import; too late if already imported.
_MUJOCO_PREIMPORTED = "mujoco" in sys.modules
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402  (MUJOCO_GL must be set before the import)
import numpy as np  # noqa: E402

from . import frames  # noqa: E402
from .backend import (  # noqa: E402
    FORWARD,
    NUM_VIEWS,
    STOP,
    TURN_LEFT,
    VIEW_STEP_DEG,
    Backend,
    BackendConfig,
    Position,
    Rotation,
    check_action,
)
from .errors import BackendUnavailable, BridgeError, InvalidPose, SceneError  # noqa: E402

SCENE_FILE = "house.xml"

AGENT_BODY = "stb_agent"
AGENT_GEOM = "stb_agent_cylinder"
AGENT_JOINTS = ("stb_agent_x", "stb_agent_y", "stb_agent_yaw")
TOPDOWN_CAMERA = "stb_topdown"
VIEW_CAMERAS = tuple(f"view_{i:02d}" for i in range(NUM_VIEWS))

#: The agent cylinder's bottom is this far above the floor (BRIDGE.md), so rugs never block it.
AGENT_BASE_CLEARANCE_M = 0.05
#: contype/conaffinity bits: the agent collides with obstacles (conaffinity 2) and nothing else.
AGENT_CONTYPE = 2
AGENT_GROUP = 4
CEILING_GROUP = 3

#: FORWARD is split into sub-steps of at most this length (no tunnelling through thin walls).
SUBSTEP_M = 0.025
#: A contact deeper than this is a penetration.
PENETRATION_TOL_M = 1e-4
#: Bisection iterations when a sub-step is blocked (2.5 cm / 2^8 ~ 0.1 mm).
BISECT_ITERS = 8

#: Absolute near clipping plane (walls as close as 1 cm render correctly).
ZNEAR_M = 0.01
#: Multisample anti-aliasing of the offscreen buffer (0 = off; depth stays exact at edges).
OFFSCREEN_SAMPLES = 0
#: Smallest offscreen buffer side; top-down renders grow the buffer when they need more.
MIN_BUFFER_PX = 64
#: Top-down camera height above the highest geom, metres.
TOPDOWN_CLEARANCE_M = 1.0

_CAT_ALL = mujoco.mjtCatBit.mjCAT_ALL.value

#: Set (to anything) to make :meth:`MujocoBackend.load_scene` print on stdout, from Python and
#: straight onto fd 1, as habitat-sim's Magnum does when its GL context starts: the check that
#: no backend output can reach the `eval --workers` protocol (docs/BRIDGE.md, "Standard output").
STDOUT_TEST_VAR = "SIMBRIDGE_TEST_STDOUT"

_GL_HINT = (
    "MuJoCo could not create an offscreen OpenGL context. Install an EGL driver (e.g. "
    "`apt-get install libegl1 libgl1-mesa-dri` for Mesa's software renderer, or an NVIDIA "
    "driver), or set MUJOCO_GL=osmesa with libosmesa6 installed. MUJOCO_GL is read when mujoco "
    "is first imported: import simbridge before mujoco or export MUJOCO_GL=egl"
)


def _camera_quat(yaw_rad: float) -> np.ndarray:
    """Quaternion of a level camera looking along body direction (cos a, sin a, 0).

    A MuJoCo camera looks along its local -Z with +Y up: x_cam = right, y_cam = +Z (up).
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    x_cam = np.array([s, -c, 0.0])
    y_cam = np.array([0.0, 0.0, 1.0])
    z_cam = np.cross(x_cam, y_cam)
    mat = np.stack([x_cam, y_cam, z_cam], axis=1)  # columns are the camera axes
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.reshape(-1))
    return q


class MujocoBackend(Backend):
    """The bridge's MuJoCo backend; see the module docstring and docs/BRIDGE.md."""

    def __init__(self, config: BackendConfig) -> None:
        super().__init__(config)
        self._model: mujoco.MjModel | None = None
        self._data: mujoco.MjData | None = None
        self._con: mujoco.MjrContext | None = None
        self._scn: mujoco.MjvScene | None = None
        self._scene_dir: Path | None = None
        self._closed = False
        self._buf_w = max(config.rgb_width, config.depth_width, MIN_BUFFER_PX)
        self._buf_h = max(config.rgb_height, config.depth_height, MIN_BUFFER_PX)
        gl_module = getattr(mujoco.GLContext, "__module__", "")
        if gl_module.endswith("glfw") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            why = (
                "mujoco was imported before simbridge could set MUJOCO_GL=egl"
                if _MUJOCO_PREIMPORTED
                else f"MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}"
            )
            raise BackendUnavailable(f"{_GL_HINT} ({why}; it chose GLFW, which needs a display)")
        try:
            self._gl = mujoco.GLContext(self._buf_w, self._buf_h)
            self._gl.make_current()
        except Exception as e:  # the GL backends raise assorted error types
            raise BackendUnavailable(f"{_GL_HINT} ({type(e).__name__}: {e})") from e

        # Pose in MuJoCo's frame: body X, Y (slide joints), floor height Z, yaw psi.
        self._xy = np.zeros(2)
        self._floor_z = 0.0
        self._yaw = frames.heading_to_yaw(0.0)

        self._opt_pano = mujoco.MjvOption()
        self._opt_top = mujoco.MjvOption()
        for opt, hidden in (
            (self._opt_pano, {AGENT_GROUP}),
            (self._opt_top, {AGENT_GROUP, CEILING_GROUP}),
        ):
            for g in range(len(opt.geomgroup)):
                opt.geomgroup[g] = 0 if g in hidden else 1
            opt.sitegroup[:] = 0
            opt.jointgroup[:] = 0
            opt.tendongroup[:] = 0
            opt.actuatorgroup[:] = 0

    # ------------------------------------------------------------------ scene

    def load_scene(self, path: str) -> None:
        self._check_open()
        if os.environ.get(STDOUT_TEST_VAR):
            print(f"Renderer: simbridge ({STDOUT_TEST_VAR}, loading {path})", flush=True)
            os.write(1, f"OpenGL version: simbridge ({STDOUT_TEST_VAR})\n".encode())
        scene_dir = Path(path)
        if not scene_dir.is_dir():
            raise SceneError(f"scene directory {str(scene_dir)!r} does not exist")
        xml = scene_dir / SCENE_FILE
        if not xml.is_file():
            raise SceneError(f"scene file {str(xml)!r} does not exist")
        try:
            spec = mujoco.MjSpec.from_file(str(xml))
        except Exception as e:
            raise SceneError(f"cannot parse {mujoco_error_line(xml, e)}") from e
        if spec.body(AGENT_BODY) is not None:
            raise SceneError(f"{str(xml)!r} already has a body named {AGENT_BODY!r}")
        self._add_agent(spec)
        spec.visual.global_.offwidth = self._buf_w
        spec.visual.global_.offheight = self._buf_h
        spec.visual.quality.offsamples = OFFSCREEN_SAMPLES
        try:
            model = spec.compile()
        except Exception as e:
            raise SceneError(
                f"cannot compile {mujoco_error_line(xml, e)} (with the agent added)"
            ) from e

        # Collision queries only: make sure contacts are on whatever the file says.
        model.opt.disableflags &= ~int(
            mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
        )
        model.vis.map.znear = ZNEAR_M / model.stat.extent
        far_needed = 2.0 * (self.config.depth_max_m + model.stat.extent)
        model.vis.map.zfar = max(model.vis.map.zfar, far_needed / model.stat.extent)

        data = mujoco.MjData(model)
        agent_body = model.body(AGENT_BODY).id
        bounds = _scene_bounds(model, data, agent_body, xml)

        # Swap scenes: the GL context stays, the per-scene render context is rebuilt.
        self._free_render_context()
        self._model = None
        self._gl.make_current()
        try:
            con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50.value)
        except mujoco.FatalError as e:
            raise BackendUnavailable(
                f"{_GL_HINT} (GL context {type(self._gl).__module__}: {e})"
            ) from e
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, con)
        con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        scn = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom + 100))
        for flag in (
            mujoco.mjtRndFlag.mjRND_SHADOW,
            mujoco.mjtRndFlag.mjRND_REFLECTION,
            mujoco.mjtRndFlag.mjRND_SKYBOX,
            mujoco.mjtRndFlag.mjRND_FOG,
            mujoco.mjtRndFlag.mjRND_HAZE,
        ):
            scn.flags[flag] = 0

        self._con, self._scn = con, scn
        self._model, self._data = model, data
        self._agent_body = agent_body
        self._agent_geom = model.geom(AGENT_GEOM).id
        self._view_cams = [model.camera(n).id for n in VIEW_CAMERAS]
        self._top_cam = model.camera(TOPDOWN_CAMERA).id
        self._bounds = bounds
        self._scene_dir = scene_dir
        self._cams = []
        for cid in [*self._view_cams, self._top_cam]:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = cid
            self._cams.append(cam)

        self._xy[:] = 0.0
        self._floor_z = 0.0
        self._yaw = frames.heading_to_yaw(0.0)
        self._sync()

    def _add_agent(self, spec: mujoco.MjSpec) -> None:
        c = self.config
        body = spec.worldbody.add_body(name=AGENT_BODY, pos=[0.0, 0.0, 0.0])
        for name, jtype, axis in (
            (AGENT_JOINTS[0], mujoco.mjtJoint.mjJNT_SLIDE, [1.0, 0.0, 0.0]),
            (AGENT_JOINTS[1], mujoco.mjtJoint.mjJNT_SLIDE, [0.0, 1.0, 0.0]),
            (AGENT_JOINTS[2], mujoco.mjtJoint.mjJNT_HINGE, [0.0, 0.0, 1.0]),
        ):
            body.add_joint(name=name, type=jtype, axis=axis)
        body.add_geom(
            name=AGENT_GEOM,
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[c.agent_radius_m, c.agent_height_m / 2.0, 0.0],
            pos=[0.0, 0.0, AGENT_BASE_CLEARANCE_M + c.agent_height_m / 2.0],
            contype=AGENT_CONTYPE,
            conaffinity=0,
            group=AGENT_GROUP,
            margin=0.0,
            gap=0.0,
            rgba=[0.2, 0.2, 0.8, 1.0],
        )
        fovy = math.degrees(c.vfov_rad(c.rgb_height, c.rgb_width))
        for i, name in enumerate(VIEW_CAMERAS):
            body.add_camera(
                name=name,
                pos=[0.0, 0.0, c.camera_height_m],
                quat=_camera_quat(math.radians(VIEW_STEP_DEG * i)),
                fovy=fovy,
            )
        spec.worldbody.add_camera(
            name=TOPDOWN_CAMERA,
            pos=[0.0, 0.0, 10.0],
            quat=[1.0, 0.0, 0.0, 0.0],
            proj=mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC,
            fovy=10.0,
        )

    # ------------------------------------------------------------------- pose

    def _sync(self) -> None:
        """Write the pose into qpos and update positions of bodies and cameras."""
        m, d = self._model, self._data
        m.body_pos[self._agent_body][2] = self._floor_z
        d.qpos[:3] = (self._xy[0], self._xy[1], self._yaw)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)

    def _penetrations(self, xy: np.ndarray) -> list[tuple[float, np.ndarray, int]]:
        """Contacts of the agent at ``xy`` (current yaw/floor) deeper than the tolerance:
        ``(dist, normal[3], other geom id)``, deepest first."""
        m, d = self._model, self._data
        m.body_pos[self._agent_body][2] = self._floor_z
        d.qpos[:3] = (xy[0], xy[1], self._yaw)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        out = []
        if d.ncon:
            con = d.contact
            geoms = np.asarray(con.geom)
            dists = np.asarray(con.dist)
            normals = np.asarray(con.frame)[:, :3]
            for k in range(d.ncon):
                g1, g2 = int(geoms[k, 0]), int(geoms[k, 1])
                if self._agent_geom not in (g1, g2) or dists[k] >= -PENETRATION_TOL_M:
                    continue
                out.append(
                    (float(dists[k]), normals[k].copy(), g2 if g1 == self._agent_geom else g1)
                )
        out.sort(key=lambda t: t[0])
        return out

    def _free(self, xy: np.ndarray) -> bool:
        return not self._penetrations(xy)

    def set_pose(self, position: Position, rotation: Rotation) -> None:
        self._check_scene()
        theta = frames.quat_to_heading(rotation)
        p = frames.habitat_to_mujoco_position(position)
        saved = (self._xy.copy(), self._floor_z, self._yaw)
        self._floor_z, self._yaw = float(p[2]), frames.heading_to_yaw(theta)
        hits = self._penetrations(p[:2])
        if hits:
            self._xy, self._floor_z, self._yaw = saved
            self._sync()
            names = sorted({self._geom_name(g) for _, _, g in hits})
            raise InvalidPose(
                f"agent at habitat position {[float(v) for v in position]} collides with "
                f"{names} (penetration {-hits[0][0]:.4f} m)"
            )
        self._xy = p[:2].copy()
        self._sync()

    def _geom_name(self, g: int) -> str:
        name = mujoco.mj_id2name(self._model, mujoco.mjtObj.mjOBJ_GEOM, g)
        return name if name else f"geom #{g}"

    def get_pose(self) -> tuple[list[float], list[float]]:
        self._check_scene()
        p = frames.mujoco_to_habitat_position([self._xy[0], self._xy[1], self._floor_z])
        q = frames.heading_to_quat(frames.yaw_to_heading(self._yaw))
        return [float(v) for v in p], [float(v) for v in q]

    # ------------------------------------------------------------------ actions

    def step(self, action: int) -> bool:
        self._check_scene()
        a = check_action(action)
        if a == STOP:
            return False
        if a == FORWARD:
            return self._forward()
        sign = 1.0 if a == TURN_LEFT else -1.0
        self._yaw = frames.wrap_angle(self._yaw + sign * math.radians(self.config.turn_angle_deg))
        self._sync()
        return False

    def _forward(self) -> bool:
        step = self.config.forward_step_m
        n = max(1, math.ceil(step / SUBSTEP_M - 1e-9))
        delta = np.array([math.cos(self._yaw), math.sin(self._yaw)]) * (step / n)
        pos = self._xy.copy()
        collided = False
        for _ in range(n):
            new, blocked = self._substep(pos, delta)
            collided |= blocked
            moved = float(np.linalg.norm(new - pos))
            pos = new
            if blocked and moved < 1e-6:
                break  # stuck: later sub-steps would be blocked the same way
        self._xy = pos
        self._sync()
        return collided

    def _advance(self, pos: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Furthest free point along ``pos + t * delta`` (t in [0, 1]) by bisection, assuming
        ``pos`` is free and ``pos + delta`` is not; returns (free point, first blocked point)."""
        lo, hi = 0.0, 1.0
        for _ in range(BISECT_ITERS):
            mid = 0.5 * (lo + hi)
            if self._free(pos + mid * delta):
                lo = mid
            else:
                hi = mid
        return pos + lo * delta, pos + hi * delta

    def _substep(self, pos: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, bool]:
        """One sub-step with sliding: move as far as free, then slide the remainder along the
        tangent plane of the obstacle(s) hit. Returns (new position, blocked)."""
        target = pos + delta
        hits = self._penetrations(target)
        if not hits:
            return target, False
        free_pt, blocked_pt = self._advance(pos, delta)
        hits = self._penetrations(blocked_pt) or hits
        rem = target - free_pt
        for _, normal, _ in hits:
            n = normal[:2]
            norm = float(np.linalg.norm(n))
            if norm < 1e-6:
                return free_pt, True  # a contact with no horizontal normal: no sliding
            n = n / norm
            rem = rem - float(rem @ n) * n
        if float(np.linalg.norm(rem)) < 1e-6:
            return free_pt, True
        slide = free_pt + rem
        if self._free(slide):
            return slide, True
        return self._advance(free_pt, rem)[0], True

    # --------------------------------------------------------------- rendering

    def render_panorama(self, rgb_out: np.ndarray, depth_out: np.ndarray) -> None:
        self._check_scene()
        self._check_panorama_buffers(rgb_out, depth_out)
        c = self.config
        self._sync()
        self._gl.make_current()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        same = (c.rgb_height, c.rgb_width) == (c.depth_height, c.depth_width)
        if same:
            self._render_views(c.rgb_height, c.rgb_width, rgb_out, depth_out)
        else:
            self._render_views(c.rgb_height, c.rgb_width, rgb_out, None)
            self._render_views(c.depth_height, c.depth_width, None, depth_out)

    def _render_views(
        self, h: int, w: int, rgb_out: np.ndarray | None, depth_out: np.ndarray | None
    ) -> None:
        m, d = self._model, self._data
        fovy = math.degrees(self.config.vfov_rad(h, w))
        for cid in self._view_cams:
            m.cam_fovy[cid] = fovy
        rect = mujoco.MjrRect(0, 0, w, h)
        rgb_tmp = np.empty((h, w, 3), np.uint8) if rgb_out is not None else None
        depth_tmp = np.empty((h, w), np.float32) if depth_out is not None else None
        near, far = self._near_far()
        for i in range(NUM_VIEWS):
            mujoco.mjv_updateScene(m, d, self._opt_pano, None, self._cams[i], _CAT_ALL, self._scn)
            mujoco.mjr_render(rect, self._scn, self._con)
            mujoco.mjr_readPixels(rgb_tmp, depth_tmp, rect, self._con)
            if rgb_out is not None:
                np.copyto(rgb_out[i], rgb_tmp[::-1])  # OpenGL row 0 is the bottom
            if depth_out is not None:
                z = _zdepth(depth_tmp, near, far)
                np.clip(z[::-1], 0.0, self.config.depth_max_m, out=depth_out[i])

    def _near_far(self) -> tuple[float, float]:
        m = self._model
        return m.vis.map.znear * m.stat.extent, m.vis.map.zfar * m.stat.extent

    def render_topdown(self, width_px: int) -> tuple[np.ndarray, dict[str, float]]:
        self._check_scene()
        if isinstance(width_px, bool) or not isinstance(width_px, int | np.integer):
            raise ValueError(f"width_px must be an integer, got {width_px!r}")
        w = int(width_px)
        if not 1 <= w <= 8192:
            raise ValueError(f"width_px must be in [1, 8192], got {w}")
        x0, x1, y0, y1, ztop = self._bounds
        # habitat x = MuJoCo X; habitat z = -MuJoCo Y, so z_min = -Y1.
        mpp = (x1 - x0) / w
        h = max(1, math.ceil((y1 - y0) / mpp - 1e-9))
        if h > 8192:
            raise ValueError(f"top-down image would be {h} px high; use a smaller width_px")
        x_min, z_min = x0, -y1
        m, d = self._model, self._data
        cid = self._top_cam
        m.cam_pos[cid] = (
            x_min + 0.5 * w * mpp,
            -(z_min + 0.5 * h * mpp),
            ztop + TOPDOWN_CLEARANCE_M,
        )
        m.cam_fovy[cid] = h * mpp  # orthographic: vertical extent in metres
        self._sync()

        self._gl.make_current()
        if w > self._con.offWidth or h > self._con.offHeight:
            mujoco.mjr_resizeOffscreen(
                max(w, self._con.offWidth), max(h, self._con.offHeight), self._con
            )
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        rect = mujoco.MjrRect(0, 0, w, h)
        mujoco.mjv_updateScene(
            m, d, self._opt_top, None, self._cams[NUM_VIEWS], _CAT_ALL, self._scn
        )
        mujoco.mjr_render(rect, self._scn, self._con)
        rgb = np.empty((h, w, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, rect, self._con)
        meta = {"x_min": float(x_min), "z_min": float(z_min), "metres_per_pixel": float(mpp)}
        return np.ascontiguousarray(rgb[::-1]), meta

    # ---------------------------------------------------------------- the rest

    def has_navigation(self) -> bool:
        return False

    def _free_render_context(self) -> None:
        if self._con is not None:
            with self._current():
                self._con.free()
            self._con = None
        self._scn = None

    @contextlib.contextmanager
    def _current(self) -> Iterator[None]:
        """This backend's GL context current for the block, the thread's previous one after.

        Freeing runs wherever Python finalises a dropped backend: its decref can be deferred to
        another thread, its cycle collector runs at any allocation, so possibly in the middle of
        another backend's render on this thread, which must get its context back.
        """
        as_current = getattr(self._gl, "as_current", None)
        if as_current is None:  # GL platforms without it (OSMesa, GLFW)
            self._gl.make_current()
            yield
        else:
            with as_current():
                yield

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        gl = getattr(self, "_gl", None)
        if gl is None:
            return
        try:
            self._free_render_context()
        finally:
            gl.free()  # (EGL: releases the thread's context only if it is this one)
            self._gl = None
            self._model = self._data = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass

    def _check_open(self) -> None:
        if self._closed:
            raise BridgeError("the MuJoCo backend is closed")

    def _check_scene(self) -> None:
        self._check_open()
        if self._model is None:
            raise BridgeError("no scene loaded: call load_scene(scene_dir) first")


_LINE_RE = re.compile(r"(?:,\s*line|Line number=)\s*(\d+)")


def mujoco_error_line(xml: Path, error: BaseException) -> str:
    """One line for MuJoCo's (multi-line) error about ``xml``: ``FILE: line N: MESSAGE``, with
    the line where MuJoCo names one and its message's lines joined by ``; ``."""
    text = str(error)
    m = _LINE_RE.search(text)
    message = ""
    for part in _LINE_RE.sub("", text).splitlines():
        part = part.strip()
        if part:
            sep = "" if not message else " " if message.endswith(":") else "; "
            message += sep + part
    where = f"{xml}: line {m.group(1)}" if m else str(xml)
    return f"{where}: {message or type(error).__name__}"


def _scene_bounds(
    m: mujoco.MjModel, d: mujoco.MjData, agent_body: int, xml: Path
) -> tuple[float, float, float, float, float]:
    """World AABB of everything but the agent: ``(X0, X1, Y0, Y1, Ztop)`` (MuJoCo frame)."""
    mujoco.mj_kinematics(m, d)
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for g in range(m.ngeom):
        if m.geom_bodyid[g] == agent_body:
            continue
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            sx, sy = m.geom_size[g][:2]
            if sx <= 0.0 or sy <= 0.0:
                continue  # infinite plane
            centre, half = np.zeros(3), np.array([sx, sy, 0.0])
        else:
            centre, half = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
        rot = d.geom_xmat[g].reshape(3, 3)
        c = d.geom_xpos[g] + rot @ centre
        h = np.abs(rot) @ half
        lo = np.minimum(lo, c - h)
        hi = np.maximum(hi, c + h)
    if not np.all(np.isfinite(lo)) or np.any(hi[:2] - lo[:2] <= 0.0):
        raise SceneError(f"{str(xml)!r} has no finite geoms to bound the house")
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), float(hi[2])


def _zdepth(raw: np.ndarray, near: float, far: float) -> np.ndarray:
    """Reversed-Z depth buffer (1 at the near plane, 0 at the far one) -> metric z-depth.

    The projection maps z to ``raw = near (far - z) / (z (far - near))``, hence
    ``z = far near / ((far - near) raw + near)``.
    """
    r = raw.astype(np.float64)
    return (far * near) / ((far - near) * r + near)
