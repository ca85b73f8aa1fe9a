"""``oneshot mirror``: the robot teaches itself at a mirror, and what that teaches it about a person.

ACQUIRE at the mirror needs no examiner and no whistle. The robot shows G(v) (``robots.icub.sim``,
MuJoCo with position actuators at 60 deg/s), waits until its own encoders say the joints have
settled (every pose joint within ``settle_deg`` of the target, at most ``settle_s``), and stores
(F(what its eye sees in the mirror), v) (``robots.mirror``: the reflected eye, drawn at the joint
angles the encoders read). The games are played vectorised, as the trials are.

What is measured, with NMAE8 (the 8 moving joints) against the pose the robot showed, the mean over
base conditions with a 95% cluster-bootstrap interval over them (``eval.stats``):

1. **Self-imitation**: a memory of k mirror pairs answers new mirror images of novel poses, at
   every mirror level of change (``robots.mirror.LEVELS``, each one factor of the mirror: dirty,
   light, distance, tilt, room, then all of them), the mirror's own conditions one at a time.
2. **Transfer to a person**: the memory of every mirror pair answers the examiner's images of the
   same novel poses (the benchmark's held-out test people and rooms, ``eval.benchmark``, at every
   level), for the feature heads given.
3. **Mixed**: the mirror pairs plus k examiner pairs, against k examiner pairs alone (the learning
   curve; k = 0 is the mirror alone), and the mean pose as the floor.

Nothing is fitted; the heads and the memory options are the project's defaults unless named. Base
condition b of the mirror (its room and mirror, ``test`` split) is paired with the benchmark's test
base condition b (a person in a room): a game is one robot in one mirror room meeting one person.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from eval import defaults, session
from eval.metrics import nmae
from eval.mirror_keys import MirrorKeys
from eval.stats import cluster_bootstrap
from oneshot.errors import InputError
from robots import mirror as R
from robots.icub import constants as C


@dataclasses.dataclass(frozen=True)
class MirrorSpec:
    """The mirror game's sizes.

    Attributes:
      bases: base conditions (mirror rooms, each paired with one test person x room).
      poses: shown poses G(v), v from the prior (seeded); the first ``teach`` are the teach pool,
        the rest the novel test poses.
      teach: the teach pool's size.
      counts: mirror pairs taught in self-imitation (each <= teach).
      examiner_counts: examiner pairs in the mixed and examiner-only curves (each <= teach).
      heads: the keys measured: F's heads (``eval.game.HEADS``), its crop heads
        (``eval.views.CROP_HEADS``: the person's crop found against the empty room, the robot's from
        its own silhouette in the mirror) or BlazePose's (``eval.views.POSE_HEADS``, the square
        found the same ways); the first is the main one.
      memory: the memory option set (``eval.trials.candidate_configs``).
      extractor: ``dino`` (F) or ``pixels`` (a downsampled image: fast runs, the test suite).
      settle_deg: the robot takes its joints to have settled when every pose joint is this near
        the target [deg] (and still).
      settle_s: the longest it waits for that [s, simulated].
      seed: seeds the poses and the conditions' changes.
    """

    bases: int = 6
    poses: int = 96
    teach: int = 60
    counts: tuple[int, ...] = (5, 10, 20, 40, 60)
    examiner_counts: tuple[int, ...] = (0, 2, 5, 10, 20, 40)
    heads: tuple[str, ...] = (defaults.WHOLE_IMAGE_HEAD, defaults.PAPER_HEAD, "crop_pool4_relative")
    memory: str = defaults.WHOLE_IMAGE_MEMORY
    extractor: str = "dino"
    settle_deg: float = 0.5
    settle_s: float = 6.0
    seed: int = 0

    @classmethod
    def quick(cls) -> "MirrorSpec":
        return cls(bases=2, poses=24, teach=14, counts=(2, 5, 14), examiner_counts=(0, 2, 5, 14),
                   heads=(defaults.WHOLE_IMAGE_HEAD,), extractor="pixels")

    def validate(self) -> "MirrorSpec":
        if self.bases < 2:
            raise InputError(f"mirror bases {self.bases}: an interval needs at least 2")
        if not 2 <= self.teach < self.poses:
            raise InputError(f"mirror teach {self.teach}, poses {self.poses}: expected 2 <= teach < poses")
        for name in ("counts", "examiner_counts"):
            bad = [k for k in getattr(self, name) if not 0 <= k <= self.teach]
            if bad or not getattr(self, name):
                raise InputError(f"mirror {name} {list(getattr(self, name))}: each must be in 0..teach ({self.teach})")
        if 0 in self.counts:
            raise InputError("mirror counts: self-imitation needs at least 1 taught pair")
        if self.extractor not in ("dino", "pixels"):
            raise InputError(f"mirror extractor {self.extractor!r}: expected dino or pixels")
        from eval.game import HEADS
        from eval.views import CROP_HEADS, POSE_HEADS

        known = [*HEADS, *CROP_HEADS, *POSE_HEADS]
        for h in self.heads:
            if h not in known:
                raise InputError(f"mirror head {h!r}: expected one of {', '.join(known)}")
        return self


def settle(shown: np.ndarray, settle_deg: float, settle_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Show each pose in turn on the simulated robot and wait for its encoders to settle.

    Returns:
      (arms (K, 2, 7) the joint angles read at the end [deg], seconds (K,) simulated time each
      took, error (K,) the largest |read - commanded| over the pose joints [deg], settled (K,)
      bool: within ``settle_deg`` and still before ``settle_s``; a pose that is not is never stored).
    """
    from robots.icub.sim import SimICub

    robot = SimICub()
    arms, seconds, err = [], [], []
    for pose in shown:
        target = robot.send_pose(pose)
        t0 = robot.time_s
        while not robot.settled(settle_deg) and robot.time_s - t0 < settle_s:
            robot.advance(0.02)
        for _ in range(10):  # and still: a settled arm that still moves has not settled
            before = robot.read_pose()
            robot.advance(0.02)
            if np.max(np.abs(robot.read_pose() - before)) < 0.02:
                break
        q = robot.data.qpos
        arms.append(np.rad2deg(np.stack([q[robot.index.qpos[s]] for s in C.SIDES])))
        seconds.append(robot.time_s - t0)
        err.append(float(np.max(np.abs(robot.read_pose() - target))))
    err = np.array(err)
    return np.array(arms), np.array(seconds), err, err <= settle_deg


def check_settled(spec: MirrorSpec, ok: np.ndarray, log=print) -> None:
    """Say each pose that did not settle (``ok`` False): it is skipped, never stored.

    Raises:
      InputError: some did not: the teach pool or the test poses would shrink, so the game does
        not run.
    """
    for i in np.flatnonzero(~ok):
        log(f"mirror: pose {i} did not settle within {spec.settle_s:g} s (to {spec.settle_deg:g} deg); skipped")
    if not ok.all():
        raise InputError(f"mirror: {int((~ok).sum())} of {len(ok)} poses did not settle within --settle-s "
                         f"{spec.settle_s:g} (to --settle-deg {spec.settle_deg:g}); none is stored, and the game "
                         f"needs all {spec.poses}: give a longer --settle-s")


def mirror_conditions(spec: MirrorSpec) -> list[dict[str, R.MirrorCondition]]:
    """{level: condition} of each base mirror condition."""
    out = []
    for b, base in enumerate(R.sample_conditions("test", spec.bases, spec.seed)):
        rng = np.random.default_rng([spec.seed, 11, b])
        out.append({lv: base if lv == "same" else R.perturb(base, lv, rng) for lv in R.LEVELS})
    return out


def mirror_features(spec, perceptions, arms, log=print):
    """{head: (B, L, K, n)} F of every mirror image, and one image per (base, level) for figures."""
    feats, shots = {h: [] for h in perceptions}, []
    with R.MirrorWorld() as world:
        every = mirror_conditions(spec)
        for b, conds in enumerate(every):  # every mirror in view before any image is drawn
            for lv in R.LEVELS:
                world.check_in_view(arms[0], conds[lv], f"mirror base {b} level {lv}")
        for b, conds in enumerate(every):
            per_level = {h: [] for h in perceptions}
            for lv in R.LEVELS:
                images = np.stack([world.render(a, conds[lv]) for a in arms])
                masks = np.stack([world.body_mask(a, conds[lv]) for a in arms]) if perceptions.needs_masks else None
                for h, f in perceptions(images, masks=masks).items():
                    per_level[h].append(f)
                shots.append(images[spec.teach])  # the first test pose
            for h in perceptions:
                feats[h].append(np.stack(per_level[h]))
            log(f"mirror: base {b + 1}/{spec.bases}: {len(R.LEVELS)} levels x {len(arms)} mirror images")
    return {h: np.stack(v) for h, v in feats.items()}, shots


def examiner_features(spec, perceptions, shown, log=print):
    """{head: (B, L, K, n)} F of the examiner copying each shown pose, the benchmark's test people
    and rooms at each of its levels, and the level names."""
    from eval import benchmark as B
    from robots.scene import World, WorldConfig

    bspec = B.BenchmarkSpec()
    bases = B.base_conditions(dataclasses.replace(bspec, test_conditions=max(spec.bases, bspec.test_conditions)), "test")
    if len(bases) < spec.bases:
        raise InputError(f"mirror bases {spec.bases}: the benchmark has {len(bases)} test conditions")
    levels = B.pool_levels(bspec)
    levels = tuple(lv for lv in levels if lv in bspec.levels)
    ids = np.arange(len(shown), dtype=np.uint32) + np.uint32(7_000_000)
    feats = {h: [] for h in perceptions}
    with World(WorldConfig()) as world:
        for b in range(spec.bases):
            conds = B.level_conditions(bspec, bases[b], b)
            per_level = {h: [] for h in perceptions}
            for i, lv in enumerate(levels):
                images = world.render(shown, conds[lv], takes=np.full(len(shown), i), ids=ids)
                for h, f in perceptions(images, world.empty([conds[lv]])[0]).items():
                    per_level[h].append(f)
            for h in perceptions:
                feats[h].append(np.stack(per_level[h]))
            log(f"mirror: person {b + 1}/{spec.bases}: {len(levels)} levels x {len(shown)} examiner images")
    return {h: np.stack(v) for h, v in feats.items()}, levels


def _played(method, g, target):
    """One compiled program: (keys (B, P, n), values (P, m), queries (B, L, T, n), valid (K, P)) ->
    (B, K, L) NMAE8 of every base condition and mask, the mean over the T test poses."""
    def one(keys, values, queries, valid):
        return nmae(g(method(keys, values, queries, valid)), target[None]).mean(-1)

    over_masks = jax.vmap(one, in_axes=(None, None, None, 0))
    return jax.jit(jax.vmap(over_masks, in_axes=(0, None, 0, None)))


def games(spec: MirrorSpec, mirror: np.ndarray, person: np.ndarray, latents: np.ndarray, shown: np.ndarray, g) -> dict:
    """NMAE8 of every game of one head, per base condition, played vectorised (``jax.vmap`` over
    base conditions and pair counts, one compilation a memory size): self-imitation (B, counts,
    mirror levels), transfer (B, person levels), mixed and examiner-only (B, examiner counts,
    person levels; examiner-only is NaN at 0 pairs), and the mean pose on the person (B, levels)."""
    from eval.trials import mean_latent, memory_method

    t = spec.teach
    test = jnp.asarray(shown[t:], jnp.float32)
    n, m = mirror.shape[-1], latents.shape[-1]
    own = _played(memory_method(session.memory_config(t, n, m, spec.memory)), g, test)
    both = _played(memory_method(session.memory_config(2 * t, n, m, spec.memory)), g, test)
    lat = jnp.asarray(latents[:t])
    keys, person_keys = jnp.asarray(mirror[:, 0, :t]), jnp.asarray(person[:, 0, :t])
    mirror_q, person_q = jnp.asarray(mirror[:, :, t:]), jnp.asarray(person[:, :, t:])
    masks = lambda ks: jnp.asarray(np.arange(t)[None] < np.asarray(ks)[:, None])  # (K, t)
    ex = masks(spec.examiner_counts)
    mixed = both(jnp.concatenate([keys, person_keys], 1), jnp.concatenate([lat, lat]), person_q,
                 jnp.concatenate([jnp.ones_like(ex), ex], 1))
    alone = np.array(own(person_keys, lat, person_q, ex.at[:, 0].set(True)))  # k = 0 replaced below
    alone[:, np.asarray(spec.examiner_counts) == 0] = np.nan
    mean = jax.vmap(lambda k, q: nmae(g(mean_latent(k, lat, q)), test[None]).mean(-1))(keys, person_q)
    return {"self": np.asarray(own(keys, lat, mirror_q, masks(spec.counts))),
            "transfer": np.asarray(own(keys, lat, person_q, masks([t])))[:, 0],
            "mixed": np.asarray(mixed), "examiner": alone, "mean_pose": np.asarray(mean)}


def answer_poses(spec: MirrorSpec, mirror: np.ndarray, latents: np.ndarray, shown: np.ndarray, g):
    """(answered poses (T, 10), their NMAE8 (T,)) of one base condition's test mirror images at
    level ``same``, from the memory of every mirror pair."""
    from eval.trials import memory_method

    t = spec.teach
    method = memory_method(session.memory_config(t, mirror.shape[-1], latents.shape[-1], spec.memory))
    lat = method(jnp.asarray(mirror[0, :t]), jnp.asarray(latents[:t]), jnp.asarray(mirror[:1, t:]))[0]
    poses = np.asarray(g(lat), np.float64)
    return poses, np.asarray(nmae(jnp.asarray(poses), jnp.asarray(shown[t:])))


def _interval(values: np.ndarray, seed: int) -> dict:
    """{mean, lo, hi} [%] over the leading base-condition axis of (B, ...) values."""
    v = np.moveaxis(np.asarray(values, np.float64), 0, -1)
    ok = np.all(np.isfinite(v), axis=-1)
    mean, lo, hi = (np.full(v.shape[:-1], np.nan) for _ in range(3))
    if ok.any():
        ci = cluster_bootstrap(v[ok], np.arange(v.shape[-1]), seed=seed, within=False)
        mean[ok], lo[ok], hi[ok] = ci.mean, ci.lo, ci.hi
    return {"mean": (100 * mean).round(3).tolist(), "lo": (100 * lo).round(3).tolist(), "hi": (100 * hi).round(3).tolist()}


def summarise(spec: MirrorSpec, per_head: dict, person_levels, settled: dict, seconds: float) -> dict:
    """The JSON summary: every game's clustered mean and interval [% NMAE8], per head."""
    heads = {}
    for h, r in per_head.items():
        heads[h] = {"self": {"counts": list(spec.counts), "levels": list(R.LEVELS), **_interval(r["self"], spec.seed)},
                    "transfer": {"levels": list(person_levels), **_interval(r["transfer"], spec.seed)},
                    "mixed": {"counts": list(spec.examiner_counts), "levels": list(person_levels), **_interval(r["mixed"], spec.seed)},
                    "examiner": {"counts": list(spec.examiner_counts), "levels": list(person_levels), **_interval(r["examiner"], spec.seed)},
                    "mean_pose": {"levels": list(person_levels), **_interval(r["mean_pose"], spec.seed)}}
    return {"spec": dataclasses.asdict(spec), "heads": heads, "settle": settled, "seconds": round(seconds, 1),
            "clusters": spec.bases, "reference": {"robot_at_the_mirror_arbitrary_nmae_pct": 5.0,
                                                  "robot_at_the_mirror_fixed_postures_nmae_pct": 1.14}}


def measure(spec: MirrorSpec, log=print) -> tuple[dict, dict]:
    """Run the mirror game (module docstring): (summary, figure data)."""
    from eval.game import ensure_dataset, ensure_generator, prior_latents

    spec = spec.validate()
    t0 = time.monotonic()
    path, _ = ensure_dataset(progress=False)
    gen, _ = ensure_generator(path, progress=False, log=log)
    latents = prior_latents(spec.poses, gen.latent_dim, spec.seed + 404)
    shown = np.asarray(gen(jnp.asarray(latents)), np.float64)
    arms, secs, err, ok = settle(shown, spec.settle_deg, spec.settle_s)
    check_settled(spec, ok, log)
    log(f"mirror: {len(shown)} poses shown and settled (median {np.median(secs):.2f} s simulated, "
        f"largest error {err.max():.2f} deg)")
    perceptions = MirrorKeys(spec)
    mirror, shots = mirror_features(spec, perceptions, arms, log)
    person, levels = examiner_features(spec, perceptions, shown, log)
    per_head = {h: games(spec, mirror[h], person[h], latents, shown, gen) for h in perceptions}
    answers, answer_nmae8 = answer_poses(spec, mirror[next(iter(perceptions))][0], latents, shown, gen)
    settled = {"median_s": float(np.median(secs)), "max_s": float(secs.max()), "max_error_deg": float(err.max())}
    summary = summarise(spec, per_head, levels, settled, time.monotonic() - t0)
    if perceptions.found:  # BlazePose: the share of images with a skeleton found
        n_mirror = spec.bases * len(R.LEVELS)
        summary["pose_found"] = {"mirror": float(np.mean(perceptions.found[:n_mirror])),
                                 "person": float(np.mean(perceptions.found[n_mirror:]))}
    return summary, {"answers": answers, "answer_nmae8": answer_nmae8, "shots": shots, "arms": arms, "shown": shown, "latents": latents, "per_head": per_head,
                     "generator": gen, "mirror": mirror, "levels": levels}


def print_summary(s: dict, log=print) -> None:
    for h, r in s["heads"].items():
        log(f"head {h}: NMAE8 [%], mean over {s['clusters']} base conditions [95% cluster interval]")
        self_ = r["self"]
        log("  self-imitation, pairs x mirror level: " + ", ".join(self_["levels"]))
        for i, k in enumerate(self_["counts"]):
            log(f"    {k:>3}: " + "  ".join(f"{m:5.2f} [{lo:5.2f}, {hi:5.2f}]" for m, lo, hi in
                                        zip(self_["mean"][i], self_["lo"][i], self_["hi"][i])))
        for name in ("transfer", "mean_pose"):
            x = r[name]
            log(f"  {name} to the person, per level ({', '.join(x['levels'])}): " +
                "  ".join(f"{m:5.2f} [{lo:5.2f}, {hi:5.2f}]" for m, lo, hi in zip(x["mean"], x["lo"], x["hi"])))
        for name in ("mixed", "examiner"):
            x = r[name]
            log(f"  {name}, examiner pairs (level same): " + "  ".join(
                f"{k}: {row[0]:5.2f}" for k, row in zip(x["counts"], x["mean"])))
    log(f"reference (the authors' follow-up): NMAE 5.0% on arbitrary poses, 1.14% on fixed postures; "
        f"{s['seconds']:.0f} s")
