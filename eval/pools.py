"""Feature pools and the games drawn from them: the data every vectorised game runs on.

A ``FeaturePool`` holds F of K robot poses under B base conditions (people x rooms) and L levels of
change, and the poses' latents; ``Section`` says which poses were rendered at which levels (a
benchmark pool renders each pose only where it is used) and ``role`` seals test conditions
(``refuse_test``). ``Games`` are draws from a pool: a base condition, the poses taught in order and
the poses tested. Both are pytrees, so they pass through ``jit``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from oneshot.errors import InputError
from robots.examiner.conditions import LEVELS


@dataclasses.dataclass(frozen=True)
class Section:
    """Poses ``start..stop-1`` of a pool, rendered only at the pool levels ``levels``.

    A benchmark pool renders what each pose is for and nothing more: the candidates to teach at
    ``same`` (plus another take and ``mild``, for the one-shot check), the test poses at every level
    of change. Features of a (level, pose) that was not rendered are NaN and never used."""

    name: str
    start: int
    stop: int
    levels: tuple[str, ...]

    @property
    def indices(self) -> np.ndarray:
        return np.arange(self.start, self.stop)


ROLES = ("selection", "validation", "adapter", "test", "")
"""What a pool's base conditions are for: choosing options, fitting learned parts, reporting; ""
for a pool made outside the benchmark (its conditions' split says where they come from)."""


@functools.partial(jax.tree_util.register_dataclass, data_fields=["features", "latents", "poses"],
                   meta_fields=["levels", "sections", "role"])
@dataclasses.dataclass(frozen=True)
class FeaturePool:
    """Features of K poses under B base conditions x L levels, and the poses' latents.

    A pytree (its arrays are leaves, ``levels``, ``sections`` and ``role`` are static), so a pool
    passes through ``jit``. NumPy arrays are checked when the pool is made; device arrays and
    tracers are taken as they are. Without ``sections`` every pose is rendered at every level.
    ``role`` seals the test conditions: code that selects or fits calls :func:`refuse_test`.
    """

    features: np.ndarray  # (B, L, K, n) float32
    latents: np.ndarray  # (K, m) v: the robot showed G(v)
    poses: np.ndarray  # (K, J) degrees, G(v)
    levels: tuple[str, ...] | None = None
    sections: tuple[Section, ...] = ()
    role: str = ""

    def __post_init__(self):
        if self.levels is None:  # the first L levels of change, in their order
            object.__setattr__(self, "levels", LEVELS[:int(np.shape(self.features)[1])])
        if isinstance(self.features, np.ndarray):
            _check_pool(self.features, self.latents, self.poses, self.levels, self.sections, self.role)

    def section(self, name: str) -> Section:
        """The section called ``name`` (InputError naming the pool's sections when there is none)."""
        for sec in self.sections:
            if sec.name == name:
                return sec
        raise InputError(f"feature pool: no section {name!r}; it has {[s.name for s in self.sections]}")

    def rendered(self) -> np.ndarray:
        """(L, K) bool: which (level, pose) features exist."""
        return _rendered(self.levels, self.sections, int(np.shape(self.features)[2]))


def _rendered(levels: tuple[str, ...], sections: tuple[Section, ...], k: int) -> np.ndarray:
    if not sections:
        return np.ones((len(levels), k), bool)
    out = np.zeros((len(levels), k), bool)
    for sec in sections:
        out[np.ix_([levels.index(lv) for lv in sec.levels], sec.indices)] = True
    return out


def _check_pool(f: np.ndarray, latents, poses, levels, sections, role) -> None:
    if f.ndim != 4:
        raise InputError(f"feature pool: features must be (B, L, K, n), got shape {f.shape}")
    _, n_levels, k, _ = f.shape
    if len(levels) != n_levels:
        raise InputError(f"feature pool: {n_levels} levels in features but {len(levels)} names")
    if np.shape(latents)[0] != k or np.ndim(poses) != 2 or np.shape(poses)[0] != k:
        raise InputError(f"feature pool: latents {np.shape(latents)} / poses {np.shape(poses)} do "
                         f"not match K = {k} poses")
    if role not in ROLES:
        raise InputError(f"feature pool: role {role!r}: expected one of {ROLES}")
    stops = [0] + [s.stop for s in sections]
    if sections and ([s.start for s in sections] != stops[:-1] or stops[-1] != k
                     or any(s.stop <= s.start or not set(s.levels) <= set(levels) for s in sections)):
        raise InputError(f"feature pool: sections {[(s.name, s.start, s.stop) for s in sections]} must "
                         f"cover poses 0..{k} in order, each at some of the levels {levels}")
    if not np.all(np.isfinite(f[:, _rendered(levels, sections, k)])):
        raise InputError("feature pool: features contain NaN or inf")


def refuse_test(pool: "FeaturePool | Games", who: str) -> None:
    """Raise InputError when ``pool`` (or the games' pool) holds test conditions: ``who`` selects or
    fits something, and nothing is selected or fitted on the test split."""
    pool = pool.pool if isinstance(pool, Games) else pool
    if pool.role == "test":
        raise InputError(f"{who}: refuses a pool of test conditions (role 'test'); select and fit on "
                         "'selection' or 'validation' conditions, report on 'test'")


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=["pool", "condition", "teach", "test"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Games:
    """Games drawn from a pool, and the pool: one pytree (``jax.tree.map(jnp.asarray, games)``
    puts all of it on the device)."""

    pool: FeaturePool
    condition: np.ndarray  # (G,) base condition index
    teach: np.ndarray  # (G, P) pool pose indices taught, in teaching order
    test: np.ndarray  # (G, T) pool pose indices tested, never taught in that game

    def __len__(self) -> int:
        return int(np.shape(self.condition)[0])

    def rows(self, start: int, stop: int) -> "Games":
        """Games start..stop-1 on the same pool."""
        return Games(self.pool, self.condition[start:stop], self.teach[start:stop], self.test[start:stop])

    def on(self, pool: FeaturePool) -> "Games":
        """The same games on another pool of the same poses and conditions (another feature head)."""
        return Games(pool, self.condition, self.teach, self.test)


def draw_games(pool: FeaturePool, n_games: int, n_teach: int, n_test: int, seed: int = 0) -> Games:
    """Draw games from a pool: disjoint teach and test poses per game."""
    b, _, k, _ = pool.features.shape
    if n_teach + n_test > k:
        raise InputError(f"a game needs {n_teach} + {n_test} poses but the pool has {k}")
    if n_games <= 0 or n_teach <= 0 or n_test <= 0:
        raise InputError("games, taught pairs and test poses must all be > 0")
    rng = np.random.default_rng(seed)
    perm = np.argsort(rng.random((n_games, k)), axis=1)
    return Games(pool, condition=rng.integers(0, b, n_games), teach=perm[:, :n_teach],
                 test=perm[:, n_teach:n_teach + n_test])


def condition_span(pool: FeaturePool) -> FeaturePool:
    """The pool with each base condition's features written in an orthonormal basis of their span.

    A game's keys and queries all come from one base condition, and a method that sees features only
    through inner products between them (every memory option set: dot or cosine, centred keys or
    queries, top-k, the novelty gate; nearest neighbour; the mean) answers the same on any features
    with the same inner products. The R rendered features of a condition (R = its rendered levels x
    poses, NaN placeholders left out) span at most R dimensions: with Q (n, r) an orthonormal basis
    of that span (QR in float64, r = min(n, R)), x Q keeps every inner product, norm and mean within
    the condition, so such a method plays a game in r dimensions instead of n. For a 4 x 4 pooled
    head (n = 6144) and a demo pool (R = 252) that is 24 times less work; where n <= R the pool is
    returned as it is, and also where r > n / 2 (the saving would not pay for the new programs'
    compilation: a CLS head of 384 on a pool of 252 rendered features a condition; a benchmark
    pool, which renders each pose only where it is used, has 50 to 120, so its CLS head is played
    on the span too). Placeholders stay NaN. The features are rounded once
    more to the pool's dtype.
    """
    feats = np.asarray(pool.features)
    b, n_levels, k, n = feats.shape
    rendered = pool.rendered()
    r = min(n, int(rendered.sum()))
    if 2 * r > n:
        return pool
    out = np.empty((b, n_levels, k, r), feats.dtype)
    for c in range(b):
        x = feats[c].astype(np.float64)
        q, _ = np.linalg.qr(x[rendered].T)  # (n, r)
        out[c] = x @ q
    return dataclasses.replace(pool, features=out)


def at_levels(pool: FeaturePool, levels: tuple[str, ...]) -> FeaturePool:
    """The pool at some of its levels only (in the order given), its sections cut to match."""
    missing = [lv for lv in levels if lv not in pool.levels]
    if missing or not levels or levels[0] != pool.levels[0]:
        raise InputError(f"feature pool: levels {list(levels)} must start with {pool.levels[0]!r} and come "
                         f"from {list(pool.levels)}")
    idx = [pool.levels.index(lv) for lv in levels]
    sections = tuple(dataclasses.replace(s, levels=tuple(lv for lv in s.levels if lv in levels))
                     for s in pool.sections)
    return dataclasses.replace(pool, features=np.asarray(pool.features)[:, idx], levels=tuple(levels),
                               sections=sections)


def with_mirrored(games: Games, mirrored: FeaturePool, encode) -> Games:
    """The same games, each taught pair taught twice: as shown, and mirrored left to right.

    A taught image of the examiner copying pose p, mirrored, is what the robot would see of the
    examiner copying the mirrored pose (the two arms exchanged, ``robots.icub.kinematics.mirror_pose``;
    the examiner copies the robot the same way with either arm). So each pair (F(image), v) gives a
    second (F(mirrored image), E(mirror(p))) at no cost to the person; the latent of the mirrored
    pose is the encoder's mean E, as for natural poses.

    Args:
      games: games on a pool with a ``teach`` section.
      mirrored: the same pool's mirrored twin (``eval.benchmark.MIRRORED_HEADS``): F of the mirrored
        images of the teach candidates at the first level.
      encode: E, poses (N, J) degrees -> latents (N, m).

    Returns:
      Games on a pool of K + P poses (the mirrored teach candidates appended as a section
      ``mirrored`` at the first level only), teaching (G, 2P): each taught pose, then its mirror.
      The first 2k taught are the first k pairs and their mirrors, so a count of 2k plays k pairs.
    """
    from robots.icub.kinematics import mirror_pose

    sec = games.pool.section("teach")
    poses = np.asarray(mirror_pose(np.asarray(games.pool.poses)[sec.start:sec.stop]), np.float32)
    return with_taught_copies(games, [mirrored], "mirrored", poses, np.asarray(encode(poses), np.float32))


def with_taught_copies(games: Games, copies: list[FeaturePool], name: str, poses: np.ndarray | None = None,
                       latents: np.ndarray | None = None) -> Games:
    """The same games, each taught pair followed by one more pair from each pool of ``copies``.

    Args:
      games: games on a pool with a ``teach`` section of P candidates.
      copies: pools of the same poses and conditions whose teach candidates at the first level hold
        other keys of the taught images (F of their mirrored or augmented copies).
      name: the appended sections' name (``name`` for one copy, ``name0``, ``name1``, ... for more).
      poses, latents: (P, J) and (P, m), the copies' values, the same for every copy (default: the
        teach candidates' own, as for augmented copies of one image).

    Returns:
      Games on a pool of K + A P poses (A = len(copies); each copy's teach candidates appended as a
      section at the first level only), teaching (G, (1 + A) P): each taught pose, then its copies
      in order. The first (1 + A) k taught are the first k pairs and their copies, so a count of
      (1 + A) k plays k pairs.
    """
    pool, sec = games.pool, games.pool.section("teach")
    k, n = int(np.shape(pool.features)[2]), sec.stop - sec.start
    poses = np.asarray(pool.poses)[sec.start:sec.stop] if poses is None else np.asarray(poses, np.float32)
    latents = np.asarray(pool.latents)[sec.start:sec.stop] if latents is None else np.asarray(latents, np.float32)
    extra = [np.asarray(c.features)[:, :, sec.start:sec.stop] for c in copies]
    names = [name] if len(copies) == 1 else [f"{name}{j}" for j in range(len(copies))]
    grown = FeaturePool(np.concatenate([np.asarray(pool.features), *extra], 2),
                        np.concatenate([np.asarray(pool.latents)] + [latents] * len(copies)),
                        np.concatenate([np.asarray(pool.poses)] + [poses] * len(copies)),
                        pool.levels, pool.sections + tuple(Section(s, k + j * n, k + (j + 1) * n, pool.levels[:1])
                                                           for j, s in enumerate(names)), pool.role)
    teach = np.asarray(games.teach)
    every = np.stack([teach] + [k + j * n + teach - sec.start for j in range(len(copies))], -1)
    return Games(grown, games.condition, every.reshape(len(teach), -1), games.test)


def draw_games_of_kind(pool: FeaturePool, kind: str, teach: int, tests: int, per_condition: int, seed: int) -> Games:
    """Games stratified over base conditions: ``per_condition`` games in each, each teaching a random
    order of ``teach`` of the pool's teach candidates and testing ``tests`` of its ``kind`` poses."""
    t_sec, q_sec = pool.section("teach"), pool.section(kind)
    if teach > t_sec.stop - t_sec.start or tests > q_sec.stop - q_sec.start:
        raise InputError(f"a game needs {teach} taught and {tests} {kind} test poses; the pool has "
                         f"{t_sec.stop - t_sec.start} and {q_sec.stop - q_sec.start}")
    b = int(np.shape(pool.features)[0])
    rng = np.random.default_rng([seed, 13])
    n = b * per_condition

    def pick(sec, k):
        return sec.start + np.argsort(rng.random((n, sec.stop - sec.start)), axis=1)[:, :k]

    return Games(pool, condition=np.repeat(np.arange(b), per_condition), teach=pick(t_sec, teach),
                 test=pick(q_sec, tests))


def first_games(games: Games, per_condition: int, of: int) -> Games:
    """The first ``per_condition`` of the ``of`` games of each condition (games of :func:`draw_games_of_kind`)."""
    keep = np.flatnonzero(np.arange(len(games)) % of < per_condition)
    return Games(games.pool, games.condition[keep], games.teach[keep], games.test[keep])


def write_pool_file(path, pools: dict, images: np.ndarray) -> None:
    """One view's pool file (what ``eval.benchmark._read_pool`` reads): the poses' latents and
    poses, the kept images and each head's features, written atomically."""
    from oneshot import io

    first = next(iter(pools.values()))
    io.write_npz(path, latents=first.latents, poses=first.poses, images=images,
                 **{f"features_{h}": p.features for h, p in pools.items()})
