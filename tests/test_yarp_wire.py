"""The YARP wire format, pinned by a recorded exchange (not by the project's own fake server).

``EXCHANGE`` is what goes over the two TCP connections of a lookup, an encoder read, a ``set poss``
and a second read, byte for byte: what the client sends and what YARP's name server (yarpserver) and
an iCub control board (the control board wrapper's RPC port, text carrier) answer. The replies are in
the form those servers give: ``Welcome <name>`` after ``CONNECT``, the registration line followed by
``*** end of message``, and encoder replies with the ``[tsta] <sequence> <time>`` stamp between the
list and ``[ok]``, which the fake server of ``tests/fake_yarp.py`` never sends. A scripted server
replays the replies only when it has received exactly the recorded request, so any change of what
the client sends, or of how it reads such replies, fails here.
"""

import socket
import threading

import numpy as np

from robots.icub import yarp
from tests.fake_yarp import FakeClock, bounded

PORT_NAME = "/icubSim/left_arm/rpc:i"
ENCS = "-30.0 30.0 0.0 45.0 0.0 -10.0 5.0 20.0 30.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0"
ENCS_AFTER = "-30.0 30.0 0.0 50.0 0.0 -10.0 5.0 20.0 30.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0"

EXCHANGE = {
    "name server": [
        (b"CONNECT /oneshot\n", b"Welcome /oneshot\n"),
        (b"d\nquery /icubSim/left_arm/rpc:i\n",
         b"registration name /icubSim/left_arm/rpc:i ip 127.0.0.1 port %(port)d type tcp\n*** end of message\n"),
    ],
    "control board": [
        (b"CONNECT /oneshot\n", b"Welcome /oneshot\n"),
        (b"d\nget encs\n", b"[is] encs (" + ENCS.encode() + b") [tsta] 10 1481555264.023854 [ok]\n"),
        (b"d\nset poss (-30.0 30.0 0.0 50.0 0.0 -10.0 5.0 20.0 30.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0)\n", b"[ok]\n"),
        (b"d\nget encs\n", b"[is] encs (" + ENCS_AFTER.encode() + b") [tsta] 11 1481555264.043871 [ok]\n"),
    ],
}
"""Connection -> [(bytes the client sends, bytes the server answers)], in order; ``%(port)d`` is the
control board's TCP port (chosen by the OS here)."""


class Replay:
    """Serves one connection per script on its own port; records what it received."""

    def __init__(self, scripts: dict[str, list[tuple[bytes, bytes]]]):
        self.received = {name: b"" for name in scripts}
        self.mismatch: list[str] = []
        self._socks, self._threads = {}, []
        for name in scripts:
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            s.listen(1)
            s.settimeout(3.0)
            self._socks[name] = s
        self.ports = {name: s.getsockname()[1] for name, s in self._socks.items()}
        fill = {b"port": self.ports["control board"]}
        for name, script in scripts.items():
            t = threading.Thread(target=self._serve, args=(name, [(a, b % fill) for a, b in script]), daemon=True)
            t.start()
            self._threads.append(t)

    def _serve(self, name, script):
        try:
            conn, _ = self._socks[name].accept()
        except OSError:
            return
        conn.settimeout(3.0)
        with conn:
            for expected, reply in script:
                got = b""
                try:
                    while len(got) < len(expected) and expected.startswith(got):
                        chunk = conn.recv(len(expected) - len(got))
                        if not chunk:
                            break
                        got += chunk
                except OSError:
                    pass
                self.received[name] += got
                if got != expected:
                    self.mismatch.append(f"{name}: expected {expected!r}, got {got!r}")
                    return
                conn.sendall(reply)

    def close(self):
        for s in self._socks.values():
            s.close()
        for t in self._threads:
            t.join(5.0)


def test_a_recorded_exchange_lookup_set_poss_get_encs():
    server = Replay(EXCHANGE)
    try:
        def session():
            rpc = yarp.RpcPort(PORT_NAME, "127.0.0.1", server.ports["name server"], timeout=1.0, retries=0)
            clock = FakeClock()
            arm = yarp.ArmPart(rpc, clock=clock, sleep=clock.sleep)
            try:
                start = arm.sync()  # get encs
                target = start.copy()
                target[3] = 50.0  # a 5 deg elbow move: one step of the speed limit
                sent = arm.set_poss(target)
                return start, sent, arm.get_encs()
            finally:
                rpc.close()

        start, sent, after = bounded(session, 5.0)
    finally:
        server.close()
    assert not server.mismatch, server.mismatch
    for name, script in EXCHANGE.items():
        assert server.received[name] == b"".join(a for a, _ in script)
    np.testing.assert_array_equal(start, [float(v) for v in ENCS.split()])
    np.testing.assert_array_equal(sent, [float(v) for v in ENCS_AFTER.split()])
    np.testing.assert_array_equal(after, sent)


def test_recorded_replies_parse():
    reply = yarp.parse_reply("[is] encs (" + ENCS + ") [tsta] 10 1481555264.023854 [ok]")
    assert reply.ok is True and reply.values == tuple(float(v) for v in ENCS.split())
    assert yarp.parse_reply("[ok]").ok is True and yarp.parse_reply("[fail]").ok is False
