"""Reading the small text files users hand the commands (maps' YAML, routes, trajectories,
relations): the file's text, and one line's numbers, each with a one-line :class:`UserError`."""

from __future__ import annotations

import math
from pathlib import Path

from experiments.errors import UserError


def read_text(path, what: str) -> str:
    """The text of ``path``; ``what`` names the file in the error (``"route file"``).

    Raises:
        UserError: ``"<path>: <what> not found"`` or ``"<path>: cannot read <what> (...)"``.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: {what} not found")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read {what} ({exc})") from None


def finite_numbers(tokens, count: int) -> list[float] | None:
    """The ``count`` tokens as finite floats, or ``None`` if they are not exactly that (the
    caller names the line and the format it expected)."""
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        return None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        return None
    return values
