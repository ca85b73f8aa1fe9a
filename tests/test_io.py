"""Atomic writes and output-path checks: no temp file outlives a killed writer, data reaches the disk
before the rename, OS errors become one-line InputErrors naming the path, outputs are checked up front."""

import errno
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from oneshot import io
from oneshot.errors import InputError

REPO = Path(__file__).resolve().parents[1]


def _hidden(folder: Path, name: str) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(f".{name}."))


def test_kill_9_during_a_save_leaves_a_temp_file_that_the_next_write_removes(tmp_path):
    target = tmp_path / "result.json"
    code = textwrap.dedent(f"""
        import os, signal
        from oneshot import io
        with io.atomic_path({str(target)!r}) as tmp:
            tmp.write_bytes(b"half a file")
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    assert not target.exists() and len(_hidden(tmp_path, target.name)) == 1  # what kill -9 leaves
    io.write_json(target, {"ok": True})
    assert target.read_text().strip().startswith("{") and _hidden(tmp_path, target.name) == []


def test_stale_temp_rules(tmp_path):
    target = tmp_path / "m.npz"
    target.write_bytes(b"old")
    live_other = os.getppid()  # a live process that is not this one
    keep = [f".m.npz.{os.getpid()}-abcdefgh.tmp.npz", f".m.npz.{live_other}-abcdefgh.tmp.npz",
            ".m.npz.notours", ".m.npz.abcdefgh.npz"]  # fresh, old-format (no pid): kept until old
    old = [".m.npz.ijklmnop.npz", f".m.npz.{live_other}-qrstuvwx.tmp.npz"]
    for name in keep + old:
        (tmp_path / name).write_bytes(b"x")
    then = time.time() - io.STALE_TEMP_S - 60
    for name in old + [".m.npz.notours"]:
        os.utime(tmp_path / name, (then, then))
    # A dead writer's temp file: the pid of a process that has ended.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / f".m.npz.{int(dead.stdout)}-zzzzzzzz.tmp.npz").write_bytes(b"x")
    (tmp_path / ".other.npz.12-abcdefgh.tmp.npz").write_bytes(b"x")  # another file's temp: not ours to touch
    io.write_npz(target, a=np.arange(3))
    assert _hidden(tmp_path, "m.npz") == sorted(keep)
    assert (tmp_path / ".other.npz.12-abcdefgh.tmp.npz").exists()
    np.testing.assert_array_equal(np.load(target)["a"], np.arange(3))


def test_the_temp_file_is_fsynced_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    calls = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        calls.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst):
        calls.append(("replace", str(src), str(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(io.os, "fsync", fsync)
    monkeypatch.setattr(io.os, "replace", replace)
    target = tmp_path / "out.json"
    io.write_json(target, {"a": 1})
    kinds = [c[0] for c in calls]
    assert kinds == ["fsync", "replace", "fsync"], calls
    tmp = calls[1][1]
    assert calls[0][1] == tmp and Path(tmp).name.startswith(f".out.json.{os.getpid()}-")  # pid in the name
    assert calls[1][2] == str(target) and calls[2][1] == str(tmp_path)


def test_os_errors_while_writing_are_one_line_input_errors(tmp_path, monkeypatch):
    for path in ("/proc/oneshot-test.json", "/proc/self/oneshot/x.json"):
        with pytest.raises(InputError) as e:
            io.write_json(path, {})
        assert path in str(e.value) and "\n" not in str(e.value)
    # A full disk in the middle of a write: the path and the reason, and no temp file left.
    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(io.np, "savez", full)
    with pytest.raises(InputError, match="No space left on device") as e:
        io.write_npz(tmp_path / "big.npz", a=np.zeros(3))
    assert str(tmp_path / "big.npz") in str(e.value)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "folder.json").mkdir()
    with pytest.raises(InputError, match="is a folder"):
        io.write_json(tmp_path / "folder.json", {})


def test_check_output_dir_and_file(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    folder = tmp_path / "runs"
    (folder / "metrics.json").mkdir(parents=True)
    cases = [
        (lambda: io.check_output_dir(afile), "--out .*afile: is a file, expected a folder"),
        (lambda: io.check_output_dir(afile / "sub"), "cannot create folder .*afile is a file"),
        (lambda: io.check_output_dir(folder, "--out", ["metrics.json"]), "metrics.json is a folder, expected a file"),
        (lambda: io.check_output_dir("/proc/oneshot-out"), "--out /proc/oneshot-out: cannot write in /proc"),
        (lambda: io.check_output_file(folder, "--data-out"), "--data-out .*runs: is a folder, expected a file path"),
        (lambda: io.check_output_file(afile / "d.npz"), "cannot create folder .*afile"),
        (lambda: io.check_output_file("/proc/oneshot.npz"), "cannot write in /proc"),
    ]
    for check, message in cases:
        with pytest.raises(InputError, match=message) as e:
            check()
        assert "\n" not in str(e.value)
    # Good paths pass and nothing is created (no folder, no probe file).
    before = sorted(tmp_path.rglob("*"))
    assert io.check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert io.check_output_file(tmp_path / "x.npz") == tmp_path / "x.npz"
    io.check_output_file(afile)  # replacing an existing file is fine
    assert sorted(tmp_path.rglob("*")) == before


def test_keep_previous_moves_the_old_file_to_the_first_free_number(tmp_path):
    path = tmp_path / "memory.npz"
    assert io.keep_previous(path) is None
    path.write_text("one")
    assert io.keep_previous(path) == tmp_path / "memory.1.npz" and not path.exists()
    path.write_text("two")
    assert io.keep_previous(path) == tmp_path / "memory.2.npz"
    assert (tmp_path / "memory.1.npz").read_text() == "one" and (tmp_path / "memory.2.npz").read_text() == "two"
