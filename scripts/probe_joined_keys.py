"""The probe of joined keys: F's colour crop and the pose detector's arm directions in one key.

    python -m scripts.probe_joined_keys [--preset full|demo] [--weights 0.5 1 2] [--out runs/joined]

The two best heads of the full benchmark fail in different places: the colour crop (DINOv2 on the
examiner's crop, their own colours) is best with the same person and light, the detector's arm
directions (``pose_dirs``: 12 numbers, appearance-free) under strong changes. A joined key is
``[unit(crop), sqrt(w) unit(pose_dirs)]``: its inner product is ``cos_crop + w cos_pose`` for
unit parts, so a cosine memory on it weighs the two similarities by w (the memory's own centring
and normalisation then act on the joined vector).

The joined heads are added to every role's pools (no F is run: they are made from the cached
heads) and the benchmark runs as it always does: the default is chosen among all candidates,
joined heads included, on the selection conditions; the MLP's settings and the nuisance ranks on
validation conditions; the held-out table reports every head. Its JSON and figures are the
benchmark's own (``benchmark_run.run``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

APPEARANCE = ("crop_colours_pool4_relative", "crop_pool4_relative")
"""The joined heads' first part: the colour crop where the preset has it (the full one), else the
crop (the demo's)."""
POSE = "pose_dirs"


def joined_name(w: float) -> str:
    return f"joined_w{w:g}"


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.where(n > 0, n, 1.0)


def join(a, b, w: float):
    """The pool whose features are ``[unit(a), sqrt(w) unit(b)]``, NaN where either part is."""
    if a.sections != b.sections or a.levels != b.levels or a.features.shape[:3] != b.features.shape[:3]:
        raise ValueError(f"joined keys: the parts' pools differ ({a.sections} against {b.sections})")
    f = np.concatenate([_unit(np.asarray(a.features, np.float64)),
                        np.sqrt(w) * _unit(np.asarray(b.features, np.float64))], axis=-1).astype(np.float32)
    return dataclasses.replace(a, features=f)


ALONE = "pose_dirs_alone"
"""The detector's arm directions on the examiner alone (``eval.views.examiner_alone``: the other
figures' pixels painted over with the empty room's), the ``--alone`` option's pose part."""


def add_joined(pools: dict, weights, pose: str = POSE) -> dict:
    """{role: {head: pool}} with the joined heads added to every role (the same parts in each)."""
    first = next(h for h in APPEARANCE if all(h in heads for heads in pools.values()))
    for heads in pools.values():
        for w in weights:
            heads[joined_name(w)] = join(heads[first], heads[pose], w)
    return pools


def add_alone(pools: dict, spec, extractor, generator, natural, progress: bool) -> dict:
    """Every role's pools with :data:`ALONE` added (rendered and detected once, then cached)."""
    from eval import benchmark as B
    from eval.views import PoseHead
    from robots.scene import World, WorldConfig

    with World(WorldConfig()) as world:
        for role, heads in pools.items():
            got, _, _ = B.load_pool(spec, role, world, extractor, generator, natural, progress,
                                    heads={ALONE: PoseHead("dirs", colours=True)})
            heads[ALONE] = got[ALONE]
    return pools


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=("full", "demo"), default="full")
    ap.add_argument("--weights", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--out", default="runs/joined")
    ap.add_argument("--alone", action="store_true",
                    help="also the detector on the examiner alone (other figures painted over with the empty "
                    "room), as a head of its own and as the joined keys' pose part")
    a = ap.parse_args(argv)
    if any(not w > 0 for w in a.weights):
        ap.error(f"--weights {a.weights}: each weight must be > 0")

    from eval import benchmark as B
    from eval import benchmark_run
    from oneshot import compilation

    compilation.enable()
    spec = B.BenchmarkSpec.full() if a.preset == "full" else B.DemoSpec()
    original = benchmark_run._pools

    def pools_with_joined(spec_, extractor, generator, natural, progress, *rest, **kwargs):
        pools, images, seconds, hands = original(spec_, extractor, generator, natural, progress, *rest, **kwargs)
        if a.alone:
            add_alone(pools, spec_, extractor, generator, natural, progress)
        return add_joined(pools, a.weights, ALONE if a.alone else POSE), images, seconds, hands

    benchmark_run._pools = pools_with_joined
    try:
        benchmark_run.run(spec, a.out)
    finally:
        benchmark_run._pools = original
    return 0


if __name__ == "__main__":
    sys.exit(main())
