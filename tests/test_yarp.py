"""The YARP client against a fake name server and iCubSim arm ports on 127.0.0.1 (tests/fake_yarp.py),
hostile ones included: replies that drip, endless Welcome lines, a huge line, malformed registrations."""

import logging
import re
import socket
import threading
import time
import tracemalloc

import numpy as np
import pytest

from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub import yarp
from robots.icub.pose import project_to_limits
from tests.fake_yarp import FakeClock, FakeYarp, bounded

TIMEOUT = 0.5
RIGHT, LEFT = "/icubSim/right_arm/rpc:i", "/icubSim/left_arm/rpc:i"


@pytest.fixture
def fake():
    server = FakeYarp()
    yield server
    assert server.stop(), "fake YARP threads did not end"


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.parametrize(
    "text, ok, values",
    [
        ("[ok]", True, None),
        ("[fail]", False, None),
        ("[is] encs (-25.0 20 0.5 1e1) [ok]", True, (-25.0, 20.0, 0.5, 10.0)),
        ("[is] encs (1 2 3) [fail]", False, (1.0, 2.0, 3.0)),
        ("registration name /x ip 1.2.3.4 port 5 type tcp", None, None),
        ("", None, None),
    ],
)
def test_parse_reply(text, ok, values):
    reply = yarp.parse_reply(text)
    assert reply.ok is ok and reply.values == values and reply.text == text


@pytest.mark.parametrize(
    "address, expected",
    [("yarp://10.0.0.2:10000", ("10.0.0.2", 10000)), ("localhost:10001", ("localhost", 10001)),
     ("yarp://icub-head", ("icub-head", 10000)), ("yarp://h:10002/", ("h", 10002))],
)
def test_parse_address(address, expected):
    assert yarp.parse_address(address) == expected


@pytest.mark.parametrize("address", ["yarp://:10000", "yarp://host:port", "yarp://host:70000"])
def test_parse_address_rejects(address):
    with pytest.raises(InputError, match="YARP address"):
        yarp.parse_address(address)


@pytest.mark.parametrize("welcome, end_of_message", [(True, True), (False, False)])
def test_name_server_query(welcome, end_of_message):
    with FakeYarp(welcome=welcome, end_of_message=end_of_message) as server:
        for name, port in server.registry.items():
            assert yarp.query(name, "127.0.0.1", server.port, TIMEOUT) == ("127.0.0.1", port)
        with pytest.raises(yarp.YarpError, match=rf"127\.0\.0\.1:{server.port}: port /icubSim/head/rpc:i is not registered"):
            yarp.query("/icubSim/head/rpc:i", "127.0.0.1", server.port, TIMEOUT)
        # Several commands on one connection: the trailing "*** end of message" of one reply is not
        # taken for the next reply.
        with yarp.Connection("127.0.0.1", server.port, "YARP name server", TIMEOUT) as conn:
            for name, port in server.registry.items():
                assert conn.request(f"query {name}").split()[-3] == str(port)


def test_nothing_listens_names_host_and_port():
    port = _free_port()
    t0 = time.monotonic()
    with pytest.raises(yarp.YarpError, match=rf"YARP name server at 127\.0\.0\.1:{port}: nothing listens"):
        yarp.ICubSim(f"yarp://127.0.0.1:{port}", timeout=TIMEOUT)
    assert time.monotonic() - t0 < 2.0


def _arrive(robot, clock, max_steps=10_000):
    """Tick the robot (20 ms of fake time a tick) until both arms were sent their targets."""
    for _ in range(max_steps):
        if robot.arrived:
            return
        clock.advance(0.02)
        robot.advance(0.02)
    raise AssertionError("the arms never reached their targets")


def test_icubsim_pose_round_trip(fake):
    clock = FakeClock()
    with yarp.ICubSim(f"yarp://127.0.0.1:{fake.port}", timeout=TIMEOUT, clock=clock, sleep=clock.sleep) as robot:
        start = robot.read_pose()
        np.testing.assert_allclose(start, np.concatenate([C.REST_DEG[:5]] * 2))
        pose = np.array([-40.0, 60.0, 20.0, 70.0, 10.0, -80.0, 30.0, 0.0, 90.0, -5.0])
        assert C.within_limits(pose[:5]) and C.within_limits(pose[5:])
        sent = robot.send_pose(pose)
        np.testing.assert_allclose(sent, pose)  # a legal pose is the target unchanged
        _arrive(robot, clock)
        np.testing.assert_allclose(robot.read_pose(), pose, atol=1e-9)
        for i, side in enumerate(C.SIDES):
            state = fake.state[f"{side}_arm"]
            np.testing.assert_allclose(state[:5], pose[5 * i:5 * i + 5], atol=1e-4)
            # Wrist and hand joints keep what was read at connection.
            np.testing.assert_allclose(state[5:7], C.REST_DEG[5:7])
            np.testing.assert_allclose(state[7:], np.arange(9) + 10.0)
            cmds = fake.commands(f"/icubSim/{side}_arm/rpc:i")
            sets = [c for c in cmds if c.startswith("set poss")]
            assert len(sets) >= 1 and all(len(c[len("set poss ("):-1].split()) == 16 for c in sets)
        # Out-of-range values are brought onto the nearest legal pose before sending.
        wild = np.array([-200, 200, 0, 0, 0, 20, -10, 100, 50, 95], float)
        sent = robot.send_pose(wild)
        clipped = np.clip(wild, C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1])
        np.testing.assert_allclose(sent, np.concatenate([project_to_limits(clipped[:5]), project_to_limits(clipped[5:])]))
        assert C.within_limits(sent[:5]) and C.within_limits(sent[5:])
        _arrive(robot, clock)
        np.testing.assert_allclose(robot.read_pose(), sent, atol=1e-9)
        arm = robot.arms["left"]
        clock.advance(yarp.STEP_HORIZON_S)  # after a pause a step may cover 60 deg/s * 0.1 s = 6 deg
        arm.set_pos(3, sent[8] - 5.0)  # so this 5 deg move goes in one command
        assert fake.commands(LEFT)[-1] == f"set pos 3 {yarp.wire_number(sent[8] - 5.0)}"
        assert fake.state["left_arm"][3] == pytest.approx(sent[8] - 5.0)
        assert arm.get_encs()[3] == pytest.approx(sent[8] - 5.0)


def test_client_side_checks(fake):
    with yarp.ICubSim(f"yarp://127.0.0.1:{fake.port}", timeout=TIMEOUT) as robot:
        n_before = len(fake.log)
        with pytest.raises(InputError, match="need exactly 16 values, got 15"):
            robot.arms["right"].set_poss(np.zeros(15))
        with pytest.raises(InputError, match="need 10 values"):
            robot.send_pose(np.zeros(9))
        with pytest.raises(InputError, match="finite"):
            robot.send_pose([np.nan] + [0.0] * 9)
        with pytest.raises(InputError, match="joint 16 is not in 0..15"):
            robot.arms["right"].set_pos(16, 0.0)
        assert len(fake.log) == n_before  # nothing was sent


def test_fail_reply_is_an_error_naming_port_and_command(fake):
    with yarp.ICubSim(f"yarp://127.0.0.1:{fake.port}", timeout=TIMEOUT) as robot:
        fake.fail.add("get encs")
        with pytest.raises(yarp.YarpError, match=r"/icubSim/right_arm/rpc:i at 127\.0\.0\.1:\d+: 'get encs' failed \(reply: '\[fail\]'\)"):
            robot.read_pose()


def test_no_reply_times_out():
    with FakeYarp(silent=True) as server:
        t0 = time.monotonic()
        with pytest.raises(yarp.YarpError, match=r"/icubSim/right_arm/rpc:i at 127\.0\.0\.1:\d+: no reply within 0\.3 s to 'get llim 0'"):
            yarp.ICubSim(f"yarp://127.0.0.1:{server.port}", timeout=0.3, retries=0)
        assert time.monotonic() - t0 < 2.0


def test_server_going_away_is_a_clear_error():
    server = FakeYarp()
    robot = yarp.ICubSim(f"yarp://127.0.0.1:{server.port}", timeout=TIMEOUT)
    robot.send_pose(robot.read_pose())
    assert server.stop()
    t0 = time.monotonic()
    with pytest.raises(yarp.YarpError, match=r"/icubSim/right_arm/rpc:i at 127\.0\.0\.1:\d+: (closed the connection|connection lost)"):
        robot.send_pose(robot.read_pose())
    assert time.monotonic() - t0 < 2.0
    robot.close()
    assert not [t for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive() and not t.daemon]


def test_robot_agent_stops_the_system_with_a_message_when_yarp_goes_away():
    from oneshot.agents import FunctionAgent
    from oneshot.blackboard import Blackboard

    server = FakeYarp()
    robot = yarp.ICubSim(f"yarp://127.0.0.1:{server.port}", timeout=TIMEOUT)
    pose = robot.read_pose()
    sent = []
    bb = Blackboard()
    bb.add(FunctionAgent("action", lambda ag, w: sent.append(robot.send_pose(pose)), period=0.01, stops_system=True))
    with bb:
        deadline = time.monotonic() + 5.0
        while len(sent) < 3 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert server.stop()
        assert bb.wait(5.0)
    robot.close()
    assert len(sent) >= 3
    (reason,) = bb.stop_reasons
    assert re.match(r"action: failed: YarpError: /icubSim/(right|left)_arm/rpc:i at 127\.0\.0\.1:\d+: ", reason), reason
    assert [e.agent for e in bb.errors] == ["action"]


# -- hostile servers: nothing hangs, nothing is buffered without bound ------------------------------


def test_a_reply_that_drips_in_is_bounded_by_a_total_deadline():
    """One byte every 0.05 s: each read returns well within the 0.3 s timeout, yet the reply as a
    whole must come within 0.3 s of sending the command."""
    with FakeYarp(drip_s=0.05) as server:
        conn = yarp.Connection("127.0.0.1", server.registry[RIGHT], RIGHT, timeout=0.3)
        t0 = time.monotonic()
        with pytest.raises(yarp.YarpError, match=r"rpc:i at 127\.0\.0\.1:\d+: no reply within 0\.3 s to 'get encs'"):
            bounded(lambda: conn.request("get encs"), 3.0)
        elapsed = time.monotonic() - t0
        assert 0.3 <= elapsed < 2 * 0.3  # it ends at its deadline, long before a second one would pass
        assert conn.broken  # a late reply would be taken for the next command's: never reused
        with pytest.raises(yarp.YarpError, match="failed earlier"):
            conn.request("get encs")


def test_endless_welcome_lines_end_in_a_timeout():
    with FakeYarp(welcome_flood=True) as server:
        conn = yarp.Connection("127.0.0.1", server.registry[RIGHT], RIGHT, timeout=0.3)
        with pytest.raises(yarp.YarpError, match=r"no reply within 0\.3 s to 'get encs' \(\d+ Welcome / end-of-message lines skipped\)"):
            bounded(lambda: conn.request("get encs"), 3.0)


def test_a_huge_reply_line_is_refused_cheaply():
    size = 64 * 2**20
    with FakeYarp(huge_reply=size) as server:
        conn = yarp.Connection("127.0.0.1", server.registry[RIGHT], RIGHT, timeout=2.0)
        tracemalloc.start()
        try:
            with pytest.raises(yarp.YarpError, match=r"reply line longer than \d+ bytes to 'get encs' \(refused\)"):
                bounded(lambda: conn.request("get encs"), 4.0)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    # The client holds at most MAX_LINE + RECV_CHUNK bytes (a bytearray over-allocates by < 2x), one
    # received chunk, and the fake server its 64 KiB send chunk: far below the 64 MiB line.
    bound = 2 * (yarp.MAX_LINE + yarp.RECV_CHUNK) + yarp.RECV_CHUNK + 65536
    assert peak < bound + 256 * 1024, f"peak {peak} bytes"  # + 256 KiB for the threads' own objects
    assert peak < size / 64


@pytest.mark.parametrize(
    "registration, shown",
    [
        (b"registration name /icubSim/right_arm/rpc:i ip \xff\xfe\xfd port 10002 type tcp\n", "ip '\ufffd\ufffd\ufffd'"),
        (b"registration name /icubSim/right_arm/rpc:i ip " + b"a" * 64 + b".local port 10002 type tcp\n", "ip 'aaaa"),
        (b"registration name /icubSim/right_arm/rpc:i ip 127.0.0.1 port 99999 type tcp\n", "port '99999'"),
        ("registration name /icubSim/right_arm/rpc:i ip 127.0.0.1 port \u0661\u0662 type tcp\n".encode(), "port '\u0661\u0662'"),
        (b"registration name /icubSim/right_arm/rpc:i ip 127.0.0.1\x00 port 10002 type tcp\n", "ip '127.0.0.1\\x00'"),
    ],
)
def test_a_malformed_address_from_the_name_server_is_a_one_line_error(registration, shown):
    with FakeYarp(registration=registration) as server:
        with pytest.raises(yarp.YarpError) as e:
            bounded(lambda: yarp.ICubSim(f"yarp://127.0.0.1:{server.port}", timeout=TIMEOUT), 3.0)
    message = str(e.value)
    assert message.startswith(f"YARP name server at 127.0.0.1:{server.port}: port /icubSim/right_arm/rpc:i has a malformed address: ")
    assert shown in message and "\n" not in message


def test_a_name_server_end_line_alone_means_not_registered():
    """yarpserver answers a query for an unknown port with its end line alone: no wait for a timeout."""
    with FakeYarp(registration=b"") as server:
        t0 = time.monotonic()
        with pytest.raises(yarp.YarpError, match=r"port /icubSim/right_arm/rpc:i is not registered \(reply: ''\)"):
            bounded(lambda: yarp.query(RIGHT, "127.0.0.1", server.port, 2.0), 3.0)
        assert time.monotonic() - t0 < 2.0  # answered, not timed out


@pytest.mark.parametrize("address", ["yarp://h\u00e9t:10000", "yarp://a b:10000", "yarp://" + "x" * 64 + ".lan:1"])
def test_a_malformed_host_is_refused(address):
    with pytest.raises(InputError, match="YARP address .*: host must be a host name or IP address"):
        yarp.parse_address(address)


# -- reconnecting ------------------------------------------------------------------------------------


def test_a_timeout_reconnects_with_backoff_and_says_so(caplog):
    with FakeYarp(mute_first=1) as server:
        with caplog.at_level(logging.WARNING, logger="robots.icub.yarp"):
            robot = bounded(lambda: yarp.ICubSim(f"yarp://127.0.0.1:{server.port}", timeout=0.3), 5.0)
        try:
            np.testing.assert_allclose(robot.read_pose(), np.concatenate([C.REST_DEG[:5]] * 2))
            assert robot.arms["right"].rpc.reconnects == 1
        finally:
            robot.close()
        assert [name for name, _ in server.connects].count(RIGHT) == 2  # the first connection dropped
        # the first command (asking the right arm for its ranges) goes unanswered; then the fake's
        # boards, as YARP's fakeMotionControl, do not tell their ranges
        warning, limits = [r.getMessage() for r in caplog.records]
        assert re.search(r"YARP /icubSim/right_arm/rpc:i: .*no reply within 0\.3 s to 'get llim 0'; "
                         r"reconnecting in 0\.1 s \(attempt 1 of 2\)", warning), warning
        assert "did not tell their ranges ('get llim'); keeping iCub_SIM's ranges" in limits


def test_reconnect_attempts_are_bounded():
    timeout, retries = 0.2, 2
    with FakeYarp(silent=True) as server:
        t0 = time.monotonic()
        with pytest.raises(yarp.YarpError, match=r"no reply within 0\.2 s to 'get llim 0'; gave up after 2 reconnect attempt\(s\)"):
            bounded(lambda: yarp.ICubSim(f"yarp://127.0.0.1:{server.port}", timeout=timeout, retries=retries), 5.0)
        elapsed = time.monotonic() - t0
    least = (retries + 1) * timeout + sum(yarp.BACKOFF_S * 2**i for i in range(retries))  # 0.9 s
    assert least <= elapsed < 2 * least


def test_interrupt_ends_a_call_in_progress_at_once():
    with FakeYarp() as server:
        robot = yarp.ICubSim(f"yarp://127.0.0.1:{server.port}", timeout=5.0)
        server.silent = True
        threading.Timer(0.2, robot.interrupt).start()
        t0 = time.monotonic()
        with pytest.raises(yarp.YarpError, match=r"rpc:i at 127\.0\.0\.1:\d+: interrupted"):
            bounded(robot.read_pose, 3.0)
        assert time.monotonic() - t0 < 1.0  # far sooner than the 5 s timeout
        with pytest.raises(yarp.YarpError, match="interrupted; not sending 'get encs'"):
            robot.read_pose()
        robot.close()
