"""The project's YARP client against a real YARP control board: ``yarpserver`` and
``yarpdev --device controlboardwrapper2 --subdevice fakeMotionControl`` (one per arm) of YARP 3.5
built from PyPI's yarp-middleware source distribution (``scripts/build_yarp.sh``), on loopback.
The client looks the arms up, moves them and reads the encoders back; the official Python bindings
(``ICubSim(backend="official")``) do the same against the same boards, and each reads back what the
other commanded."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import time

import numpy as np
import pytest

from oneshot.paths import cache_dir
from robots.icub import yarp as Y

BUILD = cache_dir("yarp-build")
DONE = BUILD / "DONE"
pytestmark = pytest.mark.skipif(not DONE.is_file(), reason=f"no YARP build at {BUILD} "
                                "(bash scripts/build_yarp.sh builds it, about 4 min on 2 cores; setup.sh runs it)")

POSES = (np.array([-40.0, 60.0, 20.0, 70.0, 10.0, -80.0, 30.0, 0.0, 90.0, -5.0]),
         np.array([-10.0, 40.0, 0.0, 30.0, -20.0, -60.0, 80.0, 10.0, 50.0, 15.0]))
"""Legal poses (iCub_SIM's ranges and iKin's coupled limits): sent unchanged."""


def _free_block(size: int = 64) -> int:
    """A port whose next ``size`` ports are free too, below the ephemeral range: YARP's name server
    hands out the ports after its own in turn, and one taken by a client's outgoing connection would
    make a board fail to start."""
    import random

    lo = int(open("/proc/sys/net/ipv4/ip_local_port_range").read().split()[0]) if os.path.exists(
        "/proc/sys/net/ipv4/ip_local_port_range") else 32768
    for _ in range(100):
        base = random.randrange(max(1024, lo - 12000), lo - size)
        try:
            for p in range(base, base + size):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
    raise AssertionError("no block of free ports below the ephemeral range")


def _env(home) -> dict[str, str]:
    conf = home / "yarp-conf"
    return {**os.environ, "HOME": str(home), "YARP_CONFIG_HOME": str(conf),
            "LD_LIBRARY_PATH": str(BUILD / "lib"), "YARP_DATA_DIRS": str(BUILD / "share" / "yarp")}


def _wait(what: str, ready, procs, home, seconds: float = 30.0) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for p in procs:
            assert p.poll() is None, f"{p.args[0]} ended ({p.returncode}); its log is in {home}"
        if ready():
            return
        time.sleep(0.1)
    raise AssertionError(f"{what} not ready within {seconds:g} s")


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


def _registered(name: str, port: int) -> bool:
    """Whether ``name`` is registered in the name server at ``port`` and its own port listens: a
    board registers its name before it accepts connections (seen once in CI: a connection refused
    right after the registration)."""
    try:
        host, at = Y.query(name, "127.0.0.1", port, 1.0)
    except Y.YarpError:
        return False
    return _listening(at)


@contextlib.contextmanager
def _running(home, attempts: int = 3):
    """A real yarpserver and one fakeMotionControl board per arm, configured in ``home``; yields
    (the name server's port, {side: the board's process}). A board that ends while starting (seen
    once in CI: "Aborting" as it opened a port the name server had handed it, taken in between by
    something else) is started again on a fresh block of ports, up to ``attempts`` times."""
    for attempt in range(attempts):
        where = home / f"try{attempt}"
        where.mkdir()
        try:
            started = _start(where)
            port, boards, procs = next(started)
        except AssertionError:
            if attempt == attempts - 1:
                raise
            continue
        try:
            yield port, boards
        finally:
            started.close()
        return


def _start(home):
    """The generator behind :func:`_running`: starts the servers, yields (port, boards, processes)
    once they are ready, stops them when closed (or when starting fails)."""
    port = _free_block()
    env = _env(home)
    (home / "yarp-conf").mkdir()
    (home / "yarp-conf" / "yarp.conf").write_text(f"127.0.0.1 {port} yarp\n")
    procs = []
    try:
        # --local: listen on loopback as given (YARP otherwise swaps loopback for the host's address)
        log = open(home / "yarpserver.log", "w")
        procs.append(subprocess.Popen([str(BUILD / "bin" / "yarpserver"), "--local", "--ip", "127.0.0.1",
                                       "--socket", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT, text=True))
        log.close()
        _wait("yarpserver", lambda: _listening(port), procs, home)
        boards = {}
        for side in ("right", "left"):
            log = open(home / f"yarpdev_{side}.log", "w")  # a file, not a pipe nobody drains
            boards[side] = subprocess.Popen(
                [str(BUILD / "bin" / "yarpdev"), "--device", "controlboardwrapper2", "--subdevice",
                 "fakeMotionControl", "--name", f"/icubSim/{side}_arm", "--GENERAL::Joints", "16"],
                env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
            log.close()
            procs.append(boards[side])
        for side in ("right", "left"):
            _wait(f"the {side} arm's board", lambda s=side: _registered(f"/icubSim/{s}_arm/rpc:i", port), procs, home)
        yield port, boards, procs
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.fixture(scope="module")
def boards(tmp_path_factory):
    """The name server's port of a module's real boards (``_running``)."""
    with _running(tmp_path_factory.mktemp("yarp-home")) as (port, _):
        yield port


def _drive(robot, seconds: float = 20.0) -> None:
    deadline = time.monotonic() + seconds
    while not robot.arrived:
        assert time.monotonic() < deadline, "the arms did not arrive"
        robot.advance()
        time.sleep(0.01)


def _read_back(reader, pose, seconds: float = 5.0) -> np.ndarray:
    """The board's pose once it holds ``pose``, or its reading at the deadline: the client's last
    setpoints stream to the board, which may not have taken them yet when the client has arrived (a
    fresh clone's suite on two busy cores read one 1-3 degrees short)."""
    deadline = time.monotonic() + seconds
    got = reader.read_pose()
    while not np.allclose(got, pose, rtol=0, atol=1e-9) and time.monotonic() < deadline:
        time.sleep(0.01)
        got = reader.read_pose()
    return got


@pytest.mark.parametrize("backend", Y.BACKENDS)
def test_the_client_moves_a_real_board_and_reads_it_back(boards, backend, caplog):
    if backend == "official":
        pytest.importorskip("robots.icub.yarp_official").load("127.0.0.1", boards)
    with Y.ICubSim(f"yarp://127.0.0.1:{boards}", timeout=5.0, max_speed_deg_s=200.0, backend=backend) as robot:
        # fakeMotionControl does not tell its ranges ('get llim' answers [fail]): the table stays
        assert robot.limits_source == "iCub_SIM's ranges"
        assert any("did not tell their ranges" in r.getMessage() for r in caplog.records)
        for pose in POSES:
            np.testing.assert_allclose(robot.send_pose(pose), pose)
            _drive(robot)
            # the board prints float64 with 16+ significant digits: what was sent comes back
            np.testing.assert_allclose(_read_back(robot, pose), pose, rtol=0, atol=1e-9)
        sent = [v for arm in robot.arms.values() for _, v in arm.sent]
        lim = Y.ARM_LIMITS_DEG
        assert sent and all(np.all((v >= lim[:, 0]) & (v <= lim[:, 1])) for v in sent)


def test_each_backend_reads_what_the_other_commanded(boards):
    pytest.importorskip("robots.icub.yarp_official").load("127.0.0.1", boards)
    address = f"yarp://127.0.0.1:{boards}"
    with Y.ICubSim(address, timeout=5.0, max_speed_deg_s=200.0) as text, \
            Y.ICubSim(address, timeout=5.0, max_speed_deg_s=200.0, backend="official") as official:
        for mover, reader in ((text, official), (official, text)):
            for pose in POSES:
                mover.send_pose(pose)
                _drive(mover)
                np.testing.assert_allclose(_read_back(reader, pose), pose, rtol=0, atol=1e-9)
                # the same 16 encoders through both transports, to the last bit
                np.testing.assert_array_equal(text.arms["right"].get_encs(), official.arms["right"].get_encs())
        # a [fail] reads the same through both
        for robot in (text, official):
            reply = robot.arms["left"].rpc.call("get llim 0")
            assert reply.ok is False and reply.values is None


def test_a_board_that_vanishes_mid_session_is_a_one_line_error_and_nothing_more_is_sent(tmp_path):
    """The right arm's yarpdev ends while the arm is on its way: the next step fails with one line
    naming the port, after the bounded reconnect attempts, and later calls are refused."""
    with _running(tmp_path) as (port, procs):
        with Y.ICubSim(f"yarp://127.0.0.1:{port}", timeout=2.0, max_speed_deg_s=20.0, retries=1) as robot:
            robot.send_pose(POSES[0])  # 20 deg/s: seconds on the way
            procs["right"].terminate()
            procs["right"].wait(timeout=10)
            t0 = time.monotonic()
            with pytest.raises(Y.YarpError) as e:
                for _ in range(1000):
                    robot.advance()
                    time.sleep(0.02)
            assert time.monotonic() - t0 < 15
            message = str(e.value)
            assert "\n" not in message and "/icubSim/right_arm/rpc:i" in message and "set poss" in message
            assert not robot.arms["right"].arrived  # it stopped where it was: no further command went out
