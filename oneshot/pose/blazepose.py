"""A person's body landmarks in an image: BlazePose's detector and landmark model, offline.

Two steps, as the models were made to be run:

1. **Where the person is**, a square region of interest (ROI) turned to the body's axis. With a
   picture of the empty room (``background``) it comes from the difference with it
   (``oneshot.person.person_mask``: the largest figure), its bounding box grown by ``margin`` and
   made square, upright. Without one, BlazePose's detector finds it: the picture letterboxed to
   224 x 224 with values in [-1, 1]; of its 2,254 anchors (SSD anchors on 28 x 28, 14 x 14 and
   7 x 7 grids, 2, 2 and 6 a cell, fixed size) those scoring at least ``min_detection`` give
   each a hips' centre and a point beyond the head, and one is kept (``pick``): by default the
   largest, the person nearest the camera, who is the one playing; the ROI is centred on the hips,
   its side 2 x their distance x ``roi_scale``, turned so that hips -> head points up. (One person
   is looked for; MediaPipe's own pipeline keeps the best score and blends overlapping anchors.)
   Measured on training-split conditions (``python -m scripts.probe_pose_pick``: 10 rooms x 12
   poses, same and crowd), the largest against the best score: median joint error 4.5 against
   4.8 px at same, 6.0 against 10.8 px in a crowd (errors over 20 px 11.7% against 40%).
2. **The landmarks**: the ROI resampled to 256 x 256 RGB in [0, 1], the landmark model's 33 body
   landmarks (x, y in the crop's pixels, a relative depth z, visibility and presence as logits),
   its pose score, and 33 *world* landmarks (metres, centred between the hips, axes turned like the
   crop's). Coordinates are mapped back to the image; world landmarks are turned back to the
   image's axes (x right, y down, z away from the camera).

3. **Facing the camera** (``facing_camera``, on by default: in the game the person faces the robot).
   Without the face in view (a tall person near the camera, the head above the frame) the model
   may take the front for the back and swap the person's sides: their left shoulder then lies on
   the image's left. Such a skeleton's left and right landmarks are swapped back. Measured on 368
   skeletons of training-split conditions (12 rooms x same and strong, 16 poses; not the test
   split): 10% were swapped, and swapping them back took the mean arm-direction error from 31.5
   to 25.2 deg (errors over 45 deg: 13.6% -> 6.0%); also negating their depth was worse (26.0).

A picture with nobody in it gives ``Skeleton.found = False`` (nobody against the empty room, no
detection, or a pose score under ``min_pose``), never a made-up pose. The landmark numbering is
BlazePose's (:data:`NAMES`); "left" and "right" are the person's own sides.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from oneshot.errors import InputError, NobodyInView

NAMES = ("nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
         "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
         "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
         "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip", "right_hip",
         "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel",
         "left_foot_index", "right_foot_index")
"""BlazePose's 33 body landmarks, in the model's order."""

SIDE_SWAP = np.array([NAMES.index(n.replace("left", "@").replace("right", "left").replace("@", "right"))
                      for n in NAMES])
"""Each landmark's number on the person's other side (itself for the nose)."""

ARM = np.array([[12, 14, 16], [11, 13, 15]])
"""(2, 3): the person's (right, left) arm x (shoulder, elbow, wrist) landmark numbers."""

HIPS = (24, 23)

DETECTOR_SIZE, LANDMARK_SIZE = 224, 256


@dataclasses.dataclass(frozen=True)
class PoseConfig:
    """How the person is found and their landmarks read.

    Attributes:
      min_detection: the detector's score (0..1) below which nobody is found.
      min_pose: the landmark model's pose score (0..1) below which nobody is found.
      roi_scale: the detector ROI's side over twice the hips-to-head-point distance (MediaPipe's 1.25).
      margin: the background ROI: the figure's box grows by this fraction of its longer side a side.
      threads: the interpreters' CPU threads.
      refine: landmark passes after the first, each on the ROI the last one's landmarks give.
      facing_camera: the person faces the camera: a skeleton with the sides swapped (the left
        shoulder on the image's left) has its left and right landmarks swapped back.
      pick: which of the detector's anchors scoring at least ``min_detection`` gives the person:
        "largest" (the longest hips -> head axis: the person nearest the camera, the one playing)
        or "score" (the best-scoring one).
    """

    min_detection: float = 0.5
    min_pose: float = 0.5
    roi_scale: float = 1.25
    margin: float = 0.15
    threads: int = 1
    refine: int = 0
    facing_camera: bool = True
    pick: str = "largest"

    def __post_init__(self):
        for name in ("min_detection", "min_pose"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"pose config: {name} = {getattr(self, name)}, expected 0..1")
        if self.pick not in ("largest", "score"):
            raise InputError(f"pose config: pick {self.pick!r}, expected 'largest' or 'score'")
        if not (0.5 <= self.roi_scale <= 4.0 and 0.0 <= self.margin <= 1.0 and self.threads >= 1):
            raise InputError(f"pose config: roi_scale {self.roi_scale} (expected 0.5..4), margin "
                             f"{self.margin} (0..1), threads {self.threads} (>= 1)")


@dataclasses.dataclass(frozen=True)
class Roi:
    """A square region of the image: centre (x, y) [px], side [px], and ``up``, the unit image
    direction of the crop's up (hips -> head; (0, -1) for an upright person)."""

    centre: tuple[float, float]
    side: float
    up: tuple[float, float] = (0.0, -1.0)

    def crop_to_image(self) -> np.ndarray:
        """(2, 3) affine map of a 256-crop's pixel (u, v) to the image's (x, y)."""
        ux, uy = self.up
        x_axis, y_axis = np.array([-uy, ux]), np.array([-ux, -uy])
        s = self.side / LANDMARK_SIZE
        origin = np.asarray(self.centre) - 0.5 * self.side * (x_axis + y_axis)
        return np.stack([s * x_axis, s * y_axis, origin], axis=1)


@dataclasses.dataclass(frozen=True)
class Skeleton:
    """What the landmark model saw. Arrays are NaN where nobody was found.

    Attributes:
      found: a person was found (see the module docstring).
      xy: (33, 2) image pixels (x right, y down).
      z: (33,) relative depth, in the crop's pixels scaled to the image's (smaller is nearer).
      visibility: (33,) the model's visibility probability of each landmark.
      world: (33, 3) metres, centred between the hips, image axes (x right, y down, z away).
      score: the pose score (0 where nothing was detected).
      roi: the region the landmarks were read in, or None.
    """

    found: bool
    xy: np.ndarray
    z: np.ndarray
    visibility: np.ndarray
    world: np.ndarray
    score: float
    roi: Roi | None

    @classmethod
    def nobody(cls, score: float = 0.0, roi: Roi | None = None) -> "Skeleton":
        nan = np.full((len(NAMES), 3), np.nan)
        return cls(False, nan[:, :2].copy(), nan[:, 0].copy(), nan[:, 0].copy(), nan.copy(), float(score), roi)


def _anchors() -> np.ndarray:
    """(2254, 2) anchor centres in [0, 1] of the 224 detector: grids of strides 8, 16, 32 with 2, 2
    and 6 anchors a cell (its five layers of strides 8, 16, 32, 32, 32 at 2 anchors each, the three
    of stride 32 sharing one grid)."""
    out = []
    for stride, per_cell in ((8, 2), (16, 2), (32, 6)):
        n = DETECTOR_SIZE // stride
        yy, xx = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
        out.append(np.repeat(np.stack([xx.ravel(), yy.ravel()], -1), per_cell, axis=0))
    return np.concatenate(out)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -60.0, 60.0)))


def check_image(image, where: str = "image") -> np.ndarray:
    """The image as (H, W, 3) uint8 BGR, or a one-line InputError naming ``where``."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 16:
        raise InputError(f"{where}: expected an (H, W, 3) uint8 BGR image at least 16 px a side, "
                         f"got {image.dtype} {image.shape}")
    return image


class PoseDetector:
    """BlazePose's detector and full landmark model (``oneshot.pose.model``'s cached files).

    Not thread-safe: one instance a thread.
    """

    def __init__(self, config: PoseConfig = PoseConfig()):
        from oneshot.pose.model import interpreter

        self.config = config
        self._det = interpreter("pose_detection.tflite", config.threads)
        self._lm = interpreter("pose_landmark_full.tflite", config.threads)
        self._anchors = _anchors()
        d_out = {tuple(d["shape"]): d["index"] for d in self._det.get_output_details()}
        self._det_io = (self._det.get_input_details()[0]["index"], d_out[(1, 2254, 12)], d_out[(1, 2254, 1)])
        l_out = {d["name"]: d["index"] for d in self._lm.get_output_details()}
        self._lm_io = (self._lm.get_input_details()[0]["index"], l_out["Identity"], l_out["Identity_1"],
                       l_out["Identity_4"])

    def detect(self, image: np.ndarray) -> tuple[Roi | None, float]:
        """The detector's ROI of the best-scoring person and its score (None below ``min_detection``)."""
        image = check_image(image)
        h, w = image.shape[:2]
        scale = DETECTOR_SIZE / max(h, w)
        nw, nh = round(w * scale), round(h * scale)
        px, py = (DETECTOR_SIZE - nw) // 2, (DETECTOR_SIZE - nh) // 2
        box = np.zeros((DETECTOR_SIZE, DETECTOR_SIZE, 3), np.float32) - 1.0
        rgb = cv2.cvtColor(cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
        box[py:py + nh, px:px + nw] = rgb.astype(np.float32) / 127.5 - 1.0
        inp, reg_i, score_i = self._det_io
        self._det.set_tensor(inp, box[None])
        self._det.invoke()
        scores = _sigmoid(self._det.get_tensor(score_i)[0, :, 0])
        ok = np.flatnonzero(scores >= self.config.min_detection)
        if not len(ok):
            return None, float(scores.max())
        raw = self._det.get_tensor(reg_i)[0, ok]
        kps = raw[:, 4:8].reshape(-1, 2, 2) / DETECTOR_SIZE + self._anchors[ok][:, None]  # hips' centre, head point
        if self.config.pick == "largest":  # the nearest person: the longest hips -> head axis
            best = int(np.argmax(np.linalg.norm(kps[:, 1] - kps[:, 0], axis=-1)))
        else:
            best = int(np.argmax(scores[ok]))
        kp = (kps[best] * DETECTOR_SIZE - [px, py]) / scale  # letterbox -> image pixels
        return self._roi_of(kp), float(scores[ok][best])

    def roi_from_background(self, image: np.ndarray, background: np.ndarray, crop=None) -> Roi | None:
        """The upright ROI of the largest figure that differs from the empty room (None: nobody)."""
        from oneshot.person import CropConfig, person_mask

        try:
            mask, _ = person_mask(image, background, crop or CropConfig())
        except NobodyInView:  # any other bad input (a background of another size) is said
            return None
        return self.roi_from_mask(mask)

    def roi_from_mask(self, mask: np.ndarray) -> Roi:
        """The upright ROI of a person's (H, W) bool mask: its square box grown by the margin."""
        from oneshot.person import square_box

        x0, y0, side = square_box(mask, self.config.margin)
        return Roi((x0 + side / 2, y0 + side / 2), side)

    def landmarks(self, image: np.ndarray, roi: Roi) -> Skeleton:
        """The landmark model on ``roi`` of the image, mapped back to the image; with ``refine``
        passes, each on the ROI the last one's alignment landmarks (33: the hips' centre, 34: a point
        beyond the head) give, as for the detector's keypoints."""
        sk, align = self._landmarks(image, roi)
        for _ in range(self.config.refine):
            if align is None:
                break
            roi2 = self._roi_of(align)
            if roi2 is None:
                break
            sk2, align = self._landmarks(image, roi2)
            if not sk2.found:
                break
            sk = sk2
        return sk

    def _roi_of(self, kp: np.ndarray) -> Roi | None:
        axis = kp[1] - kp[0]
        length = float(np.linalg.norm(axis))
        if not np.isfinite(length) or length < 1e-6:
            return None
        return Roi((float(kp[0, 0]), float(kp[0, 1])), 2.0 * length * self.config.roi_scale,
                   (float(axis[0] / length), float(axis[1] / length)))

    def _landmarks(self, image: np.ndarray, roi: Roi):
        image = check_image(image)
        a = roi.crop_to_image()
        crop = cv2.warpAffine(image, a, (LANDMARK_SIZE, LANDMARK_SIZE), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        inp, lm_i, score_i, world_i = self._lm_io
        self._lm.set_tensor(inp, (cv2.cvtColor(crop, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0)[None])
        self._lm.invoke()
        score = float(self._lm.get_tensor(score_i).ravel()[0])
        if not score >= self.config.min_pose:
            return Skeleton.nobody(score, roi), None
        raw = self._lm.get_tensor(lm_i).reshape(-1, 5).astype(np.float64)
        lm = raw[:len(NAMES)]
        world = self._lm.get_tensor(world_i).reshape(-1, 3)[:len(NAMES)].astype(np.float64)
        xy = lm[:, :2] @ a[:, :2].T + a[:, 2]
        turn = a[:, :2] / (roi.side / LANDMARK_SIZE)  # the crop's axes in the image (a rotation)
        world = np.concatenate([world[:, :2] @ turn.T, world[:, 2:]], axis=1)
        sk = Skeleton(True, xy, lm[:, 2] * roi.side / LANDMARK_SIZE, _sigmoid(lm[:, 3]), world, score, roi)
        if self.config.facing_camera and xy[11, 0] < xy[12, 0]:  # the sides swapped (module docstring, 3.)
            sk = dataclasses.replace(sk, xy=xy[SIDE_SWAP], z=sk.z[SIDE_SWAP], visibility=sk.visibility[SIDE_SWAP],
                                     world=world[SIDE_SWAP])
        return sk, raw[33:35, :2] @ a[:, :2].T + a[:, 2]

    def __call__(self, image: np.ndarray, background: np.ndarray | None = None, crop=None) -> Skeleton:
        """The person's skeleton: the ROI from the empty room where ``background`` is given, else
        from the detector; ``Skeleton.found`` False where nobody is in view."""
        image = check_image(image)
        if background is not None:
            roi, score = self.roi_from_background(image, check_image(background, "background"), crop), 1.0
        else:
            roi, score = self.detect(image)
        return self.landmarks(image, roi) if roi is not None else Skeleton.nobody(0.0 if background is not None else score)


def arm_directions(skeleton: Skeleton) -> np.ndarray:
    """(2, 2, 3) the person's (right, left) upper arm and forearm directions (unit) in the person's
    own frame as the camera sees them, from the world landmarks: x forward (toward the camera), y the
    person's left (the image's right, for a person facing the camera), z up. NaN where not found."""
    p = skeleton.world[ARM]  # (2, 3 points, 3) image axes
    seg = p[:, 1:] - p[:, :-1]
    e = np.stack([-seg[..., 2], seg[..., 0], -seg[..., 1]], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return e / np.linalg.norm(e, axis=-1, keepdims=True)
