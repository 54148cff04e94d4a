"""Model parameters as JSON files (what ``jaxslam calibrate`` writes, ``--params`` reads).

The file is one JSON object whose keys are :class:`jaxslam.spec.Params` fields: numbers, and
a list of four numbers for ``motion_noise``. Missing fields take their defaults
(:func:`jaxslam.spec.default_params`); extra top-level keys starting with ``_`` (for example
``_calibration``: how the values were obtained) are ignored.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from experiments.errors import UserError
from jaxslam.spec import Params, default_params

__all__ = ["load_params_json", "params_to_dict", "save_params_json"]


def params_to_dict(params: Params) -> dict:
    """Plain-Python dict of a :class:`Params` (floats; ``motion_noise`` a list)."""
    out = {}
    for k, v in params._asdict().items():
        a = np.asarray(v, dtype=np.float64)
        out[k] = [float(x) for x in a.reshape(-1)] if a.ndim else float(a)
    return out


def save_params_json(path, params: Params, extra: dict | None = None) -> Path:
    """Write ``params`` as JSON; ``extra`` keys are stored with a leading ``_``.

    Args:
        path: output file.
        params: the parameters.
        extra: optional metadata, e.g. ``{"calibration": {...}}`` -> ``"_calibration"``.

    Returns:
        The written path.
    """
    path = Path(path)
    data = params_to_dict(params)
    for k, v in (extra or {}).items():
        data[f"_{k}"] = v
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def load_params_json(path) -> Params:
    """Read a parameter file written by :func:`save_params_json` (or by hand).

    Raises:
        UserError: ``"<file>: ..."`` for a missing or unreadable file, JSON that is not an
            object, an unknown field, a value that is not a number (or not four numbers for
            ``motion_noise``), or a value outside its domain (``P_d`` in (0, 1), spreads > 0).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: parameter file not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not a readable JSON parameter file ({exc})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object of parameters, got "
                        f"{type(data).__name__}")
    fields = set(Params._fields)
    values = {}
    for k, v in data.items():
        if k.startswith("_"):
            continue
        if k not in fields:
            raise UserError(f"{path}: unknown parameter {k!r}; known: {sorted(fields)}")
        if k == "motion_noise":
            ok = (isinstance(v, list) and len(v) == 4
                  and all(_is_number(x) for x in v))
            if not ok:
                raise UserError(f"{path}: motion_noise must be a list of 4 numbers, got {v!r}")
        elif not _is_number(v):
            raise UserError(f"{path}: parameter {k} must be a number, got {v!r}")
        values[k] = v
    try:
        return default_params(**values)
    except ValueError as exc:
        raise UserError(f"{path}: {exc}") from None


def _is_number(x) -> bool:
    return (isinstance(x, (int, float)) and not isinstance(x, bool)
            and math.isfinite(float(x)))
