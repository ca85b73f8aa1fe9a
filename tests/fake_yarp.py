"""A small fake YARP world for tests: a name server and iCubSim arm RPC ports on 127.0.0.1.

Each listening port is a thread that accepts connections; each connection is a thread that speaks
YARP's text protocol (``CONNECT``, then ``d`` + command lines). Everything polls a stop flag every
0.05 s, so ``stop()`` ends and joins all threads within a bounded time.

Hostile modes, for tests of a client that must never hang nor buffer without bound: replies that
drip one byte at a time (``drip_s``), endless ``Welcome`` lines after ``CONNECT``
(``welcome_flood``), a reply line of any length sent without holding it in memory (``huge_reply``),
a name-server registration given as raw bytes (``registration``: malformed, non-UTF-8), and RPC
ports that leave the first commands unanswered (``mute_first``).
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from robots.icub import constants as C

POLL_S = 0.05


class FakeYarp:
    """A YARP name server plus RPC ports ``<prefix>/<part>/rpc:i`` of simulated arms.

    Args:
      parts: the parts to serve.
      dof: joints of each part.
      prefix: the robot's port prefix.
      welcome: answer ``CONNECT`` with ``Welcome <name>`` as YARP does.
      end_of_message: follow name-server replies with ``*** end of message``.
      silent: RPC ports read commands but never reply (for timeout tests).
      drip_s: send every reply one byte at a time, this many seconds apart.
      welcome_flood: answer ``CONNECT`` with ``Welcome`` lines, one every 2 ms, forever.
      huge_reply: RPC ports answer every command with one line of this many bytes.
      registration: the name server answers every query with these raw bytes.
      mute_first: the RPC ports leave the first this many commands (all ports together) unanswered.
      limits: {part: (dof, 2) ranges [deg]} that ``get llim J`` tells (``[is] llim MIN MAX [ok]``,
        as YARP's control board wrapper answers); None: ``[fail]``, as YARP's fakeMotionControl.

    Attributes:
      port: the name server's TCP port (chosen by the OS).
      state: {part: (dof,) joint positions [deg]}.
      log: (port name, command) of every command received, in order.
      times: ``time.monotonic()`` when each command of ``log`` arrived.
      connects: (port name, client name) of every ``CONNECT``, in order.
      fail: commands (exact text) that the RPC ports answer with ``[fail]``.
    """

    def __init__(self, parts=("left_arm", "right_arm"), dof: int = C.YARP_ARM_DOF, prefix: str = "/icubSim",
                 welcome: bool = True, end_of_message: bool = True, silent: bool = False,
                 drip_s: float | None = None, welcome_flood: bool = False, huge_reply: int | None = None,
                 registration: bytes | None = None, mute_first: int = 0, limits: dict | None = None):
        self.dof, self.welcome, self.end_of_message, self.silent = dof, welcome, end_of_message, silent
        self.drip_s, self.welcome_flood, self.huge_reply = drip_s, welcome_flood, huge_reply
        self.registration, self.mute_first, self.limits = registration, mute_first, limits
        self.times: list[float] = []
        self.connects: list[tuple[str, str]] = []
        rest = np.zeros(dof)
        rest[: C.N_ARM] = C.REST_DEG
        rest[C.N_ARM:] = np.arange(dof - C.N_ARM) + 10.0
        self.state = {part: rest.copy() for part in parts}
        self.log: list[tuple[str, str]] = []
        self.fail: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        self._listeners: list[socket.socket] = []
        self.registry: dict[str, int] = {}
        self.port = self._listen("/root", self._name_server)
        for part in parts:
            name = f"{prefix}/{part}/rpc:i"
            self.registry[name] = self._listen(name, lambda line, part=part, name=name: self._rpc(part, name, line))

    def _write(self, conn: socket.socket, data: bytes) -> bool:
        """Send ``data`` (dripping when asked); False if stopped first. A closed peer raises OSError."""
        step = 1 if self.drip_s else 65536
        view = memoryview(data)
        while view:
            if self._stop.is_set():
                return False
            try:
                n = conn.send(view[:step])
            except socket.timeout:
                continue
            view = view[n:]
            if self.drip_s and self._stop.wait(self.drip_s):
                return False
        return True

    def _write_huge(self, conn: socket.socket, size: int) -> None:
        chunk = b"x" * 65536
        sent = 0
        while sent < size:
            if not self._write(conn, chunk[: min(len(chunk), size - sent)]):
                return
            sent += min(len(chunk), size - sent)
        self._write(conn, b" [ok]\n")

    def _listen(self, name: str, handler) -> int:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        sock.listen(8)
        sock.settimeout(POLL_S)
        self._listeners.append(sock)
        self._spawn(self._accept, sock, handler, name)
        return sock.getsockname()[1]

    def _spawn(self, fn, *args) -> None:
        t = threading.Thread(target=fn, args=args, daemon=False)
        with self._lock:
            self._threads.append(t)
        t.start()

    def _accept(self, sock: socket.socket, handler, name: str) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = sock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            conn.settimeout(POLL_S)
            with self._lock:
                self._conns.append(conn)
            self._spawn(self._serve, conn, handler, name)

    def _serve(self, conn: socket.socket, handler, name: str) -> None:
        buf = b""
        expecting_command = False
        try:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(4096)
                except socket.timeout:
                    continue
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    line = raw.decode(errors="replace").strip()
                    if line.startswith("CONNECT "):
                        with self._lock:
                            self.connects.append((name, line[8:]))
                        if self.welcome_flood:
                            while self._write(conn, f"Welcome {line[8:]}\n".encode()) and not self._stop.wait(0.002):
                                pass
                            return
                        if self.welcome:
                            self._write(conn, f"Welcome {line[8:]}\n".encode())
                    elif line == "d" and not expecting_command:
                        expecting_command = True
                    elif expecting_command:
                        expecting_command = False
                        reply = handler(line)
                        if isinstance(reply, int):
                            self._write_huge(conn, reply)
                        elif reply is not None:
                            self._write(conn, reply if isinstance(reply, bytes) else reply.encode())
        except OSError:
            return
        finally:
            conn.close()

    def _name_server(self, line: str) -> str | bytes:
        with self._lock:
            self.log.append(("/root", line))
            self.times.append(time.monotonic())
        words = line.split()
        tail = "*** end of message\n" if self.end_of_message else ""
        if self.registration is not None and words[:1] == ["query"]:
            return self.registration + tail.encode()
        if len(words) == 2 and words[0] == "query":
            port = self.registry.get(words[1])
            if port is None:
                return f"registration name {words[1]} ip none port none type none\n" + tail
            return f"registration name {words[1]} ip 127.0.0.1 port {port} type tcp\n" + tail
        return "error unknown command\n" + tail

    def _rpc(self, part: str, name: str, line: str) -> str | int | None:
        with self._lock:
            self.log.append((name, line))
            self.times.append(time.monotonic())
            if self.silent:
                return None
            if self.mute_first > 0:
                self.mute_first -= 1
                return None
            if self.huge_reply is not None:
                return self.huge_reply
            if line in self.fail:
                return "[fail]\n"
            state = self.state[part]
            words = line.replace("(", " ( ").replace(")", " ) ").split()
            try:
                if words[:2] == ["get", "encs"]:
                    return "[is] encs (" + " ".join(f"{v:.6f}" for v in state) + ") [ok]\n"
                if words[:2] == ["set", "poss"] and words[2] == "(" and words[-1] == ")":
                    values = [float(v) for v in words[3:-1]]
                    if len(values) != self.dof:
                        return "[fail]\n"
                    state[:] = values
                    return "[ok]\n"
                if words[:2] == ["get", "llim"] and len(words) == 3 and self.limits is not None:
                    lo, hi = self.limits[part][int(words[2])]
                    return f"[is] llim {lo:.6f} {hi:.6f} [ok]\n"
                if words[:2] == ["set", "pos"] and len(words) == 4:
                    j, v = int(words[2]), float(words[3])
                    if not 0 <= j < self.dof:
                        return "[fail]\n"
                    state[j] = v
                    return "[ok]\n"
            except (ValueError, IndexError):
                pass
            return "[fail]\n"

    def commands(self, name: str) -> list[str]:
        """Commands a port received, in order."""
        with self._lock:
            return [c for n, c in self.log if n == name]

    def command_times(self, name: str, prefix: str = "") -> list[float]:
        """When a port received each command starting with ``prefix`` [``time.monotonic()`` s]."""
        with self._lock:
            return [t for (n, c), t in zip(self.log, self.times) if n == name and c.startswith(prefix)]

    def stop(self, timeout: float = 2.0) -> bool:
        """Close every socket and join every thread; True when all ended within ``timeout``."""
        self._stop.set()
        with self._lock:
            socks = self._listeners + self._conns
            threads = list(self._threads)
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        deadline = time.monotonic() + timeout
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in threads)

    def __enter__(self) -> "FakeYarp":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class FakeClock:
    """A clock for the rate and speed limits: ``clock()`` reads it, ``sleep(dt)`` advances it."""

    def __init__(self, start: float = 1000.0):
        self.now = start
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> bool:
        self.slept.append(seconds)
        self.now += max(0.0, seconds)
        return False

    def advance(self, seconds: float) -> None:
        self.now += seconds


def bounded(fn, seconds: float):
    """Run ``fn()`` in a daemon thread and return what it returns (or raise what it raises); fail
    the test if it has not finished within ``seconds`` (a hang becomes a failure, never a hung run)."""
    box: dict = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the caller
            box["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        raise AssertionError(f"did not return within {seconds:g} s")
    if "error" in box:
        raise box["error"]
    return box.get("value")
