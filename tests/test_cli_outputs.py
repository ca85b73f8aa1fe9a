"""Every command checks its output paths before any work: a bad ``--out`` is a one-line error and
exit code 2 at once, not a traceback after minutes (``demo --out FILE`` used to run 62 s first)."""

import pytest

from helpers import cli_error

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _no_work(*a, **k):
    raise AssertionError("the command started its work before checking its output paths")


@pytest.fixture
def no_work(monkeypatch):
    """Every long piece of work a command starts, replaced by a failure."""
    import eval.benchmark_run
    import eval.demo
    import eval.game
    import eval.gradients
    import eval.pose_eval
    import eval.protocol
    import robots.scene
    import train.dataset
    import train.vae

    for module, name in [(eval.demo, "run"), (eval.benchmark_run, "measure"), (eval.gradients, "run"), (eval.protocol, "run"),
                         (eval.pose_eval, "measure"),
                         (eval.game, "ensure_dataset"), (robots.scene, "demo_poses"),
                         (train.dataset, "build"), (train.dataset, "ensure"), (train.vae, "train_vae")]:
        monkeypatch.setattr(module, name, _no_work)


_error = cli_error


@pytest.mark.parametrize("command", ["demo", "benchmark", "trials", "gradients", "protocol", "world", "play",
                                     "pose-eval"])
def test_out_that_is_a_file(command, tmp_path, capsys, no_work):
    afile = tmp_path / "results"
    afile.write_text("not a folder")
    extra = ["--sim"] if command == "play" else []
    line = _error(capsys, [command, *extra, "--out", str(afile)])
    assert line == f"oneshot {command}: error: --out {afile}: is a file, expected a folder (new or existing) " \
                   "to write results into"


@pytest.mark.parametrize("command, inside", [("demo", "metrics.json"), ("benchmark", "benchmark.json"),
                                              ("gradients", "gradients.json"),
                                              ("protocol", "protocol.json"), ("world", "contact_sheet.png"),
                                              ("play", "memory.npz"), ("pose-eval", "skeletons.png")])
def test_a_result_file_that_is_a_folder(command, inside, tmp_path, capsys, no_work):
    (tmp_path / "out" / inside).mkdir(parents=True)
    extra = ["--sim"] if command == "play" else []
    line = _error(capsys, [command, *extra, "--out", str(tmp_path / "out")])
    assert f"{tmp_path / 'out' / inside} is a folder, expected a file there" in line


@pytest.mark.parametrize("command", ["demo", "benchmark", "world", "play", "pose-eval"])
def test_out_that_cannot_be_written(command, capsys, no_work):
    extra = ["--sim"] if command == "play" else []
    line = _error(capsys, [command, *extra, "--out", "/proc/oneshot-out"])
    assert "--out /proc/oneshot-out: cannot write in /proc" in line


def test_dataset_out_and_figures(tmp_path, capsys, no_work):
    folder = tmp_path / "adir"
    folder.mkdir()
    line = _error(capsys, ["dataset", "--out", str(folder)])
    assert line == f"oneshot dataset: error: --out {folder}: is a folder, expected a file path " \
                   f"(e.g. {folder / 'result.npz'})"
    afile = tmp_path / "afile"
    afile.write_text("x")
    line = _error(capsys, ["dataset", "--out", str(tmp_path / "d.npz"), "--figures", str(afile)])
    assert f"--figures {afile}: is a file, expected a folder" in line
    assert not (tmp_path / "d.npz").exists()


def test_dataset_ensure_refuses_a_folder_before_building(tmp_path, monkeypatch):
    from oneshot.errors import InputError
    from train import dataset as ds

    monkeypatch.setattr(ds, "build", _no_work)
    with pytest.raises(InputError, match="is a folder, expected a file path"):
        ds.ensure(ds.DatasetConfig(step_mm=40.0, samples=10), tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == []  # no lock file either


def test_features_and_robot_out_that_is_a_folder(tmp_path, capsys, monkeypatch):
    import oneshot.extractor
    import robots.icub.model

    monkeypatch.setattr(oneshot.extractor, "load_extractor", _no_work)
    monkeypatch.setattr(robots.icub.model, "render_pose", _no_work)
    line = _error(capsys, ["features", str(tmp_path / "img.png"), "--out", str(tmp_path)])
    assert line.startswith(f"oneshot features: error: --out {tmp_path}: is a folder, expected a file path")
    line = _error(capsys, ["robot", "--out", str(tmp_path)])
    assert line.startswith(f"oneshot robot: error: --out {tmp_path}: is a folder, expected a file path")


def test_sigterm_runs_a_command_s_cleanup_like_ctrl_c(tmp_path):
    """SIGTERM ends a command through KeyboardInterrupt, so its ``finally`` blocks (play's memory
    save, removal of temporary files) run; the exit code is 130 as for Ctrl-C."""
    import signal
    import subprocess
    import sys
    import time

    child = (
        "import argparse, sys, time\n"
        "from scripts import cli\n"
        "def slow(args):\n"
        "    try:\n"
        "        print('started', flush=True)\n"
        "        time.sleep(60)\n"
        "    finally:\n"
        "        print('cleanup ran', flush=True)\n"
        "def parser():\n"
        "    p = argparse.ArgumentParser(prog='oneshot')\n"
        "    sub = p.add_subparsers(dest='command')\n"
        "    sub.add_parser('slow').set_defaults(func=slow)\n"
        "    return p\n"
        "cli.build_parser = parser\n"
        "sys.exit(cli.main(['slow']))\n")
    proc = subprocess.Popen([sys.executable, "-c", child], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "started"
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert "cleanup ran" in out and proc.returncode == 130, (out, err, proc.returncode)
    assert "interrupted" in err
