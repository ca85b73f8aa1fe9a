"""YARP's official Python bindings as a second transport of the project's YARP client.

``OfficialRpcPort`` stands in for ``robots.icub.yarp.RpcPort``: the same ``call`` / ``check`` /
``wait`` / ``interrupt`` / ``close`` and the same parsed ``Reply``, but the port, the name lookup
and the connection are YARP's own (``yarp.Port`` in RPC mode, ``yarp.Network.connect``), so every
bottle goes over YARP's binary protocol instead of the project's text-mode sockets. Everything the
robot is protected by (joint ranges, coupled limits, rate and speed limits, dry runs) stays in
``ArmPart``, which takes either transport: ``ICubSim(..., backend="official")``.

Where the bindings come from: ``scripts/build_yarp.sh`` builds them with YARP from PyPI's
``yarp-middleware`` source distribution into ``<cache>/yarp-build/`` (for the interpreter of
``.venv``); ``load()`` imports ``yarp`` from the path, else from there.

The name server. YARP finds it through its configuration file; so that the address given here is
the one used, and the user's own ``yarp.conf`` is never rewritten, ``load()`` points YARP at a
private configuration folder (``YARP_CONFIG_HOME``) under the cache with that address in it.
"""

from __future__ import annotations

import importlib
import itertools
import os
import sys
import threading

from oneshot.errors import InputError
from oneshot.paths import cache_dir
from robots.icub.yarp import CLIENT_NAME, Reply, RpcTransport, YarpError

_YARP = None
_COUNT = itertools.count()
_LOCK = threading.Lock()


def bindings_dir():
    """Where ``scripts/build_yarp.sh`` installs the bindings for this interpreter."""
    v = sys.version_info
    return cache_dir("yarp-build") / "lib" / f"python{v.major}.{v.minor}" / "site-packages"


def bindings():
    """The ``yarp`` module (from the path, else from ``bindings_dir()``), not yet started.

    Raises:
      InputError: it does not import; the message says how to build it.
    """
    try:
        return importlib.import_module("yarp")
    except ImportError:
        where = bindings_dir()
        if where.is_dir() and str(where) not in sys.path:
            sys.path.append(str(where))
        try:
            return importlib.import_module("yarp")
        except ImportError as e:
            raise InputError(f"--yarp-backend official: YARP's Python bindings do not import ({e}); build "
                             f"them with 'bash scripts/build_yarp.sh' (into {where})") from None


def load(host: str, port: int):
    """Import the official bindings and start YARP's network with the name server at host:port.

    YARP reads its name server from ``YARP_CONFIG_HOME``, so this sets that variable for the whole
    process (and for the processes it starts afterwards).

    Raises:
      InputError: the bindings are not importable (one line saying how to build them), or YARP
        runs already with another name server in this process.
    """
    global _YARP
    with _LOCK:
        conf = cache_dir("yarp-official") / f"{host}_{port}"
        if _YARP is not None:
            if os.environ.get("YARP_CONFIG_HOME") != str(conf):
                raise InputError(f"official YARP bindings: this process uses the name server in "
                                 f"{os.environ.get('YARP_CONFIG_HOME')}, not {host}:{port}")
            return _YARP
        yarp = bindings()
        conf.mkdir(parents=True, exist_ok=True)
        tmp = conf / "yarp.conf.part"
        tmp.write_text(f"{host} {port} yarp\n")
        os.replace(tmp, conf / "yarp.conf")
        os.environ["YARP_CONFIG_HOME"] = str(conf)
        yarp.Network.init()
        _YARP = yarp
        return yarp


def _token(v) -> str:
    """One value as YARP's text mode writes it (vocabs in brackets, lists in parentheses)."""
    if v.isVocab32():
        return f"[{v.toString()}]"
    if v.isList():
        b = v.asList()
        return "(" + " ".join(_token(b.get(i)) for i in range(b.size())) + ")"
    return v.toString()


def reply_of(bottle) -> Reply:
    """The ``Reply`` of a reply bottle: its text as text mode writes it, ``ok`` from a final vocab
    ``ok`` / ``fail``, the numbers of its first list."""
    items = [bottle.get(i) for i in range(bottle.size())]
    text = " ".join(_token(v) for v in items)
    last = items[-1] if items else None
    ok = None
    if last is not None and last.isVocab32():
        ok = {"ok": True, "fail": False}.get(last.toString())
    values = None
    for v in items:
        if v.isList():
            b = v.asList()
            if all(b.get(i).isFloat64() or b.get(i).isInt32() for i in range(b.size())):
                values = tuple(b.get(i).asFloat64() for i in range(b.size()))
            break
    return Reply(text, ok, values)


class OfficialRpcPort(RpcTransport):
    """An RPC port of YARP's own, with ``robots.icub.yarp.RpcPort``'s interface.

    Args:
      name: the remote port, e.g. ``/icubSim/right_arm/rpc:i``.
      host, port: the name server.
      timeout: seconds for each reply (``yarp.Port.setTimeout``).
      client_name: the prefix of this side's port name (a counter makes it unique).

    Raises:
      YarpError: the remote port is not found or does not accept the connection.
    """

    def __init__(self, name: str, host: str, port: int, timeout: float = 2.0, client_name: str = CLIENT_NAME, **_):
        self._yarp = yarp = load(host, port)
        self.name, self.timeout, self.reconnects = name, float(timeout), 0
        self._abort = threading.Event()
        self.local = f"{client_name}/official/{next(_COUNT)}{name}"
        self.where = f"{name} (official YARP bindings, via the name server at {host}:{port})"
        self._port = yarp.Port()
        self._port.setTimeout(self.timeout)
        if not self._port.open(self.local):
            raise YarpError(f"{self.where}: could not open the local port {self.local}")
        if not yarp.Network.connect(self.local, name):
            self._port.close()
            raise YarpError(f"{self.where}: could not connect {self.local} to it (is it registered?)")

    def call(self, command: str) -> Reply:
        if self._abort.is_set():
            raise YarpError(f"{self.where}: interrupted; not sending {command!r}")
        yarp = self._yarp
        cmd, reply = yarp.Bottle(), yarp.Bottle()
        cmd.fromString(command)
        if not self._port.write(cmd, reply) or reply.size() == 0:
            raise YarpError(f"{self.where}: no reply to {command!r} within {self.timeout:g} s")
        return reply_of(reply)

    def interrupt(self) -> None:
        self._abort.set()
        self._port.interrupt()

    def close(self) -> None:
        self._port.close()
