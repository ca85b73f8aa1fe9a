"""The gradient study's optimiser settings, chosen by code on selection games of training conditions.

The learned temperature's Adam step size (``GradientsConfig.lr_scales``) and the learned key
transform's step size and pull towards its start (``lr_projs`` x ``penalties``) are each chosen from
a small grid (:func:`choose_setting`):

* every candidate is fitted on the study's training games with ``search_seeds`` of its seeds (the
  first ones of the same draws) and the full ``steps`` (what a step size does depends on how many
  steps it takes);
* its score in a game is the NMAE8 of the fitted part on the study's selection games (drawn apart
  from the fitting games on the same training-condition pool; never the held-out games), averaged
  over the levels and the fitted seeds;
* the choice is ``eval.selection.choose``'s rule: the lowest mean score, and among the candidates
  shown equivalent to it the simplest, here the one that moves least from its start: the smaller
  step, then (key transform) the stronger pull. The intervals are over the selection games' base
  conditions; where they come from one condition only (the quick preset), over the games.

The final fit then uses the chosen value with all of the study's seeds. A one-value grid is no
choice: nothing is fitted or scored for it (the record says ``searched: false``). Games of test
conditions are refused (InputError) before any work.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping

import jax
import numpy as np

from eval import trials
from oneshot.errors import InputError


def check_grids(cfg) -> None:
    """One-line InputError when a grid of ``cfg`` (a ``GradientsConfig``) is empty or holds a
    step size <= 0 (a penalty < 0), or ``search_seeds`` does not fit the seeds and devices."""
    for name, low, strict in (("lr_scales", 0.0, True), ("lr_projs", 0.0, True), ("penalties", 0.0, False)):
        values = tuple(getattr(cfg, name))
        bad = [v for v in values if not math.isfinite(v) or v < low or (strict and v == low)]
        if not values or bad:
            need = "> 0" if strict else ">= 0"
            raise InputError(f"--{name.replace('_', '-')}: every value must be finite and {need}, got {values}")
    if not 1 <= cfg.search_seeds <= cfg.seeds:
        raise InputError(f"--search-seeds must be between 1 and --seeds ({cfg.seeds}), got {cfg.search_seeds}")
    if cfg.devices is not None and cfg.search_seeds % cfg.devices:
        raise InputError(f"--search-seeds ({cfg.search_seeds}) must be a multiple of --devices ({cfg.devices})")


def search_rows(train: trials.Games, cfg) -> trials.Games:
    """The fitting games of the search: the first ``search_seeds`` seeds' share of the draws."""
    return train.rows(0, cfg.search_seeds * cfg.steps * cfg.batch)


def selection_scores(params, per_game: Callable, sel: trials.Games) -> np.ndarray:
    """(G,) NMAE8 per selection game of fitted ``params`` (a leading seed axis on every leaf),
    averaged over the levels and the seeds."""
    seeds = jax.tree.leaves(params)[0].shape[0]
    one = [np.asarray(per_game(jax.tree.map(lambda x: x[s], params), sel)).mean(0) for s in range(seeds)]
    return np.mean(one, axis=0)


def choose_setting(fit_one: Callable, per_game: Callable, sel: trials.Games, candidates: Mapping[str, object],
                   simpler: Callable[[object], tuple], who: str, seed: int = 0) -> tuple[object, dict]:
    """The candidate value chosen on the selection games ``sel``, and the record of the choice.

    Args:
      fit_one: value -> fitted params with a leading seed axis (fitted on training games).
      per_game: (params, games) -> (L, G) NMAE8 (``eval.differentiable.per_game_nmae``).
      sel: selection games of training conditions; test conditions raise InputError.
      candidates: {name: value}, the grid.
      simpler: value -> a sort key, smaller is simpler (taken among the ties).
      who: the caller, for the refusal.

    Returns:
      (value, {"grid", "searched", and for a grid of several values ``eval.selection.Choice``'s
      fields: "chosen", "best", "ties", "scores" {name: mean, lo, hi}, "margin", "games",
      "conditions"}).
    """
    trials.refuse_test(sel, who)
    if not candidates:
        raise InputError(f"{who}: an empty grid")
    names = list(candidates)
    if len(names) == 1:
        return candidates[names[0]], {"grid": names, "searched": False, "chosen": names[0]}
    from eval.selection import choose

    scores = {n: selection_scores(fit_one(v), per_game, sel) for n, v in candidates.items()}
    clusters = np.asarray(sel.condition)
    one_condition = len(np.unique(clusters)) < 2
    if one_condition:  # no interval over conditions: the games are taken as independent
        clusters = np.arange(len(clusters))
    choice = choose(scores, clusters, lambda n: simpler(candidates[n]), seed)
    return candidates[choice.chosen], {"grid": names, "searched": True, **choice.to_json(),
                                       "clusters": "games (one condition)" if one_condition else "base conditions"}
