"""A YARP client of the project's own (plain TCP sockets, no YARP install): name server, RPC, iCubSim arms.

YARP's text protocol: the name server listens on TCP 10000. A client opens a TCP connection to a
port, sends ``CONNECT <client name>\\n`` (the port answers ``Welcome <name>``), then sends each
command as ``d\\n<command>\\n`` and reads one reply line. The name server answers ``query /port``
with ``registration name /port ip X port N type tcp`` followed by a line ``*** end of message``
(an unknown port gets the end line alone, or a registration with ``ip none``). The arm RPC ports
``/icubSim/<part>/rpc:i`` take ``set pos J V`` and ``set poss (V0 ... V15)`` in degrees (exactly 16
values for an arm), ``get encs`` and ``get llim J`` (a joint's range, ``[is] llim MIN MAX [ok]``);
replies end in ``[ok]`` or ``[fail]``, e.g. ``[is] encs (v0 ... v15) [tsta] 10 1481555264.02 [ok]``
(the ``[tsta]`` stamp is optional). Checked against YARP 3.5's own ``yarpserver`` and
``controlboardwrapper2`` / ``fakeMotionControl`` (``tests/test_yarp_board.py``).

Nothing here waits without bound:

- every reply has a total deadline (``timeout`` seconds from sending the command, however the bytes
  trickle in and however many ``Welcome`` / end lines come first) and a maximum line length
  (``MAX_LINE`` bytes, refused after reading at most that plus one ``RECV_CHUNK``);
- after a failed reply (no reply in time, an overlong line, a closed or broken connection) the
  connection is dropped, since a late reply would be taken for the next command's, and
  ``RpcPort`` asks the name server again and reconnects, at most ``retries`` times with a backoff
  doubling from ``BACKOFF_S`` up to ``MAX_BACKOFF_S``, each attempt logged as a warning (logger
  ``robots.icub.yarp``); every command this module sends is idempotent (absolute positions, reads);
- ``interrupt()`` (from any thread) ends a call in progress at once and refuses later ones.

Every failure is a ``YarpError`` whose one-line message names the port, host:port and the command:
nothing listening, no reply within the timeout, a closed connection, an unknown port, a malformed
address from the name server, a ``[fail]``.

Robot safety. Every motion command that reaches the robot (``ICubSim.send_pose``, ``ArmPart.set_poss``,
``ArmPart.set_pos`` and the steps that ``advance`` sends) passes through ``ArmPart``, which keeps:

- joint ranges: iCub_SIM's ranges of all 16 arm joints (``ARM_LIMITS_DEG``) for ``/icubSim``,
  narrowed on any other prefix (a real iCub) to the real iCubs' configured ranges
  (``ICUB_ARM_LIMITS_DEG``) and, where the control board tells them (``get llim J``), to the robot's
  own; and iKin's coupled shoulder limits on joints 0-4. ``send_pose`` projects a pose onto the legal ones
  (``robots.icub.pose.project_to_limits``: the nearest legal pose) and keeps the wrist and hand at
  the positions read at connection, clipped to their ranges; the low-level ``set_poss`` / ``set_pos``
  refuse (``InputError`` naming the joint or the coupled limit) a target outside them;
- a command rate: at most ``rate_hz`` motion commands a second per arm (default 50); a command
  that comes sooner waits (interruptibly) for its turn;
- a joint speed: from the last position commanded, a command moves every joint along the straight
  line toward the target by at most ``max_speed_deg_s`` times the time since the previous command,
  that time counted up to ``STEP_HORIZON_S`` (so after a pause a command moves at most
  ``max_speed_deg_s * STEP_HORIZON_S``: 6 deg at the defaults). A farther target is approached in
  steps: ``ICubSim.advance`` (called every tick by the action agent) sends the next one. The legal
  poses are convex, so every step between legal poses is legal; should the arm start outside the
  limits (iCub_SIM's home breaks iKin's torso-clearance limit by 6.4 deg), the first step is moved
  onto the nearest legal pose, so what is sent is always legal.

One concept: the YARP client, from the wire protocol to the iCubSim arms. It stays one file because
its guarantees (bounded waits, reconnection, the joint, rate and speed limits on every motion command)
are kept by ``Connection``, ``RpcPort`` and ``ArmPart`` together, on every path a command takes.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import re
import socket
import threading
import time
from typing import Callable, Sequence

import numpy as np

from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub.pose import project_to_limits

log = logging.getLogger("robots.icub.yarp")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 10000
DEFAULT_TIMEOUT = 2.0
CLIENT_NAME = "/oneshot"
PREFIX = "/icubSim"
BACKENDS = ("text", "official")
"""The transports of ``ICubSim``: this module's own text-mode client, YARP's official bindings."""

MAX_LINE = 64 * 1024
"""The longest reply line accepted [bytes]; a 16-joint ``get encs`` reply is about 250."""
RECV_CHUNK = 4096
"""Bytes read from the socket at a time."""
DEFAULT_RETRIES = 2
"""Reconnect attempts of one call after a failed reply."""
BACKOFF_S = 0.1
"""Wait before the first reconnect attempt [s]; it doubles with each further attempt."""
MAX_BACKOFF_S = 1.0
"""The longest wait between reconnect attempts [s]."""

DEFAULT_RATE_HZ = 50.0
"""Motion commands a second per arm, at most."""
DEFAULT_SPEED_DEG_S = 60.0
"""The fastest a commanded joint position moves [deg/s]."""
STEP_HORIZON_S = 0.1
"""The longest time a single step may cover at the speed limit [s] (after a pause, or the first)."""

HAND_JOINTS = ("hand_finger", "thumb_oppose", "thumb_proximal", "thumb_distal", "index_proximal",
               "index_distal", "middle_proximal", "middle_distal", "pinky")
"""An arm part's joints 7-15 (the hand), after ``constants.ARM_JOINTS`` (joints 0-6)."""
ARM_PART_JOINTS = C.ARM_JOINTS + HAND_JOINTS
HAND_LIMITS_DEG = np.array(
    [[0.0, 60.0], [10.0, 90.0], [0.0, 90.0], [0.0, 180.0], [0.0, 90.0], [0.0, 180.0], [0.0, 90.0],
     [0.0, 180.0], [0.0, 270.0]]
)
"""iCub_SIM's ranges of an arm's joints 7-15 [deg] (same for both arms)."""
ARM_LIMITS_DEG = np.concatenate([C.LIMITS_DEG, HAND_LIMITS_DEG])
"""(16, 2) iCub_SIM's ranges of all joints of an arm part [deg]."""
ICUB_ARM_LIMITS_DEG = np.array(
    [[-95.5, 8.0], [15.0, 160.0], [-32.0, 80.0], [15.0, 106.0], [-60.0, 60.0], [-70.0, 0.0], [-15.0, 25.0],
     [12.0, 54.0], [10.0, 90.0], [0.0, 90.0], [0.0, 180.0], [0.0, 90.0], [0.0, 180.0], [0.0, 90.0],
     [0.0, 180.0], [2.0, 270.0]]
)
"""(16, 2) the real iCubs' configured ranges of an arm part [deg], both arms: the narrowest over every
iCub in the robotology ``robots-configuration`` repository (19 robots, 38 arms, at its July 2026
state): per joint the largest ``jntPosMin`` and the smallest ``jntPosMax`` of the ``LIMITS`` group
of ``<robot>/hardware/motorControl/{left,right}_arm-eb*-j*-mc.xml``. These are the values a robot's
control board enforces and reports (``get llim J``); they are narrower than iCub_SIM's on 13 of the
16 joints (e.g. shoulder roll 15-160 against 0-160.8, prosup +-60 against +-90)."""


def overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(k, 2) the overlap of two (k, 2) [min, max] ranges, joint by joint (min > max where none)."""
    return np.stack([np.maximum(a[:, 0], b[:, 0]), np.minimum(a[:, 1], b[:, 1])], axis=1)


def part_limits(prefix: str) -> tuple[np.ndarray, str]:
    """The ranges an arm part's commands are held to, before the robot is asked: iCub_SIM's for
    ``/icubSim``; for any other prefix (a real iCub) the narrower of iCub_SIM's and the real iCubs'
    configured ranges (``ICUB_ARM_LIMITS_DEG``). Returns (16, 2) [deg] and where they come from."""
    if prefix == PREFIX:
        return ARM_LIMITS_DEG.copy(), "iCub_SIM's ranges"
    return (overlap(ARM_LIMITS_DEG, ICUB_ARM_LIMITS_DEG),
            "iCub_SIM's ranges and the real iCubs' configured ranges (robots-configuration)")


_NUMBER = r"([-+]?(?:nan|inf|[0-9]+\.?[0-9]*|\.[0-9]+)(?:e[-+]?[0-9]+)?)"
"""A number as a reply writes it (``nan`` and ``inf`` included, so that ``read_limits`` refuses them)."""
_LLIM = re.compile(r"\[?llim\]?\s+" + _NUMBER + r"\s+" + _NUMBER + r"(?!\S)", re.IGNORECASE)
_SKIP = ("Welcome", "*** end of message")
_END = "*** end of message"
_HOST = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9.\-]{0,251}[A-Za-z0-9])?$|^[0-9A-Fa-f:.]{2,45}$")
_LABEL = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9\-]{0,61}[A-Za-z0-9])?$")
_PORT = re.compile(r"^[0-9]{1,5}$")


class YarpError(InputError):
    """Talking to YARP failed; the message names the port, host:port and the command.

    An ``InputError``, so the CLI prints it on one line and exits with code 2.
    """


def _positive(value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not (v > 0 and math.isfinite(v)):
        raise InputError(f"{what}: expected a finite number > 0, got {value!r}")
    return v


def valid_host(host: str) -> bool:
    """Whether ``host`` is a plausible host name, IPv4 or IPv6 address (ASCII, DNS label rules)."""
    if not isinstance(host, str) or not host.isascii() or not _HOST.match(host):
        return False
    if ":" in host:
        return True
    return all(_LABEL.match(label) for label in host.split("."))


def parse_address(address: str) -> tuple[str, int]:
    """``yarp://HOST:PORT``, ``HOST:PORT`` or ``HOST`` -> (host, port); the port defaults to 10000.

    Raises:
      InputError: an empty or malformed host or a port that is not a number in 1..65535.
    """
    text = address.strip()
    if text.startswith("yarp://"):
        text = text[len("yarp://"):]
    text = text.rstrip("/")
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(DEFAULT_PORT)
    if not host:
        raise InputError(f"YARP address {address!r}: expected yarp://HOST:PORT")
    if not _PORT.match(port) or not 1 <= int(port) <= 65535:
        raise InputError(f"YARP address {address!r}: port must be a number in 1..65535")
    if not valid_host(host):
        raise InputError(f"YARP address {address!r}: host must be a host name or IP address (ASCII letters, digits, '.', '-')")
    return host, int(port)


@dataclasses.dataclass(frozen=True)
class Reply:
    """A parsed RPC reply.

    Attributes:
      text: the reply line as received.
      ok: True for a trailing ``[ok]``, False for ``[fail]``, None for neither.
      values: the numbers of the first parenthesised list, if any (e.g. the encoders), else None.
    """

    text: str
    ok: bool | None
    values: tuple[float, ...] | None


_LIST = re.compile(r"\(([^()]*)\)")


def parse_reply(text: str) -> Reply:
    """Parse a reply line such as ``[ok]``, ``[fail]`` or ``[is] encs (1.0 2.0 ...) [ok]``."""
    tokens = text.split()
    last = tokens[-1].lower() if tokens else ""
    ok = True if last == "[ok]" else False if last == "[fail]" else None
    values = None
    m = _LIST.search(text)
    if m:
        try:
            values = tuple(float(v) for v in m.group(1).split())
        except ValueError:
            values = None
    return Reply(text, ok, values)


class Connection:
    """A text-mode connection to one YARP port.

    Args:
      host, port: where the port listens.
      what: the port's name, for messages (e.g. ``"YARP name server"``, ``"/icubSim/left_arm/rpc:i"``).
      timeout: seconds for connecting, and the total deadline of each reply.
      client_name: the name sent with ``CONNECT``.
      max_line: the longest reply line accepted [bytes].

    Attributes:
      broken: True once a reply failed (timeout, overlong line, closed, interrupted): the stream can
        no longer be trusted and every later request fails; open a new connection.

    Raises:
      YarpError: nothing listens there, the host cannot be reached or is malformed, or connecting
        timed out.
    """

    def __init__(self, host: str, port: int, what: str, timeout: float = DEFAULT_TIMEOUT,
                 client_name: str = CLIENT_NAME, max_line: int = MAX_LINE):
        self.host, self.port, self.what = host, port, what
        self.timeout = _positive(timeout, f"{what}: timeout")
        self.max_line = int(max_line)
        self.broken = False
        self._interrupted = False
        self._buf = bytearray()
        self._sock: socket.socket | None = None
        where = self.where
        if not valid_host(host) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise YarpError(f"{where}: malformed address (expected a host name or IP address and a port in 1..65535)")
        try:
            self._sock = socket.create_connection((host, port), timeout=self.timeout)
        except ConnectionRefusedError:
            raise YarpError(f"{where}: nothing listens there (connection refused)") from None
        except socket.timeout:
            raise YarpError(f"{where}: no answer within {self.timeout:g} s while connecting") from None
        except OSError as e:
            raise YarpError(f"{where}: cannot connect ({e.strerror or e})") from None
        except (UnicodeError, ValueError, OverflowError) as e:
            raise YarpError(f"{where}: malformed address ({e})") from None
        try:
            self._send(f"CONNECT {client_name}\n", "CONNECT")
        except YarpError:
            self.close()
            raise

    @property
    def where(self) -> str:
        host = self.host if valid_host(self.host) else repr(self.host)
        return f"{self.what} at {host}:{self.port}"

    def _send(self, data: str, command: str) -> None:
        try:
            self._sock.settimeout(self.timeout)
            self._sock.sendall(data.encode())
        except socket.timeout:
            self._break()
            raise YarpError(f"{self.where}: could not send {command!r} within {self.timeout:g} s") from None
        except OSError as e:
            self._break()
            raise YarpError(f"{self.where}: connection lost while sending {command!r} ({e.strerror or e})") from None

    def _break(self) -> None:
        self.broken = True
        self.close()

    def _fail(self, message: str, command: str) -> None:
        if self._interrupted:
            message = f"interrupted while waiting for the reply to {command!r}"
        self._break()
        raise YarpError(f"{self.where}: {message}")

    def _readline(self, deadline: float, command: str, skipped: int) -> bytes:
        """One line (without the newline) within ``deadline`` and ``max_line``, else ``YarpError``."""
        scanned = 0
        while True:
            i = self._buf.find(b"\n", scanned)
            if i >= 0:
                if i > self.max_line:
                    break
                line = bytes(self._buf[:i])
                del self._buf[: i + 1]
                return line
            scanned = len(self._buf)
            if scanned > self.max_line:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._interrupted:
                self._fail(self._late(command, skipped), command)
            try:
                self._sock.settimeout(remaining)
                chunk = self._sock.recv(RECV_CHUNK)
            except socket.timeout:
                self._fail(self._late(command, skipped), command)
            except OSError as e:
                self._fail(f"connection lost waiting for the reply to {command!r} ({e.strerror or e})", command)
            if not chunk:
                self._fail(f"closed the connection (sent {command!r})", command)
            self._buf += chunk
        self._fail(f"reply line longer than {self.max_line} bytes to {command!r} (refused)", command)

    def _late(self, command: str, skipped: int) -> str:
        extra = f" ({skipped} Welcome / end-of-message lines skipped)" if skipped > 1 else ""
        return f"no reply within {self.timeout:g} s to {command!r}{extra}"

    def request(self, command: str, end_ends: bool = False) -> str:
        """Send one command and return its reply line (without the newline).

        Args:
          command: one line of text.
          end_ends: a ``*** end of message`` line before any other ends the reply (it is then
            ``""``): a name server's answer for an unknown port. Otherwise such lines, and
            ``Welcome`` lines, are skipped.

        Raises:
          YarpError: no whole reply within the timeout, a line over ``max_line`` bytes, the
            connection closed or failed, or it had failed before (``broken``).
        """
        if "\n" in command or "\r" in command:
            raise InputError(f"YARP command must be one line, got {command!r}")
        if self.broken or self._sock is None:
            raise YarpError(f"{self.where}: the connection failed earlier; cannot send {command!r}")
        self._send(f"d\n{command}\n", command)
        deadline = time.monotonic() + self.timeout
        skipped = 0
        while True:
            line = self._readline(deadline, command, skipped).decode(errors="replace").strip()
            if end_ends and line.startswith(_END):
                return ""
            if line and not line.startswith(_SKIP):
                return line
            skipped += 1

    def interrupt(self) -> None:
        """End a request in progress (from another thread): it raises ``YarpError`` at once."""
        self._interrupted = True
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def __enter__(self) -> "Connection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def query(name: str, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, timeout: float = DEFAULT_TIMEOUT,
          client_name: str = CLIENT_NAME) -> tuple[str, int]:
    """Ask the YARP name server where port ``name`` listens.

    Returns:
      (ip, port) of the registered port.

    Raises:
      YarpError: the name server cannot be reached, does not know ``name``, or answers with an
        address that is not a host name / IP and a port number in 1..65535.
    """
    with Connection(host, port, "YARP name server", timeout, client_name) as conn:
        reply = conn.request(f"query {name}", end_ends=True)
    tokens = reply.split()
    fields = {tokens[i]: tokens[i + 1] for i in range(len(tokens) - 1)}
    ip, num = fields.get("ip"), fields.get("port")
    where = f"YARP name server at {host}:{port}"
    if not tokens or tokens[0] != "registration" or ip in (None, "none") or num in (None, "none"):
        raise YarpError(f"{where}: port {name} is not registered (reply: {reply!r})")
    if not valid_host(ip) or not _PORT.match(num) or not 1 <= int(num) <= 65535:
        raise YarpError(f"{where}: port {name} has a malformed address: ip {ip!r} port {num!r} "
                        f"(expected a host name or IP address and a port in 1..65535)")
    return ip, int(num)


class RpcTransport:
    """What ``ArmPart`` needs of a port: ``call(command) -> Reply`` (subclasses), ``check``, an
    interruptible ``wait`` and ``interrupt`` / ``close``; ``name``, ``where`` and ``_abort`` (a
    ``threading.Event``) are set by subclasses."""

    name: str
    where: str
    _abort: threading.Event

    def call(self, command: str) -> Reply:
        raise NotImplementedError

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``; True (early) once ``interrupt()`` was called."""
        return self._abort.wait(max(0.0, seconds))

    def check(self, command: str) -> Reply:
        """Send a command; raise ``YarpError`` unless the reply ends in ``[ok]``."""
        reply = self.call(command)
        if reply.ok is not True:
            raise YarpError(f"{self.where}: {command!r} failed (reply: {reply.text!r})")
        return reply


class RpcPort(RpcTransport):
    """An RPC port found through the name server, reconnecting after a failed reply.

    Args:
      name: the port's name, e.g. ``/icubSim/right_arm/rpc:i``.
      host, port: the name server.
      timeout: seconds for connecting, and the total deadline of each reply.
      client_name: the name sent with ``CONNECT``.
      retries: reconnect attempts of one call after a failed reply (0: none).
      backoff_s, max_backoff_s: the wait before the first attempt, doubling up to the longest [s].

    Raises:
      YarpError: the name server or the port is unreachable or unknown (no retry at construction).
    """

    def __init__(self, name: str, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 timeout: float = DEFAULT_TIMEOUT, client_name: str = CLIENT_NAME, *,
                 retries: int = DEFAULT_RETRIES, backoff_s: float = BACKOFF_S, max_backoff_s: float = MAX_BACKOFF_S):
        if isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= 100:
            raise InputError(f"{name}: retries must be an integer in 0..100, got {retries!r}")
        self.name, self.ns_host, self.ns_port = name, host, port
        self.timeout = _positive(timeout, f"{name}: timeout")
        self.client_name = client_name
        self.retries = retries
        self.backoff_s = _positive(backoff_s, f"{name}: backoff_s")
        self.max_backoff_s = _positive(max_backoff_s, f"{name}: max_backoff_s")
        self.reconnects = 0
        self._abort = threading.Event()
        self._closed = False
        self._conn: Connection | None = None
        self._where = f"{name} (via the YARP name server at {host}:{port})"
        self._conn = self._open()

    def _open(self) -> Connection:
        ip, num = query(self.name, self.ns_host, self.ns_port, self.timeout, self.client_name)
        conn = Connection(ip, num, self.name, self.timeout, self.client_name)
        self._where = conn.where
        return conn

    @property
    def where(self) -> str:
        return self._where

    def _refuse_if_stopped(self, command: str) -> None:
        if self._abort.is_set():
            raise YarpError(f"{self.where}: interrupted; not sending {command!r}")
        if self._closed:
            raise YarpError(f"{self.where}: closed; not sending {command!r}")

    def call(self, command: str) -> Reply:
        """Send a command, return the parsed reply (``[fail]`` is not an error here).

        After a failed reply the connection is dropped and, up to ``retries`` times, the port is
        looked up again, reconnected after a backoff and the command sent again.

        Raises:
          YarpError: the first failure's message, and how the reconnect attempts ended.
        """
        first: YarpError | None = None
        attempt = 0
        while True:
            self._refuse_if_stopped(command)
            try:
                if self._conn is None:
                    self._conn = self._open()
                    self.reconnects += 1
                    self._refuse_if_stopped(command)
                return parse_reply(self._conn.request(command))
            except YarpError as e:
                if self._conn is not None and self._conn.broken:
                    self._conn = None
                if self._abort.is_set():
                    raise YarpError(f"{self.where}: interrupted ({command!r} not answered)") from None
                if self._closed:
                    raise
                first = first or e
                if attempt >= self.retries:
                    if attempt == 0:
                        raise
                    last = "" if e is first else f"; last: {e}"
                    raise YarpError(f"{first}; gave up after {attempt} reconnect attempt(s){last}") from None
                delay = min(self.backoff_s * 2 ** attempt, self.max_backoff_s)
                attempt += 1
                log.warning("YARP %s: %s; reconnecting in %.2g s (attempt %d of %d)",
                            self.name, e, delay, attempt, self.retries)
                if self.wait(delay):
                    raise YarpError(f"{self.where}: interrupted ({command!r} not answered)") from None

    def interrupt(self) -> None:
        """From any thread: end a call in progress (its reply or backoff) and refuse later calls."""
        self._abort.set()
        conn = self._conn
        if conn is not None:
            conn.interrupt()

    def close(self) -> None:
        self._closed = True
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()


def wire_number(x: float) -> str:
    """A degree value as sent: the shortest decimal that reads back as exactly ``x`` (no exponent),
    so the robot gets the very value that was checked against the limits."""
    return np.format_float_positional(float(x), trim="0")


def _finite(values, what: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{what}: values must be finite degrees, got {v.tolist()}")
    return v


class ArmPart:
    """One arm part's RPC (16 joints), in degrees, with joint ranges, a rate and a speed limit.

    Every motion command to the robot goes through ``_send_step``: the target must lie within the
    part's ranges (and, for joints 0-4, iKin's coupled shoulder limits); the command waits until
    ``1 / rate_hz`` has passed since the previous one and moves at most ``max_speed_deg_s`` times the
    time since then (up to ``STEP_HORIZON_S``) from the last commanded position, along the straight
    line toward the target; ``step()`` sends the next step of an unfinished approach.

    Args:
      rpc: the part's RPC port.
      dof: joints of the part (16 for an iCub arm).
      limits_deg: (dof, 2) ranges [deg]; default ``ARM_LIMITS_DEG`` (needed when ``dof`` != 16).
      rate_hz: motion commands a second, at most.
      max_speed_deg_s: the fastest a commanded position moves [deg/s].
      clock: monotonic seconds (injectable for tests).
      sleep: ``sleep(seconds) -> bool`` (True: interrupted); default: the RPC port's interruptible wait.

    Attributes:
      setpoint: (dof,) the last position commanded (the encoders, before any command) [deg].
      goal: (dof,) the target being approached [deg].
      sent: the latest motion commands sent (up to ``HISTORY``), as (clock time, (dof,) values).
      dry_run: when True, motion commands are composed and checked as ever but kept in ``withheld``
        instead of sent (queries such as ``get encs`` still go out): nothing moves.
      withheld: the motion commands a dry run kept back, in order.
    """

    HISTORY = 10_000

    def __init__(self, rpc: RpcPort, dof: int = C.YARP_ARM_DOF, *, limits_deg=None,
                 rate_hz: float = DEFAULT_RATE_HZ, max_speed_deg_s: float = DEFAULT_SPEED_DEG_S,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], bool] | None = None,
                 dry_run: bool = False):
        self.rpc, self.dof = rpc, int(dof)
        if limits_deg is None:
            if self.dof != len(ARM_LIMITS_DEG):
                raise InputError(f"{rpc.name}: give limits_deg for a part of {dof} joints (known: {len(ARM_LIMITS_DEG)})")
            limits_deg = ARM_LIMITS_DEG
        self.limits = np.array(limits_deg, np.float64)
        if self.limits.shape != (self.dof, 2) or not np.all(self.limits[:, 0] <= self.limits[:, 1]):
            raise InputError(f"{rpc.name}: limits_deg must be ({self.dof}, 2) with min <= max")
        self.rate_hz = _positive(rate_hz, f"{rpc.name}: rate_hz")
        self.max_speed = _positive(max_speed_deg_s, f"{rpc.name}: max_speed_deg_s")
        self.clock = clock
        self.sleep = sleep if sleep is not None else rpc.wait
        self.setpoint: np.ndarray | None = None
        self.goal: np.ndarray | None = None
        self.sent: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=self.HISTORY)
        self._last_t: float | None = None
        self._joint: int | None = None  # the joint of a set_pos goal: its steps go as ``set pos``
        self.dry_run = bool(dry_run)
        self.withheld: list[str] = []

    # -- limits ------------------------------------------------------------------------------------

    def _names(self, j: int) -> str:
        return ARM_PART_JOINTS[j] if self.dof == len(ARM_PART_JOINTS) else f"joint {j}"

    def check_target(self, values: np.ndarray, what: str) -> None:
        """Raise ``InputError`` naming the first joint outside its range, or the coupled limit broken."""
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        for j in np.flatnonzero((values < lo) | (values > hi)):
            raise InputError(f"{what}: joint {j} ({self._names(j)}) = {values[j]:g} is outside its range "
                             f"[{lo[j]:g}, {hi[j]:g}] deg")
        if self.dof >= C.N_POSE_PER_ARM:
            margins = C.coupled_margins(values[: C.N_POSE_PER_ARM])
            k = int(np.argmin(margins))
            if margins[k] < -1e-6:
                raise InputError(f"{what}: joints 0-4 {np.round(values[:5], 4).tolist()} break iCub's coupled "
                                 f"shoulder limit {C.COUPLED_NAMES[k]} by {-margins[k]:.3g} deg")

    def _legal(self, values: np.ndarray) -> bool:
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        if not np.all((values >= lo - 1e-9) & (values <= hi + 1e-9)):
            return False
        return self.dof < C.N_POSE_PER_ARM or bool(np.all(C.coupled_margins(values[: C.N_POSE_PER_ARM]) >= -1e-6))

    def _make_legal(self, values: np.ndarray) -> np.ndarray:
        out = np.clip(values, self.limits[:, 0], self.limits[:, 1])
        if self.dof >= C.N_POSE_PER_ARM:
            k = min(self.dof, C.N_ARM)
            out[:k] = project_to_limits(out[:k], self.limits[:k])
        return out

    def read_limits(self) -> np.ndarray | None:
        """The robot's own ranges of the part's joints [deg] (``get llim J`` for each joint, answered
        ``[is] llim MIN MAX [ok]`` by YARP's control board wrapper), or None when the board does not
        tell (a ``[fail]``, as YARP's ``fakeMotionControl`` answers, or a reply without two numbers).

        Raises:
          YarpError: the robot's answer is not a range (min > max, or not finite).
        """
        out = np.empty((self.dof, 2))
        for j in range(self.dof):
            reply = self.rpc.call(f"get llim {j}")
            m = _LLIM.search(reply.text) if reply.ok else None
            if m is None:
                return None
            out[j] = float(m.group(1)), float(m.group(2))
            if not np.all(np.isfinite(out[j])) or out[j, 0] > out[j, 1]:
                raise YarpError(f"{self.rpc.where}: 'get llim {j}' gave {out[j].tolist()}, not a range [min, max] (reply: {reply.text!r})")
        return out

    def narrow_limits(self, ranges_deg: np.ndarray) -> None:
        """Hold every later command to the overlap of the current ranges and ``ranges_deg``
        (``(dof, 2)`` [deg]); an empty overlap, or one that leaves no room around the IK seed, is
        refused (``InputError``) and the ranges stay as they were."""
        r = np.asarray(ranges_deg, np.float64)
        both = overlap(self.limits, r)
        for j in np.flatnonzero(both[:, 0] > both[:, 1]):
            raise InputError(f"{self.rpc.where}: joint {j} ({self._names(j)}): the robot's range {r[j].tolist()} "
                             f"does not overlap the project's {self.limits[j].tolist()} deg")
        if self.dof >= C.N_POSE_PER_ARM:
            project_to_limits(C.IK_SEED_DEG[: C.N_POSE_PER_ARM], both)  # checks room around the seed
        self.limits = both

    # -- motion ------------------------------------------------------------------------------------

    def sync(self) -> np.ndarray:
        """Read the encoders and take them as the last commanded position (and the goal)."""
        encs = self.get_encs()
        self.setpoint, self.goal = encs.copy(), encs.copy()
        return encs

    def _send_step(self, now: float) -> np.ndarray:
        reach = self.max_speed * (STEP_HORIZON_S if self._last_t is None else min(now - self._last_t, STEP_HORIZON_S))
        delta = self.goal - self.setpoint
        far = float(np.max(np.abs(delta))) if delta.size else 0.0
        point = self.goal.copy() if far <= reach else self.setpoint + delta * (reach / far)
        if not self._legal(point):  # only when the arm started outside the limits
            point = self._make_legal(point)
        if not self._legal(point):
            raise YarpError(f"{self.rpc.where}: internal error: refusing to send {point.tolist()} (outside the limits)")
        changed = np.flatnonzero(point != self.setpoint)
        j = self._joint
        if j is not None and set(changed.tolist()) <= {j}:
            command = f"set pos {j} {wire_number(point[j])}"
        else:
            command = "set poss (" + " ".join(wire_number(x) for x in point) + ")"
        self._last_t = now
        if self.dry_run:
            self.withheld.append(command)
        else:
            self.rpc.check(command)
        self.setpoint = point
        self.sent.append((now, point.copy()))
        return point.copy()

    def _wait_turn(self) -> float:
        if self._last_t is not None:
            due = self._last_t + 1.0 / self.rate_hz
            while (now := self.clock()) < due:
                if self.sleep(due - now):
                    raise YarpError(f"{self.rpc.where}: interrupted while waiting to send a motion command")
        return self.clock()

    def move(self, target_deg: Sequence[float], what: str | None = None, joint: int | None = None) -> np.ndarray:
        """Head for ``target_deg`` (all ``dof`` joints, checked): send the first step now (after the
        rate limit's wait). Returns the values sent."""
        what = what or f"{self.rpc.name} set poss"
        v = _finite(target_deg, what)
        if v.shape != (self.dof,):
            raise InputError(f"{what}: need exactly {self.dof} values, got {v.size}")
        self.check_target(v, what)
        if self.setpoint is None:
            self.sync()
        now = self._wait_turn()
        self.goal, self._joint = v, joint
        return self._send_step(now)

    def set_poss(self, values_deg: Sequence[float]) -> np.ndarray:
        """Move all ``dof`` joints toward these positions [deg] (``set poss (V0 ... V15)``).

        Returns:
          (dof,) the values sent: the target, or the first step toward it when it lies farther than
          the speed limit allows (``step()`` sends the next ones).

        Raises:
          InputError: not ``dof`` finite values, a value outside its joint's range, or joints 0-4
            breaking iKin's coupled shoulder limits (nothing is sent).
        """
        return self.move(values_deg, f"{self.rpc.name} set poss")

    def set_pos(self, joint: int, value_deg: float) -> np.ndarray:
        """Move one joint toward a position [deg] (``set pos J V``); the others keep their target
        (before any command: the encoders, so from a pose outside the coupled limits it is refused).

        Returns and raises as ``set_poss`` (the message names the joint and its range).
        """
        what = f"{self.rpc.name} set pos"
        if isinstance(joint, bool) or not isinstance(joint, (int, np.integer)) or not 0 <= int(joint) < self.dof:
            raise InputError(f"{what}: joint {joint} is not in 0..{self.dof - 1}")
        (v,) = _finite([value_deg], what)
        if self.setpoint is None:
            self.sync()
        target = self.goal.copy()
        target[int(joint)] = v
        return self.move(target, what, joint=int(joint))

    def step(self) -> np.ndarray | None:
        """Send the next step toward the goal if one is due (never waits); the values sent, or None."""
        if self.arrived:
            return None
        now = self.clock()
        if self._last_t is not None and now < self._last_t + 1.0 / self.rate_hz:
            return None
        return self._send_step(now)

    @property
    def arrived(self) -> bool:
        """Whether the last command sent was the goal itself."""
        return self.setpoint is None or np.array_equal(self.setpoint, self.goal)

    def get_encs(self) -> np.ndarray:
        """The ``dof`` encoder readings [deg] (``get encs``)."""
        reply = self.rpc.check("get encs")
        if reply.values is None or len(reply.values) != self.dof:
            n = 0 if reply.values is None else len(reply.values)
            raise YarpError(f"{self.rpc.where}: 'get encs' gave {n} values, expected {self.dof} (reply: {reply.text!r})")
        v = np.array(reply.values)
        if not np.all(np.isfinite(v)):
            raise YarpError(f"{self.rpc.where}: 'get encs' gave non-finite values (reply: {reply.text!r})")
        return v


def arm_command(pose_arm_deg: np.ndarray, base_deg: np.ndarray, limits_deg: np.ndarray = ARM_LIMITS_DEG) -> np.ndarray:
    """The 16 target values of an arm: its pose joints 0-4 projected onto the legal poses (the
    part's ranges and iKin's coupled shoulder limits), the rest from ``base`` clipped to their ranges.

    Args:
      pose_arm_deg: (5,) shoulder pitch, roll, yaw, elbow, wrist prosup [deg].
      base_deg: (16,) positions of the arm's wrist and hand to keep (joints 5-15 are used) [deg].
      limits_deg: (16, 2) the part's ranges (default iCub_SIM's, ``ARM_LIMITS_DEG``).

    Returns:
      (16,) [deg], within ``limits_deg`` and iKin's coupled shoulder limits.
    """
    n = C.N_POSE_PER_ARM
    out = np.clip(np.array(base_deg, dtype=np.float64), limits_deg[:, 0], limits_deg[:, 1])
    out[:n] = project_to_limits(pose_arm_deg, limits_deg)
    return out


class ICubSim:
    """Both arms of iCubSim (or a real iCub) over YARP: the paper's 10-number pose in, encoders out.

    Args:
      address: the name server, ``yarp://HOST:PORT`` (default ``yarp://127.0.0.1:10000``).
      prefix: the robot's port prefix (``/icubSim``; ``/icub`` on a real robot).
      timeout: seconds for connecting, and the total deadline of each reply.
      client_name: the name this client gives with ``CONNECT``.
      rate_hz: motion commands a second per arm, at most.
      max_speed_deg_s: the fastest a commanded joint position moves [deg/s].
      retries: reconnect attempts of a call after a failed reply.
      clock, sleep: time source and interruptible sleep of the rate and speed limits (for tests).
      dry_run: compose and check every motion command but send none (``ArmPart.withheld``); the
        encoders are still read.
      ask_limits: ask each arm for its own ranges (``ArmPart.read_limits``) and hold commands to the
        overlap with the prefix's table (``part_limits``); a board that does not tell keeps the
        table (logged as a warning).
      backend: ``"text"``, this module's own client (no YARP install), or ``"official"``, YARP's
        Python bindings as the transport (``robots.icub.yarp_official``); the limits are the same.

    Attributes:
      target: (10,) the (legal) pose last commanded [deg].
      limits_source: where the arms' ranges come from, in words (for the session log).

    Raises:
      YarpError: the name server or an arm port is unreachable or unknown.
      InputError: a bad address or setting.
    """

    def __init__(self, address: str = f"yarp://{DEFAULT_HOST}:{DEFAULT_PORT}", prefix: str = PREFIX,
                 timeout: float = DEFAULT_TIMEOUT, client_name: str = CLIENT_NAME, *,
                 rate_hz: float = DEFAULT_RATE_HZ, max_speed_deg_s: float = DEFAULT_SPEED_DEG_S,
                 retries: int = DEFAULT_RETRIES, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], bool] | None = None, dry_run: bool = False, ask_limits: bool = True,
                 backend: str = "text"):
        host, port = parse_address(address)
        if backend not in BACKENDS:
            raise InputError(f"YARP backend {backend!r}: expected one of {', '.join(BACKENDS)}")
        if backend == "official":
            from robots.icub.yarp_official import OfficialRpcPort as port_class
        else:
            port_class = RpcPort
        self.address = f"yarp://{host}:{port}"
        _positive(rate_hz, "ICubSim rate_hz")
        _positive(max_speed_deg_s, "ICubSim max_speed_deg_s")
        self.arms: dict[str, ArmPart] = {}
        limits, self.limits_source = part_limits(prefix)
        try:
            for side in C.SIDES:
                rpc = port_class(f"{prefix}/{side}_arm/rpc:i", host, port, timeout, client_name, retries=retries)
                self.arms[side] = ArmPart(rpc, limits_deg=limits, rate_hz=rate_hz, max_speed_deg_s=max_speed_deg_s,
                                          clock=clock, sleep=sleep, dry_run=dry_run)
            if ask_limits:
                self.limits_source = self._ask_limits(self.limits_source)
            self._hold = {side: arm.sync() for side, arm in self.arms.items()}
        except BaseException:
            self.close()
            raise
        n = C.N_POSE_PER_ARM
        self.target = np.concatenate([self._hold[s][:n] for s in C.SIDES])

    def _ask_limits(self, source: str) -> str:
        told = {side: arm.read_limits() for side, arm in self.arms.items()}
        silent = [side for side, own in told.items() if own is None]
        for side, own in told.items():
            if own is not None:
                self.arms[side].narrow_limits(own)
        if not silent:
            return f"{source}, narrowed to the robot's own ('get llim')"
        log.warning("YARP %s: the %s arm(s) did not tell their ranges ('get llim'); keeping %s",
                    self.address, " and ".join(silent), source)
        telling = [side for side in told if side not in silent]
        return f"{source}; the robot's own where told ({', '.join(telling)} arm)" if telling else source

    def read_pose(self) -> np.ndarray:
        """The current pose: (10,) right arm joints 0-4 then left arm joints 0-4 [deg]."""
        return np.concatenate([self.arms[s].get_encs()[: C.N_POSE_PER_ARM] for s in C.SIDES])

    def send_pose(self, pose_deg: Sequence[float]) -> np.ndarray:
        """Command a pose: each arm heads for it at the speed limit (``advance`` goes on).

        Args:
          pose_deg: (10,) right arm joints 0-4 then left arm joints 0-4 [deg]; each arm's five are
            projected onto the nearest legal pose (iCub_SIM's ranges, iKin's coupled shoulder
            limits). The wrists and hands keep the positions read at connection, clipped to their
            ranges.

        Returns:
          (10,) the legal target pose [deg] (what the arms are heading for).
        """
        pose = _finite(pose_deg, f"{self.address} pose")
        n = C.N_POSE_PER_ARM
        if pose.shape != (2 * n,):
            raise InputError(f"{self.address} pose: need {2 * n} values (right then left arm joints 0-4), got {pose.size}")
        targets = [arm_command(pose[i * n:(i + 1) * n], self._hold[side], self.arms[side].limits)
                   for i, side in enumerate(C.SIDES)]
        for side, target in zip(C.SIDES, targets):
            self.arms[side].move(target, f"{self.address} pose ({side} arm)")
        self.target = np.concatenate([t[:n] for t in targets])
        return self.target.copy()

    def advance(self, dt: float = 0.0) -> None:
        """Send each arm's next step toward its target if one is due (never waits).

        ``dt`` is ignored (a real robot runs in wall time; the limits use ``clock``); it is there so
        that the action agent ticks this backend as it ticks a simulation.
        """
        for arm in self.arms.values():
            arm.step()

    @property
    def arrived(self) -> bool:
        """Whether both arms' last commands were their targets."""
        return all(arm.arrived for arm in self.arms.values())

    def interrupt(self) -> None:
        """From any thread: end a call in progress at once and refuse later ones (for stopping)."""
        for arm in self.arms.values():
            arm.rpc.interrupt()

    def close(self) -> None:
        for arm in self.arms.values():
            arm.rpc.close()

    def __enter__(self) -> "ICubSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
