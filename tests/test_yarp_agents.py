"""Agents stop within a bounded time even when blocked in I/O, and never keep the process alive."""

import subprocess
import sys
import textwrap
import threading
import time

import numpy as np

from oneshot.agents import CameraAgent, FrameSource
from oneshot.blackboard import Blackboard
from robots.icub import yarp
from tests.fake_yarp import FakeYarp
from helpers import wait_until as _wait_until


def test_action_agent_blocked_on_a_silent_robot_stops_at_once():
    from oneshot.agents.action import ActionAgent
    from robots.icub.sim import rest_pose

    with FakeYarp() as server:
        # A 3 s reply deadline, so that only interrupt() can end the wait within the 1 s stop below.
        robot = yarp.ICubSim(f"yarp://127.0.0.1:{server.port}", timeout=3.0)
        action = ActionAgent(lambda v: v, robot, rest_pose=rest_pose(), period=0.02)
        board = Blackboard()
        board.add(action)
        try:
            with board:
                _wait_until(lambda: board.read("robot") is not None)
                server.silent = True
                n = len(server.log)
                _wait_until(lambda: len(server.log) > n)  # a command that will never be answered
                time.sleep(0.05)
                t0 = time.monotonic()
                stuck = board.stop(timeout=1.0)
                took = time.monotonic() - t0
        finally:
            robot.close()
    assert stuck == [] and took < 1.0
    assert not action.alive
    assert action.end_reason.startswith("stopped"), action.end_reason
    assert not board.errors  # an interrupted call during a stop is not a failure


class _BlockingSource(FrameSource):
    """A source whose read blocks until interrupted (a camera that stopped delivering)."""

    description = "blocking"

    def __init__(self):
        self.unblock = threading.Event()
        self.reads = 0

    def read(self):
        self.reads += 1
        if self.reads == 1:
            return np.zeros((8, 8, 3), np.uint8)
        self.unblock.wait(30.0)
        return None

    def interrupt(self):
        self.unblock.set()


def test_camera_agent_blocked_in_its_source_stops_at_once():
    source = _BlockingSource()
    board = Blackboard()
    camera = board.add(CameraAgent(source, stops_system=False))
    with board:
        _wait_until(lambda: source.reads >= 2)
        t0 = time.monotonic()
        stuck = board.stop(timeout=1.0)
    assert stuck == [] and time.monotonic() - t0 < 1.0 and not camera.alive


def test_an_agent_stuck_beyond_interrupt_does_not_keep_the_process_alive():
    script = textwrap.dedent("""
        import threading
        from oneshot.agents import FunctionAgent
        from oneshot.blackboard import Blackboard

        forever = threading.Event()
        board = Blackboard()
        board.add(FunctionAgent("stuck", lambda agent, wake: forever.wait()))
        board.start()
        threading.Event().wait(0.1)
        print(board.stop(timeout=0.2))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=20)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "['stuck']"
