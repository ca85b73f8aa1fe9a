"""The cache's build lock: two processes that need the same cached file build it once."""

import multiprocessing as mp
import time

from oneshot.paths import build_lock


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


def test_no_lock_file_is_left_beside_the_target(tmp_path, monkeypatch):
    """A build lock of a user's output path (``oneshot dataset --out``) lives in the cache folder."""
    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path / "cache"))
    target = tmp_path / "out" / "d.npz"
    with build_lock(target):
        target.write_text("made")
    assert sorted(p.name for p in target.parent.iterdir()) == ["d.npz"]
    from oneshot.paths import lock_path

    lock = lock_path(target)
    assert lock.parent == tmp_path / "cache" / "locks" and lock.exists()
    # The same file by another spelling has the same lock; another file has another.
    assert lock_path(tmp_path / "out" / ".." / "out" / "d.npz") == lock
    assert lock_path(tmp_path / "out" / "e.npz") != lock
