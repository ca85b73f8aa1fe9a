"""The project's YARP client against the real YARP name server (``yarpserver`` of PyPI's
yarp-middleware 3.5.1, fetched by ``scripts/setup_yarp.sh``): it registers ports and answers the
client's lookups, and an arm found through it moves and reads its encoders back. The control board
here is the project's fake (``tests/fake_yarp.py``): the wheel's ``yarpdev`` lists no device. The
real control board (YARP built from source) is ``tests/test_yarp_board.py``'s."""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from oneshot.paths import cache_dir
from robots.icub import constants as C
from robots.icub import yarp as Y

ROOT = cache_dir("yarp")
SERVER = ROOT / "yarp" / "bin" / "yarpserver"
pytestmark = pytest.mark.skipif(not SERVER.is_file(), reason=f"no real yarpserver at {SERVER} "
                                "(bash scripts/setup_yarp.sh fetches it; setup.sh runs it)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def yarpserver(tmp_path):
    """A real yarpserver on loopback, its configuration in a fresh home; yields its port."""
    port = _free_port()
    # The official bindings (tests/test_yarp_board.py) set YARP_CONFIG_HOME for the whole process;
    # a server started after them in the same worker must not inherit their yarp.conf.
    env = {k: v for k, v in os.environ.items() if not k.startswith("YARP_")}
    env.update(HOME=str(tmp_path), YARP_CONFIG_HOME=str(tmp_path / "yarp-conf"),
               LD_LIBRARY_PATH=f"{ROOT / 'yarp_middleware.libs'}:{ROOT / 'yarp' / 'lib'}")
    proc = subprocess.Popen([str(SERVER), "--ip", "127.0.0.1", "--socket", str(port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.stdout.read()
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                time.sleep(0.1)
        else:
            raise AssertionError("yarpserver did not listen within 20 s")
        yield port
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _register(port: int, name: str, at: int) -> str:
    with Y.Connection("127.0.0.1", port, "YARP name server", 5.0, "/oneshot/test") as conn:
        return conn.request(f"register {name} tcp 127.0.0.1 {at}", end_ends=True)


def test_the_real_name_server_answers_the_client_s_lookups(yarpserver):
    reply = _register(yarpserver, "/icubSim/right_arm/rpc:i", 12345)
    assert reply.split()[:2] == ["registration", "name"] and "12345" in reply
    assert Y.query("/icubSim/right_arm/rpc:i", "127.0.0.1", yarpserver) == ("127.0.0.1", 12345)
    with pytest.raises(Y.YarpError, match="port /icubSim/nothing is not registered"):
        Y.query("/icubSim/nothing", "127.0.0.1", yarpserver)


def test_an_arm_found_through_the_real_name_server_moves_and_reads_back(yarpserver):
    """The fake control board's ports registered in the real name server: the client looks them up
    there, sends position commands within the limits and reads the encoders back."""
    from tests.fake_yarp import FakeYarp

    with FakeYarp() as board:
        for name, at in board.registry.items():
            _register(yarpserver, name, at)
        with Y.ICubSim(f"yarp://127.0.0.1:{yarpserver}", timeout=5.0) as robot:
            start = robot.read_pose()
            np.testing.assert_allclose(start, np.concatenate([C.REST_DEG[:5]] * 2))
            pose = np.array([-40.0, 60.0, 20.0, 70.0, 10.0, -80.0, 30.0, 0.0, 90.0, -5.0])
            np.testing.assert_allclose(robot.send_pose(pose), pose)  # legal: sent unchanged
            deadline = time.monotonic() + 20
            while not robot.arrived and time.monotonic() < deadline:
                robot.advance(0.05)
                time.sleep(0.02)
            np.testing.assert_allclose(robot.read_pose(), pose, atol=1e-9)  # exact decimals on the wire, float64
        assert any(line.startswith("set poss") for line in board.commands("/icubSim/right_arm/rpc:i"))
