"""The gradual learner of the trials: a small MLP trained with Adam on a game's taught pairs.

Fitting (:meth:`MLP.fit`) and answering (:meth:`MLP.answer`) are apart, so that one fit answers
several sets of test queries of the same game (``eval.trials.answers``' ``extra_tests``: the
benchmark's shown and natural test poses are taught the same pairs). Calling the MLP fits and
answers in one go, the same operations.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from jax import Array


@dataclasses.dataclass(frozen=True)
class MLP:
    """A small MLP (standardised features -> hidden -> latent) trained with Adam on the valid
    taught pairs: the gradual learner. Full-batch Adam steps in a loop; invalid pairs carry zero
    weight in the standardisation and the loss."""

    hidden: int = 64
    steps: int = 300
    lr: float = 3e-3
    seed: int = 0

    def __call__(self, keys: Array, values: Array, queries: Array, valid: Array | None = None,
                 log_scale: Array | None = None, steps: Array | None = None) -> Array:
        """Train on the valid pairs, answer the queries. ``log_scale`` (the log of the learning
        rate) and ``steps`` (the number of Adam steps), when given, are data (``compiled_form``:
        settings that differ only in them share a program)."""
        return self.answer(self.fit(keys, values, valid, log_scale, steps), queries)

    def fit(self, keys: Array, values: Array, valid: Array | None = None, log_scale: Array | None = None,
            steps: Array | None = None) -> tuple[dict, Array, Array]:
        """(parameters, feature means, feature spreads) after training on the valid pairs."""
        w = (jnp.ones(keys.shape[0], bool) if valid is None else valid).astype(keys.dtype)[:, None]
        count = jnp.sum(w)
        mu = jnp.sum(w * keys, 0) / count
        sd = jnp.sqrt(jnp.sum(w * (keys - mu) ** 2, 0) / count) + 1e-3
        x = (keys - mu) / sd
        params = self._init(keys.shape[-1], values.shape[-1])
        opt = optax.adam(self.lr if log_scale is None else jnp.exp(log_scale))

        def loss(p):
            return jnp.sum(w * (self._f(p, x) - values) ** 2) / (count * values.shape[-1])

        def step(_, carry):
            p, s = carry
            u, s = opt.update(jax.grad(loss)(p), s, p)
            return optax.apply_updates(p, u), s

        # a Python number of steps is a scan; a traced one a while loop (the same steps)
        params, _ = jax.lax.fori_loop(0, self.steps if steps is None else steps, step,
                                      (params, opt.init(params)))
        return params, mu, sd

    def answer(self, fitted: tuple[dict, Array, Array], queries: Array) -> Array:
        """Latents (..., m) of queries (..., n) by the fitted MLP (:meth:`fit`)."""
        params, mu, sd = fitted
        return self._f(params, (queries - mu) / sd)

    def _init(self, n: int, m: int) -> dict:
        k1, k2 = jax.random.split(jax.random.PRNGKey(self.seed))
        return {"w1": jax.random.normal(k1, (n, self.hidden)) / jnp.sqrt(n), "b1": jnp.zeros(self.hidden),
                "w2": jax.random.normal(k2, (self.hidden, m)) / jnp.sqrt(self.hidden), "b2": jnp.zeros(m)}

    @staticmethod
    def _f(p: dict, x: Array) -> Array:
        return jnp.tanh(x @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"]


def mlp_method(hidden: int = 64, steps: int = 300, lr: float = 3e-3, seed: int = 0) -> MLP:
    return MLP(hidden, steps, lr, seed)
