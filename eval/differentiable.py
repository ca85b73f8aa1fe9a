"""The imitation game as a differentiable function of the memory's parameters, and Adam over games.

The memory A, the generator G and the forward kinematics are all JAX, so the imitation error of a
game,

    L = mean over held-out test images q of  err(G(A(T(q), T(K), V)), p*)

(``err`` in joint space, NMAE8 smoothed, or Cartesian, elbow and wrist in mm) is differentiable with
respect to the temperature log d and the key transform T (``eval.key_space``). ``answer_fn``,
``game_loss`` and ``batch_loss`` build L from the parameters; ``fit`` runs an Optax optimizer on
it, several seeds vmapped under one ``jit`` and the steps in ``lax.scan``.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array, lax

from eval import trials
from eval.key_space import transform
from eval.metrics import MOVING_JOINTS, POSE_RANGE_DEG, nmae, select_joints
from oneshot import losses
from oneshot import memory as M
from oneshot.errors import InputError
from oneshot.game import play
from robots.icub.kinematics import pose_points

LOSSES = ("joint", "cartesian")


def icub_joint_error(pose: Array, target: Array, eps: float = 0.01) -> Array:
    """(...,) NMAE8 of iCub poses (..., 10) [deg] (the headline metric, over the 8 moving joints),
    smooth within ``eps`` degrees of 0."""
    return losses.joint_error(select_joints(pose, MOVING_JOINTS), select_joints(target, MOVING_JOINTS),
                              POSE_RANGE_DEG[MOVING_JOINTS], eps)


def _elbow_wrist(pose: Array) -> Array:
    return pose_points(pose)[..., 1:3, :]  # (..., 2 arms, elbow + wrist, 3)


def icub_cartesian_error(pose: Array, target: Array, eps: float = 1e-5) -> Array:
    """(...,) mean elbow and wrist distance of both arms [mm], through the JAX kinematics."""
    return losses.point_error(_elbow_wrist, pose, target, eps=eps, unit=1000.0)


ERRORS: dict[str, Callable[[Array, Array], Array]] = {"joint": icub_joint_error, "cartesian": icub_cartesian_error}


def error_fn(name: str) -> Callable[[Array, Array], Array]:
    if name not in ERRORS:
        raise InputError(f"loss must be one of {LOSSES}, got {name!r}")
    return ERRORS[name]


def answer_fn(config: M.MemoryConfig) -> Callable:
    """(params, keys (P, n), values (P, m), queries (..., n), valid (P,) | None) -> latents (..., m).

    ``params`` may hold "log_scale" (log d, or log t for cosine; the config's value otherwise) and
    "A", "B" (the key transform); ACQUIRE stores the transformed pairs, USE answers."""
    method = trials.MemoryMethod(config)

    def answer(params: dict, keys: Array, values: Array, queries: Array, valid: Array | None = None) -> Array:
        return method(transform(params, keys), values, transform(params, queries), valid,
                      log_scale=params.get("log_scale"))

    return answer


def game_loss(answer: Callable, generator: Callable, error: Callable) -> Callable:
    """(params, pool, cond, teach, test) -> () loss of one game (:func:`oneshot.game.play`)."""

    def loss(params, pool: trials.FeaturePool, cond, teach, test):
        latent = play(pool.features, pool.latents, teach, test, functools.partial(answer, params), condition=cond)
        return jnp.mean(error(generator(latent), pool.poses[test][None]))

    return loss


def batch_loss(one: Callable) -> Callable:
    """(params, pool, conds (G,), teach (G, P), test (G, T)) -> () mean of ``one`` over games."""

    def loss(params, pool, cond, teach, test):
        per = jax.vmap(one, in_axes=(None, None, 0, 0, 0))(params, pool, cond, teach, test)
        return jnp.mean(per)

    return loss


def per_game_nmae(answer: Callable, generator: Callable) -> Callable:
    """Jittable (params, games) -> (L, G) NMAE8 per level and game (the metric, not smoothed)."""

    def one(params, pool, cond, teach, test):
        latent = play(pool.features, pool.latents, teach, test, functools.partial(answer, params), condition=cond)
        return nmae(generator(latent), pool.poses[test][None]).mean(-1)  # (L,)

    def fn(params, g: trials.Games):
        per = jax.vmap(one, in_axes=(None, None, 0, 0, 0))(params, g.pool, g.condition, g.teach, g.test)
        return per.T

    return fn


def on_device(games: trials.Games) -> trials.Games:
    """The games and their pool as device arrays."""
    return jax.tree.map(jnp.asarray, games)


def fit(loss: Callable, params0: dict, draws: trials.Games, steps: int, batch: int,
        optimizer: optax.GradientTransformation, penalty: Callable | None = None,
        devices: int | None = None) -> dict:
    """Adam (or any Optax optimizer) on a game loss, one run per seed, all seeds vmapped under one
    ``jit`` and the steps in ``lax.scan``.

    Args:
      loss: the batch loss (see ``batch_loss``).
      params0: initial params with a leading seed axis S on every leaf.
      draws: S * steps * batch training games (seed-major) on the training pool, each step's batch
        disjoint in draw; games of test conditions are refused (InputError).
      steps, batch: optimisation steps and games per step.
      optimizer: the Optax transformation.
      penalty: params -> () added to the loss (e.g. a pull towards the start).
      devices: split the seeds over this many devices (a ``seeds`` mesh axis; S must be a multiple
        of it); the pool is replicated. None: the default device.

    Returns:
      {"params": final (S, ...), "loss": (S, steps) training loss per step (penalty excluded),
       "trajectory": params per step (S, steps, ...)}.
    """
    trials.refuse_test(draws, "differentiable.fit")
    s = jax.tree.leaves(params0)[0].shape[0]
    shape = (s, steps, batch)
    data = jax.tree.map(jnp.asarray, draws.pool)
    cond = jnp.asarray(draws.condition).reshape(shape)
    teach = jnp.asarray(draws.teach).reshape(shape + (-1,))
    test = jnp.asarray(draws.test).reshape(shape + (-1,))

    def objective(p, d, c, te, ts):
        value = loss(p, d, c, te, ts)
        return value + (penalty(p) if penalty is not None else 0.0), value

    def one_seed(d, p0, conds, teaches, tests):
        def step(carry, xs):
            p, st = carry
            (_, value), g = jax.value_and_grad(objective, has_aux=True)(p, d, *xs)
            updates, st = optimizer.update(g, st, p)
            p = optax.apply_updates(p, updates)
            return (p, st), (value, p)

        (p, _), (values, traj) = lax.scan(step, (p0, optimizer.init(p0)), (conds, teaches, tests))
        return p, values, traj

    if devices is not None:
        from jax.sharding import NamedSharding, PartitionSpec

        from oneshot import sharding as S

        mesh = S.make_mesh(devices, axis="seeds")
        if s % mesh.size:
            raise InputError(f"{s} seeds cannot be split evenly over {mesh.size} devices")
        split, whole = NamedSharding(mesh, PartitionSpec("seeds")), NamedSharding(mesh, PartitionSpec())
        params0, cond, teach, test = jax.tree.map(lambda x: S.place(np.asarray(x), split), (params0, cond, teach, test))
        data = jax.tree.map(lambda x: S.place(np.asarray(x), whole), data)
    p, values, traj = jax.jit(jax.vmap(one_seed, in_axes=(None, 0, 0, 0, 0)))(data, params0, cond, teach, test)
    if devices is not None:
        p, values, traj = jax.tree.map(lambda x: jnp.asarray(S.gather(x)), (p, values, traj))
    return {"params": p, "loss": values, "trajectory": traj}
