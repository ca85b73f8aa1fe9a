"""Sharded trials and the pair-sharded memory against their one-device versions, on 4 CPU devices.

The main test process already has one CPU device, so the checks run in a subprocess that sets
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` before it imports jax.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from oneshot import sharding as S
from oneshot.errors import InputError

ROOT = Path(__file__).resolve().parents[1]

CHILD = textwrap.dedent(r'''
    import dataclasses, json
    import jax, jax.numpy as jnp, numpy as np
    from oneshot import memory as M, sharding as S
    from eval import trials, sharded
    from scripts.bench_trials import synthetic_pool
    from tests.tolerance import attention_bound, game_metric_rtol

    out = {"devices": jax.device_count()}
    rng = np.random.default_rng(0)
    C, n, m, B = 203, 384, 2, 37  # 203 pairs: not a multiple of 4, padded with invalid slots

    def data(strength, noise):
        common = rng.normal(size=n) * strength
        keys = common + rng.normal(size=(C, n)) * noise
        queries = common + rng.normal(size=(B, n)) * noise
        return keys, rng.normal(size=(C, m)), rng.random(C) > 0.25, queries

    def reference(keys, values, valid, queries, d):
        logits = queries @ keys.T / d
        logits[:, ~valid] = -np.inf
        w = np.exp(logits - logits.max(1, keepdims=True))
        return (w / w.sum(1, keepdims=True)) @ values

    mesh = S.make_mesh(4)
    # every USE jitted: one compiled program per config and dtype (op by op, shard_map and the
    # fold each compile dozens of small programs)
    use = jax.jit(S.use, static_argnames=("mesh", "axis"))
    one_use = jax.jit(M.use)
    sharded_use = jax.jit(S.sharded_use, static_argnames=("scale", "mesh", "axis", "similarity", "precision", "chunk"))
    errs, bounds = {}, {}
    # float32, a common component as strong as the pose-dependent part (logits ~ 50)
    keys, values, valid, queries = data(1.0, 1.0)

    def memory(cfg, dtype):
        cast = lambda x: jnp.asarray(x, dtype)
        mem = dataclasses.replace(M.init(cfg), keys=cast(keys), values=cast(values), valid=jnp.asarray(valid),
                                  count=jnp.asarray(valid.sum(), jnp.int32),
                                  key_sum=cast((keys * valid[:, None]).sum(0)) if cfg.tracks_key_sum
                                  else jnp.zeros(n, dtype))
        return M.observe(mem, cast(queries[:5])) if cfg.center_queries else mem

    def bound(cfg, dtype):
        centre = keys[valid].mean(0) if cfg.center_keys else None
        qc = queries[:5].mean(0) if cfg.center_queries else None
        return attention_bound(queries, keys[valid], values[valid], cfg.initial_scale, cfg.similarity,
                               key_centre=centre, query_centre=qc, dtype=dtype)

    for name, opts in {"dot": {}, "cosine_centred": {"similarity": "cosine", "temperature": 0.05, "center_keys": True},
                       "dot_centred_queries_chunk16": {"center_queries": True, "scale": 2.0, "chunk": 16}}.items():
        cfg = M.MemoryConfig(capacity=C, key_dim=n, value_dim=m, **opts)
        mem = memory(cfg, jnp.float32)
        sm = S.shard_memory(mem, mesh)
        assert sm.config.capacity == 204 and len(sm.keys.sharding.device_set) == 4
        errs[name] = float(jnp.max(jnp.abs(use(sm, jnp.asarray(queries, jnp.float32), mesh)
                                           - one_use(mem, jnp.asarray(queries, jnp.float32)))))
        bounds[name] = bound(cfg, np.float32)
        # the same in float64, where the two summation orders must agree to float64 rounding
        with jax.enable_x64(True):
            cfg64 = dataclasses.replace(cfg, dtype="float64")
            mem64 = memory(cfg64, jnp.float64)
            got = use(S.shard_memory(mem64, mesh), jnp.asarray(queries), mesh)
            errs[name + "_f64"] = float(jnp.max(jnp.abs(got - one_use(mem64, jnp.asarray(queries)))))
            bounds[name + "_f64"] = bound(cfg64, np.float64)
    out["use_bounds"] = bounds
    # the plain-array entry point against NumPy in float64: a strong common component (logits ~ 470,
    # as with raw DINO CLS features), where float32 itself is only good to ~1e-4
    keys, values, valid, queries = data(3.0, 0.3)
    pad = lambda x: np.concatenate([x, np.zeros((1,) + x.shape[1:], x.dtype)])
    with jax.enable_x64(True):
        got = sharded_use(jnp.asarray(pad(keys)), jnp.asarray(pad(values)), jnp.asarray(pad(valid)),
                            jnp.asarray(queries), "cbrt", mesh)
        cfg = M.MemoryConfig(capacity=C, key_dim=n, value_dim=m, dtype="float64")
        mem = dataclasses.replace(M.init(cfg), keys=jnp.asarray(keys), values=jnp.asarray(values),
                                  valid=jnp.asarray(valid), count=jnp.asarray(valid.sum(), jnp.int32))
        ref = reference(keys, values, valid, queries, n ** (1 / 3))
        errs["strong_f64_vs_use"] = float(np.max(np.abs(np.asarray(got) - np.asarray(one_use(mem, jnp.asarray(queries))))))
        errs["strong_f64_vs_numpy"] = float(np.max(np.abs(np.asarray(got) - ref)))
        out["strong_peak_weight_logit_gap"] = float(np.median(np.diff(np.sort(
            queries @ keys[valid].T / n ** (1 / 3), 1)[:, -2:], axis=1)))
        empty = sharded_use(jnp.zeros((8, n)), jnp.ones((8, m)), jnp.zeros(8, bool), jnp.ones((3, n)), 1.0, mesh)
        errs["empty_is_prior"] = float(np.max(np.abs(np.asarray(empty))))
    out["use"] = errs

    # the trials in float64, where the per-device batches' other summation order is worth a few
    # eps64 (float32's worst-case bound, with the pool's large common component, is not sharp enough
    # to tell a game given to the wrong device from rounding)
    pool, gen = synthetic_pool(30, n_conditions=2)
    with jax.enable_x64(True):
        pool64 = trials.FeaturePool(*(np.asarray(a, np.float64) for a in (pool.features, pool.latents, pool.poses)))
        games = trials.draw_games(pool, 10, 6, 4, seed=3).on(pool64)
        methods = {"paper": trials.memory_method(dataclasses.replace(trials.paper_config(), dtype="float64"))}
        one = trials.evaluate(games, methods, [6], gen, oracle=lambda p: p)
        four = sharded.evaluate(games, methods, [6], gen, oracle=lambda p: p, devices=4, batch_games=6)
    diffs = {}
    for part in one:
        for meth in one[part]:
            for metric, a in one[part][meth].items():
                b = four[part][meth][metric]
                assert a.shape == b.shape, (part, meth, metric, a.shape, b.shape)
                assert a.dtype == b.dtype and (metric == "operational" or a.dtype == np.float64), (metric, a.dtype)
                diffs[f"{part}/{meth}/{metric}"] = float(np.max(np.abs(a - b) / (1.0 + np.abs(a))))
    out["trials"] = diffs
    out["trials_nmae8_mean"] = float(one["novel"]["paper"]["nmae8"].mean())
    # both sides round: twice one side's derived bound
    out["trials_rtol"] = 2 * game_metric_rtol(pool64, games, 6, float(np.finfo(np.float64).eps))
    out["trials_games_spread"] = float(one["novel"]["paper"]["nmae8"][0].std(-1).min())  # over games

    # the gradient study's seeds split over the 4 devices: the same training as on one device, in
    # float64 (float32 sums in another order differ by more than a bound can say through Adam's steps)
    import optax
    from eval import gradients as GR
    steps, batch = 6, 3
    with jax.enable_x64(True):
        draws = trials.draw_games(pool, 4 * steps * batch, 6, 4, seed=5).on(pool64)
        cfg64 = dataclasses.replace(trials.paper_config(), scale=3.0, dtype="float64")
        loss = GR.batch_loss(GR.game_loss(GR.answer_fn(cfg64), gen, GR.icub_joint_error))
        starts = {"log_scale": jnp.log(jnp.asarray([1.0, 3.0, 10.0, 30.0], jnp.float64))}
        a = GR.fit(loss, starts, draws, steps, batch, optax.adam(0.1))
        b = GR.fit(loss, starts, draws, steps, batch, optax.adam(0.1), devices=4)
        pairs = [(np.asarray(a["params"]["log_scale"]), np.asarray(b["params"]["log_scale"])),
                 (np.asarray(a["loss"]), np.asarray(b["loss"]))]
        assert all(x.dtype == np.float64 for pair in pairs for x in pair)
        out["fit_seeds_max_diff"] = float(max(np.max(np.abs(x - y)) for x, y in pairs))
        # each of the steps sums the batch's games (pairs + n terms each) in another order, and the
        # difference is carried forward at most linearly
        out["fit_bound"] = float(np.finfo(np.float64).eps * steps * batch * (6 + n)
                                 * max(1.0, *(float(np.max(np.abs(x))) for x, _ in pairs)))
        out["fit_loss_moved"] = float(np.max(np.abs(np.diff(np.asarray(a["loss"]), axis=1))))
        try:
            GR.fit(loss, {"log_scale": starts["log_scale"][:3]}, draws.rows(0, 54), steps, batch, optax.adam(0.1),
                   devices=4)
            out["fit_uneven_error"] = ""
        except Exception as e:
            out["fit_uneven_error"] = str(e)
    print("RESULT" + json.dumps(out))
''')


@pytest.fixture(scope="module")
def child():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-c", CHILD], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT"))
    return json.loads(line[len("RESULT"):])


@pytest.mark.slow
def test_four_devices(child):
    assert child["devices"] == 4


def test_sharded_use_equals_use(child):
    errs, bounds = child["use"], child["use_bounds"]
    for name in ("dot", "cosine_centred", "dot_centred_queries_chunk16"):
        # float32 within its derived rounding bound; float64 within its own (~1e-10): a wrong
        # shard combination would be off by the size of the answers (~1), in both
        assert errs[name] <= bounds[name], (name, errs[name], bounds[name])
        assert errs[name + "_f64"] <= bounds[name + "_f64"] < 1e-8, (name, errs[name + "_f64"], bounds[name + "_f64"])
    assert errs["strong_f64_vs_use"] < 1e-10
    assert errs["strong_f64_vs_numpy"] < 1e-10
    assert errs["empty_is_prior"] == 0.0
    # the strong case really is peaked: the best two logits differ by less than a few units
    assert child["strong_peak_weight_logit_gap"] < 5.0


def test_sharded_trials_equal_one_device(child):
    assert len(child["trials"]) >= 10
    rtol = child["trials_rtol"]
    for name, diff in child["trials"].items():  # |a - b| / (1 + |a|) <= |a - b| / |a|, and <= |a - b|
        # the sharded path keeps the float64 pool's dtype, so the distances in mm are good to float64
        # too (when it cast the pool to float32 they differed by up to a float32 chain of 10 links over a 710 mm reach, far over rtol)
        assert diff <= rtol, (name, diff, rtol)
    assert 0.0 < child["trials_nmae8_mean"] < 1.0
    # discriminating: games given to the wrong device slot would differ by the games' spread
    assert rtol < 0.1 * child["trials_games_spread"], (rtol, child["trials_games_spread"])


def test_gradient_seeds_split_over_devices_equal_one_device(child):
    assert child["fit_seeds_max_diff"] <= child["fit_bound"] < 1e-9, (child["fit_seeds_max_diff"], child["fit_bound"])
    assert child["fit_loss_moved"] > 0  # the runs really trained
    assert "cannot be split evenly over 4 devices" in child["fit_uneven_error"]


def test_distributed_env():
    assert S.distributed_env({}) is None
    assert S.distributed_env({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}) is None
    assert S.distributed_env({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4"}) == {}
    assert S.distributed_env({"OMPI_COMM_WORLD_SIZE": "2"}) == {}
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    assert S.distributed_env(env) == {"coordinator_address": "10.0.0.1:1234", "num_processes": 2, "process_id": 1}
    with pytest.raises(InputError, match="JAX_PROCESS_ID"):
        S.distributed_env({**env, "JAX_PROCESS_ID": "2"})
    with pytest.raises(InputError, match="JAX_NUM_PROCESSES"):
        S.distributed_env({"JAX_COORDINATOR_ADDRESS": "h:1"})
    assert S.maybe_initialize_distributed({}) is False


def test_bad_input():
    mesh = S.make_mesh(1)
    with pytest.raises(InputError, match="devices"):
        S.make_mesh(10_000)
    with pytest.raises(InputError, match="axes"):
        S.shard_memory(__import__("oneshot.memory").memory.init(4, 3, 2), mesh, axis="games")


def test_cli_devices_out_of_range(capsys):
    import jax

    from scripts.cli import main

    n = jax.device_count()  # 1 here, or what XLA_FLAGS forces
    assert main(["trials", "--devices", "64", "--games", "1"]) == 2
    assert f"--devices must be in 1..{n}" in capsys.readouterr().err
    assert main(["gradients", "--devices", "64", "--quick"]) == 2
    assert f"--devices must be in 1..{n}" in capsys.readouterr().err
    assert main(["gradients", "--devices", "0", "--quick"]) == 2
    assert "--devices must be >= 1" in capsys.readouterr().err


def test_games_device(monkeypatch):
    """The games' placement: "cpu" makes the host's CPU the default device of the block (where F runs
    on a GPU, the games do not), and a device the benchmark does not know is said before any work."""
    import jax
    import jax.numpy as jnp

    from eval import benchmark as B, benchmark_run, sharded

    with sharded.games_on("cpu"):
        assert jax.jit(lambda x: x + 1)(jnp.ones(3)).devices() == {jax.devices("cpu")[0]}
    with sharded.games_on("default"):
        assert jax.jit(lambda x: x + 1)(jnp.ones(3)).devices() == {jax.devices()[0]}
    monkeypatch.setattr(benchmark_run, "models", lambda *a: pytest.fail("work began before the check"))
    with pytest.raises(InputError, match=r"games device 'gpu': expected one of \['default', 'cpu'\]"):
        benchmark_run.measure(B.BenchmarkSpec.quick(), progress=False, log=lambda s: None, games_device="gpu")
