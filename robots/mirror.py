"""The iCub at a plane mirror: what its own eye sees of itself.

The scene is the iCub (``robots/icub/icub.xml``) in a small room of its own: a floor, a wall behind
the robot (what the mirror shows behind it), two side walls and a key light. A plane mirror stands
in front of the robot, facing it, ``distance_m`` ahead of the eyes along the robot's view (-x),
turned by ``yaw_deg`` about the vertical and ``pitch_deg`` about the robot's left-right axis.

How a mirror image is made. A plane mirror with unit normal n through the point m reflects each
point p to p' = p - 2 ((p - m) . n) n. What the eye sees in the mirror is what a camera at the
eye's reflection would see, with the reflected axes: x' = R x, y' = R y, z' = R z, where
R = I - 2 n n^T. That frame is left-handed (det R = -1), so it is drawn as the right-handed camera
(-x', y', z'), which sees the same rays with the image's columns reversed; flipping the columns
back gives the mirror image (``MirrorWorld.render``). The reflected camera keeps the eye's
intrinsics (``constants.CAMERA_FY``, 320 x 240). The mirror is taken as large as the view: its
frame is not drawn. A dirty or tinted mirror (``tint``, ``smudge``) is applied to the image: a
colour multiplier and soft smudges that lower contrast where they lie.

What the tests hold this to (``tests/test_mirror.py``): the robot's left arm appears on the left of
the image the robot sees (as in any mirror; a person facing it puts their left arm on its right),
and a hand's point reflected across the plane and projected with the eye camera's intrinsics lands
on the hand as drawn, within a few pixels.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import mujoco
import numpy as np

from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub.mjcf import XML_PATH as ICUB_XML
from robots.icub.model import ArmIndex, arms_to_qpos

EYE = "left_eye"
"""The eye camera whose view is drawn (as the examiner's world uses)."""

LEVELS = ("same", "dirty", "light", "distance", "tilt", "room", "strong")
"""The mirror's levels of change from a base condition: ``same``; one factor each (``dirty``: a
tinted, smudged mirror; ``light``: the key light's direction and strength; ``distance``: the mirror
0.15-0.3 m farther or nearer; ``tilt``: turned 3-6 deg about both axes; ``room``: other wall and
floor colours); ``strong``: all of those at once."""


@dataclasses.dataclass(frozen=True)
class MirrorCondition:
    """One mirror and its room.

    Attributes:
      distance_m: from the eyes to the mirror along the robot's view [m].
      yaw_deg, pitch_deg: the mirror's turn about the vertical and about the robot's left-right axis.
      wall_rgb, floor_rgb: the room's colours (what the mirror shows behind and below the robot).
      light_dir: the key light's direction (world frame, pointing down); light: its diffuse strength.
      tint: (3,) colour multiplier of the mirror (1, 1, 1: clean), RGB.
      smudge: 0 (clean) .. 1, how much of the mirror is smudged.
      seed: where the smudges lie.
    """

    distance_m: float = 0.6
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    wall_rgb: tuple[float, float, float] = (0.8, 0.8, 0.78)
    floor_rgb: tuple[float, float, float] = (0.6, 0.6, 0.6)
    light_dir: tuple[float, float, float] = (-0.4, 0.2, -0.9)
    light: float = 0.7
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    smudge: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if not 0.4 <= self.distance_m <= 2.0:
            raise InputError(f"mirror distance_m {self.distance_m}: expected 0.4..2.0 m")
        for name in ("yaw_deg", "pitch_deg"):
            if not abs(getattr(self, name)) <= 20:
                raise InputError(f"mirror {name} {getattr(self, name):g}: expected -20..20 deg")
        if not 0.0 <= self.smudge <= 1.0:
            raise InputError(f"mirror smudge {self.smudge}: expected 0..1")


def _rgb(rng, lo: float, hi: float) -> tuple[float, float, float]:
    return tuple(round(float(x), 3) for x in rng.uniform(lo, hi, 3))


def sample_conditions(split: str, n: int, seed: int = 0) -> list[MirrorCondition]:
    """``n`` base mirror conditions of a split (``train`` or ``test``: disjoint seeds)."""
    if split not in ("train", "test"):
        raise InputError(f"mirror split {split!r}: expected train or test")
    rng = np.random.default_rng([seed, 0 if split == "train" else 1, 7919])
    out = []
    for i in range(n):
        out.append(MirrorCondition(
            distance_m=round(float(rng.uniform(0.5, 0.75)), 3), wall_rgb=_rgb(rng, 0.35, 0.95),
            floor_rgb=_rgb(rng, 0.3, 0.8), light_dir=(round(float(rng.uniform(-0.6, -0.2)), 3),
                                                      round(float(rng.uniform(-0.3, 0.3)), 3), -0.9),
            light=round(float(rng.uniform(0.55, 0.8)), 3), seed=int(rng.integers(1 << 30))))
    return out


def perturb(c: MirrorCondition, level: str, rng) -> MirrorCondition:
    """The condition ``c`` changed as ``level`` says (``LEVELS``)."""
    if level not in LEVELS:
        raise InputError(f"mirror level {level!r}: expected one of {', '.join(LEVELS)}")
    change: dict = {}
    if level in ("dirty", "strong"):
        change.update(tint=_rgb(rng, 0.78, 1.0), smudge=round(float(rng.uniform(0.4, 0.8)), 3),
                      seed=int(rng.integers(1 << 30)))
    if level in ("light", "strong"):
        change.update(light_dir=(round(float(rng.uniform(-0.8, 0.1)), 3), round(float(rng.uniform(-0.6, 0.6)), 3), -0.8),
                      light=round(float(rng.uniform(0.35, 0.95)), 3))
    if level in ("distance", "strong"):
        step = float(rng.uniform(0.15, 0.3)) * (1 if rng.uniform() < 0.5 else -1)
        d = c.distance_m + step
        change["distance_m"] = round(d if 0.4 <= d <= 1.2 else c.distance_m - step, 3)
    if level in ("tilt", "strong"):
        change.update(yaw_deg=round(float(rng.uniform(3, 6) * rng.choice([-1, 1])), 3),
                      pitch_deg=round(float(rng.uniform(3, 6) * rng.choice([-1, 1])), 3))
    if level in ("room", "strong"):
        change.update(wall_rgb=_rgb(rng, 0.2, 1.0), floor_rgb=_rgb(rng, 0.2, 0.9))
    return dataclasses.replace(c, **change)


def mirror_plane(c: MirrorCondition, eye_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a point m, the unit normal n toward the robot) of the mirror of ``c`` for an eye at
    ``eye_pos``: the plane ``distance_m`` ahead (-x), turned by yaw (about z) then pitch (about y)."""
    yaw, pitch = np.deg2rad(c.yaw_deg), np.deg2rad(c.pitch_deg)
    n = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    m = np.asarray(eye_pos, np.float64) + np.array([-c.distance_m, 0.0, 0.0])
    return m, n


def reflect_points(points: np.ndarray, m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """p - 2 ((p - m) . n) n for (..., 3) points."""
    p = np.asarray(points, np.float64)
    return p - 2.0 * ((p - m) @ n)[..., None] * n


@functools.cache
def mirror_model() -> mujoco.MjModel:
    """The iCub in its room with a free camera for the reflected eye (cached: copy before editing)."""
    spec = mujoco.MjSpec.from_file(str(ICUB_XML))
    spec.modelname = "mirror"
    room = """<mujoco model="room">
  <worldbody>
    <light name="key" type="directional" pos="0 0 4" dir="-0.4 0.2 -0.9" diffuse="0.7 0.7 0.7" specular="0 0 0"/>
    <geom name="floor" type="plane" size="5 5 0.1" rgba="0.6 0.6 0.6 1" contype="0" conaffinity="0"/>
    <geom name="wall_back" type="plane" pos="1.2 0 1.5" zaxis="-1 0 0" size="3 3 0.1" rgba="0.8 0.8 0.78 1" contype="0" conaffinity="0"/>
    <geom name="wall_left" type="plane" pos="0 -1.8 1.5" zaxis="0 1 0" size="3 3 0.1" rgba="0.8 0.8 0.78 1" contype="0" conaffinity="0"/>
    <geom name="wall_right" type="plane" pos="0 1.8 1.5" zaxis="0 -1 0" size="3 3 0.1" rgba="0.8 0.8 0.78 1" contype="0" conaffinity="0"/>
    <camera name="reflected_eye" pos="-1.6 0 1" xyaxes="0 1 0 0 0 1"/>
    <camera name="side" pos="-0.3 -1.75 0.75" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <geom name="glass" type="box" size="0.006 0.45 0.55" pos="-0.6 0 0.6" rgba="0.55 0.75 0.95 0.45" group="5" contype="0" conaffinity="0"/>
  </worldbody>
</mujoco>"""
    spec.attach(mujoco.MjSpec.from_string(room), frame=spec.worldbody.add_frame(), prefix="room/")
    model = spec.compile()
    model.vis.headlight.diffuse[:] = 0.25
    model.vis.headlight.ambient[:] = 0.25
    model.vis.headlight.specular[:] = 0.0
    model.vis.map.znear = 0.01
    return model


def _camera_quat(xmat: np.ndarray) -> np.ndarray:
    """The quaternion (w, x, y, z) of a camera whose frame's columns are ``xmat``'s."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(xmat, np.float64).reshape(9))
    return q


class MirrorWorld:
    """Draws what the iCub's eye sees in the mirror, and where points appear in that image.

    Args:
      width, height: the image [px] (the eye's 320 x 240 by default).
    """

    def __init__(self, width: int = C.CAMERA_WIDTH, height: int = C.CAMERA_HEIGHT):
        self.model = copy.copy(mirror_model())
        self.data = mujoco.MjData(self.model)
        self.index = ArmIndex.of(self.model)
        self.width, self.height = int(width), int(height)
        self.eye = self.model.camera(EYE).id
        self.cam = self.model.camera("room/reflected_eye").id
        fovy = float(self.model.cam_fovy[self.eye])
        self.model.cam_fovy[self.cam] = fovy
        self.fy = self.height / 2 / np.tan(np.deg2rad(fovy) / 2)
        self._geoms = {n: self.model.geom(f"room/{n}").id for n in ("floor", "wall_back", "wall_left", "wall_right")}
        self._light = self.model.light("room/key").id
        self._renderer = None

    def _renderer_of(self) -> mujoco.Renderer:
        if self._renderer is None:
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, self.width)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, self.height)
            self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
        return self._renderer

    def pose(self, arms_deg: np.ndarray, c: MirrorCondition) -> None:
        """Set the arms ((2, 7) right then left, or (10,) joints 0-4 with the wrists at 0) [deg] and
        the room, eye and mirror camera of ``c``."""
        arms = np.asarray(arms_deg, np.float64)
        if arms.shape == (10,):
            full = np.zeros((2, C.N_ARM))
            full[:, : C.N_POSE_PER_ARM] = arms.reshape(2, C.N_POSE_PER_ARM)
            arms = full
        self.data.qpos[:] = arms_to_qpos(self.model, arms[0], arms[1])
        m = self.model
        m.geom_rgba[self._geoms["floor"], :3] = c.floor_rgb
        for w in ("wall_back", "wall_left", "wall_right"):
            m.geom_rgba[self._geoms[w], :3] = c.wall_rgb
        d = np.asarray(c.light_dir, np.float64)
        m.light_dir[self._light] = d / np.linalg.norm(d)
        m.light_diffuse[self._light] = c.light
        mujoco.mj_forward(m, self.data)
        pos, xmat = self.eye_frame()
        mp, n = mirror_plane(c, pos)
        r = np.eye(3) - 2.0 * np.outer(n, n)
        axes = r @ xmat  # columns: the reflected x, y, z (a left-handed frame)
        axes[:, 0] *= -1.0  # drawn right-handed: the same rays, the columns reversed
        m.cam_pos[self.cam] = reflect_points(pos, mp, n)
        m.cam_quat[self.cam] = _camera_quat(axes)
        glass = m.geom("room/glass").id  # drawn in the side view only (group 5)
        m.geom_pos[glass] = mp + np.array([0.0, 0.0, 0.6 - mp[2]])
        u = np.cross([0.0, 0.0, 1.0], n)
        u /= np.linalg.norm(u)
        m.geom_quat[glass] = _camera_quat(np.stack([n, u, np.cross(n, u)], axis=1))
        mujoco.mj_forward(m, self.data)

    def eye_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), axes (3, 3), columns x, y, z) of the eye camera now."""
        return self.data.cam_xpos[self.eye].copy(), self.data.cam_xmat[self.eye].reshape(3, 3).copy()

    def render(self, arms_deg, c: MirrorCondition, segmentation: bool = False) -> np.ndarray:
        """(height, width, 3) uint8 BGR: the mirror image the eye sees (or, with ``segmentation``,
        (height, width) geom ids, -1 where none, without the mirror's tint and smudges)."""
        self.pose(arms_deg, c)
        r = self._renderer_of()
        if segmentation:
            r.enable_segmentation_rendering()
            r.update_scene(self.data, camera=self.cam)
            both = r.render()
            r.disable_segmentation_rendering()
            seg = np.where(both[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), both[..., 0], -1)
            return np.ascontiguousarray(seg[:, ::-1])
        r.update_scene(self.data, camera=self.cam)
        rgb = r.render()[:, ::-1]
        return _mirror_surface(np.ascontiguousarray(rgb[..., ::-1]), c)

    def body_mask(self, arms_deg, c: MirrorCondition) -> np.ndarray:
        """(height, width) bool: where the robot's own body is in the mirror image. What a robot
        knows from a model of its body drawn in the mirror's geometry (here: MuJoCo's segmentation
        through the reflected camera, every geom of a body other than the room's)."""
        seg = self.render(arms_deg, c, segmentation=True)
        return (seg >= 0) & (self.model.geom_bodyid[np.maximum(seg, 0)] != 0)

    MIN_BODY = 0.02
    """The least share of the image the robot's body must cover for it to see itself."""

    def check_in_view(self, arms_deg, c: MirrorCondition, where: str) -> None:
        """Raise ``InputError`` when the robot does not see itself in the mirror of ``c`` (its body
        covers less than ``MIN_BODY`` of the image: a mirror turned or placed out of its view)."""
        share = float(self.body_mask(arms_deg, c).mean())
        if share < self.MIN_BODY:
            raise InputError(f"{where}: the robot does not see itself in the mirror (its body covers "
                             f"{100 * share:.1f}% of the image, expected >= {100 * self.MIN_BODY:g}%): "
                             f"distance_m {c.distance_m:g}, yaw_deg {c.yaw_deg:g}, pitch_deg {c.pitch_deg:g}")

    def side_view(self, arms_deg, c: MirrorCondition, width: int = 320, height: int = 240) -> np.ndarray:
        """(height, width, 3) uint8 BGR: the robot and its mirror (drawn as tinted glass) from the side."""
        self.pose(arms_deg, c)
        opt = mujoco.MjvOption()
        opt.geomgroup[5] = 1
        r = self._renderer_of()
        if (width, height) != (self.width, self.height):
            raise InputError(f"side view {width}x{height}: this MirrorWorld draws {self.width}x{self.height}")
        r.update_scene(self.data, camera=self.model.camera("room/side").id, scene_option=opt)
        return np.ascontiguousarray(r.render()[..., ::-1])

    def project(self, points_world: np.ndarray, c: MirrorCondition) -> np.ndarray:
        """(..., 2) pixel (u right, v down) where the eye sees ``points_world``' reflections: each
        point reflected across the mirror, then projected by the eye camera's pinhole."""
        pos, xmat = self.eye_frame()
        mp, n = mirror_plane(c, pos)
        q = reflect_points(points_world, mp, n) - pos
        x, y, z = q @ xmat[:, 0], q @ xmat[:, 1], q @ xmat[:, 2]
        u = self.width / 2 + self.fy * x / -z
        v = self.height / 2 - self.fy * y / -z
        return np.stack([u, v], -1)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "MirrorWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _mirror_surface(bgr: np.ndarray, c: MirrorCondition) -> np.ndarray:
    """The mirror's tint and smudges on a clean mirror image (BGR uint8)."""
    if c.smudge <= 0 and tuple(c.tint) == (1.0, 1.0, 1.0):
        return bgr
    img = bgr.astype(np.float32) * np.asarray(c.tint[::-1], np.float32)
    if c.smudge > 0:
        rng = np.random.default_rng(c.seed)
        h, w = img.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w]
        haze = np.zeros((h, w), np.float32)
        for _ in range(int(round(4 + 8 * c.smudge))):
            cx, cy, s = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.05, 0.18) * w
            haze += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s)).astype(np.float32)
        alpha = np.clip(haze * 0.6 * c.smudge, 0.0, 0.7)[..., None]
        grey = img.mean(axis=(0, 1), keepdims=True)
        img = img * (1 - alpha) + grey * alpha
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)
