"""The benchmark's frozen specification, its three sets of conditions, and its feature pools.

``oneshot benchmark`` is the one place held-out results come from. Its specification is versioned
and frozen: a :class:`BenchmarkSpec` (presets ``full``, ``demo``, ``quick``) and :data:`VERSION`
fix every number, and the spec's digest names its pools and its results.

The independent units are people x rooms, the base conditions. Three disjoint sets of them, each
used for one thing only:

- ``selection`` (training palette): choosing options, e.g. the default memory and feature head;
- ``validation`` (training palette, other draws): fitting learned parts and their settings, e.g.
  the gradual MLP's;
- ``test`` (the held-out palette: colours, skin tones, hair colours and backdrop patterns never
  seen in training): reporting. Code that selects or fits refuses a test pool
  (``eval.trials.refuse_test``).

A pool renders each pose only where it is used (``eval.trials.Section``): the candidates to teach
at ``same`` (and, on test conditions, at ``retake``: the same condition, the examiner's next
attempt, for the one-shot check on a taught pose's other image), and the test poses at every level
of change. Test poses come in two kinds, reported apart: ``shown``, G(v) with v from the prior (what
ACQUIRE sees), and ``natural``, poses of the natural-pose dataset's held-out part, which the VAE never
trained on (what a person shows at USE time; there the oracle G(E(p)) is a real bound).

One concept: the frozen specification and the pools it defines (their plan, poses, conditions and
cache). It stays one file so that everything that fixes a benchmark number is read in one place.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval.game import HEADS, _render_and_extract, pose_ids, prior_latents, world_code_digest
from eval.views import (COLOUR_HEADS, CROP_HEADS, MIRRORED, POSE_HEADS, augmented_heads, describe, head_plan,
                        load_by_view, mirrored_heads, needs_colours, reference_colours, split_views)
from eval.pools import FeaturePool, Games, Section, first_games, write_pool_file  # noqa: F401 (first_games: the benchmark's name)
from eval.pools import draw_games_of_kind as draw_games  # noqa: F401 (the benchmark's stratified games)
from oneshot.augment import AugmentConfig
from oneshot.errors import InputError
from oneshot.extractor import QUANTIZE
from oneshot.paths import build_lock, cache_dir
from robots.examiner.conditions import LEVELS, perturb, sample_conditions

VERSION = "6"
"""The benchmark's version: it changes whenever what a spec means changes (levels, pose kinds,
condition draws), so results of two versions are never compared as if they were one. Version 2:
a selection or validation pool holds ``select_candidates`` teach candidates and each of its games
teaches ``select_teach_poses`` of them (in version 1 every game taught all of them, so the games of
one condition differed only in order and test poses; ``--select-candidates`` equal to
``--select-teach-poses`` gives version 1's pools). Version 3: the colour crop keeps the examiner's
colours where half of the figure has them (``eval.views.CROP_COLOURS``; 0.6 before), and its heads
are reported but are candidates for the default only with ``colour_candidates`` (they were
before): they need a picture of the person alone, which the live system does not take. Version 4:
the crop view's crop (``eval.views.CROP``) cuts the figure to the colours of its front person, found
in each image itself (``oneshot.colours.front_colours``), so that a bystander touching the examiner
leaves the crop without any picture of the examiner alone. Version 5: the crops' difference with the
empty room has a weak threshold (``CropConfig.weak`` = 12): pixels that differ by more than 12 join
the changed pixels they touch, so a shirt of the wall's colour, which differs from the wall by its
shading only, stays in the examiner's mask. Version 6: the crop view has a second head, the patch
tokens on an 8x8 grid (``crop_pool8_relative``), a candidate for the default like every head.
Version 7 was run and not kept (README, "Local linear answers"): version 6 with nine local linear
candidates (``MemoryConfig.local_linear``); its games took 4,011 s on the 2-core CPU against version
6's 560 s, so the candidates are out again and the version is 6."""

POOL_VERSION = "1"
"""What a cached pool's content means (its plan, poses, conditions and heads are in its name too):
apart from :data:`VERSION`, so that a new spec version whose pools hold the same images reuses them
(version 2 changed the selection games, not what a pool of a given plan holds)."""

RETAKE = "retake"
"""A pool level that is not a change of condition: the base condition, the examiner's next take."""

POOL_HEADS = {**HEADS, **CROP_HEADS}
"""The heads of a benchmark pool: of the whole eye image (``eval.game.HEADS``) and of the examiner's
crop (``eval.views.CROP_HEADS``), each view cached apart (a head added to one keeps the other's)."""

MIRRORED_HEADS = mirrored_heads(POOL_HEADS)
"""The mirrored twins of :data:`POOL_HEADS`, which a test pool holds where its spec asks
(``BenchmarkSpec.mirror``): two more runs of F per teach candidate (``eval.views.head_plan``)."""

ROLE_SEEDS = {"selection": 1000, "validation": 2000, "test": 3000, "adapter": 4000}
"""Base-condition draws are seeded by role (and the spec's seed), so the three sets never share one."""


@dataclasses.dataclass(frozen=True)
class BenchmarkSpec:
    """Everything that fixes the benchmark's numbers.

    Attributes:
      name: the preset's name ("full", "demo", "quick" or a user's).
      selection_conditions: base conditions for choosing options (training palette).
      validation_conditions: base conditions for fitting learned parts (training palette).
      test_conditions: held-out base conditions for reporting.
      teach_poses: candidates to teach per test game (the largest pair count).
      select_teach_poses: poses taught per selection or validation game.
      select_candidates: teach candidates in a selection or validation pool, of which each game
        draws its own ``select_teach_poses`` (at 40 of 120 two games share 13 taught poses on
        average, so the games of a condition are distinct memories, not one memory tested on other
        poses).
      shown_tests: shown test poses in a pool (G(v), v from the prior).
      natural_tests: natural test poses in a test pool (the dataset's held-out part).
      tests_per_game: test poses per game, drawn from a pool's test poses of one kind.
      games_per_condition: test games per base condition.
      select_games_per_condition: selection and validation games per base condition.
      mlp_games_per_condition: of those, and of the test games, the ones the gradual MLP plays (its
        Adam steps on 6144 pooled features cost seconds a game on 2 cores); its interval is still
        clustered over every base condition.
      counts: taught-pair counts of the learning curves (each at most ``teach_poses``).
      levels: levels of change tested.
      seed: seeds conditions, poses and games.
      dataset_quick: play on the quick natural-pose dataset (and its VAE), not the embedded one.
      extractor: the feature model F, a registered name (``dinov2-s14``, the project's backbone;
        ``dino-vits8``, the paper's ViT-S/8, once its ONNX is in the cache) or the path of an ONNX
        image model. The pools are cached per model (its SHA-256 names them).
      mirror: also measure the default taught each pair twice, as shown and mirrored left to right
        (the row default_mirrored; the test pool holds the mirrored views of the teach candidates).
        Off in the full preset since it was measured and not adopted (README); on in the quick one.
      augment: augmented copies of each taught crop (``oneshot.augment``: the person's colours, build
        and place changed; 0: none): the selection and test pools hold F of each copy of the teach
        candidates' crops, for every crop head; whether the copies help the default is measured on
        selection conditions (``eval.selection.choose_augment``), and the test rows default_augmented
        (and default_nuisance_augmented) teach each pair with its copies' keys too. ``augment`` more
        runs of F per teach candidate and crop view.
      augment_moves: the copies also change the examiner's size, width and place (False: their
        colours only).
      adapter_conditions: base conditions of the training palette (a fourth set, apart from the
        other three; 0: none) whose shown poses, at every level, give the key adapter's nuisance
        directions (``eval.adapter``: learned on many people); its rank is chosen on the validation
        conditions, and the test rows default_adapted and the adapter's learning curve over the
        number of training people report it.
      colours: every pool also holds the heads of the crop cut to the examiner's own colours
        (eval.views.COLOUR_HEADS), reported beside the other heads.
      colour_candidates: the colour crop's heads are candidates for the default too (off: the
        default must be a head that every command, the live system included, can run; the colour
        crop needs a picture of the person alone).
      pose: pools hold the pose view's keys (eval.views.POSE_HEADS: BlazePose's arm landmarks, no
        F; needs the pose extra), and every test table the peer (eval.peer) and the memory on them.
      pose_candidates: the pose view's heads are candidates for the default too (README).
      backend: what runs F: onnx (onnxruntime on the CPU) or jax (the same ViT in JAX, on the GPU
        where JAX has one); jax pools are cached apart.
      dtype: F's matrix products under the jax backend: float32 or bfloat16.
      quantize: none (F in float32) or int8: onnxruntime runs the model's dynamically quantised
        twin (``oneshot.extractor.model.quantize_model``; the onnx backend only); its pools are
        cached apart (F's identity names it).
    """

    name: str = "full"
    selection_conditions: int = 4
    validation_conditions: int = 4
    test_conditions: int = 16
    teach_poses: int = 100
    select_teach_poses: int = 40
    select_candidates: int = 120
    shown_tests: int = 12
    natural_tests: int = 12
    tests_per_game: int = 8
    games_per_condition: int = 8
    select_games_per_condition: int = 16
    mlp_games_per_condition: int = 2
    counts: tuple[int, ...] = (1, 2, 5, 10, 20, 50, 100)
    levels: tuple[str, ...] = LEVELS
    seed: int = 0
    dataset_quick: bool = False
    extractor: str = "dinov2-s14"
    mirror: bool = False
    augment: int = 0
    augment_moves: bool = True
    adapter_conditions: int = 0
    colours: bool = True
    colour_candidates: bool = False
    pose: bool = True
    pose_candidates: bool = False
    backend: str = dataclasses.field(default="onnx", metadata={"choices": ("onnx", "jax")})
    dtype: str = dataclasses.field(default="float32", metadata={"choices": ("float32", "bfloat16")})
    quantize: str = dataclasses.field(default="none", metadata={"choices": QUANTIZE})

    @classmethod
    def full(cls) -> "BenchmarkSpec":
        """The full run: 16 held-out people x rooms, 100 pairs."""
        return cls()

    @classmethod
    def demo(cls) -> "DemoSpec":
        """``oneshot demo``'s games (:class:`DemoSpec`)."""
        return DemoSpec()

    @classmethod
    def quick(cls) -> "BenchmarkSpec":
        """A small run on the quick dataset for the test suite (about a minute on 2 cores)."""
        return cls(name="quick", selection_conditions=2, validation_conditions=2, test_conditions=3,
                   teach_poses=6, select_teach_poses=6, select_candidates=12, shown_tests=3, natural_tests=3, tests_per_game=3,
                   games_per_condition=2, select_games_per_condition=4, mlp_games_per_condition=1, counts=(1, 3, 6),
                   dataset_quick=True, mirror=True, augment=1, adapter_conditions=4)

    def validate(self) -> "BenchmarkSpec":
        """Check that the spec can be met; InputError naming the first field that cannot."""
        for f in ("selection_conditions", "validation_conditions", "test_conditions", "teach_poses",
                  "select_teach_poses", "select_candidates", "shown_tests", "natural_tests", "tests_per_game",
                  "games_per_condition", "select_games_per_condition", "mlp_games_per_condition"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise InputError(f"benchmark spec {self.name!r}: {f} = {v!r}, expected an integer >= 1")
        if self.mlp_games_per_condition > min(self.games_per_condition, self.select_games_per_condition):
            raise InputError(f"benchmark spec {self.name!r}: mlp_games_per_condition = {self.mlp_games_per_condition}, "
                             "expected <= games_per_condition and select_games_per_condition")
        if self.select_candidates < self.select_teach_poses:
            raise InputError(f"benchmark spec {self.name!r}: select_candidates = {self.select_candidates}, "
                             f"expected >= select_teach_poses ({self.select_teach_poses})")
        if min(self.selection_conditions, self.validation_conditions, self.test_conditions) < 2:
            raise InputError(f"benchmark spec {self.name!r}: every set needs >= 2 base conditions (the "
                             "intervals resample them)")
        if not (isinstance(self.adapter_conditions, int) and (self.adapter_conditions == 0
                                                               or 2 <= self.adapter_conditions <= 512)):
            raise InputError(f"benchmark spec {self.name!r}: adapter_conditions = {self.adapter_conditions!r}, "
                             "expected 0 (none) or an integer in 2..512")
        if not (isinstance(self.augment, int) and 0 <= self.augment <= 64):
            raise InputError(f"benchmark spec {self.name!r}: augment = {self.augment!r}, expected an integer in 0..64")
        if self.quantize != "none" and self.backend != "onnx":
            raise InputError(f"benchmark spec {self.name!r}: quantize = {self.quantize!r} with backend = "
                             f"{self.backend!r}; expected backend 'onnx' (int8 runs under onnxruntime only)")
        if self.colour_candidates and not self.colours:
            raise InputError(f"benchmark spec {self.name!r}: colour_candidates = True, expected colours = True too")
        if self.pose_candidates and not self.pose:
            raise InputError(f"benchmark spec {self.name!r}: pose_candidates = True, expected pose = True too")
        if self.tests_per_game > min(self.shown_tests, self.natural_tests):
            raise InputError(f"benchmark spec {self.name!r}: tests_per_game = {self.tests_per_game}, expected "
                             f"<= shown_tests and natural_tests ({self.shown_tests}, {self.natural_tests})")
        if not self.counts or any(not 1 <= k <= self.teach_poses for k in self.counts):
            raise InputError(f"benchmark spec {self.name!r}: counts = {list(self.counts)}, expected "
                             f"pair counts in 1..teach_poses ({self.teach_poses})")
        unknown = [lv for lv in self.levels if lv not in LEVELS]
        if unknown or not self.levels or self.levels[0] != "same":
            raise InputError(f"benchmark spec {self.name!r}: levels = {list(self.levels)}, expected "
                             f"'same' first, then some of {list(LEVELS[1:])}")
        return self

    def to_json(self) -> dict:
        """The spec as JSON; F's backend, dtype and quantisation only where they are not onnxruntime's
        float32, and the pose fields only where on, so that the digests of the runs before them stay theirs."""
        plain = (self.backend, self.dtype) == ("onnx", "float32")
        drop = ({"backend", "dtype"} if plain else set()) | {k for k in ("pose", "pose_candidates", "colour_candidates", "augment")
                                                              if not getattr(self, k)}
        drop |= {"augment_moves"} if self.augment_moves or not self.augment else set()
        drop |= set() if self.adapter_conditions else {"adapter_conditions"}
        drop |= {"quantize"} if self.quantize == "none" else set()
        return {"version": VERSION, **{k: v for k, v in dataclasses.asdict(self).items() if k not in drop}}

    def digest(self) -> str:
        """12 hex digits naming this version and spec (its pools, its results)."""
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:12]


@dataclasses.dataclass(frozen=True)
class DemoSpec(BenchmarkSpec):
    """``oneshot demo``: the benchmark's machinery on fewer conditions (8 held-out people x rooms, 30
    pairs; minutes on 2 cores), and a picture of the game.

    Attributes:
      picture_poses: held-out shown poses pictured in game.png (what the robot saw, its answer, the truth).
      devices: split the games over this many devices (``eval.sharded``; none: one device).
    """

    name: str = "demo"
    validation_conditions: int = 2
    test_conditions: int = 8
    teach_poses: int = 30
    select_teach_poses: int = 20
    # each selection game teaches its own 20 of 60 candidates (version 2's layout, as the full preset's);
    # until the nineteenth session 20 (every game of a condition taught the same pairs)
    select_candidates: int = 60
    shown_tests: int = 6
    natural_tests: int = 6
    tests_per_game: int = 6
    counts: tuple[int, ...] = (1, 2, 5, 10, 20, 30)
    mirror: bool = False
    colours: bool = False  # one more run of F per image: 1.3 min more on 2 cores
    picture_poses: int = 3
    devices: int | None = None

    @classmethod
    def quick(cls) -> "DemoSpec":
        """The benchmark's quick preset as the demo plays it: without the mirrored, augmented and adapted rows."""
        return dataclasses.replace(super().quick(), mirror=False, augment=0, adapter_conditions=0)


def base_conditions(spec: BenchmarkSpec, role: str) -> list:
    """The base conditions (people x rooms) of one role: a pure function of the spec's seed."""
    if role not in ROLE_SEEDS:
        raise InputError(f"benchmark role {role!r}: expected one of {list(ROLE_SEEDS)}")
    n = getattr(spec, f"{role}_conditions")
    return sample_conditions("test" if role == "test" else "train", n, seed=ROLE_SEEDS[role] + spec.seed)


def pool_levels(spec: BenchmarkSpec) -> tuple[str, ...]:
    """The levels a pool holds: ``same``, ``retake``, then the spec's levels of change."""
    return ("same", RETAKE) + tuple(spec.levels[1:])


def level_conditions(spec: BenchmarkSpec, base, b: int) -> dict:
    """{pool level: condition} for base condition ``b`` (``same`` and ``retake``: the base itself)."""
    rng = np.random.default_rng([spec.seed, 7, b])
    return {lv: base if lv in ("same", RETAKE) else perturb(base, lv, rng) for lv in pool_levels(spec)}


def pool_plan(spec: BenchmarkSpec, role: str) -> list[Section]:
    """The sections of a pool of ``role``: teach candidates, shown tests, and (test) natural tests."""
    tested = tuple(lv for lv in pool_levels(spec) if lv != RETAKE)
    if role == "test":
        sizes = [("teach", spec.teach_poses, ("same", RETAKE)), ("shown", spec.shown_tests, tested),
                 ("natural", spec.natural_tests, tested)]
    elif role == "adapter":  # what a pose's features do when only the person, room or light change
        sizes = [("shown", spec.shown_tests, tested)]
    else:
        sizes = [("teach", spec.select_candidates, ("same",)), ("shown", spec.shown_tests, tested)]
    out, start = [], 0
    for name, n, levels in sizes:
        out.append(Section(name, start, start + n, levels))
        start += n
    return out


def pool_heads(spec: BenchmarkSpec, role: str) -> dict:
    """The heads of a pool of ``role``: :data:`POOL_HEADS`, the colour crop's and the pose view's where
    the spec asks (``colours``, ``pose``; an adapter pool holds F's heads only), on test conditions
    the mirrored twins (``mirror``), and on selection and test conditions the crop heads' augmented
    copies (``augment``)."""
    f_heads = {**POOL_HEADS, **(COLOUR_HEADS if spec.colours else {})}
    if role == "adapter":  # F's heads only (the pose heads' nuisance rank is chosen 0 on validation conditions)
        return f_heads
    heads = {**f_heads, **(POSE_HEADS if spec.pose else {})}
    return {**heads, **(MIRRORED_HEADS if spec.mirror and role == "test" else {}),
            **(augmented_heads(heads, augment_config(spec)) if spec.augment and role != "validation" else {})}


def augment_config(spec: BenchmarkSpec) -> AugmentConfig:
    """The augmented copies a spec asks for: ``augment`` copies, moved or in their colours only."""
    if spec.augment_moves:
        return AugmentConfig(copies=spec.augment)
    return AugmentConfig(copies=spec.augment, scale=(1.0, 1.0), stretch=(1.0, 1.0), shift=0.0)


def pool_poses(spec: BenchmarkSpec, role: str, generator, natural: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(latents (K, m), poses (K, 10) deg) of a pool of ``role``: G(v) with v from the prior for the
    teach and shown sections; for the natural section, held-out dataset poses p and their E(p)."""
    plan = pool_plan(spec, role)
    n_prior = sum(s.stop - s.start for s in plan if s.name != "natural")
    latents = prior_latents(n_prior, generator.latent_dim, ROLE_SEEDS[role] + spec.seed)
    poses = np.asarray(jax.jit(generator.g)(jnp.asarray(latents)), np.float32)
    if role != "test":
        return latents, poses
    k = spec.natural_tests
    if len(natural) < k:
        raise InputError(f"benchmark spec {spec.name!r}: natural_tests = {k}, but the dataset's held-out "
                         f"part has {len(natural)} poses")
    pick = np.sort(np.random.default_rng([spec.seed, 11]).choice(len(natural), k, replace=False))
    p = np.asarray(natural[pick], np.float32)
    mu = np.asarray(generator.encode_mean(jnp.asarray(p)), np.float32)
    return np.concatenate([latents, mu]), np.concatenate([poses, p])


def build_pool(spec: BenchmarkSpec, role: str, world, extractor, generator, natural: np.ndarray,
               progress: bool = True, keep_images: int = 0, heads: dict = HEADS,
               workers: int | None = None) -> tuple[dict, np.ndarray, dict]:
    """Render and extract the pools (one per head in ``heads``) of one role, rendering in ``workers``
    processes beside F (``eval.render_pool``; default ``render_workers()``, 0: here, serially).

    Returns:
      ({head: FeaturePool}, kept images (L, keep, H, W, 3) BGR of the first shown test poses under
      the first base condition, {"render_s", "features_s", "pose_s", "crop_s", "wait_s"}).
    """
    import contextlib

    from tqdm import tqdm

    from eval.render_pool import Unit, extract_units, render_workers

    workers = render_workers() if workers is None else workers  # a bad setting is said before any work
    plan, levels = pool_plan(spec, role), pool_levels(spec)
    latents, poses = pool_poses(spec, role, generator, natural)
    bases = base_conditions(spec, role)
    ids = role_pose_ids(spec, role, len(poses))
    feats = {h: None for h in heads}
    kept = np.zeros((len(levels), keep_images, world.config.height, world.config.width, 3), np.uint8)
    seconds = {"render_s": 0.0, "features_s": 0.0, "pose_s": 0.0, "crop_s": 0.0, "wait_s": 0.0}
    plans = {h: head_plan(plan, s) for h, s in heads.items()}
    wanted = [(sec, lv, hs) for i, sec in enumerate(plan) for lv in sec.levels  # what no head reads is not rendered
              if (hs := {h: s for h, s in heads.items() if lv in plans[h][i].levels})]
    total = len(bases) * sum(sec.stop - sec.start for sec, _, _ in wanted)

    def units():  # made as they are rendered, so their errors come where the serial path meets them
        for b, base in enumerate(bases):
            conds = level_conditions(spec, base, b)
            colours = reference_colours(world, conds["same"]) if needs_colours(heads) else None
            for sec, lv, sec_heads in wanted:
                li = levels.index(lv)
                keep = kept[li] if (b == 0 and sec.name == "shown") else kept[li, :0]
                yield Unit((b, li, sec), poses[sec.start:sec.stop], conds[lv], li, sec_heads,
                           f"{role} condition {b}, level {lv}, {sec.name} poses", keep, ids[sec.start:sec.stop], colours)

    with tqdm(total=total, desc=f"render + features ({role} conditions)", unit="image",
              disable=not progress, leave=False) as bar, \
            contextlib.closing(extract_units(world, extractor, units(), seconds, bar, workers,
                                             _render_and_extract)) as outs:
        for (b, li, sec), out in outs:
            for h, x in out.items():
                if feats[h] is None:
                    feats[h] = np.full((len(bases), len(levels), len(poses), x.shape[-1]), np.nan, np.float32)
                feats[h][b, li, sec.start:sec.stop] = x
    pools = {h: FeaturePool(f, latents, poses, levels, plans[h], role) for h, f in feats.items()}
    return pools, kept, seconds


def role_pose_ids(spec: BenchmarkSpec, role: str, k: int) -> np.ndarray:
    """The ids of a pool's poses for the examiner's imprecision (``eval.game.pose_ids``): its role,
    seed and pose index, the same on every CPU."""
    return pose_ids(f"benchmark/{role}/{spec.seed}", k)


def _cache_path(spec: BenchmarkSpec, role: str, extractor, generator, world, natural: np.ndarray,
                heads: dict = HEADS) -> Path:
    """Named by what fixes the pool's content only (not the games, counts or name of the spec)."""
    what = {"version": POOL_VERSION, "seed": spec.seed, "conditions": getattr(spec, f"{role}_conditions"),
            "levels": list(pool_levels(spec)), "plan": [dataclasses.astuple(s) for s in pool_plan(spec, role)]}
    text = json.dumps({"pool": what, "role": role, "extractor": extractor.identity,
                       "generator": generator.folder.name, "world": repr(world.config),
                       "world_code": world_code_digest(), "heads": describe(heads),
                       "natural": hashlib.sha256(np.ascontiguousarray(natural).tobytes()).hexdigest()
                       if role == "test" else None},  # only a test pool holds natural poses
                      sort_keys=True)
    return cache_dir("pools") / f"bench-{role}-{hashlib.sha256(text.encode()).hexdigest()[:16]}.npz"


def load_pool(spec: BenchmarkSpec, role: str, world, extractor, generator, natural: np.ndarray,
              progress: bool = True, keep_images: int = 0, log=print,
              heads: dict | None = None) -> tuple[dict, np.ndarray, dict]:
    """:func:`build_pool` of ``heads`` (default: :func:`pool_heads`), cached by content, a file per
    view: a cached pool is reused, a corrupt one said and rebuilt; views missing together are built
    from one rendering. The third item gains "cached" (every view was cached)."""
    heads = pool_heads(spec, role) if heads is None else heads
    built = _build_views_together(spec, role, world, extractor, generator, natural, progress, keep_images, heads)
    pools, kept, seconds = load_by_view(heads, lambda vheads, keep: _load_view(
        spec, role, world, extractor, generator, natural, progress, keep_images if keep else 0, log, vheads))
    if built is None:
        return pools, kept, seconds
    return pools, kept, {n: seconds.get(n, 0.0) + built[n] for n in built} | {"cached": False}


def _build_views_together(spec, role, world, extractor, generator, natural, progress, keep_images,
                          heads) -> dict | None:
    """Where two or more views' pools are missing from the cache, render the images once and run
    F on each view of them, then write each view's file (as :func:`_load_view` would have, one
    rendering fewer per view). Returns the seconds spent, or None when nothing was built here."""
    import contextlib

    views = split_views(heads)
    paths = {v: _cache_path(spec, role, extractor, generator, world, natural, vh) for v, vh in views.items()}
    missing = [v for v in views if not paths[v].exists()]
    if len(missing) < 2:
        return None
    with contextlib.ExitStack() as locks:
        for v in missing:  # always in the views' order, so two processes cannot deadlock
            locks.enter_context(build_lock(paths[v]))
        if any(paths[v].exists() for v in missing):  # another process built one meanwhile
            return None
        union = {n: s for v in missing for n, s in views[v].items()}
        pools, kept, seconds = build_pool(spec, role, world, extractor, generator, natural, progress,
                                          keep_images, heads=union)
        for v in missing:
            images = kept if v == next(iter(views)) else kept[:, :0]  # the first view keeps the images
            write_pool_file(paths[v], {h: pools[h] for h in views[v]}, images)
    return seconds


def _load_view(spec, role, world, extractor, generator, natural, progress, keep_images, log, heads):
    path = _cache_path(spec, role, extractor, generator, world, natural, heads)
    with build_lock(path):
        if path.exists():
            try:
                pools, kept = _read_pool(path, spec, role, heads)
                if kept.shape[1] >= keep_images:
                    return pools, kept[:, :keep_images], {"render_s": 0.0, "features_s": 0.0, "cached": True}
                log(f"benchmark pool cache {path} keeps {kept.shape[1]} images, {keep_images} asked for; rebuilding it")
            except Exception as e:  # noqa: BLE001 - any unreadable cache is rebuilt
                log(f"benchmark pool cache {path} is unreadable ({type(e).__name__}: {e}); rebuilding it")
            path.unlink(missing_ok=True)
        pools, kept, seconds = build_pool(spec, role, world, extractor, generator, natural, progress, keep_images,
                                          heads=heads)
        write_pool_file(path, pools, kept)
    return pools, kept, {**seconds, "cached": False}


def _read_pool(path: Path, spec: BenchmarkSpec, role: str, heads: dict = HEADS) -> tuple[dict, np.ndarray]:
    plan, levels = pool_plan(spec, role), pool_levels(spec)
    with np.load(path, allow_pickle=False) as f:
        pools = {h: FeaturePool(f[f"features_{h}"], f["latents"], f["poses"], levels, head_plan(plan, s), role)
                 for h, s in heads.items()}
        return pools, f["images"]
