"""The ranges the YARP client holds a robot's arms to: iCub_SIM's for ``/icubSim``, the real iCubs'
configured ranges for any other prefix, and the robot's own where its control board tells them
(``get llim J``)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub import yarp as Y
from robots.icub.pose import project_to_limits
from tests.fake_yarp import FakeYarp

POSE = np.array([-40.0, 60.0, 20.0, 90.0, 75.0, -40.0, 60.0, 20.0, 70.0, -75.0])
"""Legal in iCub_SIM (prosup 75 and -75; the coupled limit allows 77.5 at elbow 90), outside the real
iCubs' prosup range (+-60)."""


def _real() -> np.ndarray:
    return Y.part_limits("/icub")[0]


def test_the_real_ranges_are_the_overlap_of_iCub_SIM_and_the_configured_ones():
    lim, source = Y.part_limits("/icub")
    assert "robots-configuration" in source
    np.testing.assert_array_equal(lim[:, 0], np.maximum(Y.ARM_LIMITS_DEG[:, 0], Y.ICUB_ARM_LIMITS_DEG[:, 0]))
    np.testing.assert_array_equal(lim[:, 1], np.minimum(Y.ARM_LIMITS_DEG[:, 1], Y.ICUB_ARM_LIMITS_DEG[:, 1]))
    assert np.all(lim[:, 0] < lim[:, 1])
    np.testing.assert_array_equal(Y.part_limits("/icubSim")[0], Y.ARM_LIMITS_DEG)
    # facts of the table (robots-configuration, LIMITS jntPosMin / jntPosMax): prosup +-60, roll from 15
    np.testing.assert_array_equal(lim[4], [-60.0, 60.0])
    np.testing.assert_array_equal(lim[1], [15.0, 160.0])
    np.testing.assert_array_equal(lim[0], [-95.0, 8.0])  # iCub_SIM's -95 is the narrower minimum


def test_projection_onto_narrower_ranges_is_the_nearest_legal_pose():
    lim = _real()[: C.N_ARM]
    rng = np.random.default_rng(1)
    z = rng.uniform(lim[:5, 0], lim[:5, 1], (4000, 5))
    legal = z[C.within_limits(z)]
    assert len(legal) > 500
    for x0 in rng.uniform(-300, 300, (200, 5)):
        p = project_to_limits(x0, lim)
        assert C.within_limits(p) and np.all((p >= lim[:5, 0] - 1e-9) & (p <= lim[:5, 1] + 1e-9))
        # the projection onto a convex set: (x0 - p) . (z - p) <= 0 for every legal z (round-off of
        # sums of 5 products of numbers up to ~500 deg, relative 1e-12)
        assert np.max((legal - p) @ (x0 - p)) <= 1e-12 * 5 * 500 * 500
    np.testing.assert_allclose(project_to_limits([*legal[0], 30.0, -50.0], lim)[5:], [0.0, -15.0])
    with pytest.raises(InputError, match="must hold the pose"):
        project_to_limits(legal[0], np.array([[0.0, 1.0]] * 7))


def _drive(robot, seconds: float = 10.0):
    deadline = time.monotonic() + seconds
    while not robot.arrived:
        assert time.monotonic() < deadline, "the arms did not arrive"
        robot.advance()
        time.sleep(0.005)


def test_a_real_icub_prefix_holds_every_command_to_the_real_ranges():
    with FakeYarp(prefix="/icub") as board:
        with Y.ICubSim(f"yarp://127.0.0.1:{board.port}", prefix="/icub", max_speed_deg_s=200.0) as robot:
            assert "robots-configuration" in robot.limits_source
            target = robot.send_pose(POSE)
            np.testing.assert_allclose(target[[4, 9]], [60.0, -60.0])  # prosup onto +-60
            np.testing.assert_allclose(target[[0, 1, 2, 3]], POSE[[0, 1, 2, 3]])
            _drive(robot)
            np.testing.assert_allclose(robot.read_pose(), target, atol=1e-5)
            with pytest.raises(InputError, match=r"joint 4 \(wrist_prosup\) = 75 is outside its range \[-60, 60\]"):
                robot.arms["right"].set_pos(4, 75.0)
        lim = _real()
        for line in board.commands("/icub/right_arm/rpc:i") + board.commands("/icub/left_arm/rpc:i"):
            if line.startswith("set poss"):
                v = np.array([float(x) for x in line[len("set poss ("):-1].split()])
                assert np.all((v >= lim[:, 0]) & (v <= lim[:, 1])), line


def test_the_robot_s_own_ranges_narrow_the_commands():
    own = Y.ARM_LIMITS_DEG.copy()
    own[3] = [20.0, 85.0]  # this robot's elbow stops at 85
    with FakeYarp(limits={"right_arm": own, "left_arm": own}) as board:
        with Y.ICubSim(f"yarp://127.0.0.1:{board.port}", max_speed_deg_s=200.0) as robot:
            assert robot.limits_source == "iCub_SIM's ranges, narrowed to the robot's own ('get llim')"
            np.testing.assert_array_equal(robot.arms["left"].limits[3], [20.0, 85.0])
            target = robot.send_pose(POSE)
            assert target[3] == pytest.approx(85.0) and target[8] == pytest.approx(70.0)
        assert [c for c in board.commands("/icubSim/right_arm/rpc:i") if c.startswith("get llim")] == \
            [f"get llim {j}" for j in range(16)]


def test_a_robot_that_tells_no_ranges_keeps_the_table(caplog):
    with FakeYarp() as board:
        with Y.ICubSim(f"yarp://127.0.0.1:{board.port}") as robot:
            assert robot.limits_source == "iCub_SIM's ranges"
            np.testing.assert_array_equal(robot.arms["right"].limits, Y.ARM_LIMITS_DEG)
    assert any("did not tell their ranges" in r.getMessage() for r in caplog.records)
    with FakeYarp() as board:
        with Y.ICubSim(f"yarp://127.0.0.1:{board.port}", ask_limits=False):
            pass
        assert not [c for c in board.commands("/icubSim/right_arm/rpc:i") if c.startswith("get llim")]


@pytest.mark.parametrize("bad, message", [
    ([[10.0, -10.0]], r"'get llim 0' gave \[10\.0, -10\.0\], not a range"),
    ([[200.0, 300.0]], r"joint 0 \(shoulder_pitch\): the robot's range \[200\.0, 300\.0\] does not overlap"),
    ([[-95.0, -90.0]], r"must hold the pose"),
])
def test_a_robot_s_impossible_ranges_are_refused_before_anything_moves(bad, message):
    own = Y.ARM_LIMITS_DEG.copy()
    own[0] = bad[0]
    with FakeYarp(limits={"right_arm": own, "left_arm": own}) as board:
        with pytest.raises(InputError, match=message):
            Y.ICubSim(f"yarp://127.0.0.1:{board.port}")
        assert not [c for n, c in board.log if c.startswith("set")]


def test_play_dry_run_names_the_ranges_of_a_real_icub(tmp_path, capsys):
    """``oneshot play --robot-prefix /icub --dry-run`` prints where the ranges come from and those of
    joints 0-4; an iCub that tells its own (a narrower elbow here) narrows them; nothing moves."""
    from scripts.cli import main

    own = Y.ICUB_ARM_LIMITS_DEG.copy()
    own[3] = [20.0, 85.0]
    with FakeYarp(prefix="/icub", limits={"right_arm": own, "left_arm": own}) as board:
        rc = main(["play", "--camera", "0", "--robot", f"yarp://127.0.0.1:{board.port}", "--robot-prefix", "/icub",
                   "--dry-run", "--out", str(tmp_path / "d")])
        assert not [c for _, c in board.log if c.startswith("set")]
    out = capsys.readouterr().out
    assert rc == 0 and "nothing was sent" in out
    line = next(x for x in out.splitlines() if "joint ranges" in x)
    assert "the real iCubs' configured ranges (robots-configuration), narrowed to the robot's own" in line
    assert "[20.0, 85.0]" in line and "[-60.0, 60.0]" in line


def test_play_refuses_an_unknown_yarp_backend(tmp_path, capsys):
    from scripts.cli import main

    with pytest.raises(SystemExit) as e:  # argparse's choices: a one-line usage error
        main(["play", "--camera", "0", "--robot", "yarp://127.0.0.1:10000", "--yarp-backend", "ros",
              "--out", str(tmp_path / "d")])
    assert e.value.code == 2
    assert "invalid choice: 'ros' (choose from 'text', 'official')" in capsys.readouterr().err
    with pytest.raises(InputError, match="YARP backend 'ros': expected one of text, official"):
        Y.ICubSim("yarp://127.0.0.1:10000", backend="ros")


def test_the_official_backend_without_its_bindings_is_a_one_line_error(tmp_path, monkeypatch):
    import sys

    from robots.icub import yarp_official

    monkeypatch.setitem(sys.modules, "yarp", None)  # as if not importable
    monkeypatch.setattr(yarp_official, "bindings_dir", lambda: tmp_path / "none")
    with pytest.raises(InputError, match=r"YARP's Python bindings do not import .*'bash scripts/build_yarp.sh'"):
        yarp_official.bindings()


class _Told(Y.RpcTransport):
    """An RPC stand-in answering every ``get llim J`` with one reply text."""

    name = where = "/stub/rpc:i"

    def __init__(self, text: str):
        self.text, self._abort = text, threading.Event()

    def call(self, command: str):
        return Y.parse_reply(self.text)


@pytest.mark.parametrize("text, told", [
    ("[is] llim -95.5 8 [ok]", [-95.5, 8.0]),
    ("[is] llim -9.55e1 8.000000 [tsta] 3 1798076640.9 [ok]", [-95.5, 8.0]),
    ("[is] llim (1 2) [ok]", None),  # not two numbers: the board does not tell
    ("[is] llim 1 2x [ok]", None),
    ("[fail]", None),
])
def test_read_limits_takes_two_numbers_or_nothing(text, told):
    got = Y.ArmPart(_Told(text)).read_limits()
    if told is None:
        assert got is None
    else:
        np.testing.assert_array_equal(got, np.tile(told, (16, 1)))
    with pytest.raises(Y.YarpError, match=r"'get llim 0' gave \[nan, 3\.0\], not a range"):
        Y.ArmPart(_Told("[is] llim nan 3 [ok]")).read_limits()
