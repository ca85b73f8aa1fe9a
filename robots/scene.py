"""The simulated world: the iCub, an examiner facing it, floor, backdrop and a key light; ``World`` renders it.

The world model is composed with ``mujoco.MjSpec``: the iCub (``robots/icub/icub.xml``, names kept),
a stage (prefix ``stage/``: floor, backdrop with one material per pattern of ``BACKDROPS``, key
light, third-person cameras), the examiner (``robots/examiner/examiner.xml``, prefix ``examiner/``)
and a second copy of that person, the bystander (prefix ``bystander/``). It is compiled once; a
``Condition`` is applied by editing model fields (body, geom and site positions and sizes for
stature and build, material colours, the backdrop's material, the light, the eye camera's pose,
the bystander's place and the orientations of its arm bodies), so one compiled model serves every
condition. A person out of the picture (the bystander of a condition without one; both people in
``World.empty``) stands 50 m below the floor, beyond the eye's far clipping plane: it draws nothing.

``World.render`` is the only way the robot's perception gets anything of the examiner: it returns
images from the robot's eye, nothing else; the examiner's joints are computed inside each call and
dropped. Images are deterministic functions of (pose, condition, take, config).
``World.hand_pixels`` and ``World.hands_in_view`` say, without rendering, where the examiner's
hands fall in those images and whether they are in the frame: they measure the world (how often a
raised hand leaves the picture) and are not for the robot's perception.

One concept: the simulated world, composed, conditioned and rendered (``contact_sheet`` is its picture
of poses under conditions, ``condition_sheet`` its picture of one pose under a grid of conditions).
It stays one file because composition, ``apply_condition``, ``set_pose`` and the renderer share the
compiled model's name index (``_Index``).
"""

from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import functools
import queue
import threading
import zlib
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from oneshot.errors import InputError
from robots.examiner import constants as E
from robots.examiner import mjcf as examiner_mjcf
from robots.examiner.conditions import BACKDROPS, Condition
from robots.examiner.imitate import ImitationConfig, noisy_hinges_batch, solve_batch
from robots.icub import constants as C
from robots.icub.mjcf import XML_PATH as ICUB_XML, look_at
from robots.icub.model import ArmIndex

EYE_CAMERAS = ("left_eye", "right_eye")
VIEW_CAMERAS = ("side", "behind")
"""Third-person cameras: ``side`` shows robot and examiner side by side, ``behind`` looks over the
robot's back (image right = the robot's right, as the examiner's mirrored copy appears to the eye)."""

BACKDROP_X = -4.2
"""World x of the backdrop plane [m] (behind the farthest examiner)."""

NUM_SLICES, NUM_STACKS = 16, 8
"""Tessellation of capsules and ellipsoids (MuJoCo's defaults are 28 and 16; these render ~1.5x
faster in software GL and look the same at 320x240)."""
ROBOT_GROUP = 2
"""Geom group of the iCub's visual geoms. The robot's eye view does not draw them: the head is
behind the camera and the arms rest below the view (a test checks no pixel changes)."""

_SIDE_CAM = ((-1.1, -3.1, 1.25), (-1.1, 0.0, 0.9))
_BEHIND_CAM = ((0.95, 0.0, 1.3), (0.0, 0.0, 0.82))


def _stripes(height: int, width: int) -> np.ndarray:
    """Grey levels (height, width) of the ``stripes`` texture: vertical bands of three widths."""
    u = np.arange(height) / height
    bands = (np.floor(u * 8) % 2 == 0) | ((u * 8) % 1 < 0.12)
    return np.broadcast_to(np.where(bands, 1.0, 0.62)[:, None], (height, width))


def _gradient(height: int, width: int) -> np.ndarray:
    """Grey levels (height, width) of the ``gradient`` texture: light at the top, dark at the floor."""
    return np.broadcast_to(np.linspace(1.0, 0.4, width)[None, :], (height, width))


PAINTED = {"stripes": _stripes, "gradient": _gradient}
"""Backdrop textures MuJoCo has no builtin for: name -> grey levels, written into ``tex_data``."""


def _paint(model: mujoco.MjModel) -> None:
    for name, grey in PAINTED.items():
        t = model.texture(f"stage/{name}").id
        h, w, nc = model.tex_height[t], model.tex_width[t], model.tex_nchannel[t]
        img = np.repeat(np.round(255 * grey(h, w))[..., None], nc, -1).astype(np.uint8)
        model.tex_data[model.tex_adr[t]: model.tex_adr[t] + h * w * nc] = img.ravel()


def _stage_xml() -> str:
    textures = {"checker": 'builtin="checker" rgb1="1 1 1" rgb2="0.72 0.72 0.72"',
                "grid": 'builtin="flat" mark="edge" rgb1="1 1 1" markrgb="0.5 0.5 0.5"',
                "dots": 'builtin="flat" mark="random" random="0.03" rgb1="1 1 1" markrgb="0.45 0.45 0.45"',
                "blocks": 'builtin="checker" rgb1="1 1 1" rgb2="0.6 0.6 0.6"',
                **{n: 'builtin="flat" rgb1="1 1 1"' for n in PAINTED}}
    repeat = {"checker": "3 8", "grid": "5 12", "dots": "1.5 4", "blocks": "1 2.4", "stripes": "1 3",
              "gradient": "1 1"}
    tex = "\n".join(f'    <texture name="{n}" type="2d" {a} width="256" height="256"/>' for n, a in textures.items())
    mats = "\n".join(f'    <material name="backdrop_{n}" texture="{n}" texrepeat="{repeat[n]}" specular="0"/>'
                     for n in textures)
    cams = "\n".join(f'    <camera name="{n}" pos="{" ".join(map(str, p))}" xyaxes="{look_at(p, t)}" fovy="45"/>'
                     for n, (p, t) in (("side", _SIDE_CAM), ("behind", _BEHIND_CAM)))
    return f"""<mujoco model="stage">
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.85 0.87 0.9" rgb2="0.55 0.58 0.62" width="64" height="64"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="1 1 1" rgb2="0.85 0.85 0.85" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="12 12" specular="0"/>
{tex}
    <material name="backdrop_plain" rgba="1 1 1 1" specular="0"/>
{mats}
  </asset>
  <worldbody>
    <light name="key" type="directional" pos="0 0 4" dir="-0.6 0 -0.8" diffuse="0.7 0.7 0.7" specular="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" size="7 7 1" material="floor" contype="0" conaffinity="0"/>
    <geom name="backdrop" type="plane" pos="{BACKDROP_X} 0 2.5" zaxis="1 0 0" size="2.5 6 1"
          material="backdrop_plain" contype="0" conaffinity="0"/>
{cams}
  </worldbody>
</mujoco>
"""


@functools.cache
def world_model() -> mujoco.MjModel:
    """The compiled world (iCub + stage + examiner at 2 m + bystander). Cached: copy it before editing."""
    spec = mujoco.MjSpec.from_file(str(ICUB_XML))
    spec.modelname = "world"
    spec.attach(mujoco.MjSpec.from_string(_stage_xml()), frame=spec.worldbody.add_frame(), prefix="stage/")
    for prefix, pos in (("examiner/", [-2.0, 0.0, 0.0]), ("bystander/", [-2.6, 0.7, 0.0])):
        spec.attach(mujoco.MjSpec.from_file(str(examiner_mjcf.XML_PATH)),
                    frame=spec.worldbody.add_frame(pos=pos), prefix=prefix)
    model = spec.compile()
    _paint(model)
    model.stat.extent = 2.0
    model.stat.center[:] = (-1.0, 0.0, 0.9)
    model.vis.map.znear = 0.005
    model.vis.map.zfar = 5.0
    model.vis.headlight.diffuse[:] = 0.1
    model.vis.headlight.specular[:] = 0.0
    model.vis.quality.numslices = NUM_SLICES
    model.vis.quality.numstacks = NUM_STACKS
    return model


@dataclasses.dataclass(frozen=True)
class _Person:
    """Static addresses of one person's (examiner's or bystander's) fields in the world model, and
    the nominal values a stature and build scale."""

    qpos: np.ndarray
    """(2, 5) qpos addresses of the arm hinges, right arm first."""
    root: int
    bodies: np.ndarray
    body_pos: np.ndarray
    body_quat: np.ndarray
    geoms: np.ndarray
    geom_pos: np.ndarray
    geom_size: np.ndarray
    geom_rbound: np.ndarray
    girth: np.ndarray
    sites: np.ndarray
    site_pos: np.ndarray
    mats: dict
    sleeves: np.ndarray

    @classmethod
    def of(cls, m: mujoco.MjModel, prefix: str) -> "_Person":
        qpos = np.array([[m.joint(f"{prefix}{s}_{j}").qposadr[0] for j in E.ARM_JOINTS] for s in E.SIDES])
        root = m.body(f"{prefix}body").id
        bodies = np.array([m.body(f"{prefix}{s}_{b}").id for s in E.SIDES for b in ("upper_arm", "forearm", "hand")])
        geoms = np.array([m.geom(f"{prefix}{g.name}").id for g in examiner_mjcf.GEOMS])
        sites = np.array([i for i in range(m.nsite) if m.site_bodyid[i] in set(bodies) | {root}])
        return cls(
            qpos=qpos, root=root, bodies=bodies, body_pos=m.body_pos[bodies].copy(), body_quat=m.body_quat[bodies].copy(),
            geoms=geoms, geom_pos=m.geom_pos[geoms].copy(), geom_size=m.geom_size[geoms].copy(),
            geom_rbound=m.geom_rbound[geoms].copy(),
            girth=np.stack([examiner_mjcf.GIRTH[g.name] for g in examiner_mjcf.GEOMS]),
            sites=sites, site_pos=m.site_pos[sites].copy(),
            mats={n: m.material(f"{prefix}{n}").id for n in ("skin", "hair", "shirt", "trousers")},
            sleeves=np.array([m.geom(f"{prefix}{g}").id for g in examiner_mjcf.SLEEVE_GEOMS]),
        )


@dataclasses.dataclass(frozen=True)
class _Index:
    """Static addresses of everything a condition or a pose edits in the world model."""

    examiner: _Person
    bystander: _Person
    backdrop: int
    backdrop_mats: dict
    floor_mat: int
    light: int
    eye_cams: np.ndarray
    eye_pos: np.ndarray
    eye_quat: np.ndarray
    robot: ArmIndex

    @classmethod
    def of(cls, m: mujoco.MjModel) -> "_Index":
        eyes = np.array([m.camera(c).id for c in EYE_CAMERAS])
        return cls(
            examiner=_Person.of(m, "examiner/"), bystander=_Person.of(m, "bystander/"),
            backdrop=m.geom("stage/backdrop").id,
            backdrop_mats={b: m.material(f"stage/backdrop_{b}").id for b in BACKDROPS},
            floor_mat=m.material("stage/floor").id, light=m.light("stage/key").id,
            eye_cams=eyes, eye_pos=m.cam_pos[eyes].copy(), eye_quat=m.cam_quat[eyes].copy(),
            robot=ArmIndex.of(m),
        )

    @property
    def ex_qpos(self) -> np.ndarray:
        """(2, 5) qpos addresses of the examiner's arm hinges."""
        return self.examiner.qpos

    @property
    def ex_root(self) -> int:
        """Body id of the examiner's root."""
        return self.examiner.root

    @property
    def ex_geoms(self) -> np.ndarray:
        """Geom ids of the examiner."""
        return self.examiner.geoms


def _quat_z(angle: float) -> np.ndarray:
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def _tilt_quat(tilt_deg) -> np.ndarray:
    out = np.array([1.0, 0.0, 0.0, 0.0])
    for axis, deg in zip(np.eye(3), tilt_deg):
        q = np.zeros(4)
        mujoco.mju_axisAngle2Quat(q, axis, np.deg2rad(deg))
        mujoco.mju_mulQuat(out, out.copy(), q)
    return out


def examiner_yaw(condition: Condition) -> float:
    """Heading of the examiner [rad] about world z: facing the robot's torso axis."""
    return float(np.arctan2(-condition.lateral_m, condition.distance_m))


def bystander_place(condition: Condition) -> tuple[np.ndarray, float]:
    """Where the bystander stands: its feet (3,) in the world frame [m] and its heading [rad] about
    world z (facing the robot's torso axis, turned by ``bystander_yaw_deg``)."""
    c = condition
    x, y = -(c.distance_m + c.bystander_behind_m), c.lateral_m + c.bystander_beside_m
    return np.array([x, y, 0.0]), float(np.arctan2(-y, -x) + np.deg2rad(c.bystander_yaw_deg))


def light_direction(condition: Condition) -> np.ndarray:
    """(3,) unit direction the key light travels in, in the world frame."""
    az, el = np.deg2rad(condition.light_azimuth_deg), np.deg2rad(condition.light_elevation_deg)
    yaw = examiner_yaw(condition)
    source = np.array([np.cos(el) * np.cos(az + yaw), np.cos(el) * np.sin(az + yaw), np.sin(el)])
    return -source


HIDDEN_Z = -50.0
"""Height [m] a person out of the picture is put at: under the floor, beyond the eye's far plane."""


def _dress(model: mujoco.MjModel, p: _Person, stature_m: float, build: float, colours: dict,
           sleeves: str) -> None:
    """Scale one person to a stature and build, and colour its materials (name -> RGB)."""
    s = stature_m / E.NOMINAL_STATURE_M
    model.body_pos[p.bodies] = p.body_pos * s
    model.geom_pos[p.geoms] = p.geom_pos * s
    model.geom_size[p.geoms] = p.geom_size * s * (1.0 + p.girth * (build - 1.0))
    model.geom_rbound[p.geoms] = p.geom_rbound * s * max(1.0, build)
    model.site_pos[p.sites] = p.site_pos * s
    for name, rgb in colours.items():
        model.mat_rgba[p.mats[name]] = (*rgb, 1.0)
    model.geom_matid[p.sleeves] = p.mats["shirt" if sleeves == "long" else "skin"]


def _arm_quats(arms_deg) -> np.ndarray:
    """(6, 4) orientations of the upper arm, forearm and hand bodies (right arm, then left) relative
    to their parents that hold 10 hinge angles [deg] with every joint at 0: the joints' rotations,
    in MuJoCo's order, baked into the bodies' frames."""
    q = np.deg2rad(np.reshape(arms_deg, (len(E.SIDES), E.N_JOINTS)))
    out = []
    for s, side in enumerate(E.SIDES):
        rot = []
        for j in range(E.N_JOINTS):
            r = np.zeros(4)
            mujoco.mju_axisAngle2Quat(r, E.AXES[side][j], q[s, j])
            rot.append(r)
        upper = rot[0].copy()
        for r in rot[1:3]:
            mujoco.mju_mulQuat(upper, upper.copy(), r)
        out += [upper, rot[3], rot[4]]
    return np.stack(out)


def _apply_bystander(model: mujoco.MjModel, p: _Person, c: Condition) -> None:
    """Place, dress and pose the bystander (its fixed arm angles in its arm bodies' orientations,
    so ``set_pose`` never needs them), or hide it when the condition has none."""
    if not c.bystander:
        model.body_pos[p.root] = (0.0, 0.0, HIDDEN_Z)
        model.body_quat[p.bodies] = p.body_quat
        return
    pos, yaw = bystander_place(c)
    model.body_pos[p.root] = pos
    model.body_quat[p.root] = _quat_z(yaw)
    _dress(model, p, c.bystander_stature_m, c.bystander_build,
           {n: getattr(c, f"bystander_{n}_rgb") for n in ("skin", "hair", "shirt", "trousers")},
           c.bystander_sleeves)
    model.body_quat[p.bodies] = _arm_quats(c.bystander_arms_deg)


def apply_condition(model: mujoco.MjModel, index: _Index, condition: Condition,
                    gaze_pitch_deg: float = 0.0) -> None:
    """Write every condition-dependent field of ``model`` (all of them, so order never matters).

    ``gaze_pitch_deg`` tilts both eye cameras up about their own horizontal axis (a fixed head
    pitch of the robot), before the condition's jitter."""
    c = condition
    ex = index.examiner
    model.body_pos[ex.root] = (-c.distance_m, c.lateral_m, 0.0)
    model.body_quat[ex.root] = _quat_z(examiner_yaw(c))
    _dress(model, ex, c.stature_m, c.build,
           {n: getattr(c, f"{n}_rgb") for n in ("skin", "hair", "shirt", "trousers")}, c.sleeves)
    _apply_bystander(model, index.bystander, c)
    mat = index.backdrop_mats[c.backdrop]
    model.geom_matid[index.backdrop] = mat
    model.mat_rgba[mat] = (*c.backdrop_rgb, 1.0)
    model.mat_rgba[index.floor_mat] = (*c.floor_rgb, 1.0)
    d = light_direction(c)
    model.light_dir[index.light] = d
    model.light_pos[index.light] = model.body_pos[ex.root] - 4.0 * d
    model.light_diffuse[index.light] = c.light_intensity
    model.vis.headlight.ambient[:] = c.ambient
    t = c.camera_tilt_deg
    tilt = _tilt_quat((t[0] + gaze_pitch_deg, t[1], t[2]))
    for k, cam in enumerate(index.eye_cams):
        model.cam_pos[cam] = index.eye_pos[k] + np.asarray(c.camera_shift_m)
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, index.eye_quat[k], tilt)
        model.cam_quat[cam] = q


def set_pose(model: mujoco.MjModel, data: mujoco.MjData, index: _Index, robot_arms_deg: np.ndarray,
             examiner_deg: np.ndarray | None) -> None:
    """Pose the robot ((2, 7) right, left [deg]) and the examiner ((2, 5) hinge angles [deg], or None
    to take it and the bystander out of the picture), then compute positions for rendering. The
    bystander's joints stay at 0: ``apply_condition`` posed its arm bodies."""
    data.qpos[:] = 0.0
    for s, side in enumerate(C.SIDES):
        data.qpos[index.robot.qpos[side]] = np.deg2rad(robot_arms_deg[s])
    if examiner_deg is None:
        model.body_pos[[index.examiner.root, index.bystander.root], 2] = HIDDEN_Z
    else:
        data.qpos[index.examiner.qpos] = np.deg2rad(examiner_deg)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)


HAND_SITES = tuple(f"examiner/{side}_hand" for side in E.SIDES)
"""What counts as the examiner's hand (right, then left: the examiner's own sides): the
``{side}_hand`` site of ``examiner.xml``, the far end of the hand's ellipsoid (the fingertips of
the open hand), the point of the arm farthest from the shoulder."""

ARM_SITES = tuple(tuple(f"examiner/{side}_{joint}" for joint in ("shoulder", "elbow", "wrist")) for side in E.SIDES)
"""The examiner's (right, left) arm joints' centres (shoulder, elbow, wrist sites of ``examiner.xml``)."""


def eye_pixels(model: mujoco.MjModel, data: mujoco.MjData, camera: int, points, width: int,
               height: int) -> np.ndarray:
    """Where a camera of the posed world puts world points, in an image of ``width`` x ``height``.

    The pinhole MuJoCo renders through: the camera's pose ``cam_xpos``/``cam_xmat`` (as
    ``mj_kinematics`` and ``mj_camlight`` left them in ``data``: x right, y up, looking along -z),
    its vertical field of view ``cam_fovy`` over the image height and square pixels, so the image's
    aspect sets the horizontal one (the eye cameras have no sensor size, so MuJoCo ignores intrinsics).

    Args:
      model, data: the world model and its posed data.
      camera: the camera's id.
      points: (N, 3) world points [m].
      width, height: the image size [px].

    Returns:
      (N, 3) float64 (u, v, depth): u, v [px] from the image's top-left corner (pixel row i,
      column j covers v in [i, i + 1), u in [j, j + 1)); depth [m] along the optical axis, <= 0
      behind the camera (u, v are then NaN).
    """
    p = (np.asarray(points, np.float64).reshape(-1, 3) - data.cam_xpos[camera]) @ data.cam_xmat[camera].reshape(3, 3)
    depth = -p[:, 2]
    f = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[camera]) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        ahead = np.where(depth > 0, depth, np.nan)
        u = 0.5 * width + f * p[:, 0] / ahead
        v = 0.5 * height - f * p[:, 1] / ahead
    return np.stack([u, v, depth], -1)


def in_frame(model: mujoco.MjModel, uvd: np.ndarray, width: int, height: int) -> np.ndarray:
    """Whether points fall inside the image and between the camera's near and far clipping planes.

    Only the frame is tested: a point hidden behind something else in view counts as in view.

    Args:
      model: the world model (its clipping planes, in units of ``stat.extent``).
      uvd: (..., 3) ``eye_pixels`` answers.
      width, height: the image size [px] they were computed for.

    Returns:
      (...) bool.
    """
    scale = model.stat.extent
    u, v, d = uvd[..., 0], uvd[..., 1], uvd[..., 2]
    with np.errstate(invalid="ignore"):
        return ((d > model.vis.map.znear * scale) & (d < model.vis.map.zfar * scale)
                & (u >= 0) & (u < width) & (v >= 0) & (v < height))


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """Static settings of the world and its renderer."""

    width: int = C.CAMERA_WIDTH
    height: int = C.CAMERA_HEIGHT
    camera: str = "left_eye"
    threads: int = 2
    """Render threads, each with its own model copy, MjData and GL context."""
    imitation: ImitationConfig = ImitationConfig()
    noise_seed: int = 0
    """Seed of the examiner's imprecision (see ``World.render``)."""
    shadows: bool = False
    reflections: bool = False
    multisample: int = 0
    """MSAA samples of the offscreen buffer; 0 is several times faster in software GL."""
    gaze_pitch_deg: float = 0.0
    """The robot's head pitch [deg], + up. 0: the eyes look level along -x (iCub_SIM's home); a
    few degrees up keeps raised hands of a standing examiner in view at the cost of the feet."""

    def __post_init__(self):
        if self.camera not in EYE_CAMERAS:
            raise InputError(f"camera {self.camera!r}: expected one of {EYE_CAMERAS}")
        if not (16 <= self.width <= 2048 and 16 <= self.height <= 2048):
            raise InputError(f"image size {self.width}x{self.height}: expected 16..2048 each")
        if self.threads < 1:
            raise InputError(f"threads must be >= 1, got {self.threads}")
        if not -30.0 <= self.gaze_pitch_deg <= 30.0:
            raise InputError(f"gaze pitch {self.gaze_pitch_deg} deg: expected -30..30")


class _Canvas:
    """One renderer of one size on one thread: its own model copy, data and GL context."""

    def __init__(self, width: int, height: int, multisample: int):
        self.model = copy.copy(world_model())
        self.model.vis.global_.offwidth = width
        self.model.vis.global_.offheight = height
        self.model.vis.quality.offsamples = multisample
        self.index = _Index.of(self.model)
        self.data = mujoco.MjData(self.model)
        try:
            self.renderer = mujoco.Renderer(self.model, height=height, width=width)
        except Exception as e:
            raise RuntimeError(
                f"cannot create a {width}x{height} MuJoCo renderer ({e}); for headless rendering set "
                "MUJOCO_GL=egl (Debian: libegl1 libegl-mesa0) or MUJOCO_GL=osmesa (libosmesa6)"
            ) from None
        self.buffer = np.empty((height, width, 3), np.uint8)
        self.option = mujoco.MjvOption()

    def draw(self, camera: str, shadows: bool, reflections: bool, out: np.ndarray) -> None:
        """The picture (BGR into ``out``), or with an (H, W) bool ``out``, the examiner's pixels."""
        eye = camera in EYE_CAMERAS
        self.option.geomgroup[ROBOT_GROUP] = not eye
        self.renderer.update_scene(self.data, camera=camera, scene_option=self.option)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = reflections
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = not eye
        if out.dtype != bool:
            self.renderer.render(out=self.buffer)
            out[...] = self.buffer[..., ::-1]
            return
        self.renderer.enable_segmentation_rendering()
        try:
            seg = self.renderer.render()  # (H, W, 2): object id, object type per pixel
        finally:
            self.renderer.disable_segmentation_rendering()
        out[...] = (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & np.isin(seg[..., 0], self.index.ex_geoms)

    def close(self) -> None:
        self.renderer.close()


class _Worker:
    """A thread that owns its canvases (a GL context is current on one thread only) and runs jobs."""

    def __init__(self):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, daemon=True, name="world-render")
        self._thread.start()

    def _run(self) -> None:
        canvases: dict = {}
        while True:
            job = self._jobs.get()
            if job is None:
                break
            fn, future = job
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn(canvases))
                except BaseException as e:  # handed to the caller
                    future.set_exception(e)
        for canvas in canvases.values():
            canvas.close()

    def submit(self, fn: Callable[[dict], object]) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put((fn, future))
        return future

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join()


_CHUNK = 64
"""The examiner's joints are solved 64 poses per jitted call (one compilation for any batch)."""


def _pose_hash(poses: np.ndarray) -> np.ndarray:
    """(B,) uint32: each pose's default id, the CRC-32 of its float32 bytes."""
    return np.array([zlib.crc32(np.ascontiguousarray(p, np.float32).tobytes()) for p in poses], np.uint32)


@jax.jit
def _keys(seed, hashes, takes):
    base = jax.random.key(seed)
    return jax.vmap(lambda h, t: jax.random.fold_in(jax.random.fold_in(base, h), t))(hashes, takes)


class World:
    """The iCub's world with an examiner who copies each shown pose; renders what the robot sees.

    Args:
      config: a ``WorldConfig``.

    Use as a context manager, or call ``close()``, to free the render threads.
    """

    def __init__(self, config: WorldConfig = WorldConfig()):
        self.config = config
        self._workers = [_Worker() for _ in range(config.threads)]
        self._lock = threading.Lock()

    def close(self) -> None:
        for w in self._workers:
            w.close()
        self._workers = []

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, robot_poses_deg, conditions: Condition | Sequence[Condition],
               takes=None, ids=None) -> np.ndarray:
        """What the robot's eye sees of the examiner copying each pose.

        Args:
          robot_poses_deg: (B, 10) poses the robot shows (right joints 0-4, left joints 0-4) [deg];
            clipped to iCub_SIM's limits, as its controller does.
          conditions: one ``Condition`` for all, or B of them.
          takes: (B,) ints, default 0: the examiner's attempt number. Its imprecision is a fixed
            function of (``noise_seed``, pose id, take): the same pose and take give the same copy
            under any condition; another take is a fresh attempt.
          ids: (B,) uint32 names of the poses for the examiner's imprecision; default a hash of each
            pose's float32 bytes. Give them where the same pose may be computed elsewhere with
            other rounding (a pool's pose index: a pose solved or decoded on another CPU differs in
            its last bits, and its hash, so its copy, would differ entirely).

        Returns:
          (B, height, width, 3) uint8 images in BGR order from ``config.camera``. The robot's own
          arms are at its rest pose in these images (it holds still while looking).
        """
        return self._eye(robot_poses_deg, conditions, takes, ids, masks=False)

    def hand_pixels(self, robot_poses_deg, conditions: Condition | Sequence[Condition],
                    takes=None, ids=None) -> np.ndarray:
        """Where the eye camera puts the examiner's hands in each image ``render`` draws with the
        same arguments (the same examiner joints: the same code path, noise and takes), without
        rendering.

        Args:
          robot_poses_deg, conditions, takes, ids: as in ``render``.

        Returns:
          (B, 2, 3) float64 ``eye_pixels`` answers (u [px], v [px], depth [m]) of the right and
          left hand's point (``HAND_SITES``: the fingertips), for ``config``'s camera and image size.
        """
        return self._site_pixels(HAND_SITES, robot_poses_deg, conditions, takes, ids)

    def arm_pixels(self, robot_poses_deg, conditions: Condition | Sequence[Condition],
                   takes=None, ids=None) -> np.ndarray:
        """Where the eye camera puts the examiner's shoulder, elbow and wrist joints (``ARM_SITES``:
        the joints' centres) in each image ``render`` draws with the same arguments, without rendering:
        (B, 2, 3, 3) ``eye_pixels`` answers, examiner arm (right, left) x (shoulder, elbow, wrist).
        The truth a pose detector is judged by (``oneshot.pose``), not for the robot's perception."""
        out = self._site_pixels(sum(ARM_SITES, ()), robot_poses_deg, conditions, takes, ids)
        return out.reshape(len(out), len(E.SIDES), 3, 3)

    def arm_directions(self, robot_poses_deg, takes=None, ids=None) -> np.ndarray:
        """The examiner's true arm directions in each image ``render`` draws with the same arguments:
        (B, 2, 2, 3) examiner arm (right, left) x (upper arm, forearm) x unit xyz in the examiner's own
        frame (x forward, y their left, z up), of the copy actually made (imprecision included). No
        condition is needed: stature, build and room do not turn a direction. The truth a judge of
        imitation is checked against (``eval.pose_eval``)."""
        from robots.examiner.kinematics import arm_vectors

        hinges = jnp.asarray(self._copies(robot_poses_deg, Condition(), takes, ids)[2], jnp.float32)
        if not len(hinges):
            return np.zeros((0, len(E.SIDES), 2, 3))
        arms = [jax.vmap(lambda q, s=side: arm_vectors(q, s)[:2])(hinges[:, i]) for i, side in enumerate(E.SIDES)]
        return np.asarray(jnp.stack(arms, axis=1), np.float64)

    def _site_pixels(self, site_names, robot_poses_deg, conditions, takes, ids) -> np.ndarray:
        poses, conds, examiner = self._copies(robot_poses_deg, conditions, takes, ids)
        out = np.empty((len(poses), len(site_names), 3))
        if not len(poses):
            return out
        cfg = self.config
        model = copy.copy(world_model())  # a fresh copy each call: nothing of the examiner is kept
        index, data = _Index.of(model), mujoco.MjData(model)
        cam, sites = model.camera(cfg.camera).id, [model.site(s).id for s in site_names]
        rest = np.broadcast_to(C.REST_DEG, (2, C.N_ARM))
        for b in range(len(poses)):
            apply_condition(model, index, conds[b], cfg.gaze_pitch_deg)
            set_pose(model, data, index, rest, examiner[b])
            out[b] = eye_pixels(model, data, cam, data.site_xpos[sites], cfg.width, cfg.height)
        return out

    def hands_in_view(self, robot_poses_deg, conditions: Condition | Sequence[Condition],
                      takes=None, ids=None) -> np.ndarray:
        """Whether each image ``render`` draws with the same arguments has the examiner's right and
        left hand in its frame.

        "The hand" is its fingertip point (``HAND_SITES``), projected as ``hand_pixels`` does (the
        camera's pose, fovy and the image aspect); it is in view when it lies inside the image and
        in front of the camera (``in_frame``). Only the frame is tested: a hand hidden behind the
        examiner's body, or the bystander, still counts as in view.

        Args:
          robot_poses_deg, conditions, takes, ids: as in ``render``.

        Returns:
          (B, 2) bool: right hand, left hand (the examiner's own sides).
        """
        uvd = self.hand_pixels(robot_poses_deg, conditions, takes, ids)
        return in_frame(world_model(), uvd, self.config.width, self.config.height)

    def third_person(self, robot_poses_deg, conditions: Condition | Sequence[Condition], takes=None,
                     camera: str = "side", width: int = 640, height: int = 480,
                     examiner: bool = True) -> np.ndarray:
        """Pictures of the game: the robot in each pose and the examiner copying it.

        Args:
          robot_poses_deg, conditions, takes: as in ``render``.
          camera: "side" (both side by side) or "behind" (over the robot's back).
          width, height: image size in pixels.
          examiner: False leaves the examiner out (the robot alone).

        Returns:
          (B, height, width, 3) uint8 BGR images.
        """
        if camera not in VIEW_CAMERAS:
            raise InputError(f"camera {camera!r}: expected one of {VIEW_CAMERAS}")
        if not (16 <= width <= 2048 and 16 <= height <= 2048):
            raise InputError(f"image size {width}x{height}: expected 16..2048 each")
        poses, conds, takes = self._inputs(robot_poses_deg, conditions, takes)
        arms = np.stack([np.concatenate([poses[:, :5], np.broadcast_to(C.REST_DEG[5:], (len(poses), 2))], -1),
                         np.concatenate([poses[:, 5:], np.broadcast_to(C.REST_DEG[5:], (len(poses), 2))], -1)], 1)
        copies = self._examiner(poses, takes) if examiner else None
        return self._draw(width, height, f"stage/{camera}", conds, arms, copies)

    def examiner_masks(self, robot_poses_deg, conditions: Condition | Sequence[Condition],
                       takes=None, ids=None) -> np.ndarray:
        """The examiner's true silhouette in each image ``render`` draws with the same arguments:
        (B, height, width) bool, the pixels where the eye camera sees one of the examiner's geoms
        (MuJoCo's segmentation rendering; the bystander and the room are False). A reference to
        judge the robot's own figure finding by (``oneshot.person``), not for its perception."""
        return self._eye(robot_poses_deg, conditions, takes, ids, masks=True)

    def _eye(self, robot_poses_deg, conditions, takes, ids, masks: bool) -> np.ndarray:
        """The eye camera's pictures (or the examiner's pixels) of the examiner copying each pose,
        the robot at rest: the one body of ``render`` and ``examiner_masks``."""
        poses, conds, examiner = self._copies(robot_poses_deg, conditions, takes, ids)
        rest = np.broadcast_to(C.REST_DEG, (len(poses), 2, C.N_ARM))
        cfg = self.config
        return self._draw(cfg.width, cfg.height, cfg.camera, conds, rest, examiner, masks=masks)

    def empty(self, conditions: Sequence[Condition]) -> np.ndarray:
        """(B, height, width, 3) BGR eye images of the scene with nobody in it, one per condition:
        what the robot sees when the examiner is out of view."""
        rest = np.broadcast_to(C.REST_DEG, (len(conditions), 2, C.N_ARM))
        cfg = self.config
        return self._draw(cfg.width, cfg.height, cfg.camera, list(conditions), rest, None)

    def _inputs(self, robot_poses_deg, conditions, takes):
        poses = np.asarray(robot_poses_deg, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 10:
            raise InputError(f"robot poses: expected shape (B, 10) in degrees, got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise InputError("robot poses: values must be finite numbers (degrees)")
        poses = np.clip(poses, C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1])
        n = len(poses)
        conds = [conditions] * n if isinstance(conditions, Condition) else list(conditions)
        if len(conds) != n or not all(isinstance(c, Condition) for c in conds):
            raise InputError(f"conditions: expected one Condition or {n} of them")
        takes = np.zeros(n, np.uint32) if takes is None else np.asarray(takes)
        if takes.shape != (n,) or not np.issubdtype(takes.dtype, np.integer) or np.any(takes < 0):
            raise InputError(f"takes: expected {n} integers >= 0")
        return poses, conds, takes.astype(np.uint32)

    def _copies(self, robot_poses_deg, conditions, takes, ids=None):
        """Checked inputs and the examiner's (B, 2, 5) hinge angles [deg] for them: the one path by
        which ``render`` and ``hand_pixels`` get the examiner's joints. Returns (poses, conditions,
        hinges)."""
        poses, conds, takes = self._inputs(robot_poses_deg, conditions, takes)
        if ids is not None:
            ids = np.asarray(ids)
            if ids.shape != (len(poses),) or not np.issubdtype(ids.dtype, np.integer) or np.any(ids < 0) \
                    or np.any(ids > np.iinfo(np.uint32).max):
                raise InputError(f"pose ids: expected {len(poses)} integers in 0..2^32-1, got shape {ids.shape}")
        return poses, conds, self._examiner(poses, takes, ids)

    def _examiner(self, poses: np.ndarray, takes: np.ndarray, ids=None) -> np.ndarray:
        n = len(poses)
        chunks = -(-n // _CHUNK)
        pad = chunks * _CHUNK - n
        p32 = np.pad(poses.astype(np.float32), ((0, pad), (0, 0)))
        hashes = np.pad(_pose_hash(p32[:n]) if ids is None else np.asarray(ids, np.uint32), (0, pad))
        takes = np.pad(takes, (0, pad))
        cfg = self.config
        out = []
        for k in range(0, chunks * _CHUNK, _CHUNK):
            q, _ = solve_batch(p32[k:k + _CHUNK], cfg.imitation.mode)
            keys = _keys(cfg.noise_seed, hashes[k:k + _CHUNK], takes[k:k + _CHUNK])
            out.append(np.asarray(noisy_hinges_batch(q, keys, jnp.float32(cfg.imitation.noise_deg))))
        return np.concatenate(out or [np.zeros((0, 2, E.N_JOINTS))]).astype(np.float64)[:n]

    def _draw(self, width, height, camera, conds, robot_arms, examiner, masks: bool = False) -> np.ndarray:
        n = len(conds)
        out = np.empty((n, height, width), bool) if masks else np.empty((n, height, width, 3), np.uint8)
        if n == 0:
            return out
        cfg = self.config

        def job(indices):
            def run(canvases):
                key = (width, height)
                if key not in canvases:
                    canvases[key] = _Canvas(width, height, cfg.multisample)
                cv = canvases[key]
                for b in indices:
                    apply_condition(cv.model, cv.index, conds[b], cfg.gaze_pitch_deg)
                    set_pose(cv.model, cv.data, cv.index, robot_arms[b],
                             None if examiner is None else examiner[b])
                    cv.draw(camera, cfg.shadows, cfg.reflections, out[b])
            return run

        with self._lock:
            if not self._workers:
                raise RuntimeError("World is closed")
            chunks = [c for c in np.array_split(np.arange(n), len(self._workers)) if len(c)]
            futures = [self._workers[i].submit(job(c)) for i, c in enumerate(chunks)]
            for f in futures:
                f.result()
        return out


CANONICAL_POSES = np.array(
    [
        [-25, 20, 0, 50, 0, -25, 20, 0, 50, 0],  # iCub_SIM home
        [0, 90, 0, 15.5, 0, 0, 90, 0, 15.5, 0],  # both arms out sideways
        [-90, 20, 0, 15.5, 0, -25, 20, 0, 50, 0],  # right arm forward
        [-25, 20, 0, 50, 0, 0, 160, 0, 15.5, 0],  # left arm up
        [-60, 40, 30, 100, 0, -60, 40, 30, 100, 0],  # both forearms up in front
        [-40, 60, 20, 70, 60, -90, 30, -20, 30, -60],  # two different arms
    ],
    dtype=float,
)
"""Poses that are easy to judge by eye (rows of the paper's 10 numbers, degrees)."""


def out_of_view_fraction(world: World, poses_deg, conditions: Sequence[Condition], takes=None) -> float:
    """The share of images with at least one of the examiner's hands out of the frame
    (``World.hands_in_view``), over every pose shown under every condition.

    Args:
      world: the world.
      poses_deg: (P, 10) robot poses [deg].
      conditions: K conditions.
      takes: (P,) takes of the poses, default 0 (the same under every condition).

    Returns:
      The fraction of the P * K images, in [0, 1].
    """
    poses = np.asarray(poses_deg, np.float64)
    k = len(conditions)
    if poses.ndim != 2 or not len(poses) or not k:
        raise InputError(f"out of view: expected (P >= 1, 10) poses and >= 1 condition, got {poses.shape} "
                         f"and {k}")
    t = None if takes is None else np.repeat(np.asarray(takes), k)
    seen = world.hands_in_view(np.repeat(poses, k, axis=0), [c for _ in poses for c in conditions], t)
    return float(np.mean(~seen.all(axis=1)))


def demo_poses(n: int, seed: int = 0) -> np.ndarray:
    """``n`` robot poses: the canonical ones first, then random ones within iCub_SIM's joint and
    coupled shoulder limits. Returns (n, 10) degrees."""
    if n < 1:
        raise InputError(f"number of poses must be >= 1, got {n}")
    out = list(CANONICAL_POSES[:n])
    rng = np.random.default_rng(seed)
    lo, hi = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
    while len(out) < n:
        p = rng.uniform(lo, hi)
        if C.within_limits(p[:5]) and C.within_limits(p[5:]):
            out.append(p.round(1))
    return np.stack(out)


def label_tile(image: np.ndarray, text: str, scale: float | None = None) -> np.ndarray:
    """A copy of ``image`` with ``text`` in its top-left corner (white on a black outline), as the
    sheets label their tiles; ``scale`` by default follows the image's width."""
    return _label(image, text, max(0.42, image.shape[1] / 560) if scale is None else scale)


def _label(image: np.ndarray, text: str, scale: float = 0.42) -> np.ndarray:
    import cv2

    image = image.copy()
    y = 6 + round(24 * scale)
    for colour, thick in (((0, 0, 0), max(3, round(6 * scale))), ((255, 255, 255), max(1, round(2 * scale)))):
        cv2.putText(image, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)
    return image


def contact_sheet(world: World, poses_deg: np.ndarray, conditions: Sequence[Condition]) -> np.ndarray:
    """One picture to judge the examiner at a glance: a row per pose, the robot seen from behind
    (image right = its right) and then what its eye sees of the examiner copying it under each
    condition (mirrored copies then look like a mirror image of the first column).

    Args:
      world: the renderer.
      poses_deg: (P, 10) robot poses [deg].
      conditions: K conditions (columns).

    Returns:
      (P * h, (K + 1) * w, 3) uint8 BGR image, h x w the world's eye image size.
    """
    cfg = world.config
    p, k = len(poses_deg), len(conditions)
    robot = world.third_person(poses_deg, conditions[0], camera="behind", width=cfg.width, height=cfg.height,
                               examiner=False)
    eye = world.render(np.repeat(poses_deg, k, axis=0), [c for _ in range(p) for c in conditions])
    rows = []
    for i in range(p):
        tiles = [_label(robot[i], f"pose {i}: robot from behind")]
        tiles += [_label(eye[i * k + j], f"eye, {conditions[j].split} condition {j}") for j in range(k)]
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def condition_sheet(world: World, pose_deg: np.ndarray, rows: Sequence[Sequence[Condition]],
                    labels: Sequence[Sequence[str]]) -> np.ndarray:
    """A grid of what the robot's eye sees of the examiner copying one pose under many conditions,
    e.g. a row per base condition and a column per level of change.

    Args:
      world: the renderer.
      pose_deg: (10,) the robot's pose [deg].
      rows: R rows of C conditions each.
      labels: R rows of C labels, written on the tiles.

    Returns:
      (R * h, C * w, 3) uint8 BGR image, h x w the world's eye image size.
    """
    flat = [c for row in rows for c in row]
    shape = [len(row) for row in rows]
    if not flat or len(set(shape)) != 1 or [len(row) for row in labels] != shape:
        raise InputError(f"condition sheet: expected rows of equal length and a label per condition, got "
                         f"{shape} conditions and {[len(row) for row in labels]} labels")
    eye = world.render(np.tile(np.asarray(pose_deg, float), (len(flat), 1)), flat)
    scale = max(0.42, world.config.width / 560)
    tiles = [_label(img, text, scale) for img, text in zip(eye, (t for row in labels for t in row))]
    k = shape[0]
    return np.concatenate([np.concatenate(tiles[i * k:(i + 1) * k], axis=1) for i in range(len(rows))], axis=0)
