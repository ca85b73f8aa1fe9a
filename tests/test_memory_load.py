"""``memory.load`` trusts nothing: every invariant of a memory file is checked, one line names the field."""

from __future__ import annotations

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from oneshot import memory as M
from oneshot.errors import InputError

acquire_many = jax.jit(M.acquire_many)


def _fields(path):
    with np.load(path) as z:
        return dict(z)


def _write(tmp_path, fields, name="bad.npz"):
    path = tmp_path / name
    np.savez(path, **fields)
    return path


def _config(fields):
    return json.loads(str(fields["config"]))


@pytest.fixture
def saved(tmp_path):
    """A reject memory with centring (5 of 7 slots) and a ring memory that wrapped, saved."""
    rng = np.random.default_rng(0)
    mem = acquire_many(M.init(7, 5, 2, center_keys=True), rng.normal(size=(5, 5)) * 3, rng.normal(size=(5, 2)))
    ring = acquire_many(M.init(4, 5, 2, full="ring", center_keys=True), rng.normal(size=(6, 5)) * 3, rng.normal(size=(6, 2)))
    return M.save(tmp_path / "mem.npz", mem), M.save(tmp_path / "ring.npz", ring)


def _bad(tmp_path, path, **changes):
    fields = _fields(path)
    fields.update(changes)
    return _write(tmp_path, fields)


def _refused(path, field, what):
    return pytest.raises(InputError, match=re.escape(f"{path}: field '{field}' ") + what)


def test_good_files_load_and_answer_as_saved(saved, tmp_path):
    for path in saved:
        mem = M.load(path)
        assert int(mem.count) == int(mem.valid.sum())
    rng = np.random.default_rng(1)
    batch = jax.vmap(lambda k, v: M.acquire_many(M.init(3, 5, 2, full="ring", center_keys=True), k, v))(
        rng.normal(size=(2, 5, 5)), rng.normal(size=(2, 5, 2)))
    back = M.load(M.save(tmp_path / "batch.npz", batch))
    np.testing.assert_array_equal(np.asarray(back.keys), np.asarray(batch.keys))


@pytest.mark.parametrize("change,field,what", [
    (dict(count=np.int32(1)), "count", r"is 1 but field 'valid' marks 5 slots; expected the number of valid slots"),
    (dict(count=np.int32(1_000_000)), "count", r"is 1000000; expected 0 to capacity=7"),
    (dict(count=np.int32(-1)), "count", r"is -1; expected 0 to capacity=7"),
    (dict(count=np.float64(5.0)), "count", r"has dtype float64; expected an integer"),
    (dict(written=np.int32(6)), "written", r"is 6 but 'count' is 5; .*expected written = count"),
    (dict(written=np.int64(-3)), "written", r"is -3; expected 0 to"),
    (dict(valid=(np.arange(7) < 5).astype(np.float32)), "valid", r"has dtype float32; expected bool"),
    (dict(valid=np.array([1, 1, 1, 1, 0, 0, 1], bool)), "valid", r"marks slots other than the first 'count'"),
], ids=["count-1-of-5-valid", "count-1e6", "count-negative", "count-float", "written-not-count", "written-negative",
        "valid-float", "valid-not-a-prefix"])
def test_counts_and_masks_that_disagree_are_refused(saved, tmp_path, change, field, what):
    bad = _bad(tmp_path, saved[0], **change)
    with _refused(bad, field, what):
        M.load(bad)


@pytest.mark.parametrize("field", ["keys", "values", "key_sum", "ring_next", "log_scale", "query_mean", "query_decay"])
@pytest.mark.parametrize("bad_value", [np.nan, np.inf])
def test_non_finite_numbers_are_refused(saved, tmp_path, field, bad_value):
    fields = _fields(saved[0])
    x = fields[field].copy()
    x.reshape(-1)[-1] = bad_value  # the last number: an empty slot's for keys and values
    bad = _write(tmp_path, {**fields, field: x})
    with _refused(bad, field, r"holds NaN or inf \(as float32\); expected finite numbers"):
        M.load(bad)


def test_numbers_beyond_float32_are_refused_not_made_infinite(saved, tmp_path):
    fields = _fields(saved[0])
    keys = fields["keys"].astype(np.float64)
    keys[0, 0] = 1e39
    bad = _write(tmp_path, {**fields, "keys": keys})
    with _refused(bad, "keys", "holds NaN or inf"):
        M.load(bad)


def test_running_sums_and_the_ring_cursor_must_match_the_keys(saved, tmp_path):
    mem_path, ring_path = saved
    fields = _fields(mem_path)
    bad = _bad(tmp_path, mem_path, key_sum=fields["key_sum"] + 1.0)
    with _refused(bad, "key_sum", r"is 1 away from the sum of the valid keys"):
        M.load(bad)
    fields = _fields(ring_path)
    assert int(fields["written"]) == 6
    bad = _bad(tmp_path, ring_path, ring_next=fields["keys"][1])  # the cursor is at slot 6 % 4 = 2
    with _refused(bad, "ring_next", r"differs from the key at slot written % capacity"):
        M.load(bad)
    bad = _bad(tmp_path, ring_path, written=np.int32(3))
    with _refused(bad, "written", r"is 3 but 'count' is 4; a ring memory has count = min\(written, capacity=4\)"):
        M.load(bad)
    bad = _bad(tmp_path, ring_path, query_decay=np.float32(2.0))
    with _refused(bad, "query_decay", r"is 2.0; expected a number in \[0, 1\]"):
        M.load(bad)


@pytest.mark.parametrize("change,what", [
    (dict(scale=[1]), r"scale must be one of \('cbrt', 'sqrt'\) or a number > 0, got \[1\]"),
    (dict(scale=float("nan")), r"scale must be"),
    (dict(temperature=None), r"temperature must be a number > 0, got None"),
    (dict(query_momentum="0.9"), r"query_momentum must be a number in \[0, 1\), got '0.9'"),
    (dict(prior=5), r"prior must be None or value_dim=2 finite numbers, got 5"),
    (dict(prior=["a", "b"]), r"prior must be None or value_dim=2 finite numbers"),
    (dict(precision=["x"]), r"precision must be one of \('default', 'high', 'highest'\), got \['x'\]"),
    (dict(similarity=None), r"similarity must be one of"),
    (dict(center_keys="yes"), r"center_keys must be true or false, got 'yes'"),
    (dict(novelty="big"), r"novelty must be None or a number >= 0"),
    (dict(top_k=2.5), r"top_k must be None or a positive integer"),
    (dict(capacity=None), r"capacity must be a positive integer, got None"),
], ids=lambda x: "-".join(f"{k}={v!r}" for k, v in x.items()) if isinstance(x, dict) else "")
def test_bad_config_fields_are_one_line_input_errors(saved, tmp_path, change, what):
    fields = _fields(saved[0])
    config = {**_config(fields), **change}
    bad = _write(tmp_path, {**fields, "config": np.array(json.dumps(config))})
    with pytest.raises(InputError, match=re.escape(f"{bad}: memory config: ") + what):
        M.load(bad)


@pytest.mark.parametrize("text,what", [("null", "expected a JSON object"), ("[1, 2]", "expected a JSON object"),
                                       (None, r"missing fields \['capacity'\]")])
def test_config_that_is_not_an_object_or_lacks_fields(saved, tmp_path, text, what):
    fields = _fields(saved[0])
    if text is None:
        config = _config(fields)
        del config["capacity"]
        text = json.dumps(config)
    bad = _write(tmp_path, {**fields, "config": np.array(text)})
    with pytest.raises(InputError, match=re.escape(f"{bad}: memory config: ") + what):
        M.load(bad)


def test_a_float64_memory_without_x64_is_refused_not_silently_float32(tmp_path):
    with jax.enable_x64(True):
        mem = acquire_many(M.init(3, 4, 2, dtype="float64"), np.ones((2, 4)), np.ones((2, 2)))
        path = M.save(tmp_path / "f64.npz", mem)
        back = M.load(path)
        assert back.keys.dtype == jnp.float64
    with pytest.raises(InputError, match=re.escape(f"{path}: config field 'dtype' is 'float64' but jax's x64 mode is off")):
        M.load(path)
