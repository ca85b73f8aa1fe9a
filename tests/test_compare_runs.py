"""``scripts.compare_runs``: two runs' agreement, cell by cell, against a hand-made pair of runs."""

import copy

import pytest

from oneshot.errors import InputError
from scripts.compare_runs import compare


def _run():
    def cell(m, half):
        return {"mean": [0.2, m], "lo": [0.1, m - half], "hi": [0.3, m + half]}

    novel = {"default": {"nmae8": {"same": cell(0.08, 0.01), "strong": cell(0.10, 0.02)}},
             "mean": {"nmae8": {"same": cell(0.17, 0.0), "strong": cell(0.17, 0.0)}}}
    return {"benchmark": {"name": "demo", "seed": 0},
            "default": {"selection": {"chosen": "pool4/a", "margin": {"mean": 0.003}}},
            "mlp": {"cls": {"settings": {"hidden": 64}}}, "nuisance": {"cls": {"rank": 4}},
            "test": {"shown": {"heads": {"cls": {"novel": novel}}}}}


def test_a_run_agrees_with_itself_and_a_moved_cell_is_named():
    a = _run()
    same = compare(a, copy.deepcopy(a))
    k = same["kinds"]["shown"]
    assert same["choices"]["default"] and k["cells"] == 4 and k["max_abs_pt"] == 0 and not k["beyond_half_width"]
    b = copy.deepcopy(a)
    b["test"]["shown"]["heads"]["cls"]["novel"]["default"]["nmae8"]["strong"]["mean"][-1] = 0.13  # +3 pt, 1.5 half-widths
    b["test"]["shown"]["heads"]["cls"]["novel"]["mean"]["nmae8"]["same"]["mean"][-1] = 0.18  # no width: points only
    b["default"]["selection"]["chosen"] = "cls/b"
    out = compare(a, b)
    (moved,) = out["kinds"]["shown"]["beyond_half_width"]
    assert (moved["method"], moved["level"]) == ("default", "strong")
    assert moved["delta_pt"] == pytest.approx(3.0) and moved["half_widths"] == pytest.approx(1.5)
    assert out["kinds"]["shown"]["max_abs_pt"] == pytest.approx(3.0) and not out["choices"]["default"]


def test_runs_of_other_specs_are_refused():
    b = _run()
    b["benchmark"]["seed"] = 1
    with pytest.raises(InputError, match="different specs.*seed"):
        compare(_run(), b)


def test_runs_of_two_backends_compare_only_when_asked():
    from scripts.compare_runs import BACKEND_FIELDS

    b = _run()
    b["benchmark"].update(backend="jax", dtype="float32")
    with pytest.raises(InputError, match="differs in backend, dtype"):
        compare(_run(), b)
    assert compare(_run(), b, BACKEND_FIELDS)["kinds"]["shown"]["max_abs_pt"] == 0
    c = _run()
    c["benchmark"]["quantize"] = "int8"  # float32 against int8 onnxruntime: another implementation of F
    with pytest.raises(InputError, match="differs in quantize"):
        compare(_run(), c)
    assert compare(_run(), c, BACKEND_FIELDS)["kinds"]["shown"]["max_abs_pt"] == 0
    b["benchmark"]["seed"] = 1  # any other field still refuses
    with pytest.raises(InputError, match="differs in seed"):
        compare(_run(), b, BACKEND_FIELDS)


def test_a_gzipped_run_reads_as_the_plain_one(tmp_path):
    import gzip
    import json

    from scripts.compare_runs import _load

    plain, packed = tmp_path / "benchmark.json", tmp_path / "benchmark.json.gz"
    plain.write_text(json.dumps(_run()))
    with gzip.open(packed, "wt") as f:
        json.dump(_run(), f)
    assert _load(str(packed)) == _load(str(plain)) == _run()


def test_a_run_without_the_pose_view_compares_on_the_heads_of_both():
    from scripts.compare_runs import POSE_FIELDS

    a = _run()
    a["benchmark"]["pose"] = True
    pose = copy.deepcopy(a["test"]["shown"]["heads"]["cls"])
    pose["novel"]["default"]["nmae8"]["same"]["mean"][-1] = 0.5  # would be 42 pt beyond, were it compared
    a["test"]["shown"]["heads"]["pose_xy"] = pose
    a["mlp"]["pose_xy"], a["nuisance"]["pose_xy"] = {"settings": {"hidden": 32}}, {"rank": 0}
    b = _run()
    b["benchmark"]["pose"] = False
    with pytest.raises(InputError, match="differs in pose"):
        compare(a, b)
    out = compare(a, b, POSE_FIELDS)
    assert out["heads"] == ["cls"] and out["left_out"] == ["pose_xy"]
    assert out["kinds"]["shown"]["cells"] == 4 and out["kinds"]["shown"]["max_abs_pt"] == 0
    assert list(out["choices"]["mlp"]) == ["cls"]
