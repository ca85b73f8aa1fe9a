"""``oneshot robot`` and ``oneshot --version``: headless rendering and one-line errors."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

import oneshot
from scripts.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert oneshot.__version__ in capsys.readouterr().out


def test_robot_renders_pose_to_png(tmp_path):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    assert main(["robot", "--pose", "right=-40,60,20,70,0 left=-40,60,20,70,0", "--out", str(a)]) == 0
    assert main(["robot", "--pose", "right=-90,10,0,100,0 left_elbow=100", "--out", str(b)]) == 0
    img_a, img_b = cv2.imread(str(a)), cv2.imread(str(b))
    assert img_a.shape == (480, 640, 3)
    assert img_a.std() > 20  # a real picture, not a blank frame
    # Different arm poses change a visible part of the picture.
    changed = np.mean(np.any(np.abs(img_a.astype(int) - img_b.astype(int)) > 30, axis=-1))
    assert 0.005 < changed < 0.5


BAD_POSES = [
    ("right=-40,200,20,70,0", "right_shoulder_roll = 200 is outside its range [0, 160.8] deg"),
    ("left_elbow=5", "left_elbow = 5 is outside its range [15.5, 106] deg"),
    ("right=1,2,3,4,5,6,7,8", "right: got 8 values, expected 1 to 7"),
    ("right_knee=10", "unknown joint 'right_knee'"),
    ("middle=1,2", "unknown arm or joint 'middle'"),
    ("right=a,b", "values must be numbers"),
]


@pytest.mark.parametrize("pose, message", BAD_POSES)
def test_robot_bad_pose_is_a_one_line_error_with_exit_code_2(tmp_path, capsys, pose, message):
    """Every bad pose through ``main`` (what ``python -m scripts.cli`` calls): exit code 2, one line."""
    out = tmp_path / "x.png"
    assert main(["robot", "--pose", pose, "--out", str(out)]) == 2
    stderr = capsys.readouterr().err
    err = [line for line in stderr.splitlines() if line.startswith("oneshot")]
    assert len(err) == 1 and message in err[0], stderr
    assert "Traceback" not in stderr
    assert not out.exists()


def test_bad_pose_in_a_process_exits_with_code_2_and_one_line(tmp_path):
    """The process itself (``python -m scripts.cli``): its exit status is 2 and stderr has one line,
    no traceback (one bad pose; the messages of all of them are checked through ``main`` above)."""
    out = tmp_path / "x.png"
    pose, message = BAD_POSES[0]
    proc = subprocess.run(
        [sys.executable, "-m", "scripts.cli", "robot", "--pose", pose, "--out", str(out)],
        capture_output=True, text=True,
    )
    assert proc.returncode == 2
    err = [line for line in proc.stderr.splitlines() if line.startswith("oneshot")]
    assert len(err) == 1 and message in err[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_robot_pose_with_a_joint_twice_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "x.png"
    assert main(["robot", "--pose", "left_elbow=90 left_elbow=30", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["oneshot robot: error: pose: left_elbow is given twice ('left_elbow=90' and 'left_elbow=30'); "
                   "expected each joint once"]
    assert not out.exists()


@pytest.mark.parametrize(
    "spec, joint",
    [
        ("left_elbow=90 left_elbow=30", "left_elbow"),
        ("right=-40,60,20,70 right_elbow=50", "right_elbow"),
        ("right_shoulder_roll=40 right=-40,60", "right_shoulder_roll"),
        ("left=-40,60 left=-30,50", "left_shoulder_pitch"),
    ],
)
def test_a_joint_given_twice_is_an_error_naming_it(spec, joint):
    from oneshot.errors import InputError
    from robots.icub.pose import parse_pose

    with pytest.raises(InputError, match=f"pose: {joint} is given twice"):
        parse_pose(spec)


def test_each_joint_once_is_fine():
    from robots.icub.pose import parse_pose

    arms = parse_pose("right=-40,60,20 right_elbow=70 left_elbow=30")
    np.testing.assert_allclose(arms["right"][:4], [-40, 60, 20, 70])
    assert arms["left"][3] == 30
