"""The nuisance directions a session removes (``eval.nuisance``): the shipped file is the benchmark's
choice, a Perception with them applied gives x - (x U) U^T against float64 NumPy, its identity keeps
memories of raw and projected keys apart, and a bad file is one line naming the file and field."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from eval import defaults, nuisance as N, session
from oneshot.errors import InputError

EPS32 = float(np.finfo(np.float32).eps)


def _directions(n: int, r: int, seed: int = 0) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, r)))
    return q.astype(np.float32)


def test_shipped_directions_are_the_full_benchmarks_choice():
    with gzip.open(defaults.RECORD, "rt") as f:
        run = json.load(f)
    size = 64 * 384  # the 8x8 grid of DINOv2-S/14's 384-wide patch tokens
    d = N.load(defaults.NUISANCE, size, defaults.HEAD)
    assert d.u.shape == (size, run["nuisance"][defaults.HEAD]["rank"]) == (size, 8)
    meta = json.loads(str(np.load(N.path_of(defaults.NUISANCE))["meta"]))
    assert meta["benchmark_digest"] == run["digest"] and meta["head"] == defaults.HEAD
    # the selection games replayed with these directions gave the recorded score when the file was written
    assert meta["selection_score"] == run["nuisance"][defaults.HEAD]["selection"]["scores"]["r8"]["mean"]
    assert N.resolve(defaults.HEAD) == N.resolve(None) == defaults.NUISANCE
    assert N.resolve(defaults.WHOLE_IMAGE_HEAD) is None and N.resolve(defaults.HEAD, "none") is None
    with pytest.raises(InputError, match="--nuisance bogus: expected one of crop_pool8_relative-r8 or none"):
        N.resolve(defaults.HEAD, "bogus")


def test_perception_with_directions_removed_against_numpy(tmp_path):
    base = session.load_perception("pixels")
    n, r = base.size, 3
    u = _directions(n, r)
    N.write(tmp_path / "d.npz", u, "pixels-test")
    d = N.load("test", n, "pixels-test", path=tmp_path / "d.npz")
    f = N.applied(base, d)
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    x = np.asarray(base.batch(images), np.float64)
    got = np.asarray(f.batch(images))
    want = x - (x @ u.astype(np.float64)) @ u.astype(np.float64).T
    # float32: x U sums n products, (x U) U^T sums r more, then one subtraction; |U| columns are unit
    bound = EPS32 * (n + r + 2) * np.abs(x).max()
    assert got.dtype == np.float32 and np.abs(got - want).max() <= bound, (np.abs(got - want).max(), bound)
    assert np.abs(got.astype(np.float64) @ u.astype(np.float64)).max() <= 2 * bound  # nothing left along U
    assert np.abs(x @ u).max() > 100 * bound  # the images had a part along U to remove
    assert np.abs(f(images[0]) - want[0]).max() <= bound  # one image alone (another product kernel)
    assert f.record["nuisance"] == {"name": "test", "head": "pixels-test", "rank": r, "sha256": N.digest(u)}
    assert f.record["identity"] == f"{base.record['identity']}/nuisance-{N.digest(u)[:12]}"
    assert base.record.get("nuisance") is None and session.setup_record(f, "paper")["nuisance"] == "test"


def test_crop_perception_keeps_its_look_at_the_room(tmp_path):
    """A head that needs the empty room gets the directions after it has looked (its batch before refuses)."""
    seen = []

    def looks_at(empty):
        seen.append(empty.shape)
        return lambda images: np.ones((len(images), 4), np.float32)

    def unseen(images):
        raise InputError("no room yet")

    crop = session.Perception("dino", 4, {"name": "dino", "head": "h", "identity": "i"}, unseen, looks_at)
    u = np.eye(4, 1, dtype=np.float32)
    N.write(tmp_path / "d.npz", u, "h")
    f = N.applied(crop, N.load("e0", 4, "h", path=tmp_path / "d.npz"))
    with pytest.raises(InputError, match="no room yet"):
        f(np.zeros((2, 2, 3), np.uint8))
    looking = f.looking_at(np.zeros((5, 6, 3), np.uint8))
    np.testing.assert_array_equal(looking(np.zeros((2, 2, 3), np.uint8)), [0, 1, 1, 1])
    assert seen == [(5, 6, 3)] and looking.record["identity"].startswith("i/nuisance-")


def test_memory_of_raw_keys_is_refused_by_the_projected_f(tmp_path):
    from oneshot import memory as M

    base = session.load_perception("pixels")
    N.write(tmp_path / "d.npz", _directions(base.size, 2), "pixels-test")
    f = N.applied(base, N.load("test", base.size, path=tmp_path / "d.npz"))
    memory = M.init(4, base.size, 2)
    raw = {"features": dict(base.record)}
    session.check_features("raw.npz", memory, raw, base)  # its own F: accepted
    with pytest.raises(InputError, match=r"raw.npz: field 'meta.features' records keys .* expected .*nuisance-"):
        session.check_features("raw.npz", memory, raw, f)
    assert N.recorded({"features": f.record}) == "test" and N.recorded(raw) == N.recorded(None) == "none"
    assert session.describe_features(f.record).endswith(", nuisance directions test removed")
    assert "nuisance" not in session.describe_features(base.record)


def test_bad_directions_files(tmp_path):
    u = _directions(10, 2)
    path = tmp_path / "d.npz"
    N.write(path, u, "h")
    with pytest.raises(InputError, match=r"d.npz: field 'directions' is float32 \(10, 2\); expected float32 \(12, r\)"):
        N.load("x", 12, path=path)
    with pytest.raises(InputError, match=r"d.npz: field 'meta.head' is 'h'; expected 'g'"):
        N.load("x", 10, "g", path=path)
    with pytest.raises(InputError, match="no such nuisance directions file"):
        N.load("x", 10, path=tmp_path / "none.npz")
    meta = json.loads(str(np.load(path)["meta"]))
    np.savez(tmp_path / "changed.npz", directions=u * 1.5, meta=np.asarray(json.dumps(meta)))
    with pytest.raises(InputError, match=r"changed.npz: field 'meta.sha256' is '[0-9a-f]+'; expected [0-9a-f]+"):
        N.load("x", 10, path=tmp_path / "changed.npz")
    N.write(tmp_path / "skew.npz", u * 1.5, "h")  # its own hash, but not orthonormal
    with pytest.raises(InputError, match="skew.npz: field 'directions' has columns .* from orthonormal"):
        N.load("x", 10, path=tmp_path / "skew.npz")
    np.savez(tmp_path / "old.npz", directions=u, meta=np.asarray(json.dumps({**meta, "format": "other/0"})))
    with pytest.raises(InputError, match="old.npz: field 'meta.format' is 'other/0'; expected 'oneshot.nuisance/1'"):
        N.load("x", 10, path=tmp_path / "old.npz")
    np.savez(tmp_path / "bare.npz", directions=u)
    with pytest.raises(InputError, match="bare.npz: no field 'meta'"):
        N.load("x", 10, path=tmp_path / "bare.npz")


def test_play_refuses_an_unknown_nuisance_before_any_work(capsys, tmp_path):
    from scripts.cli import main

    assert main(["play", "--sim", "--nuisance", "bogus", "--out", str(tmp_path / "p")]) == 2
    assert "--nuisance bogus: expected one of crop_pool8_relative-r8 or none" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()
