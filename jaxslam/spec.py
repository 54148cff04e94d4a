"""Static specifications and the shape glossary, the vocabulary every other module imports
together: the glossary and conventions below define the shapes and frames that
:class:`GridSpec`, :class:`SensorSpec`, :class:`FilterSpec` and :class:`Params` are written
in. The traced :class:`Params` live in :mod:`jaxslam.params` and are re-exported here, so
``from jaxslam.spec import Params, default_params`` keeps working.

Shape glossary (used in every docstring of the library):

    S   particles
    B   sensor beams (450 by default)
    M   padded returns per scan (B plus a clutter allowance); a mask marks the real ones
    H,W cells of the occupancy grid (rows along +y, columns along +x)
    J   hypothetical scans (measurement draws) per evaluated step
    K   candidate actions (paths)
    L   controls per candidate path
    T   time steps of a log

Conventions:

* A pose is ``[x, y, phi]`` (``(..., 3)``), phi in radians.
* A control is ``u = [d, dphi]`` (``(..., 2)``): turn ``dphi / 2``, move ``d``, turn ``dphi / 2``.
* A grid array has shape ``(H, W)``; cell ``[i, j]`` has its centre at
  ``x = origin_x + (j + 0.5) * resolution``, ``y = origin_y + (i + 0.5) * resolution``.
  Row 0 is the lowest ``y`` (images are flipped on input/output only).
* A scan is a :class:`Scan` of padded ``(M,)`` arrays: range, bearing (relative to the
  robot heading, in (-pi, pi]) and a validity mask.

Static specs (shapes, counts, geometry) are frozen dataclasses registered as pytrees with no
leaves, so they can be closed over or passed to ``jit`` without recompiling for equal values.
Tunable numbers live in :class:`Params`, a NamedTuple of arrays: changing them never
recompiles, ``vmap`` can sweep them and gradients reach them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.params import MOTION_NOISE_DEFAULT, Params, default_params, validate_params

__all__ = [
    "GridSpec",
    "SensorSpec",
    "FilterSpec",
    "Params",
    "Scan",
    "compact_scan",
    "default_params",
    "MOTION_NOISE_DEFAULT",
    "validate_params",
    "REFINE_METHODS",
    "MOTION_MODELS",
    "ISLAND_WEIGHTS",
    "PROPOSALS",
    "LIKELIHOOD_OCCUPANCY",
]


def _array_module(*arrays):
    """``jax.numpy`` when any input is a JAX array (a tracer included), else NumPy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def _static_pytree(cls):
    """Register a frozen dataclass as a pytree with no leaves (all fields static)."""
    jax.tree_util.register_pytree_node(
        cls,
        lambda obj: ((), obj),
        lambda aux, _: aux,
    )
    return cls


@_static_pytree
@dataclasses.dataclass(frozen=True)
class GridSpec:
    """Geometry of an occupancy grid.

    Attributes:
        height: H, number of rows (along +y).
        width: W, number of columns (along +x).
        resolution: cell side length in a.u. (the note: 0.02).
        origin_x: x of the grid's lower-left corner.
        origin_y: y of the grid's lower-left corner.
    """

    height: int
    width: int
    resolution: float = 0.02
    origin_x: float = 0.0
    origin_y: float = 0.0

    def __post_init__(self):
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"grid shape must be positive, got {self.height} x {self.width}")
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise ValueError(f"grid resolution must be > 0, got {self.resolution}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def n_cells(self) -> int:
        return self.height * self.width

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates ``(xs (W,), ys (H,))`` as float64 NumPy arrays."""
        xs = self.origin_x + (np.arange(self.width) + 0.5) * self.resolution
        ys = self.origin_y + (np.arange(self.height) + 0.5) * self.resolution
        return xs, ys

    def world_to_cell(self, x, y):
        """Continuous cell coordinates ``(col, row)`` of a point (cell centres at integers)."""
        col = (x - self.origin_x) / self.resolution - 0.5
        row = (y - self.origin_y) / self.resolution - 0.5
        return col, row

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x0, x1, y0, y1)`` of the grid, as matplotlib's ``imshow`` takes it."""
        return (self.origin_x, self.origin_x + self.width * self.resolution,
                self.origin_y, self.origin_y + self.height * self.resolution)

    def cell_of(self, x, y):
        """Integer ``(row, col)`` of the cell holding each point (``floor``; may lie outside).

        Args:
            x, y: map-frame coordinates, any (equal) shape; JAX arrays (traced or not) give
                JAX results, anything else NumPy.

        Returns:
            ``(row, col)`` int32 arrays of the inputs' shape. Test them with :meth:`contains`.
        """
        xp = _array_module(x, y)
        col = xp.floor((x - self.origin_x) / self.resolution).astype(xp.int32)
        row = xp.floor((y - self.origin_y) / self.resolution).astype(xp.int32)
        return row, col

    def cell_centre(self, row, col):
        """Map-frame ``(x, y)`` of the centres of cells ``(row, col)`` (integer arrays).

        float32 for JAX inputs (the filter's precision), float64 for NumPy ones.
        """
        xp = _array_module(row, col)
        ft = xp.float32 if xp is jnp else xp.float64
        return (self.origin_x + (xp.asarray(col).astype(ft) + 0.5) * self.resolution,
                self.origin_y + (xp.asarray(row).astype(ft) + 0.5) * self.resolution)

    def cell_offset(self, row, col, x0, y0):
        """``(dx, dy)``: the centres of cells ``(row, col)`` less the point ``(x0, y0)``.

        The same values as :meth:`cell_centre` minus the point, computed one coordinate at a
        time (the order the compiled callers were measured with).
        """
        xp = _array_module(row, col)
        ft = xp.float32 if xp is jnp else xp.float64
        dx = self.origin_x + (xp.asarray(col).astype(ft) + 0.5) * self.resolution - x0
        dy = self.origin_y + (xp.asarray(row).astype(ft) + 0.5) * self.resolution - y0
        return dx, dy

    def contains(self, row, col):
        """Whether cells ``(row, col)`` lie in the grid, bool of their shape."""
        return (col >= 0) & (col < self.width) & (row >= 0) & (row < self.height)

    def flat_index(self, row, col):
        """Row-major flat index ``row * W + col`` of cells (in the grid: see :meth:`contains`)."""
        return row * self.width + col

    def unflatten(self, flat):
        """``(row, col)`` of row-major flat cell indices (the inverse of :meth:`flat_index`)."""
        return flat // self.width, flat % self.width

    @staticmethod
    def centred(extent_x: tuple[float, float], extent_y: tuple[float, float],
                resolution: float = 0.02, margin: float = 0.2) -> "GridSpec":
        """Smallest grid covering ``[x0, x1] x [y0, y1]`` plus a margin, on cell boundaries."""
        x0, x1 = extent_x
        y0, y1 = extent_y
        ox = math.floor((x0 - margin) / resolution) * resolution
        oy = math.floor((y0 - margin) / resolution) * resolution
        w = int(math.ceil((x1 + margin - ox) / resolution))
        h = int(math.ceil((y1 + margin - oy) / resolution))
        return GridSpec(height=h, width=w, resolution=resolution, origin_x=ox, origin_y=oy)


@_static_pytree
@dataclasses.dataclass(frozen=True)
class SensorSpec:
    """Static geometry of the ranging sensor (the note's section 4).

    Attributes:
        n_beams: B, beams over the field of view (450 = one every 0.8 deg).
        r_max: maximum range R_max in a.u. (2.5).
        fov: field of view in radians (2 pi).
        max_clutter: clutter returns kept per scan; the padded scan has
            ``M = n_beams + max_clutter`` slots. P(Poisson(8) > 40) is below 1e-14.
        n_vis_bins: bearing bins of the polar depth buffer used for visibility (finer than
            the beams; 1024 pseudo-angle bins are at most 0.45 deg wide).
        ray_step: sample spacing along a visibility ray, as a fraction of a cell.
    """

    n_beams: int = 450
    r_max: float = 2.5
    fov: float = 2.0 * math.pi
    max_clutter: int = 40
    n_vis_bins: int = 1024
    ray_step: float = 1.0

    def __post_init__(self):
        if self.n_beams <= 0:
            raise ValueError(f"n_beams must be positive, got {self.n_beams}")
        if not (self.r_max > 0 and math.isfinite(self.r_max)):
            raise ValueError(f"r_max must be > 0, got {self.r_max}")
        if self.max_clutter < 0:
            raise ValueError(f"max_clutter must be >= 0, got {self.max_clutter}")

    @property
    def max_returns(self) -> int:
        """M, the padded number of returns of a scan."""
        return self.n_beams + self.max_clutter

    def beam_bearings(self) -> np.ndarray:
        """Bearings of the B beams relative to the heading, ``(B,)`` float64 in (-pi, pi]."""
        if abs(self.fov - 2.0 * math.pi) < 1e-12:
            b = -math.pi + (np.arange(self.n_beams) + 1) * (2.0 * math.pi / self.n_beams)
        else:
            b = np.linspace(-self.fov / 2, self.fov / 2, self.n_beams)
        return b


REFINE_METHODS = ("newton", "bhhh")
"""The refined proposal's step rules (:class:`FilterSpec` ``refine_method``), default first."""

MOTION_MODELS = ("note", "odometry")
"""What a control is (:class:`FilterSpec` ``motion_model``), default first."""

PROPOSALS = ("motion", "gmapping", "gmapping-is")
"""How a step draws and weights the particles' poses (:class:`FilterSpec` ``proposal``)."""

LIKELIHOOD_OCCUPANCY = ("map", "not-free")
"""The occupancy eq. 4 scores a return on (:class:`FilterSpec` ``likelihood_occupancy``),
default first."""

ISLAND_WEIGHTS = ("equal", "evidence")
"""How the islands share the particle set (:class:`FilterSpec` ``island_weights``), default
first."""


@_static_pytree
@dataclasses.dataclass(frozen=True)
class FilterSpec:
    """Everything static about a filter: shapes and structural options.

    The measured reasons for each default are in ``docs/decisions.md`` ("Filter").

    Attributes:
        grid: the map grid (in the map frame, i.e. the robot's start frame).
        sensor: the sensor geometry.
        n_particles: S.
        likelihood: ``"nearest"`` (the note: the cell nearest the return) or ``"bilinear"``
            (occupancy interpolated at the return's end point, smooth in the pose), both
            eq. 4; or ``"rfs"``, the normalised Poisson likelihood of
            :func:`jaxslam.measurement.rfs_log_likelihood` (beam-wise first hits, clutter and
            missed-detection factors), which calibration needs and eq. 4 is not.
        likelihood_occupancy: the occupancy ``r`` eq. 4 scores a return on: ``"map"``
            (default, the note: the cell's ``r``) or ``"not-free"`` (``min(1, r / 0.5)``:
            only evidence that a cell is free lowers a return's term, and an unknown cell
            scores a return as an occupied one does). With ``"map"`` a return that lands on a
            mapped wall scores ``log 2`` above one on an unknown cell; ``"not-free"`` tests
            whether that pulls the estimate short on moves that uncover new map. Measured, it
            doubles pillar-hall's lag instead (``docs/decisions.md``, "Two remedies for the
            shared lag"). The weights, the proposals and the planner's eq. 7 reward use it;
            the map update (eq. 2-3) does not.
        update_map: ``True`` (default, SLAM): eq. 2 updates every particle's map. ``False``:
            localisation in a fixed, given map (the initial log-odds), as calibration against
            a known map does; the map update and its visibility casting are skipped.
        map_estimate: ``"mean"`` (the note: the particles' plain average) or ``"weighted"``.
        gate_cells: half-width of the stencil of cells around each return that receive its
            ``g_n / (lambda c)`` contribution in eq. 3: 0 (default) the cell the return lands
            in, the cell eq. 4 scores it on (``n_z``); 2 gives 5 x 5 cells (4 sigma_r at the
            note's values). Eq. 3 treats cells as independent, so a wider stencil also credits
            the free cell in front of a wall and maps walls a cell thick towards the viewer.
        opaque_from_scan: visibility treats a cell as opaque when the current scan puts a
            return on it: ``"endpoint"`` (default: the cell nearest each return), ``"ratio"``
            (the literal rule ``S_n > 1``, which with ``sigma_r`` half a cell also makes the
            free cell before a wall opaque and hides the wall cell behind it) or ``"none"``.
        beam_footprint_bins: the depth buffer is min-filtered over this many bins on each
            side (:func:`jaxslam.raycast.widen_depth`), so a return occludes its beam's
            angular footprint and a wall is not seen through between two returns. ``None``
            (default): one beam spacing in mean bin widths, rounded up (3 for 450 beams and
            1024 bins). 0 is the literal per-bin depth.
        update_vis_slack: in the map update (eq. 2), a cell is visible up to this far (a.u.,
            plus half a cell) behind the first opaque cell of its bearing bin (default 0.02,
            two ``sigma_r`` at the note's values), so the cells of a wall blurred by the range
            noise are all updated. A fixed length, not a multiple of the traced ``sigma_r``,
            so that gradients in ``sigma_r`` meet no visibility jumps.
        update_miss_band: in the map update (eq. 2), a visible cell whose centre range lies
            within this far (a.u.) of the range of a return of the scan in its bearing bin
            (the scan's own depth buffer, :func:`jaxslam.raycast.return_depth`, widened by
            the beam footprint as the visibility's is) is only raised, never lowered: the
            beam's return fell in a neighbouring cell of the same wall, which is no evidence
            that this one is free. 0 (default): the note's eq. 2 everywhere. Where the
            returns do not lie on the filter's cell centres (a grid off the world's raster,
            exact returns), the note's update lowers the wall cells nearer the viewer that
            the beams pass through on the way to their neighbours', which maps walls a little
            away from every viewer (``docs/decisions.md``).
        refine_steps: a gradient-refined proposal (in the spirit of GMapping's scan-matched
            proposal): after sampling from the motion model, each particle's pose takes this
            many steps up the bilinear eq. 4 against its own prior map before it is weighted.
            0 (default) is the note's plain proposal. The weights are *not* corrected for the
            changed proposal, so this is an approximation.
        refine_method: how the refined proposal climbs eq. 4: ``"newton"`` (default: the
            saddle-free Newton steps on the exact Hessian, :func:`jaxslam.refine.refine_pose`)
            or ``"bhhh"`` (the outer product of the per-return gradients as the curvature,
            :func:`jaxslam.refine.refine_pose_bhhh`; cheaper, less accurate).
        refine_stride: the refinement climbs eq. 4 on every ``refine_stride``-th return of
            the scan (1: all); the weights use every ``weight_stride``-th.
        proposal: how a step draws and weights the new poses. ``"motion"`` (default): from
            the motion model, moved ``refine_steps`` steps up eq. 4 when that is above 0
            (``refine_method``, ``refine_stride``), and weighted by eq. 4 at the final pose
            (the note's plain proposal with 0 steps; with more, uncorrected for the moved
            pose). ``"gmapping"``: GMapping's improved proposal with its importance weights
            (:mod:`jaxslam.proposal`): ``refine_steps`` Newton steps to the mode of eq. 4 times
            the motion density, in the motion noise's coordinates, a Gaussian fitted at
            ``2 D + 1`` points around it, the pose drawn from that Gaussian and the weight
            multiplied by its normaliser ``eta``. Its eq. 4 is the bilinear form (smooth in the
            pose, without the occlusion test) on every ``weight_stride``-th return, tempered
            by ``Params.likelihood_temperature``; it is not differentiated (zero gradient).
        weight_stride: the weights use eq. 4 on every ``weight_stride``-th return of the scan
            (1, default: all). Skipping beams is one of the two corrections for the
            correlation between neighbouring beams that eq. 4's product over returns ignores
            (GMapping's ``lskip``, *Probabilistic Robotics* section 6.3.4); the other is
            ``Params.likelihood_temperature``. The map update always uses every return.
        proposal_backtrack: the fractions of each of the ``"gmapping"`` proposal's Newton
            steps that are tried (the best is kept if the target rises); default the full
            step and a quarter of it. ``(1.0, 0.5, 0.25, 0.125)``, the default until
            2026-12-23, evaluates the target at twice as many points for the same accuracy
            on the loop route (15 seeds, ``docs/decisions.md``).
        proposal_starts: extra starting points of the ``"gmapping"`` proposal's Newton search,
            as offsets of the heading noise from the motion model's mean, in its standard
            deviations (``()``, default: the search starts from the particle's motion-model
            draw only). The target is evaluated at the draw and at every offset, and the
            search starts from the best: eq. 4 in the heading is rugged at the scale of a cell
            seen from the robot (about 2 degrees at 0.6 a.u.), and a local search from one draw
            stays in the nearest of its modes.
        proposal_search_stride: the ``"gmapping"`` proposal's Newton search (its derivatives
            and trial points) evaluates eq. 4 on every ``proposal_search_stride``-th of the
            returns the fit uses (every ``weight_stride * proposal_search_stride``-th return),
            scaled by ``proposal_search_stride`` so that it climbs the same target; from
            the search's end one Newton step on the fit's returns (their gradient and the
            Hessian the fit takes anyway) moves to the mode of the whole target, since an
            unscented fit off the mode is biased. The Laplace fit, the fitting points and the
            weight ``eta`` use every ``weight_stride``-th return (1, default: the search uses
            the fit's returns). Above 1 it needs ``proposal`` ``"gmapping"`` or
            ``"gmapping-is"`` and ``refine_steps >= 1`` (there is no search to thin
            otherwise). GMapping's scan matcher likewise searches on a subset of the beams
            (``lskip``).
        likelihood_vis_sigmas: in eq. 4, the cell of a return counts as visible when it lies
            no more than this many ``sigma_r`` (plus half a cell) behind the first opaque
            cell. ``None`` (default) drops the occlusion test from eq. 4: ``d_n = P_d`` for
            every cell within ``R_max`` (a strict test scores the correct pose below displaced
            ones, since eq. 3 blurs mapped walls towards the viewer).
        motion_model: what a step's ``control`` is and which density moves the particles:
            ``"note"`` (default, :mod:`jaxslam.motion`): ``u = (d, dphi)`` with
            ``Params.motion_noise`` the four coefficients of :data:`MOTION_NOISE_DEFAULT`;
            ``"odometry"`` (:mod:`jaxslam.odometry`): a ``(dx, dy, dtheta)`` odometry increment
            in the frame of the earlier odometry pose, with ``Params.motion_noise`` the four
            rotation-translation-rotation alphas of *Probabilistic Robotics*, table 5.6.
        islands: the particles form this many independent filters ("islands") of
            ``n_particles / islands`` particles each (1, default: one filter). Each island
            normalises and resamples its own particles (when its own ESS drops below
            ``Params.resample_threshold`` times its size) and keeps the weight
            ``1 / islands``; the set's estimates (pose moments, map estimate, the reward) are
            those of the equal mixture. A filter's particles share their ancestry within a
            few steps, so one filter's cloud holds only the last steps' uncertainty; the
            islands' lineages part for good, and their spread carries the drift accumulated
            along the route (``docs/decisions.md``, "Islands"). ``n_particles`` must be a
            multiple of ``islands``.
        island_weights: how the islands are weighted: ``"equal"`` (default), each keeps
            ``1 / islands`` (independent filters side by side); ``"evidence"``, each island's
            share is multiplied by its marginal likelihood every step (the island particle
            filter of Vergé, Dubarry, Del Moral and Moulines, 2015), and the islands
            themselves are resampled, whole, when the ESS of their shares drops below
            ``Params.resample_threshold`` times ``islands``.
        lead_island_size: 0 (default): the islands are equal, ``n_particles / islands``
            particles each. Otherwise island 0, the one a robot acts on
            (:func:`jaxslam.filter.lead_island`), has this many particles and the other
            ``islands - 1`` share the rest equally (``n_particles - lead_island_size`` must
            be a positive multiple of ``islands - 1``): one filter large enough to act on, and
            small ones beside it whose independent lineages hold the drift for the mixture's
            uncertainty (``docs/decisions.md``, "A large island and small ones"). The shares
            stay ``1 / islands``; needs ``island_weights="equal"`` (islands of other sizes
            cannot copy one another).
        update_window: True (default): steps 2-5 (eq. 3's sums, the opaque cells, the
            visibility and eq. 2) run on a block of the grid round the particles that holds
            every cell within ``R_max`` of them, when the grid is much larger than that block
            (:mod:`jaxslam.update_window`); the maps are the same bit for bit. False: on the
            whole grid always. Only the step's cost differs.
    """

    grid: GridSpec
    sensor: SensorSpec = SensorSpec()
    n_particles: int = 40
    likelihood: str = "nearest"
    likelihood_occupancy: str = "map"
    map_estimate: str = "mean"
    gate_cells: int = 0
    opaque_from_scan: str = "endpoint"
    likelihood_vis_sigmas: float | None = None
    beam_footprint_bins: int | None = None
    update_vis_slack: float = 0.02
    update_miss_band: float = 0.0
    refine_steps: int = 0
    refine_method: str = "newton"
    refine_stride: int = 1
    update_map: bool = True
    motion_model: str = "note"
    proposal: str = "motion"
    weight_stride: int = 1
    proposal_backtrack: tuple[float, ...] = (1.0, 0.25)
    proposal_starts: tuple[float, ...] = ()
    proposal_search_stride: int = 1
    islands: int = 1
    island_weights: str = "equal"
    lead_island_size: int = 0
    update_window: bool = True

    def __post_init__(self):
        if self.n_particles <= 0:
            raise ValueError(f"n_particles must be positive, got {self.n_particles}")
        isl, lead = self.islands, self.lead_island_size
        if isinstance(isl, bool) or int(isl) != isl or isl < 1:
            raise ValueError(f"islands must be a positive integer that divides n_particles "
                             f"({self.n_particles}; any, with lead_island_size), got {isl!r}")
        if isinstance(lead, bool) or int(lead) != lead or lead < 0:
            raise ValueError(f"lead_island_size must be an integer >= 0, got {lead!r}")
        if lead == 0 and self.n_particles % isl:
            raise ValueError(f"islands must be a positive integer that divides n_particles "
                             f"({self.n_particles}), got {isl!r}")
        if lead > 0:
            rest = self.n_particles - lead
            if isl < 2 or rest <= 0 or rest % (isl - 1):
                raise ValueError(
                    f"lead_island_size {lead} needs islands >= 2 and n_particles - "
                    f"lead_island_size ({rest}) a positive multiple of islands - 1 "
                    f"({isl - 1}), with n_particles {self.n_particles}, islands {isl}")
            if self.island_weights != "equal":
                raise ValueError(f"lead_island_size needs island_weights 'equal' (islands of "
                                 f"other sizes cannot copy one another), got "
                                 f"{self.island_weights!r}")
        if self.island_weights not in ISLAND_WEIGHTS:
            raise ValueError(f"island_weights must be one of {', '.join(ISLAND_WEIGHTS)}, "
                             f"got {self.island_weights!r}")
        if self.likelihood not in ("nearest", "bilinear", "rfs"):
            raise ValueError(f"likelihood must be 'nearest', 'bilinear' or 'rfs', "
                             f"got {self.likelihood!r}")
        if not (isinstance(self.update_miss_band, (int, float))
                and math.isfinite(self.update_miss_band) and self.update_miss_band >= 0):
            raise ValueError(f"update_miss_band must be a finite distance >= 0, "
                             f"got {self.update_miss_band!r}")
        if self.likelihood_occupancy not in LIKELIHOOD_OCCUPANCY:
            raise ValueError(f"likelihood_occupancy must be one of "
                             f"{', '.join(LIKELIHOOD_OCCUPANCY)}, "
                             f"got {self.likelihood_occupancy!r}")
        if self.map_estimate not in ("mean", "weighted"):
            raise ValueError(f"map_estimate must be 'mean' or 'weighted', "
                             f"got {self.map_estimate!r}")
        for name, least in (("gate_cells", 0), ("refine_stride", 1), ("weight_stride", 1),
                            ("proposal_search_stride", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {v!r}")
        if self.refine_method not in REFINE_METHODS:
            raise ValueError(f"refine_method must be one of {', '.join(REFINE_METHODS)}, "
                             f"got {self.refine_method!r}")
        bt = self.proposal_backtrack
        if (not isinstance(bt, tuple) or not bt
                or not all(isinstance(f, (int, float)) and 0.0 < f <= 4.0 for f in bt)):
            raise ValueError(f"proposal_backtrack must be a non-empty tuple of step fractions "
                             f"in (0, 4], got {bt!r}")
        st = self.proposal_starts
        if (not isinstance(st, tuple)
                or not all(isinstance(f, (int, float)) and math.isfinite(f) for f in st)):
            raise ValueError(f"proposal_starts must be a tuple of finite offsets (standard "
                             f"deviations of the heading noise), got {st!r}")
        if self.proposal not in PROPOSALS:
            raise ValueError(f"proposal must be one of {', '.join(PROPOSALS)}, "
                             f"got {self.proposal!r}")
        if self.proposal_search_stride > 1 and (self.proposal == "motion"
                                                 or self.refine_steps < 1):
            raise ValueError(f"proposal_search_stride {self.proposal_search_stride} applies to "
                             f"the Newton search of proposal 'gmapping' or 'gmapping-is' with "
                             f"refine_steps >= 1, got proposal {self.proposal!r} and "
                             f"refine_steps {self.refine_steps}")
        if self.proposal == "gmapping" and self.likelihood == "rfs":
            raise ValueError("proposal 'gmapping' fits eq. 4's bilinear form; it cannot be "
                             "combined with likelihood='rfs'")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model must be one of {', '.join(MOTION_MODELS)}, "
                             f"got {self.motion_model!r}")
        if self.opaque_from_scan not in ("ratio", "endpoint", "none"):
            raise ValueError(f"opaque_from_scan must be 'ratio', 'endpoint' or 'none', "
                             f"got {self.opaque_from_scan!r}")

    @property
    def island_sizes(self) -> tuple[int, ...]:
        """The islands' particle counts, island 0 first (``islands``, ``lead_island_size``);
        the particles of island ``i`` follow those of islands ``0 .. i - 1``."""
        n, lead = int(self.islands), int(self.lead_island_size)
        if lead == 0:
            return (self.n_particles // n,) * n
        return (lead,) + ((self.n_particles - lead) // (n - 1),) * (n - 1)

    @property
    def island_starts(self) -> tuple[int, ...]:
        """The index of each island's first particle (the prefix sums of ``island_sizes``)."""
        sizes = self.island_sizes
        return tuple(sum(sizes[:i]) for i in range(len(sizes)))

    @property
    def equal_islands(self) -> bool:
        """Whether every island has ``n_particles / islands`` particles."""
        return len(set(self.island_sizes)) == 1

    @property
    def footprint_bins(self) -> int:
        """The depth buffer's min-filter half-width in bins (see ``beam_footprint_bins``)."""
        if self.beam_footprint_bins is not None:
            return int(self.beam_footprint_bins)
        spacing = self.sensor.fov / self.sensor.n_beams
        return int(math.ceil(spacing / (2.0 * math.pi / self.sensor.n_vis_bins) - 1e-9))


class Scan(NamedTuple):
    """A padded scan: a set of (range, bearing) returns in fixed-size arrays.

    Attributes:
        ranges: range of each return (a.u.).             shape=(..., M), float32
        bearings: bearing relative to heading (rad).      shape=(..., M), float32
        mask: True for a real return, False for padding.  shape=(..., M), bool
    """

    ranges: jax.Array
    bearings: jax.Array
    mask: jax.Array


def compact_scan(scan: Scan, quantum: int = 128) -> Scan:
    """A host-side scan with its real returns first, padded to fewer slots.

    The filter's eq. 3-4 work over every slot of a scan, padding included; a simulated scan
    of the note's sensor holds 490 slots (450 beams and 40 of clutter) of which about 230-380
    are real returns (missed detections and beams beyond ``R_max`` are padding). This keeps
    the real returns in their order, then padding, in the smallest multiple of ``quantum``
    slots that holds them (at most ``M``). A filter step gives the same result for it as for
    the full scan up to rounding (the padding adds exact zeros; the sums over the returns are
    taken in another order), at fewer slots' cost; each slot count the filter meets is one
    compilation of its step (at most ``ceil(M / quantum)``).

    Args:
        scan: a :class:`Scan` of NumPy arrays ``(M,)``, or a stack of scans ``(T, M)`` (a
            log), which keeps one slot count for all: that of its fullest scan.
        quantum: the slot counts are multiples of this, ``>= 1``.

    Returns:
        A :class:`Scan` of NumPy arrays ``(M',)`` (or ``(T, M')``),
        ``M' = min(M, quantum max(1, ceil(n / quantum)))``, ``n`` the real returns (of the
        fullest scan).
    """
    if quantum < 1:
        raise ValueError(f"quantum must be >= 1, got {quantum}")
    mask = np.asarray(scan.mask, dtype=bool)
    if mask.ndim not in (1, 2):
        raise ValueError(f"compact_scan takes a scan (M,) or a stack of scans (T, M), got "
                         f"mask {mask.shape}")
    m = mask.shape[-1]
    n = int(mask.sum(axis=-1).max()) if mask.size else 0
    size = min(m, quantum * max(1, -(-n // quantum)))
    order = np.argsort(~mask, axis=-1, kind="stable")[..., :size]
    return Scan(*(np.take_along_axis(np.asarray(a), order, axis=-1) for a in scan))
