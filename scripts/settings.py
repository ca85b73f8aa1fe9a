"""Command-line options generated from a run's settings dataclass, so a default is typed only once.

A run's settings are one frozen dataclass (``DemoSpec``, ``TrainConfig``, ...). Its field
defaults are the ``full`` preset; a ``quick()`` classmethod (``small()`` where a field is named
``quick``), where there is one, is the ``quick`` preset (``--quick``). For every field, ``add_fields`` adds one option:

- ``int``, ``float``, ``str``: ``--name VALUE``; ``X | None`` also takes ``none`` (except for ``str``);
- ``bool``: ``--name`` / ``--no-name``;
- ``tuple[X, ...]`` and ``tuple[X, X]``: values separated by spaces or commas (``--counts 1 5 10``,
  ``--counts 1,5,10``; a negative first value: ``--x-mm=-300,200`` or ``--x-mm -300 200``).

The option is ``--`` plus the field name with ``-`` for ``_``, unless the field's metadata says
``flag``; its help is the metadata's ``help`` or the field's entry in the class docstring's
``Attributes:`` section, followed by the default of each preset. Metadata ``choices`` and
``metavar`` pass through to argparse; ``cli: False`` leaves a field off the command line.

``from_args`` builds the settings in three layers: the preset (``--quick`` or not), then the file
of ``--config FILE`` (the settings recorded in a run's metrics JSON, or a plain settings JSON),
then the options given explicitly on the command line. A default never overrides a file.

Why not ``tyro``: the CLI keeps its argparse parser (subcommands that are thin modules, hand-made
options such as ``--out`` beside the generated ones, tests that walk the parser), the types in
use are few, and a hundred lines of argparse add no dependency.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import types
import typing
from pathlib import Path
from typing import Any

from oneshot.errors import InputError

GIVEN = "_settings_given"
"""Attribute of the parsed namespace: the dests of the generated options given explicitly."""

CLASSES = "_settings_classes"
"""Attribute of the parsed namespace: the settings classes of the command (``add_config``); the
fields of a plain settings file are shared out among them."""


# -- types ---------------------------------------------------------------------------------------

def _optional(tp) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], len(args) < len(typing.get_args(tp))
    return tp, False


def _tuple_shape(tp) -> tuple[Any, int | None] | None:
    """(element type, length or None for any length) of a tuple type, None for other types."""
    if typing.get_origin(tp) is not tuple:
        return None
    args = typing.get_args(tp)
    if len(args) == 2 and args[1] is Ellipsis:
        return args[0], None
    if args and all(a == args[0] for a in args):
        return args[0], len(args)
    raise TypeError(f"unsupported tuple type {tp}")


_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
_PLURALS = {bool: "true/false values", int: "integers", float: "numbers", str: "strings"}


def type_name(tp) -> str:
    """What a JSON value of type ``tp`` must be, in words ("a list of 2 numbers or null")."""
    inner, none = _optional(tp)
    shape = _tuple_shape(inner)
    if shape:
        elem, n = shape
        name = f"a list of {f'{n} ' if n else ''}{_PLURALS.get(elem, type_name(elem))}"
    else:
        name = _NAMES.get(inner, getattr(inner, "__name__", str(inner)))
    return f"{name} or null" if none else name


def _from_json(tp, value, where: str):
    inner, none = _optional(tp)
    if value is None and none:
        return None
    shape = _tuple_shape(inner)
    ok = False
    if shape and isinstance(value, (list, tuple)) and (shape[1] is None or len(value) == shape[1]):
        return tuple(_from_json(shape[0], v, f"{where}[{i}]") for i, v in enumerate(value))
    if inner is bool:
        ok = isinstance(value, bool)
    elif inner is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif inner is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif inner is str:
        ok = isinstance(value, str)
    if not ok:
        shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
        raise InputError(f"{where} = {shown}: expected {type_name(tp)}")
    return value


def _from_text(tp, tokens):
    """The value of a generated option from its command-line string(s); ValueError if malformed."""
    inner, none = _optional(tp)
    shape = _tuple_shape(inner)
    if shape:
        elem, n = shape
        tokens = [tokens] if isinstance(tokens, str) else tokens
        parts = [p for t in tokens for p in t.split(",") if p.strip()]
        if n is not None and len(parts) != n:
            raise ValueError(f"expected {n} values, got {len(parts)} ({' '.join(tokens)!r})")
        if not parts:
            raise ValueError("expected at least one value")
        return tuple(_from_text(elem, p) for p in parts)
    text = tokens.strip()
    if none and inner is not str and text.lower() == "none":
        return None
    try:
        return inner(text)
    except ValueError:
        raise ValueError(f"expected {type_name(inner)}, got {text!r}") from None


def render(value) -> str:
    """A value as one writes it on the command line."""
    if isinstance(value, (tuple, list)):
        return ",".join(render(v) for v in value)
    if value is None:
        return "none"
    if isinstance(value, float):
        short = f"{value:g}"
        return short if float(short) == value else repr(value)
    return str(value)


# -- help text -----------------------------------------------------------------------------------

def docstring_attributes(cls) -> dict[str, str]:
    """{name: text} of the ``Attributes:`` section of a class docstring (Google style)."""
    doc = cls.__doc__ or ""
    lines = doc.expandtabs().splitlines()
    out: dict[str, str] = {}
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return out
    indent, name = None, None
    for line in lines[start + 1:]:
        if not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        indent = depth if indent is None else indent
        if depth < indent:
            break
        m = re.match(r"(\w+)(?:\s*\([^)]*\))?:\s*(.*)", line.strip())
        if depth == indent and m:
            name = m.group(1)
            out[name] = m.group(2)
        elif name is not None:
            out[name] += " " + line.strip()
    return out


def field_help(cls, f: dataclasses.Field) -> str | None:
    """The field's help: its metadata's, else its entry in the docstring of ``cls`` or of the first
    base class that documents it (a preset subclass documents only its own new fields)."""
    text = f.metadata.get("help")
    for klass in cls.__mro__:
        if text:
            break
        text = docstring_attributes(klass).get(f.name) if klass.__doc__ else None
    return text.replace("``", "") if text else text


def cli_fields(cls) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.metadata.get("cli", True)]


def flag(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


# -- presets -------------------------------------------------------------------------------------

QUICK = ("quick", "small")
"""Names of the classmethod that makes a class's quick preset, first found wins (``small`` where a
field is named ``quick``, as in ``GradientsConfig``)."""


def _quick_method(cls):
    for name in QUICK:
        method = getattr(cls, name, None)
        if callable(method):
            return method
    return None


def has_quick(cls) -> bool:
    return _quick_method(cls) is not None


def preset(cls, name: str = "full"):
    """The named preset of a settings class: ``full`` (the field defaults) or ``quick``."""
    if name == "full":
        return cls()
    if name == "quick" and has_quick(cls):
        return _quick_method(cls)()
    raise ValueError(f"{cls.__name__} has no preset {name!r}")


# -- the parser ----------------------------------------------------------------------------------

class _Setting(argparse.Action):
    """Stores a generated option's value (converted by the field's type) and notes it was given."""

    def __init__(self, option_strings, dest, field_type=None, **kwargs):
        self.field_type = field_type
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        if self.nargs == 0:
            value = not option_string.startswith("--no-")
        else:
            try:
                value = _from_text(self.field_type, values)
            except ValueError as e:
                raise argparse.ArgumentError(self, str(e)) from None
        setattr(namespace, self.dest, value)
        setattr(namespace, GIVEN, set(getattr(namespace, GIVEN, ())) | {self.dest})


def add_fields(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> None:
    """One option per field of the settings dataclass ``cls`` (see the module docstring)."""
    hints = typing.get_type_hints(cls)
    full = preset(cls, "full")
    quick = preset(cls, "quick") if has_quick(cls) else None
    for f in cli_fields(cls):
        if f.name in skip:
            continue
        text = field_help(cls, f)
        if not text:
            raise TypeError(f"{cls.__name__}.{f.name}: no help (metadata 'help' or a docstring entry)")
        tp = hints[f.name]
        default = getattr(full, f.name)
        inner, _ = _optional(tp)
        name = flag(f)
        shown = (lambda v: name if v else "--no-" + name[2:]) if inner is bool else render
        text = f"{text.rstrip('.')} (default: {shown(default)}"
        if quick is not None and getattr(quick, f.name) != default:
            text += f"; with --quick: {shown(getattr(quick, f.name))}"
        kwargs: dict[str, Any] = {"help": text.replace("%", "%%") + ")", "default": default,
                                  "dest": f.name, "field_type": tp}
        if inner is bool:
            parser.add_argument(name, "--no-" + name[2:], nargs=0, action=_Setting, **kwargs)
            continue
        shape = _tuple_shape(inner)
        if shape:  # usage "A [B ...]": argparse's form of nargs="+" with a pair of names
            metavar = f.metadata.get("metavar", "N" if shape[0] in (int, float) else "V")
            kwargs.update(nargs="+", metavar=(metavar, metavar) if isinstance(metavar, str) else tuple(metavar))
        elif "metavar" in f.metadata or "choices" not in f.metadata:
            kwargs["metavar"] = f.metadata.get("metavar", {int: "N", float: "X"}.get(inner, f.name.upper()))
        if "choices" in f.metadata:
            kwargs["choices"] = tuple(f.metadata["choices"])
        parser.add_argument(name, action=_Setting, **kwargs)


def add_config(parser: argparse.ArgumentParser, *classes) -> None:
    """``--config FILE``: start from the settings recorded in a run's JSON (or a settings JSON)."""
    names = ", ".join(c.__name__ for c in classes)
    parser.set_defaults(**{CLASSES: classes})
    parser.add_argument("--config", default=None, metavar="FILE.json",
                        help=f"re-run with the {names} settings of this file: the \"run\" block of a "
                             "metrics JSON a run wrote, or a JSON object of settings fields; options "
                             "given on the command line override it (default: none, the preset)")


def add_command(sub, name: str, cls, func, *, help: str, description: str, quick: str | None, out: str):
    """A subcommand whose settings are ``cls``: ``--quick`` (when ``quick`` says what it is),
    ``--config``, one option a field, ``--out`` (default ``out``); returns the parser."""
    p = sub.add_parser(name, help=help, description=description)
    if quick is not None:
        add_quick(p, quick)
    add_config(p, cls)
    add_fields(p, cls)
    p.add_argument("--out", default=out, help="output folder (default: %(default)s)")
    p.set_defaults(func=func)
    return p


def add_quick(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--quick", action="store_true",
                        help=f"the quick preset: {what} (default: off, the full preset)")


def from_args(cls, args: argparse.Namespace, base=None):
    """Settings of ``cls``: preset (``--quick``), then ``--config FILE``, then explicit options;
    a ``base`` given stands for the first two."""
    if base is None:
        base = preset(cls, "quick" if getattr(args, "quick", False) and has_quick(cls) else "full")
        if getattr(args, "config", None):
            base = load_settings(cls, args.config, base, getattr(args, CLASSES, ()))
    given = getattr(args, GIVEN, set())
    changes = {f.name: getattr(args, f.name) for f in cli_fields(cls) if f.name in given}
    return dataclasses.replace(base, **changes)


def require_positive(cfg, *names: str) -> None:
    """InputError naming the option when one of the integer fields ``names`` of ``cfg`` is < 1
    (None, where the field allows it, passes)."""
    by_name = {f.name: f for f in dataclasses.fields(cfg)}
    for name in names:
        value = getattr(cfg, name)
        values = value if isinstance(value, tuple) else (value,)
        if any(v is not None and v < 1 for v in values):
            raise InputError(f"{flag(by_name[name])} must be >= 1, got {render(value)}")


# -- settings files ------------------------------------------------------------------------------

def read_sections(path: str | Path) -> dict[str, Any] | None:
    """The settings sections ({class name: fields}) of a run's JSON, or None for a plain settings
    file (the object itself). A dataset ``.npz`` is read through its ``meta_json``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--config {path}: no such file (expected a run's metrics JSON or a settings JSON)")
    try:
        if path.suffix == ".npz":
            import numpy as np

            with np.load(path, allow_pickle=False) as f:
                data = json.loads(str(f["meta_json"]))
        else:
            data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"{path}: cannot read settings from it ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object of settings, got a {type(data).__name__}")
    run = data.get("run")
    if isinstance(run, dict) and isinstance(run.get("settings"), dict):
        return {"": data, **run["settings"]}
    return {"": data, None: data}


def from_dict(cls, values: dict, source: str, base=None):
    """``base`` (default ``cls()``) with the fields in ``values`` (JSON values), type-checked."""
    if not isinstance(values, dict):
        raise InputError(f"{source}: {cls.__name__} settings must be a JSON object, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    changes = {}
    for key, value in values.items():
        if key not in names:
            raise InputError(f"{source}: unknown field {key!r} of {cls.__name__}; expected one of {', '.join(names)}")
        changes[key] = _from_json(hints[key], value, f"{source}: field {key!r}")
    try:
        return dataclasses.replace(cls() if base is None else base, **changes)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None


def load_settings(cls, path: str | Path, base=None, siblings: tuple = ()):
    """The ``cls`` settings of a file: its run block's section for ``cls`` or, for a plain settings
    JSON, the whole object (less the fields of the ``siblings``, the command's other settings
    classes); fields it does not give stay as in ``base``."""
    sections = read_sections(path)
    if None in sections:
        values = dict(sections[None])
        own = {f.name for f in dataclasses.fields(cls)}
        for other in siblings:
            for f in dataclasses.fields(other):
                if f.name not in own:
                    values.pop(f.name, None)
        return from_dict(cls, values, str(path), base)
    if cls.__name__ not in sections:
        have = ", ".join(k for k in sections if k) or "none"
        raise InputError(f"{path}: its run block holds no {cls.__name__} settings (it holds: {have})")
    return from_dict(cls, sections[cls.__name__], f"{path}: {cls.__name__}", base)
