"""Options declared once: a configuration dataclass's field carries its default, help and check.

:func:`option` declares a field; :func:`check_fields` runs every field's check (a
:class:`~experiments.errors.UserError` naming the first bad one, as its command-line option);
:func:`add_field_options` adds one ``argparse`` option per field (``--name-with-dashes``; a
boolean that defaults to True becomes ``--no-name``). So an option is written in one place, and
the command line, the checks and the defaults cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

from experiments.errors import UserError

__all__ = ["Check", "add_field_options", "check_fields", "int_at_least", "number", "one_of",
           "option"]

Check = Callable[[object], "str | None"]


# -- checks: each returns None for a good value, else what the value must be ------------------
def int_at_least(lo: int) -> Check:
    def check(v):
        ok = isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo
        return None if ok else f"an integer >= {lo}"
    return check


def number(lo: float, hi: float = math.inf, lo_open: bool = False,
            hi_open: bool = False) -> Check:
    def check(v):
        ok = (isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
              and math.isfinite(v) and (v > lo if lo_open else v >= lo)
              and (v < hi if hi_open else v <= hi))
        if ok:
            return None
        if hi == math.inf:
            return f"a finite number {'>' if lo_open else '>='} {lo:g}"
        return f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    return check


def one_of(choices: Sequence[str]) -> Check:
    def check(v):
        return None if v in choices else f"one of {', '.join(choices)}"
    return check


def _boolean(v):
    return None if isinstance(v, bool) else "True or False"


def option(default, help: str, check: Check | None = None, choices: Sequence[str] | None = None,
           cli: bool = True, metavar: str | None = None, parse: Callable | None = None,
           aliases: Sequence[str] = ()):
    """A configuration field: its default, help and check, declared once.

    Args:
        default: the default value.
        help: one line for ``--help`` (the default is appended).
        check: returns None for a good value, else what it must be; default: by ``choices``,
            or a boolean check for a boolean default.
        choices: the allowed strings (checked, and offered by ``--help``).
        cli: whether :func:`add_field_options` adds a command-line option for it.
        metavar: the option's placeholder in ``--help``.
        parse: turns the option's text into the value (default: the default's type).
        aliases: more flags for the same option (``"--other-name"``), for a name another
            command uses for the same thing.
    """
    if check is None and choices is not None:
        check = one_of(choices)
    if check is None and isinstance(default, bool):
        check = _boolean
    return dataclasses.field(default=default, metadata=dict(
        help=help, check=check, choices=None if choices is None else tuple(choices), cli=cli,
        metavar=metavar, parse=parse, aliases=tuple(aliases)))




def check_fields(config) -> None:
    """Run every field's check; raise :class:`UserError` naming the first bad field."""
    for f in dataclasses.fields(config):
        check = f.metadata.get("check")
        value = getattr(config, f.name)
        what = None if check is None else check(value)
        if what is not None:
            raise UserError(f"--{f.name.replace('_', '-')} must be {what}, got {value!r}")


def add_field_options(p, cls, exclude: Sequence[str] = (), defaults: dict | None = None) -> None:
    """One ``argparse`` option per field of dataclass ``cls`` declared with :func:`option`.

    Args:
        p: a parser or argument group.
        cls: the dataclass.
        exclude: fields to leave out.
        defaults: per-command defaults overriding the declared ones.
    """
    defaults = dict(defaults or {})
    base = cls()
    for f in dataclasses.fields(cls):
        md = f.metadata
        if "help" not in md or not md.get("cli", True) or f.name in exclude:
            continue
        default = defaults.get(f.name, getattr(base, f.name))
        flag = "--" + f.name.replace("_", "-")
        if isinstance(default, bool):
            if default:
                p.add_argument(f"--no-{f.name.replace('_', '-')}", dest=f.name,
                               action="store_false", help=f"turn off: {md['help']}")
            else:
                p.add_argument(flag, dest=f.name, action="store_true", help=md["help"])
            continue
        kw = dict(default=default, help=f"{md['help']} (default {default})")
        if md.get("choices"):
            kw["choices"] = list(md["choices"])
        elif md.get("parse") is not None:
            kw["type"] = md["parse"]
        elif default is not None:
            kw["type"] = type(default)
        if md.get("metavar"):
            kw["metavar"] = md["metavar"]
        p.add_argument(flag, *md.get("aliases", ()), dest=f.name, **kw)
