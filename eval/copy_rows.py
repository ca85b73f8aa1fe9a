"""The benchmark's rows whose games teach each pair with more than one key: the pair's mirrored
twin (``default_mirrored``, ``eval.pools.with_mirrored``) and its augmented copies
(``default_augmented``, ``default_nuisance_augmented``; ``oneshot.augment``,
``eval.pools.with_taught_copies``), each the chosen default's option set on the same games as the
default, at every count of pairs shown."""

from __future__ import annotations

from typing import Callable

from eval.key_space import without_directions
from eval.pools import with_mirrored, with_taught_copies
from eval.views import MIRRORED, augmented_of


def split_copies(test_pools: dict) -> tuple[dict, dict]:
    """Takes the copies' pools out of ``test_pools`` (in place): ({head: its mirrored twin},
    {head: [its augmented copies' pools, copy 0 first]})."""
    mirrored = {h[:-len(MIRRORED)]: test_pools.pop(h) for h in list(test_pools) if h.endswith(MIRRORED)}
    augmented: dict = {}
    for h in [h for h in test_pools if augmented_of(h)]:
        base, j = augmented_of(h)
        augmented.setdefault(base, {})[j] = test_pools.pop(h)
    return mirrored, {h: [c[j] for j in sorted(c)] for h, c in augmented.items()}


def copy_rows(g, mirrored, augmented: list | None, removed, u, default, counts, generator,
              evaluate: Callable) -> dict:
    """{row: {metric: (C, L, G)}} of one head's games ``g``: ``default_mirrored`` where ``mirrored``
    (the head's mirrored twin pool), ``default_augmented`` where ``augmented`` (its copies' pools),
    and ``default_nuisance_augmented`` where also ``removed`` (the head's pool with the nuisance
    directions ``u`` removed, which are removed from the copies alike)."""
    out = {}
    if mirrored is not None:
        twice = with_mirrored(g, mirrored, generator.encode_mean)
        out.update(evaluate(twice, {"default_mirrored": default}, [2 * k for k in counts], generator,
                            taught=False)["novel"])
    if augmented:
        grown = [(1 + len(augmented)) * k for k in counts]
        out.update(evaluate(with_taught_copies(g, augmented, "augmented"), {"default_augmented": default}, grown,
                            generator, taught=False, per_pose=("nmae8",))["novel"])
        if removed is not None:
            both = with_taught_copies(g.on(removed), [without_directions(c, u) for c in augmented], "augmented")
            out.update(evaluate(both, {"default_nuisance_augmented": default}, grown, generator, taught=False,
                                per_pose=("nmae8",))["novel"])
    return out
