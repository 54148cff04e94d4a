"""Read and write ROS ``map_server`` maps (a YAML file and its PGM/PNG image).

A map is a YAML file such as::

    image: office.pgm          # relative to the YAML file (or absolute)
    resolution: 0.02           # a.u. per cell, > 0
    origin: [0.0, 0.0, 0.0]    # pose of the lower-left pixel's corner: x, y, yaw
    negate: 0                  # 0: white = free; 1: black = free
    occupied_thresh: 0.65      # p > occupied_thresh -> occupied
    free_thresh: 0.196         # p < free_thresh -> free
    mode: trinary              # optional: trinary (default), scale or raw

Each pixel value ``v`` (channels averaged) gives ``p = (255 - v) / 255`` (``v / 255`` when
``negate`` is 1), as ``map_server`` does. In memory a map is an :class:`OccupancyMap` whose
``occupancy`` array follows the project's grid convention (row 0 = lowest y; the image is
flipped only here, at file I/O) and holds:

* ``trinary``: 1.0 (occupied), 0.0 (free) or NaN (unknown: between the thresholds);
* ``scale``: ``p`` itself in [0, 1] (NaN where an alpha channel is transparent); the
  thresholds then only classify cells (:meth:`OccupancyMap.occupied_mask`). This differs from
  ``map_server``'s 0..100 cost scaling on purpose: a probability round-trips through a file;
* ``raw``: ``v / 100`` for ``v <= 100``, NaN above.

Rotated maps (``origin`` yaw != 0) are rejected with a clear error: ``map_server`` itself
ignores the yaw in most versions, so such a file is ambiguous.

Every problem with a file raises :class:`experiments.errors.UserError` with a one-line message
naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import cv2
import numpy as np
import yaml

from experiments.errors import UserError
from experiments.io.text import read_text

__all__ = ["REQUIRED_FIELDS", "OccupancyMap", "load_map", "save_map"]

REQUIRED_FIELDS = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
MODES = ("trinary", "scale", "raw")

# map_saver's pixel values for trinary maps.
_PIX_OCCUPIED, _PIX_FREE, _PIX_UNKNOWN = 0, 254, 205


@dataclasses.dataclass(frozen=True, eq=False)
class OccupancyMap:
    """An occupancy raster with its geometry.

    Attributes:
        occupancy: ``(H, W)`` float64, row 0 = lowest y (see the module docstring for the
            values per mode; NaN = unknown).
        resolution: cell side in a.u. (> 0).
        origin: ``(x, y, yaw)`` of the lower-left corner of cell ``[0, 0]``; yaw is 0.
        mode: ``"trinary"``, ``"scale"`` or ``"raw"``.
        occupied_thresh: cells with ``occupancy > occupied_thresh`` are occupied.
        free_thresh: cells with ``occupancy < free_thresh`` are free.
        source: the YAML file it came from (``None`` if built in memory).
    """

    occupancy: np.ndarray
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mode: str = "trinary"
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    source: str | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupancy.shape

    def occupied_mask(self, unknown_as_occupied: bool = True) -> np.ndarray:
        """``(H, W)`` bool: occupied cells (and unknown ones, by default)."""
        occ = np.nan_to_num(self.occupancy, nan=-1.0) > self.occupied_thresh
        if unknown_as_occupied:
            occ |= np.isnan(self.occupancy)
        return occ

    def free_mask(self) -> np.ndarray:
        """``(H, W)`` bool: free cells (known and below ``free_thresh``)."""
        return np.nan_to_num(self.occupancy, nan=2.0) < self.free_thresh

    def unknown_mask(self) -> np.ndarray:
        """``(H, W)`` bool: unknown cells (NaN)."""
        return np.isnan(self.occupancy)

    def equals(self, other: OccupancyMap, atol: float = 0.0) -> bool:
        """Same geometry, mode, thresholds and occupancy (NaN equal to NaN; ``atol`` on values)."""
        return (
            self.shape == other.shape
            and self.resolution == other.resolution
            and tuple(self.origin) == tuple(other.origin)
            and self.mode == other.mode
            and self.occupied_thresh == other.occupied_thresh
            and self.free_thresh == other.free_thresh
            and bool(np.all(np.isnan(self.occupancy) == np.isnan(other.occupancy)))
            and bool(np.allclose(np.nan_to_num(self.occupancy), np.nan_to_num(other.occupancy),
                                 rtol=0.0, atol=atol))
        )


def _number(path, data, key, integer=False):
    value = data[key]
    if isinstance(value, bool) and not integer:
        raise UserError(f"{path}: field '{key}' must be a number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{path}: field '{key}' must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise UserError(f"{path}: field '{key}' must be finite, got {value!r}")
    return out


def load_map(yaml_path) -> OccupancyMap:
    """Read a ROS ``map_server`` map.

    Args:
        yaml_path: path of the YAML file.

    Returns:
        The :class:`OccupancyMap` (occupancy ``(H, W)`` float64, row 0 = lowest y).

    Raises:
        UserError: ``"<file>: <problem>"`` for a missing/unreadable file, bad YAML, a missing
            field, a bad value (resolution <= 0, thresholds outside [0, 1] or not ordered,
            nonzero yaw, unknown mode) or an image that does not load.
    """
    path = Path(yaml_path)
    text = read_text(path, "map file")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "syntax error"
        raise UserError(f"{path}: not valid YAML ({first})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a YAML mapping with fields {', '.join(REQUIRED_FIELDS)}")
    missing = [k for k in REQUIRED_FIELDS if k not in data]
    if missing:
        raise UserError(f"{path}: missing field(s) {', '.join(missing)}")

    resolution = _number(path, data, "resolution")
    if resolution <= 0:
        raise UserError(f"{path}: resolution must be > 0, got {data['resolution']!r}")
    origin = data["origin"]
    if not isinstance(origin, (list, tuple)) or len(origin) != 3:
        raise UserError(f"{path}: origin must be a list [x, y, yaw], got {origin!r}")
    try:
        origin = tuple(float(v) for v in origin)
    except (TypeError, ValueError):
        raise UserError(f"{path}: origin must be three numbers, got {data['origin']!r}") from None
    if not all(math.isfinite(v) for v in origin):
        raise UserError(f"{path}: origin must be finite, got {data['origin']!r}")
    if abs(origin[2]) > 1e-12:
        raise UserError(f"{path}: origin yaw must be 0 (rotated maps are not supported), "
                        f"got {origin[2]}")
    origin = (origin[0], origin[1], 0.0)
    negate = data["negate"]
    if isinstance(negate, str) or negate not in (0, 1):
        raise UserError(f"{path}: negate must be 0 or 1, got {negate!r}")
    occ_t = _number(path, data, "occupied_thresh")
    free_t = _number(path, data, "free_thresh")
    if not (0.0 <= free_t <= 1.0 and 0.0 <= occ_t <= 1.0):
        raise UserError(f"{path}: occupied_thresh and free_thresh must lie in [0, 1], "
                        f"got {occ_t} and {free_t}")
    if not free_t < occ_t:
        raise UserError(f"{path}: free_thresh ({free_t}) must be below occupied_thresh ({occ_t})")
    mode = data.get("mode", "trinary")
    if mode not in MODES:
        raise UserError(f"{path}: mode must be one of {', '.join(MODES)}, got {mode!r}")
    image = data["image"]
    if not isinstance(image, str) or not image:
        raise UserError(f"{path}: field 'image' must be a file name, got {image!r}")
    image_path = Path(image) if os.path.isabs(image) else path.parent / image
    if not image_path.is_file():
        raise UserError(f"{path}: image file {image_path} not found")
    img = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise UserError(f"{path}: image file {image_path} could not be loaded as an image")

    occupancy = _pixels_to_occupancy(img, bool(negate), mode, occ_t, free_t)
    return OccupancyMap(occupancy=occupancy, resolution=resolution, origin=origin, mode=mode,
                        occupied_thresh=occ_t, free_thresh=free_t, source=str(path))


def _pixels_to_occupancy(img, negate, mode, occ_t, free_t):
    """Image ``(rows, cols[, channels])`` (row 0 = top) -> occupancy (row 0 = lowest y)."""
    if img.dtype == np.uint16:
        scale = 65535.0
    elif img.dtype == np.uint8:
        scale = 255.0
    else:
        scale = float(np.iinfo(img.dtype).max) if np.issubdtype(img.dtype, np.integer) else 1.0
    alpha = None
    if img.ndim == 3:
        if img.shape[2] == 4:
            alpha = img[..., 3].astype(np.float64) / scale
            img = img[..., :3]
        value = img.astype(np.float64).mean(axis=2)
    else:
        value = img.astype(np.float64)
    value = value[::-1]  # image row 0 is the top (highest y)
    if alpha is not None:
        alpha = alpha[::-1]
    if mode == "raw":
        raw = value * (255.0 / scale)
        occ = np.where(raw <= 100.0, raw / 100.0, np.nan)
        return np.ascontiguousarray(occ)
    p = value / scale if negate else (scale - value) / scale
    if mode == "trinary":
        occ = np.full(p.shape, np.nan)
        occ[p > occ_t] = 1.0
        occ[p < free_t] = 0.0
    else:  # scale
        occ = p.copy()
        if alpha is not None:
            occ[alpha < 1.0] = np.nan
    return np.ascontiguousarray(occ)


def save_map(path_stem_or_yaml, occupancy, resolution, origin=(0.0, 0.0, 0.0),
             mode: str = "trinary", occupied_thresh: float = 0.65,
             free_thresh: float = 0.196) -> Path:
    """Write a ROS ``map_server`` map: ``<stem>.yaml`` and ``<stem>.pgm`` (8-bit, P5).

    Args:
        path_stem_or_yaml: ``dir/name`` or ``dir/name.yaml``; the image is ``dir/name.pgm``
            and the YAML refers to it by its bare name.
        occupancy: ``(H, W)``, row 0 = lowest y: bool (True = occupied) or float
            probabilities in [0, 1] with NaN for unknown.
        resolution: cell side (> 0).
        origin: ``(x, y)`` or ``(x, y, yaw)`` with yaw 0.
        mode: ``"trinary"`` writes map_saver's values (0 occupied, 254 free, 205 unknown,
            cells classified with the thresholds); ``"scale"`` writes
            ``round(255 * (1 - p))`` (unknown as 205 is not representable: NaN is rejected).
        occupied_thresh, free_thresh: written to the YAML (and used to classify in trinary).

    Returns:
        The path of the YAML file.

    Raises:
        ValueError: on a bad array, resolution, origin or mode.
    """
    occ = np.asarray(occupancy)
    if occ.ndim != 2 or occ.size == 0:
        raise ValueError(f"occupancy must be a non-empty (H, W) array, got shape {occ.shape}")
    if not (float(resolution) > 0 and math.isfinite(float(resolution))):
        raise ValueError(f"resolution must be > 0, got {resolution}")
    origin = tuple(float(v) for v in origin)
    if len(origin) == 2:
        origin = origin + (0.0,)
    if len(origin) != 3 or origin[2] != 0.0:
        raise ValueError(f"origin must be (x, y[, 0]), got {origin}")
    if mode not in ("trinary", "scale"):
        raise ValueError(f"save_map mode must be 'trinary' or 'scale', got {mode!r}")
    if not 0.0 <= free_thresh < occupied_thresh <= 1.0:
        raise ValueError(f"need 0 <= free_thresh < occupied_thresh <= 1, got "
                         f"{free_thresh}, {occupied_thresh}")
    if occ.dtype == bool:
        p = occ.astype(np.float64)
    else:
        p = occ.astype(np.float64)
        finite = p[np.isfinite(p)]
        if np.any(np.isinf(p)) or np.any((finite < 0) | (finite > 1)):
            raise ValueError("occupancy values must lie in [0, 1] (NaN for unknown)")
    if mode == "trinary":
        pix = np.full(p.shape, _PIX_UNKNOWN, dtype=np.uint8)
        pix[np.nan_to_num(p, nan=-1.0) > occupied_thresh] = _PIX_OCCUPIED
        pix[np.nan_to_num(p, nan=2.0) < free_thresh] = _PIX_FREE
    else:
        if np.any(np.isnan(p)):
            raise ValueError("scale mode cannot store unknown (NaN) cells; use trinary")
        pix = np.rint(255.0 * (1.0 - p)).astype(np.uint8)

    stem = Path(path_stem_or_yaml)
    if stem.suffix in (".yaml", ".yml", ".pgm"):
        stem = stem.with_suffix("")
    stem.parent.mkdir(parents=True, exist_ok=True)
    yaml_path = stem.with_suffix(".yaml")
    pgm_path = stem.with_suffix(".pgm")
    rows, cols = pix.shape
    with open(pgm_path, "wb") as f:
        f.write(f"P5\n{cols} {rows}\n255\n".encode("ascii"))
        f.write(np.ascontiguousarray(pix[::-1]).tobytes())
    lines = [
        f"image: {pgm_path.name}",
        f"resolution: {float(resolution)!r}",
        f"origin: [{origin[0]!r}, {origin[1]!r}, 0.0]",
        "negate: 0",
        f"occupied_thresh: {float(occupied_thresh)!r}",
        f"free_thresh: {float(free_thresh)!r}",
        f"mode: {mode}",
    ]
    yaml_path.write_text("\n".join(lines) + "\n")
    return yaml_path
