"""The ``oneshot`` command: one subcommand per capability, each a thin module in ``scripts/``.

A subcommand module defines ``add_parser(subparsers)``, which registers its arguments and sets
``func`` to a callable taking the parsed namespace. A run's options are generated from its settings
dataclass (``scripts.settings``), so building the parser imports the modules that define them (JAX
among them); the work's own imports stay inside ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading

import oneshot
from oneshot.errors import InputError

# Module names under scripts/, in the order ``oneshot --help`` lists them.
COMMANDS = [
    "cmd_demo",
    "cmd_benchmark",
    "cmd_trials",
    "cmd_gradients",
    "cmd_protocol",
    "cmd_robot",
    "cmd_dataset",
    "cmd_features",
    "cmd_train_vae",
    "cmd_world",
    "cmd_play",
    "cmd_teach",
    "cmd_answer",
    "cmd_memory",
    "cmd_pose_eval",
    "cmd_mirror",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oneshot",
        description="One-shot imitation of arm poses on the iCub through an attention memory.",
    )
    parser.add_argument("--version", action="version", version=f"oneshot {oneshot.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"scripts.{name}").add_parser(sub)
    return parser


def _terminate(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    # SIGTERM (a job scheduler, `kill`) ends a command like Ctrl-C: its cleanup runs (play saves its
    # memory, temporary files are removed); only SIGKILL leaves no chance to
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
    # Headless rendering unless the user chose otherwise: set before the parser's imports, since
    # mujoco picks its OpenGL backend once, when it is first imported
    os.environ.setdefault("MUJOCO_GL", "egl")
    # compiled programs persist between runs (ONESHOT_COMPILATION_CACHE=0 turns it off); switched on
    # before any JAX computation, which is when JAX reads the setting
    from oneshot import compilation

    compilation.enable()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except InputError as e:
        print(f"oneshot {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"oneshot {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
