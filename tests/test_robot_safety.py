"""What reaches the robot stays legal and gentle: coupled shoulder limits, joint ranges on every path,
checked wrist and hand, a command rate limit and a joint speed limit (YARP client and MuJoCo iCub)."""

import time

import numpy as np
import pytest

from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub import yarp
from robots.icub.pose import project_to_limits
from tests.fake_yarp import FakeClock, FakeYarp

TIMEOUT = 0.5
RIGHT, LEFT = "/icubSim/right_arm/rpc:i", "/icubSim/left_arm/rpc:i"
BAD = [10.0, 0.0, 80.0, 15.5, 0.0]
"""Inside iCub_SIM's ranges, but q1 >= 26.42 - 0.0427 q2 is broken by 23 deg."""


@pytest.fixture
def fake():
    server = FakeYarp()
    yield server
    assert server.stop(), "fake YARP threads did not end"


def _robot(fake, clock=None, **kwargs):
    if clock is not None:
        kwargs.update(clock=clock, sleep=clock.sleep)
    return yarp.ICubSim(f"yarp://127.0.0.1:{fake.port}", timeout=TIMEOUT, **kwargs)


def _sent_values(fake, port):
    """The 16 values of every ``set poss`` a port received, and the joint/value of every ``set pos``."""
    out = []
    for c in fake.commands(port):
        if c.startswith("set poss ("):
            out.append(np.array([float(v) for v in c[len("set poss ("):-1].split()]))
        elif c.startswith("set pos "):
            _, _, j, v = c.split()
            out.append((int(j), float(v)))
    return out


def _legal16(values):
    lim = yarp.ARM_LIMITS_DEG
    return bool(C.within_limits(values[: C.N_ARM]) and np.all((values >= lim[:, 0]) & (values <= lim[:, 1])))


def _arrive(robot, clock):
    for _ in range(10_000):
        if robot.arrived:
            return
        clock.advance(0.02)
        robot.advance(0.02)
    raise AssertionError("never arrived")


def test_the_bad_pose_really_is_bad():
    assert np.all((np.array(BAD) >= C.LIMITS_DEG[:5, 0]) & (np.array(BAD) <= C.LIMITS_DEG[:5, 1]))
    assert not C.within_limits(BAD)


def test_send_pose_keeps_the_coupled_shoulder_limits(fake):
    clock = FakeClock()
    with _robot(fake, clock) as robot:
        start = robot.arms["right"].setpoint.copy()  # iCub_SIM's home: outside the coupled limits
        assert not C.within_limits(start[:5])
        target = robot.send_pose(BAD * 2)
        # The first step leaves the home pose onto a legal one: at most one speed-limited step plus
        # the home's distance to the legal poses (the projection of a point of the segment from the
        # home to a legal target is no farther than the home is).
        first = robot.arms["right"].setpoint
        home_gap = np.linalg.norm(start[:5] - project_to_limits(start[:5]))
        assert np.abs(first - start).max() <= yarp.DEFAULT_SPEED_DEG_S * yarp.STEP_HORIZON_S + home_gap + 1e-9
        assert C.within_limits(target[:5]) and C.within_limits(target[5:])
        np.testing.assert_allclose(target[:5], project_to_limits(BAD))
        _arrive(robot, clock)
    for port in (RIGHT, LEFT):
        sent = _sent_values(fake, port)
        assert sent and all(_legal16(v) for v in sent)  # every command on the wire, the first steps too
        np.testing.assert_allclose(sent[-1][:5], target[:5])


def test_projection_is_the_nearest_legal_pose():
    rng = np.random.default_rng(0)
    z = rng.uniform(C.LIMITS_DEG[:5, 0], C.LIMITS_DEG[:5, 1], (4000, 5))
    legal = z[C.within_limits(z)]
    assert len(legal) > 500
    for x0 in rng.uniform(-300, 300, (300, 5)):
        p = project_to_limits(x0)
        assert C.within_limits(p)
        # The projection onto a convex set: (x0 - p) . (z - p) <= 0 for every legal z, up to the
        # round-off of sums of products of numbers of at most ~500 deg (relative 1e-12).
        d = x0 - p
        assert np.max((legal - p) @ d) <= 1e-12 * 5 * 500 * 500
    for z in legal[:100]:
        np.testing.assert_array_equal(project_to_limits(z), z)  # legal poses come back unchanged
    q7 = project_to_limits([*BAD, 30.0, -50.0])  # wrist pitch/yaw clipped to their ranges
    np.testing.assert_allclose(q7[5:], [0.0, -20.0])


def test_sim_robot_keeps_the_coupled_shoulder_limits():
    from robots.icub.sim import SimICub, rest_pose

    robot = SimICub()
    assert C.within_limits(rest_pose()[:5]) and C.within_limits(rest_pose()[5:])
    target = robot.send_pose(BAD * 2)
    assert C.within_limits(target[:5]) and C.within_limits(target[5:])
    np.testing.assert_allclose(robot.target, target)
    with pytest.raises(InputError, match="SimICub pose: expected 10 finite numbers"):
        robot.send_pose([np.inf] * 10)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda arm: arm.set_pos(0, 1000.0), r"set pos: joint 0 \(shoulder_pitch\) = 1000 is outside its range \[-95, 10\] deg"),
        (lambda arm: arm.set_pos(15, -5.0), r"set pos: joint 15 \(pinky\) = -5 is outside its range \[0, 270\] deg"),
        (lambda arm: arm.set_poss([-30, 30, 0, 50, 0, 0, 0, 0, 10, 0, 0, 0, 0, 0, 0, 300]),
         r"set poss: joint 15 \(pinky\) = 300 is outside its range"),
        (lambda arm: arm.set_poss([-30, 30, 0, 50, 0, 20, 0, 0, 10, 0, 0, 0, 0, 0, 0, 0]),
         r"set poss: joint 5 \(wrist_pitch\) = 20 is outside its range \[-90, 0\] deg"),
        (lambda arm: arm.set_poss(BAD + [0, 0, 0, 10, 0, 0, 0, 0, 0, 0, 0]),
         r"set poss: joints 0-4 .* break iCub's coupled shoulder limit q1 >= 26.42 - 0.0427 q2 by 23 deg"),
    ],
)
def test_low_level_commands_refuse_values_outside_the_ranges(fake, call, message):
    with _robot(fake) as robot:
        n_before = len(fake.log)
        with pytest.raises(InputError, match=message):
            call(robot.arms["right"])
        assert len(fake.log) == n_before  # nothing was sent


def test_wrist_and_hand_read_at_connection_are_clipped_to_their_ranges(fake):
    hand = fake.state["right_arm"]
    hand[5], hand[6], hand[8], hand[15] = 30.0, -45.0, 0.0, 400.0  # pitch > 0, yaw < -20, thumb < 10, pinky > 270
    clock = FakeClock()
    with _robot(fake, clock) as robot:
        robot.send_pose([-30, 30, 0, 50, 0] * 2)
        _arrive(robot, clock)
    sent = _sent_values(fake, RIGHT)
    assert all(_legal16(v) for v in sent)
    np.testing.assert_allclose(sent[-1][[5, 6, 8, 15]], [0.0, -20.0, 10.0, 270.0])


def _alternating_poses():
    a = np.array([-30.0, 40.0, 0.0, 50.0, 0.0] * 2)
    b = a + np.array([0, 60, 0, 0, 0] * 2)  # 60 deg jumps of the shoulder roll, both legal
    assert all(C.within_limits(p[:5]) and C.within_limits(p[5:]) for p in (a, b))
    return a, b


def test_rate_and_speed_limits_with_a_fake_clock(fake):
    clock = FakeClock()
    rate, speed = 50.0, 60.0
    with _robot(fake, clock, rate_hz=rate, max_speed_deg_s=speed) as robot:
        a, b = _alternating_poses()
        t0 = clock.now
        for i in range(200):  # as fast as the caller can: 60 deg jumps back and forth
            robot.send_pose(a if i % 2 else b)
        elapsed = clock.now - t0
        history = list(robot.arms["right"].sent)
    assert len(history) == 200
    assert elapsed >= 199 / rate - 1e-9  # 200 commands take at least 199 intervals
    times = np.array([t for t, _ in history])
    values = np.array([v for _, v in history])
    dt = np.diff(times)
    assert dt.min() >= 1 / rate - 1e-9
    step = np.abs(np.diff(values, axis=0)).max(axis=1)
    assert np.all(step <= speed * np.minimum(dt, yarp.STEP_HORIZON_S) + 1e-9)
    # What the server got is what the client says it sent.
    np.testing.assert_allclose(np.array(_sent_values(fake, RIGHT)), values)


def test_rate_limit_on_the_wall_clock(fake):
    a, b = _alternating_poses()
    n, rate = 11, 50.0  # the default rate limit
    with _robot(fake) as robot:
        t0 = time.monotonic()
        for i in range(n):
            robot.send_pose(a if i % 2 else b)
        elapsed = time.monotonic() - t0
    assert elapsed >= (n - 1) / rate  # each command after the first waited for its turn
    assert len(_sent_values(fake, RIGHT)) == n  # none dropped


def test_low_level_commands_are_rate_and_speed_limited_too(fake):
    clock = FakeClock()
    with _robot(fake, clock) as robot:
        arm = robot.arms["left"]
        target = arm.setpoint.copy()
        target[:5] = [-30, 40, 0, 50, 0]
        for _ in range(20):
            arm.set_poss(target)  # the first steps out of the home pose, then the target
        arm.set_pos(3, 100.0)  # 50 deg away: one step of at most 60 deg/s * 20 ms
    history = list(arm.sent)
    dt = np.diff([t for t, _ in history])
    step = np.abs(np.diff([v for _, v in history], axis=0)).max(axis=1)
    assert dt.min() >= 1 / yarp.DEFAULT_RATE_HZ - 1e-9
    assert np.all(step <= yarp.DEFAULT_SPEED_DEG_S * np.minimum(dt, yarp.STEP_HORIZON_S) + 1e-9)
    assert fake.commands(LEFT)[-1].startswith("set pos 3 ")
    assert float(fake.commands(LEFT)[-1].split()[-1]) == pytest.approx(50.0 + yarp.DEFAULT_SPEED_DEG_S * 0.02)


def test_a_far_target_is_approached_in_steps(fake):
    clock = FakeClock()
    speed, tick = 60.0, 0.02
    for part in ("right_arm", "left_arm"):
        fake.state[part][: C.N_ARM] = C.IDLE_DEG  # a legal start: every step is within the speed limit
    with _robot(fake, clock, max_speed_deg_s=speed) as robot:
        start = robot.arms["right"].setpoint.copy()
        goal = np.array([-90.0, 30.0, 0.0, 100.0, 0.0] * 2)
        target = robot.send_pose(goal)
        np.testing.assert_allclose(target, goal)
        first = robot.arms["right"].setpoint
        assert np.abs(first - start).max() <= speed * yarp.STEP_HORIZON_S + 1e-9
        ticks = 0
        while not robot.arrived:
            clock.advance(tick)
            robot.advance(tick)
            ticks += 1
            assert ticks < 1000
        np.testing.assert_allclose(robot.read_pose(), goal)
    history = np.array([v for _, v in robot.arms["right"].sent])
    assert np.abs(np.diff(history, axis=0)).max() <= speed * tick + 1e-9
    # 65 deg of shoulder pitch (-25 to -90): the first step 6 deg, then 1.2 deg a tick.
    far = np.abs(goal[:5] - start[:5]).max()
    assert ticks == int(np.ceil((far - speed * yarp.STEP_HORIZON_S) / (speed * tick) - 1e-9))


@pytest.mark.parametrize("kwargs, message", [
    ({"rate_hz": 0}, "rate_hz: expected a finite number > 0"),
    ({"max_speed_deg_s": float("inf")}, "max_speed_deg_s: expected a finite number > 0"),
    ({"retries": -1}, "retries must be an integer in 0..100"),
])
def test_bad_limit_settings_are_refused(fake, kwargs, message):
    with pytest.raises(InputError, match=message):
        _robot(fake, **kwargs)
