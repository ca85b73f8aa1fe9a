"""The keys of the mirror game (``eval.mirror``): F's whole-image heads, its crop heads and
BlazePose's arm directions, for the robot's reflection and for the person alike."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from eval import defaults, session

if TYPE_CHECKING:
    from eval.mirror import MirrorSpec


class MirrorKeys:
    """The keys of a batch of images under every head measured: the whole-image heads from one run
    of the ViT, the crop heads (``eval.views.CROP_HEADS``) from one run on the figure's crops, and
    BlazePose's (``eval.views.POSE_HEADS``) on the figure's square; the figure is the person's,
    found against the empty room, or the robot's own silhouette in the mirror
    (``robots.mirror.MirrorWorld.body_mask``)."""

    def __init__(self, spec: MirrorSpec):
        from eval.game import HEADS
        from eval.views import CROP_HEADS, POSE_HEADS

        self.pixels = spec.extractor == "pixels"
        self.found: list[float] = []  # BlazePose: the share of each batch with a skeleton found
        if self.pixels:
            self.perception = session.load_perception("pixels")
            self.names = ("pixels",)
            return
        self.names = tuple(spec.heads)
        self.whole = {h: HEADS[h] for h in spec.heads if h in HEADS}
        self.crops = {h: CROP_HEADS[h] for h in spec.heads if h in CROP_HEADS}
        self.poses = {h: POSE_HEADS[h] for h in spec.heads if h in POSE_HEADS}
        if self.whole or self.crops:
            from oneshot.extractor import load_extractor

            self.extractor = load_extractor(session.extractor_config(defaults.WHOLE_IMAGE_HEAD))

    @property
    def needs_masks(self) -> bool:
        return not self.pixels and bool(self.crops or self.poses)

    def _pose_keys(self, images, background, masks) -> dict[str, np.ndarray]:
        """BlazePose's keys: the square from the figure's mask (the robot's own silhouette) where
        given, else against ``background`` (the person's empty room)."""
        from eval.views import detector, pose_key
        from oneshot.person import square_box
        from oneshot.pose.blazepose import Roi

        det = detector()
        if masks is None:
            skeletons = [det(i, background) for i in images]
        else:
            skeletons = []
            for i, k in zip(images, masks):
                x0, y0, side = square_box(k, det.config.margin)
                skeletons.append(det.landmarks(i, Roi((x0 + side / 2, y0 + side / 2), side)))
        self.found.append(float(np.mean([sk.found for sk in skeletons])))
        return {n: np.stack([pose_key(sk, h.kind) for sk in skeletons]) for n, h in self.poses.items()}

    def __iter__(self):
        return iter(self.names)

    def __call__(self, images: np.ndarray, background: np.ndarray | None = None,
                 masks: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """{head: (N, n)} of the images; the crops from the figures' ``masks`` (N, H, W) where given,
        else against ``background``."""
        if self.pixels:
            return {"pixels": np.asarray(self.perception.batch(list(images)), np.float32)}
        out = {}
        if self.whole:
            got = self.extractor.heads(list(images), list(self.whole.values()))
            out.update({n: np.asarray(got[s], np.float32) for n, s in self.whole.items()})
        if self.crops:
            from eval.views import CROP, crop_features, crop_heads
            from oneshot.person import crop_from_mask

            if masks is not None:
                got = crop_heads(self.extractor, [crop_from_mask(i, k, CROP) for i, k in zip(images, masks)], self.crops)
            else:
                got = crop_features(self.extractor, images, background, self.crops, where="mirror game image")
            out.update({n: np.asarray(v, np.float32) for n, v in got.items()})
        if self.poses:
            out.update(self._pose_keys(images, background, masks))
        return {n: out[n] for n in self.names}
