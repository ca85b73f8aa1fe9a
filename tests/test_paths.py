"""The cache folder and its build lock: two processes that need the same cached file build it once."""

import multiprocessing as mp
import sys
import time

import pytest

from oneshot.paths import build_lock, cache_dir, lock_path

HOLD_S = 1.0  # how long the first process holds the lock


def _build(target, log, delay):
    time.sleep(delay)
    with build_lock(target):
        if target.exists():
            log.put("reused")
            return
        time.sleep(0.6)  # a slow build
        target.write_text("made")
        log.put("built")


def test_second_process_waits_and_reuses(tmp_path):
    target = tmp_path / "cache" / "thing.npz"
    ctx = mp.get_context("spawn")
    log = ctx.Queue()
    procs = [ctx.Process(target=_build, args=(target, log, d)) for d in (0.0, 0.2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
    assert sorted(log.get(timeout=5) for _ in procs) == ["built", "reused"]
    assert target.read_text() == "made"


def _hold(target, held, ready, log):
    with build_lock(target):
        held.set()
        ready.wait(60)  # the other process is about to ask for its lock: hold it from now on
        time.sleep(HOLD_S)
        log.put(("released", time.time()))


def _take(target, ready, log):
    ready.set()
    asked = time.time()
    with build_lock(target):
        log.put(("acquired", time.time()))
    log.put(("asked", asked))


def _race(first, second):
    """When the second process asked for the lock of ``second``, when it got it, and when the first
    let go of the lock of ``first``, which it held for ``HOLD_S`` after the second asked."""
    ctx = mp.get_context("spawn")
    held, ready, log = ctx.Event(), ctx.Event(), ctx.Queue()
    holder = ctx.Process(target=_hold, args=(first, held, ready, log))
    holder.start()
    assert held.wait(60), "the first process never took the lock"
    taker = ctx.Process(target=_take, args=(second, ready, log))
    taker.start()
    for p in (holder, taker):
        p.join(60)
        assert p.exitcode == 0
    return dict(log.get(timeout=5) for _ in range(3))


def test_two_processes_never_hold_the_same_lock_at_once(tmp_path, monkeypatch):
    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path / "cache"))
    target = tmp_path / "out" / "d.npz"
    t = _race(target, target)
    # The second got the lock only after the first let go (the first stamps just before it does).
    assert t["acquired"] >= t["released"]
    assert t["acquired"] - t["asked"] > 0.5 * HOLD_S


def test_locks_of_different_targets_do_not_wait_for_each_other(tmp_path, monkeypatch):
    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path / "cache"))
    t = _race(tmp_path / "out" / "d.npz", tmp_path / "out" / "e.npz")
    assert t["acquired"] < t["released"]


def test_no_lock_file_is_left_beside_the_target(tmp_path, monkeypatch):
    """A build lock of a user's output path (``oneshot dataset --out``) lives in the cache folder."""
    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path / "cache"))
    target = tmp_path / "out" / "d.npz"
    lock = lock_path(target)
    with build_lock(target):
        target.write_text("made")
        assert lock.exists()
    assert sorted(p.name for p in target.parent.iterdir()) == ["d.npz"]
    assert lock.parent == tmp_path / "cache" / "locks"
    # The same file by another spelling has the same lock; another file has another.
    assert lock_path(tmp_path / "out" / ".." / "out" / "d.npz") == lock
    assert lock_path(tmp_path / "out" / "e.npz") != lock


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="XDG_CACHE_HOME is the Linux convention")
def test_cache_folder_follows_xdg_cache_home_and_oneshot_cache(tmp_path, monkeypatch):
    home = tmp_path / "home"
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("ONESHOT_CACHE", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert cache_dir() == home / ".cache" / "oneshot"  # the default, where the warm cache is
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir("models") == tmp_path / "xdg" / "oneshot" / "models"
    assert (tmp_path / "xdg" / "oneshot" / "models").is_dir()
    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path / "mine"))  # the project's own override wins
    assert cache_dir() == tmp_path / "mine"
