"""Memories as files a person handles: merged, resized, shown (``oneshot memory show|merge``), each
answering as ``oneshot.memory`` answers on the same pairs, and refused with one line when they
cannot be combined."""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import cli_error
from oneshot import memory as M

acquire_many = jax.jit(M.acquire_many)

CONFIGS = {
    "paper": {},
    "centred": dict(center_keys=True),
    "ring": dict(full="ring", center_keys=True),
    "cosine": dict(similarity="cosine", center_queries=True),
    "novelty": dict(novelty=0.5),
}


def _pair_set(rng, b, n=6, m=2):
    return rng.normal(size=(b, n)).astype(np.float32) * 3, rng.normal(size=(b, m)).astype(np.float32)


@pytest.fixture(scope="module")
def generator():
    from eval.game import ensure_dataset, ensure_generator
    from train.dataset import DatasetConfig

    quick = DatasetConfig.quick()
    path, _ = ensure_dataset(progress=False, step_mm=quick.step_mm, samples=quick.samples)
    return ensure_generator(path, progress=False)[0]


@pytest.mark.parametrize("name", CONFIGS)
def test_merged_saved_and_loaded_answers_as_the_memory_of_the_same_pairs(name, tmp_path):
    """A then B, saved and loaded, answers bit for bit as ``oneshot.memory.of_pairs`` of A's pairs
    (oldest first) followed by B's; a ring that wrapped gives its pairs oldest first."""
    rng = np.random.default_rng(0)
    options = CONFIGS[name]
    (ka, va), (kb, vb) = _pair_set(rng, 7), _pair_set(rng, 3)
    a = acquire_many(M.init(5, 6, 2, **options), ka, va)  # a ring of 5 keeps pairs 2..6
    b = acquire_many(M.init(4, 6, 2, **options), kb, vb)
    first = 2 if options.get("full") == "ring" else 0
    if name == "novelty":  # the gate refused some of A's pairs: take those it kept
        ka, va = np.asarray(a.keys[:int(a.count)]), np.asarray(a.values[:int(a.count)])
        kb, vb = np.asarray(b.keys[:int(b.count)]), np.asarray(b.values[:int(b.count)])
    keys, values = np.concatenate([ka[first:first + int(a.count)], kb]), np.concatenate([va[first:first + int(a.count)], vb])
    np.testing.assert_array_equal(M.pairs(a)[1], va[first:first + int(a.count)])
    held = int(a.count) + int(b.count)
    merged = M.load(M.save(tmp_path / "c.npz", M.merge(a, b, capacity=held)))
    plain = dataclasses.replace(a.config, novelty=None)  # of_pairs would gate again; the merge does not
    ref = M.of_pairs(plain, jnp.asarray(keys), jnp.asarray(values))
    assert int(merged.count) == held == int(ref.count)
    np.testing.assert_array_equal(np.asarray(merged.keys), np.asarray(ref.keys))
    np.testing.assert_array_equal(np.asarray(merged.key_sum), np.asarray(ref.key_sum))
    queries = jnp.asarray(rng.normal(size=(9, 6)).astype(np.float32) * 3)
    np.testing.assert_array_equal(np.asarray(M.use(merged, queries)), np.asarray(M.use(ref, queries)))
    # the default capacity holds both; acquiring into it goes on after B's pairs
    roomy = M.merge(a, b)
    assert roomy.config.capacity == max(5, 4, held) and int(roomy.count) == held
    more = M.acquire(roomy, jnp.ones(6), jnp.ones(2)) if held < roomy.config.capacity else roomy
    assert int(more.count) == min(held + 1, roomy.config.capacity)


def test_resize_keeps_the_session_state_and_refuses_to_lose_pairs():
    rng = np.random.default_rng(1)
    k, v = _pair_set(rng, 6)
    ring = acquire_many(M.init(4, 6, 2, full="ring", center_queries=True), k, v)
    seen = M.observe(ring, jnp.asarray(rng.normal(size=(3, 6)), jnp.float32))
    big = M.resize(seen, 10)
    np.testing.assert_array_equal(np.asarray(big.values[:4]), v[2:])  # oldest first
    np.testing.assert_array_equal(np.asarray(big.query_mean), np.asarray(seen.query_mean))
    assert float(big.query_decay) == float(seen.query_decay) < 1
    q = jnp.asarray(rng.normal(size=(6,)), jnp.float32)
    # the same pairs, the same query centre: the answer of the smaller memory, to rounding (the key
    # sums add the same four keys in another order; tests/tolerance.py bounds what that can do)
    from tolerance import attention_bound

    c = np.asarray(M.query_centre(seen))
    bound = attention_bound(q, np.asarray(seen.keys), np.asarray(seen.values), float(np.exp(seen.log_scale)),
                            "dot", query_centre=c)
    np.testing.assert_allclose(np.asarray(M.use(big, q)), np.asarray(M.use(seen, q)), rtol=0, atol=bound)
    from oneshot.errors import InputError

    with pytest.raises(InputError, match="4 pairs do not fit a capacity of 3"):
        M.resize(seen, 3)


def _saved(tmp_path, name, cap=5, count=3, meta=None, seed=0, **options):
    rng = np.random.default_rng(seed)
    k, v = _pair_set(rng, count, n=options.pop("n", 6))
    return M.save(tmp_path / name, acquire_many(M.init(cap, k.shape[1], 2, **options), k, v), meta)


@pytest.mark.parametrize("change, field, a_value, b_value", [
    (dict(n=7), "key_dim", "6", "7"),
    (dict(similarity="cosine"), "similarity", "'dot'", "'cosine'"),
    (dict(center_keys=True), "center_keys", "False", "True"),
    (dict(full="ring"), "full", "'reject'", "'ring'"),
    (dict(scale="sqrt"), "scale", "'cbrt'", "'sqrt'"),
])
def test_merge_refuses_other_configs_naming_both_files_and_the_field(tmp_path, capsys, change, field, a_value,
                                                                     b_value):
    a, b, c = _saved(tmp_path, "a.npz"), _saved(tmp_path, "b.npz", **change), tmp_path / "c.npz"
    line = cli_error(capsys, ["memory", "merge", str(a), str(b), "--out", str(c)])
    assert line == (f"oneshot memory: error: memory merge: memory config field '{field}' is {a_value} in {a} and "
                    f"{b_value} in {b}; expected the same")
    assert not c.exists()


def test_merge_refuses_other_f_or_g_and_too_small_a_capacity(tmp_path, capsys):
    f1 = {"features": {"name": "dino", "identity": "aaa"}, "generator": {"folder": "vae-1"}}
    f2 = {"features": {"name": "pixels", "identity": "bbb"}, "generator": {"folder": "vae-1"}}
    g2 = {"features": {"name": "dino", "identity": "aaa"}, "generator": {"folder": "vae-2"}}
    a, b, g = _saved(tmp_path, "a.npz", meta=f1), _saved(tmp_path, "b.npz", meta=f2), _saved(tmp_path, "g.npz", meta=g2)
    c = tmp_path / "c.npz"
    line = cli_error(capsys, ["memory", "merge", str(a), str(b), "--out", str(c)])
    assert line.startswith(f"oneshot memory: error: memory merge: field 'meta.features.identity' is 'aaa' in {a} and "
                           f"'bbb' in {b}; expected the same")
    line = cli_error(capsys, ["memory", "merge", str(a), str(g), "--out", str(c)])
    assert f"field 'meta.generator.folder' is 'vae-1' in {a} and 'vae-2' in {g}" in line
    line = cli_error(capsys, ["memory", "merge", str(a), str(a), "--out", str(c), "--capacity", "5"])
    assert line == (f"oneshot memory: error: {a}, {a}: merge: capacity 5 cannot hold the 6 pairs of both memories; "
                    "expected a capacity >= 6")
    fields = dict(np.load(a))
    fields["log_scale"] = np.float32(2.0)
    np.savez(tmp_path / "d.npz", **fields)
    line = cli_error(capsys, ["memory", "merge", str(a), str(tmp_path / "d.npz"), "--out", str(c)])
    assert "field 'log_scale' is" in line and "expected the same" in line
    assert not c.exists()


def test_merge_cli_writes_a_then_b_keeps_an_earlier_file_and_is_atomic(tmp_path, capsys, monkeypatch):
    from scripts.cli import main

    meta = {"features": {"name": "pixels", "identity": "x"}, "memory_options": "paper", "generator": {"folder": "vae-1"}}
    a, b = _saved(tmp_path, "a.npz", meta=meta, seed=1), _saved(tmp_path, "b.npz", cap=4, count=2, seed=2)
    c = tmp_path / "c.npz"
    assert main(["memory", "merge", str(a), str(b), "--out", str(c)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {c}: 5 / 5 pairs (3 of {a}, then 2 of {b})" in out and f"{b} records no F or G" in out
    merged, (ma, mb) = M.load(c), (M.load(a), M.load(b))
    np.testing.assert_array_equal(np.asarray(merged.values[:5]),
                                  np.concatenate([np.asarray(ma.values[:3]), np.asarray(mb.values[:2])]))
    assert M.read_meta(c) == {**meta, "merged_from": [str(a), str(b)]}
    before = c.read_bytes()
    # a write that fails half-way (a full disk) leaves the earlier file where it was, and no other
    real = np.savez

    def full_disk(f, **arrays):
        real(f, **arrays)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", full_disk)
    line = cli_error(capsys, ["memory", "merge", str(a), str(b), "--out", str(c)])
    assert line == f"oneshot memory: error: {c}: cannot write (No space left on device)"
    assert c.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "b.npz", "c.npz"]
    monkeypatch.setattr(np, "savez", real)
    assert main(["memory", "merge", str(b), str(a), "--out", str(c)]) == 0  # the first merge is kept aside
    assert (tmp_path / "c.1.npz").read_bytes() == before and f"kept the file that was at {c} as" in capsys.readouterr().out


def test_show_prints_size_config_statistics_and_the_poses_and_draws_them(tmp_path, capsys, generator):
    """``memory show``: every number printed is the memory's own (recomputed here in float64), the
    poses are G of the stored latents, and each picture of the sheet is that pose drawn."""
    from eval import memory_report as R
    from scripts.cli import main

    rng = np.random.default_rng(3)
    keys = rng.normal(size=(4, 6)).astype(np.float32) + 2
    latents = rng.normal(size=(4, 2)).astype(np.float32)
    path = M.save(tmp_path / "m.npz", acquire_many(M.init(9, 6, 2), keys, latents))
    sheet = tmp_path / "sheet.png"
    assert main(["memory", "show", str(path), "--quick", "--out", str(sheet)]) == 0
    out = capsys.readouterr().out
    assert "size: 4 / 9 pairs (4 written, when full: reject)" in out and "similarity=dot" in out
    k = keys.astype(np.float64)
    norms = np.linalg.norm(k, axis=1)
    cos = (k / norms[:, None]) @ (k / norms[:, None]).T
    assert f"|k| min {norms.min():.4g}, median {np.median(norms):.4g}, max {norms.max():.4g}" in out
    assert f"cosine of two keys: mean {cos[~np.eye(4, dtype=bool)].mean():.4f}" in out
    logits = k @ k.T / 6 ** (1 / 3)
    w = np.exp(logits - logits.max(1, keepdims=True))
    own = np.diag(w / w.sum(1, keepdims=True))
    assert f"weight a stored key gives its own pair: mean {own.mean():.4f}, min {own.min():.4f}" in out
    poses = np.asarray(generator.g(jnp.asarray(latents)), np.float64)
    table = out[out.index(" pair  latent_0"):].splitlines()[1:5]
    for i, line in enumerate(table):
        nums = np.array(line.split()[1:], float)
        np.testing.assert_allclose(nums[:2], latents[i], atol=5e-5)  # printed to 4 decimals
        np.testing.assert_allclose(nums[2:], poses[i], atol=0.05 + 1e-9)  # printed to 0.1 deg
    import cv2

    picture = cv2.imread(str(sheet))
    assert picture.shape == (R.TITLE + R.STRIP + 240, 4 * 240, 3)
    renderer = R.pose_renderer()
    try:
        drawn = [R.draw_pose(renderer, p) for p in poses]
    finally:
        renderer.close()
    for i in range(4):
        y, x = R.tile_box(i, 4)
        np.testing.assert_array_equal(picture[y:y + 240, x:x + 240], drawn[i])
    assert len({d.tobytes() for d in drawn}) == 4  # four poses, four pictures


def test_show_refuses_a_memory_of_another_g(tmp_path, capsys, generator):
    meta = {"generator": {"folder": "vae-0000", "latent_dim": 2, "dataset_step_mm": 30.0, "dataset_samples": 6000}}
    path = _saved(tmp_path, "m.npz", meta=meta)
    line = cli_error(capsys, ["memory", "show", str(path)])
    assert line == (f"oneshot memory: error: {path}: field 'meta.generator.folder' is 'vae-0000'; expected "
                    f"'{generator.folder.name}' (the G of these dataset settings; the memory's latents mean other "
                    "poses under another G)")
    line = cli_error(capsys, ["memory", "show", str(path), "--dataset-step-mm", "10"])
    assert re.fullmatch(rf"oneshot memory: error: --dataset-step-mm 10: {re.escape(str(path))} was taught with the G "
                        r"of dataset_step_mm = 30 .*", line)
