"""Settings: one dataclass per run, CLI options generated from it, ``--config FILE`` re-runs.

The parser is the real one (``scripts.cli.build_parser``); files are the run block that
``oneshot.provenance.run_info`` writes into every driver's JSON.
"""

import argparse
import dataclasses
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from eval.benchmark import BenchmarkSpec, DemoSpec
from eval.gradients import GradientsConfig
from eval.protocol import ProtocolConfig
from oneshot import provenance
from scripts import settings
from helpers import cli_error
from scripts.cli import build_parser, main
from eval.mirror import MirrorSpec
from scripts.cmd_features import FeaturesConfig
from scripts.cmd_answer import AnswerConfig
from scripts.cmd_play import PlayConfig
from scripts.cmd_teach import TeachConfig
from scripts.cmd_robot import RobotRenderConfig
from scripts.cmd_train_vae import ModelSettings
from scripts.cmd_trials import TrialsConfig
from scripts.cmd_world import ContactSheetConfig
from train.dataset import DatasetConfig
from train.vae import TrainConfig

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]

# command -> (its settings classes, the arguments it requires)
RUNS = {
    "demo": ((DemoSpec,), []), "benchmark": ((BenchmarkSpec,), []), "trials": ((TrialsConfig,), []), "gradients": ((GradientsConfig,), []),
    "protocol": ((ProtocolConfig,), []), "robot": ((RobotRenderConfig,), []),
    "dataset": ((DatasetConfig,), []), "features": ((FeaturesConfig,), []),
    "train-vae": ((ModelSettings, TrainConfig), ["--data", "d.npz", "--out", "o"]),
    "world": ((ContactSheetConfig,), []), "play": ((PlayConfig,), []),
    "teach": ((TeachConfig,), ["frames", "--poses", "p.csv", "--out", "m.npz"]),
    "answer": ((AnswerConfig,), ["m.npz", "frames", "--out", "a.csv"]),
    "memory": ((), ["show", "m.npz"]), "pose-eval": ((BenchmarkSpec,), []), "mirror": ((MirrorSpec,), []),
}


def _subparsers(parser):
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return action.choices


def test_every_option_of_every_command_has_help_that_shows_its_default():
    subs = _subparsers(build_parser())
    assert set(subs) == set(RUNS)
    missing, checked = [], 0
    for name, sub in subs.items():
        formatter = sub._get_formatter()
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            where = f"{name} {'/'.join(action.option_strings) or action.dest}"
            text = formatter._expand_help(action) if action.help else ""
            checked += 1
            if not text.strip():
                missing.append(f"{where}: no help")
                continue
            if not action.option_strings:  # a positional: help, no default to show
                continue
            if action.required:  # no default: the help says it is required
                if "(required)" not in text:
                    missing.append(f"{where}: a required option whose help does not say so: {text!r}")
                continue
            if "default" not in text:
                missing.append(f"{where}: help does not say its default: {text!r}")
            elif isinstance(action, settings._Setting):
                shown = action.option_strings[0 if action.default else 1] if action.nargs == 0 \
                    else settings.render(action.default)
                if f"(default: {shown}" not in text:
                    missing.append(f"{where}: help shows no default {shown!r}: {text!r}")
            elif action.default not in (None, False) and str(action.default) not in text:
                missing.append(f"{where}: help does not show the default {action.default!r}: {text!r}")
    assert not missing, "\n".join(missing)
    assert checked > 100  # every command's options were walked


@pytest.mark.parametrize("command", RUNS)
def test_the_options_default_to_the_dataclass_and_quick_to_its_preset(command):
    parser = build_parser()
    classes, required = RUNS[command]
    for quick in ([], ["--quick"]) if any(settings.has_quick(c) for c in classes) else ([],):
        args = parser.parse_args([command, *required, *quick])
        for cls in classes:
            want = settings.preset(cls, "quick" if quick and settings.has_quick(cls) else "full")
            assert settings.from_args(cls, args) == want
    for cls in classes:
        for f in settings.cli_fields(cls):  # one option per field, its default the field's
            (action,) = [a for a in _subparsers(parser)[command]._actions if a.dest == f.name]
            assert action.default == getattr(cls(), f.name), (command, f.name)


def test_today_s_defaults_are_kept():
    """The values the hand-written options had before they were generated."""
    assert TrialsConfig().demo_config() == DemoSpec()  # trials' 64 games x (1..30 pairs) is the demo
    assert TrainConfig() == TrainConfig(epochs=10, batch_size=32, learning_rate=0.005, recon_weight=100.0,
                                        kl_weight=1.0, constraint_weight=10.0, seed=0)
    assert ModelSettings() == ModelSettings(latent_dim=2, widths=(6,))
    assert ProtocolConfig(poses=10, images_per_pose=4, seed=5) == ProtocolConfig()
    assert (PlayConfig().pairs, PlayConfig().use_poses, PlayConfig().seed, PlayConfig().extractor) == (5, 4, 0, "dino")
    assert ContactSheetConfig() == ContactSheetConfig(poses=6, conditions=3, split="train", seed=0, mode="mirror",
                                                      noise=3.0)
    assert (GradientsConfig().steps, GradientsConfig().seeds) == (150, 4)
    assert (GradientsConfig.small().steps, GradientsConfig.small().seeds) == (25, 2)


def test_the_quick_dataset_is_defined_once():
    q = DatasetConfig.quick()
    assert (q.step_mm, q.samples) == (30.0, 6000)
    assert (PlayConfig.quick().dataset_step_mm, PlayConfig.quick().dataset_samples) == (q.step_mm, q.samples)
    assert DemoSpec.quick().dataset_quick and not DemoSpec().dataset_quick  # the benchmark plays DatasetConfig.quick()
    for path in ["eval/demo.py", "scripts/cmd_play.py", "scripts/bench_play.py", "tests/test_play.py"]:
        assert not re.search(r"30\.0\s*,\s*6000|samples\s*=\s*6000", (ROOT / path).read_text()), path


def test_option_values_are_parsed_by_the_field_types(capsys):
    parser = build_parser()
    a = parser.parse_args(["demo", "--counts", "1,5", "10", "--devices", "2", "--dataset-quick"])
    cfg = settings.from_args(DemoSpec, a)
    assert (cfg.counts, cfg.devices, cfg.dataset_quick) == ((1, 5, 10), 2, True)
    assert settings.from_args(DemoSpec, parser.parse_args(["demo", "--devices", "none"])).devices is None
    d = settings.from_args(DatasetConfig, parser.parse_args(["dataset", "--x-mm=-250,150", "--y-mm", "-10", "20",
                                                             "--no-collision-filter"]))
    assert (d.x_mm, d.y_mm, d.collision_filter) == ((-250.0, 150.0), (-10.0, 20.0), False)
    t = settings.from_args(TrialsConfig, parser.parse_args(["trials", "--pairs", "20,5,5,1"]))
    assert t.pairs == (1, 5, 20)
    assert settings.from_args(TrainConfig, parser.parse_args(["train-vae", "--data", "d", "--out", "o",
                                                              "--lr", "0.01"])).learning_rate == 0.01
    for argv, message in [(["demo", "--teach-poses", "ten"], "argument --teach-poses: expected an integer, got 'ten'"),
                          (["dataset", "--x-mm", "1,2,3"], "argument --x-mm: expected 2 values, got 3"),
                          (["gradients", "--loss", "l1"], "argument --loss: invalid choice: 'l1'")]:
        with pytest.raises(SystemExit) as e:
            parser.parse_args(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err


@pytest.fixture
def no_work(monkeypatch):
    import eval.demo
    import eval.gradients
    from tests.helpers import forbid_runs

    forbid_runs(monkeypatch, eval.demo, eval.gradients)


def _variant(cls):
    """An instance of ``cls`` with every field changed from its default (types kept)."""
    hints = __import__("typing").get_type_hints(cls)
    changes = {}
    for f in dataclasses.fields(cls):
        v, (tp, _) = getattr(cls(), f.name), settings._optional(hints[f.name])
        choices = f.metadata.get("choices")
        if choices:
            changes[f.name] = next(c for c in choices if c != v)
        elif tp is bool:
            changes[f.name] = not v
        elif tp is int:
            changes[f.name] = (v or 1) + 1
        elif tp is float:
            changes[f.name] = v / 2 if v else 0.5  # within a fraction's (0, 1) too
        elif tp is str:
            changes[f.name] = (v or "x") + "y"
        elif isinstance(v[0], str):  # a tuple of names: one fewer
            changes[f.name] = tuple(v)[:-1]
        else:  # a tuple: one more element
            changes[f.name] = tuple(v) + (type(v[0])(max(v) + 1),) if settings._tuple_shape(tp)[1] is None \
                else tuple(type(x)(x + 1) for x in v)
    return cls(**changes)


@pytest.mark.parametrize("cls", [DemoSpec, GradientsConfig, ProtocolConfig, DatasetConfig, TrainConfig,
                                 TrialsConfig, PlayConfig, ContactSheetConfig, RobotRenderConfig, FeaturesConfig,
                                 ModelSettings])
def test_settings_round_trip_through_a_metrics_json(cls, tmp_path):
    cfg = _variant(cls)
    assert all(getattr(cfg, f.name) != getattr(cls(), f.name) for f in dataclasses.fields(cls))
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({"results": [1, 2], "run": provenance.run_info(cfg)}))
    assert settings.load_settings(cls, path) == cfg
    plain = tmp_path / "settings.json"
    plain.write_text(json.dumps(dataclasses.asdict(cfg)))
    assert settings.load_settings(cls, plain) == cfg


def test_config_file_then_explicit_options(tmp_path, no_work):
    cfg = dataclasses.replace(DemoSpec.quick(), seed=3, counts=(1, 2))
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({"run": provenance.run_info(cfg)}))
    parser = build_parser()
    assert settings.from_args(DemoSpec, parser.parse_args(["demo", "--config", str(path)])) == cfg
    # an option given explicitly overrides the file, even when it repeats the default; a default never does
    over = settings.from_args(DemoSpec, parser.parse_args(["demo", "--config", str(path), "--seed", "0"]))
    assert over == dataclasses.replace(cfg, seed=0)
    # a partial plain settings file: the rest is the preset
    part = tmp_path / "part.json"
    part.write_text(json.dumps({"teach_poses": 7}))
    got = settings.from_args(DemoSpec, parser.parse_args(["demo", "--quick", "--config", str(part)]))
    assert got == dataclasses.replace(DemoSpec.quick(), teach_poses=7)


_error = cli_error


@pytest.mark.parametrize("content, message", [
    ({"run": {"settings": {"DemoSpec": {"seed": 1, "sed": 2}}}},
     "{f}: DemoSpec: unknown field 'sed' of DemoSpec; expected one of name, "),
    ({"sed": 2}, "{f}: unknown field 'sed' of DemoSpec; expected one of name, "),
    ({"teach_poses": "ten"}, "{f}: field 'teach_poses' = 'ten': expected an integer"),
    ({"teach_poses": True}, "{f}: field 'teach_poses' = True: expected an integer"),
    ({"counts": [1, "5"]}, "{f}: field 'counts'[1] = '5': expected an integer"),
    ({"counts": 5}, "{f}: field 'counts' = 5: expected a list of integers"),
    ({"devices": "two"}, "{f}: field 'devices' = 'two': expected an integer or null"),
    ({"dataset_quick": "yes"}, "{f}: field 'dataset_quick' = 'yes': expected true or false"),
    ({"run": {"settings": {"GradientsConfig": {}}}}, "{f}: its run block holds no DemoSpec settings (it holds: "
                                                      "GradientsConfig)"),
    ([1, 2], "{f}: expected a JSON object of settings, got a list"),
])
def test_a_bad_settings_file_is_a_one_line_error_naming_file_and_field(content, message, tmp_path, capsys, no_work):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    line = _error(capsys, ["demo", "--config", str(path), "--out", str(tmp_path / "out")])
    assert line.startswith("oneshot demo: error: " + message.format(f=path)), line


def test_a_missing_or_broken_settings_file_is_a_one_line_error(tmp_path, capsys, no_work):
    assert _error(capsys, ["demo", "--config", str(tmp_path / "none.json")]) == \
        f"oneshot demo: error: --config {tmp_path / 'none.json'}: no such file (expected a run's metrics JSON " \
        "or a settings JSON)"
    broken = tmp_path / "broken.json"
    broken.write_text('{"seed": 1,')
    assert _error(capsys, ["demo", "--config", str(broken)]).startswith(
        f"oneshot demo: error: {broken}: not valid JSON (")
    # a value the dataclass itself refuses, said with the file
    bad = tmp_path / "zero.json"
    bad.write_text(json.dumps({"games": 0}))
    assert _error(capsys, ["trials", "--config", str(bad)]) == \
        f"oneshot trials: error: {bad}: --games must be >= 1, got 0"


def test_settings_of_a_dataset_file(tmp_path):
    from oneshot import io

    cfg = dataclasses.replace(DatasetConfig.quick(), seed=4, collision_filter=False)
    path = io.write_npz(tmp_path / "d.npz", joints_deg=np.zeros((1, 10), np.float32),
                        meta_json=np.array(json.dumps({"config": cfg.to_json(), "run": provenance.run_info(cfg)})))
    args = build_parser().parse_args(["dataset", "--config", str(path), "--samples", "9"])
    assert settings.from_args(DatasetConfig, args) == dataclasses.replace(cfg, samples=9)


def test_a_plain_settings_file_is_shared_among_a_command_s_classes(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"epochs": 3, "latent_dim": 4}))
    args = build_parser().parse_args(["train-vae", "--data", "d", "--out", "o", "--config", str(path)])
    assert settings.from_args(TrainConfig, args) == TrainConfig(epochs=3)
    assert settings.from_args(ModelSettings, args) == ModelSettings(latent_dim=4)
    path.write_text(json.dumps({"epochs": 3, "latent": 4}))
    with pytest.raises(__import__("oneshot.errors").errors.InputError, match="unknown field 'latent' of TrainConfig"):
        settings.from_args(TrainConfig, args)


def test_train_vae_reruns_from_its_metrics_json(tmp_path, capsys):
    """Train, then re-run from the metrics JSON it wrote: the same settings and the same result."""
    from train import vae as T

    data = tmp_path / "poses.npz"
    T.save_pose_dataset(data, T.synthetic_pose_dataset(600, seed=1, arm_dim=1))
    first, again = tmp_path / "a", tmp_path / "b"
    assert main(["train-vae", "--data", str(data), "--out", str(first), "--quiet", "--no-onnx", "--epochs", "2",
                 "--latent-dim", "3", "--widths", "5", "--seed", "4", "--kl-weight", "0.5"]) == 0
    m1 = json.loads((first / "metrics.json").read_text())
    run = m1["run"]["settings"]
    assert run["TrainConfig"] == dataclasses.asdict(TrainConfig(epochs=2, seed=4, kl_weight=0.5))
    assert run["ModelSettings"] == {"latent_dim": 3, "widths": [5]}
    assert run["VAEConfig"]["latent_dim"] == 3
    assert main(["train-vae", "--data", str(data), "--out", str(again), "--quiet", "--no-onnx",
                 "--config", str(first / "metrics.json")]) == 0
    m2 = json.loads((again / "metrics.json").read_text())
    assert m2["run"]["settings"] == run
    assert m2["test_rmse_deg"] == m1["test_rmse_deg"] and m2["history"] == m1["history"]
    # without its ModelSettings section (a checkpoint written through the Python API), the model
    # sizes come from the VAEConfig recorded beside the TrainConfig
    del m1["run"]["settings"]["ModelSettings"]
    api = tmp_path / "api.json"
    api.write_text(json.dumps(m1))
    args = build_parser().parse_args(["train-vae", "--data", "d", "--out", "o", "--config", str(api)])
    assert ModelSettings.from_file(api, ModelSettings(), args._settings_classes) == ModelSettings(3, (5,))


def test_stamp_adds_a_section_and_keeps_the_rest(tmp_path):
    path = tmp_path / "metrics.json"
    demo = DemoSpec.quick()
    path.write_text(json.dumps({"summary": 1, "run": provenance.run_info(demo)}))
    trials = TrialsConfig(games=3, pairs=(1, 2))
    provenance.stamp(path, trials)
    data = json.loads(path.read_text())
    assert data["summary"] == 1 and set(data["run"]["settings"]) == {"DemoSpec", "TrialsConfig"}
    assert settings.load_settings(TrialsConfig, path) == trials
    assert settings.load_settings(DemoSpec, path) == demo
    bare = tmp_path / "bare.json"
    bare.write_text("{}")
    provenance.stamp(bare, trials)  # a file with no run block gets a whole one
    assert json.loads(bare.read_text())["run"]["versions"]["numpy"] == np.__version__


def test_run_info_says_versions_git_and_device(tmp_path):
    import jax

    info = provenance.run_info(ProtocolConfig())
    assert set(info["versions"]) == {"jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "onnxruntime", "opencv"}
    assert info["versions"]["jax"] == jax.__version__ and info["versions"]["numpy"] == np.__version__
    assert info["device"]["platform"] == jax.devices()[0].platform
    assert info["device"]["kind"] == jax.devices()[0].device_kind and info["device"]["count"] == jax.device_count()
    json.dumps(info)  # JSON as it is
    if (ROOT / ".git").exists():  # this checkout: HEAD's commit
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
        assert info["git_commit"] == head.stdout.strip() and isinstance(info["git_dirty"], bool)
    assert provenance.git_state(tmp_path) == {"git_commit": None, "git_dirty": None}  # not a checkout
    (tmp_path / ".git").write_text("gitdir: /nonexistent\n")  # a broken one: None, not an error
    assert provenance.git_state(tmp_path) == {"git_commit": None, "git_dirty": None}


def test_cpu_model(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Example CPU @ 2.00GHz\n")
    assert provenance.cpu_model(f) == "Example CPU @ 2.00GHz"
    missing = provenance.cpu_model(tmp_path / "none")  # no /proc: platform's word or None, no error
    assert missing is None or isinstance(missing, str)


def test_features_error_has_one_prefix(capsys):
    assert _error(capsys, ["features"]) == \
        "oneshot features: error: give at least one IMAGE file (or --models / --download NAME)"


@pytest.mark.parametrize("argv", [["play"], ["play", "--sim", "--camera", "0"]])
def test_play_wants_one_source(argv, capsys):
    assert _error(capsys, argv) == \
        "oneshot play: error: give one of --sim (a scripted simulated session) or --camera SOURCE (a real set-up)"


def test_robot_renders_without_mujoco_gl_set(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = tmp_path / "r.png"
    proc = subprocess.run([sys.executable, "-m", "scripts.cli", "robot", "--size", "64x48", "--out", str(out)],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import cv2

    assert cv2.imread(str(out)).shape == (48, 64, 3)
