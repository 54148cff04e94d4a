"""Hypothetical scans: draws from the predictive density of a scan (note section 3.2;
``docs/model.md``, "Reward").

A hypothetical scan for a predicted pose and one particle's map is drawn the way the simulator
makes a real one, on a *drawn* map:

1. every cell ``n`` of the particle's map is occupied with probability ``r_n = sigmoid(l_n)``,
   independently (one Bernoulli draw per cell, shared by all beams of the scan, so two beams
   that cross the same cell agree about it);
2. each of the B beams returns the first occupied cell it meets (the robot's own cell
   excepted: the robot stands there); the return is kept when that
   cell's centre lies within ``R_max`` and it is detected (probability ``P_d``);
3. a kept return is the cell centre's range and bearing plus Gaussian noise
   (``sigma_r``, ``sigma_b``), as in the simulator and the filter's ``g_n``;
4. ``min(Poisson(lambda), max_clutter)`` clutter returns are spread uniformly over the disc
   of radius ``R_max`` (range ``R_max sqrt(U)``, bearing uniform).

The result is a padded :class:`jaxslam.spec.Scan` of ``M = B + max_clutter`` slots: slot ``b < B``
is beam ``b`` (masked when it returns nothing), the clutter follows in slots ``B, B+1, ...``.

Randomness. ``jax.random`` costs too much per cell sample on the CPU (``docs/jax-cpu-notes.md``), so the
per-cell occupancy draws come from a cheap integer hash: ``u_n = fmix32((n * 0x9E3779B1) ^ seed)``
(the MurmurHash3 finaliser) with a 32-bit ``seed`` per scan, and cell ``n`` is occupied when
``u_n < floor(r_n 2^32)``. Everything else (one seed, B detection uniforms, 2B normals and the
clutter of a scan) is drawn with ``jax.random`` into a :class:`ScanNoise`, which is small.

Ray marching. A beam is sampled at ``(k + 1/2) * ray_step * resolution`` for
``k < ceil(R_max / (ray_step * resolution))``, like the filter's depth buffer
(:func:`jaxslam.raycast.depth_buffer`); with ``ray_step = 1`` a ray can pass a cell it only
clips at a corner (a chord shorter than one cell), the same approximation the filter's
visibility makes. ``ray_step = 0.5`` halves that and doubles the cost.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam import se2
from jaxslam.spec import FilterSpec, GridSpec, Params, Scan, SensorSpec

__all__ = [
    "ScanNoise",
    "bits_to_uniform",
    "draw_noise",
    "draw_scan",
    "draw_scan_in_stack",
    "first_hit_samples",
    "first_returns",
    "hash_bits",
    "occupancy_thresholds",
    "sample_scan",
    "thresholds_from_occupancy",
]

_GOLDEN = 0x9E3779B1


class ScanNoise(NamedTuple):
    """The random inputs of one hypothetical scan (leading axes allowed for many scans).

    Attributes:
        seed: seed of the per-cell occupancy hash.            shape=(), uint32
        detect: detection uniforms, one per beam.             shape=(B,), float32
        normals: range and bearing standard normals.          shape=(B, 2), float32
        n_clutter: number of clutter returns (<= max_clutter). shape=(), int32
        clutter_u: uniforms for clutter range and bearing.    shape=(max_clutter, 2), float32
    """

    seed: jax.Array
    detect: jax.Array
    normals: jax.Array
    n_clutter: jax.Array
    clutter_u: jax.Array


def _fmix32(x):
    """MurmurHash3's 32-bit finaliser (a bijection on uint32 with full avalanche)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def hash_bits(seed, index):
    """32 pseudo-random bits for each cell ``index`` under a scan ``seed``.

    Args:
        seed: uint32 scalar (or broadcastable).
        index: int array of flat cell indices, any shape.

    Returns:
        uint32 array of ``index``'s shape.
    """
    x = jnp.asarray(index).astype(jnp.uint32) * jnp.uint32(_GOLDEN)
    return _fmix32(x ^ jnp.asarray(seed).astype(jnp.uint32))


def bits_to_uniform(bits):
    """uint32 bits -> float32 uniforms in [0, 1) (the top 24 bits)."""
    return (bits >> 8).astype(jnp.float32) * jnp.float32(2.0 ** -24)


def occupancy_thresholds(logodds):
    """``floor(r 2^32)`` as uint32 with ``r = sigmoid(l)``: cell occupied iff hash < threshold.

    Args:
        logodds: ``(..., H, W)`` float32.

    Returns:
        ``(..., H, W)`` uint32 (``r = 1`` maps to ``2^32 - 256``, the largest float32 below
        ``2^32``).
    """
    return thresholds_from_occupancy(jax.nn.sigmoid(jnp.asarray(logodds, jnp.float32)))


def thresholds_from_occupancy(r):
    """:func:`occupancy_thresholds` from the occupancy probabilities ``r = sigmoid(l)``
    themselves (for a caller that holds them already). ``(...)`` float32 -> uint32."""
    t = jnp.minimum(jnp.floor(r * jnp.float32(2.0 ** 32)), jnp.float32(4294967040.0))
    return t.astype(jnp.uint32)


def draw_noise(key, sensor: SensorSpec, params: Params) -> ScanNoise:
    """The random inputs of one hypothetical scan (vmap over keys for many).

    Args:
        key: PRNG key.
        sensor: provides ``n_beams`` and ``max_clutter``.
        params: provides ``clutter_rate`` (lambda).
    """
    k_seed, k_det, k_norm, k_count, k_clut = jax.random.split(key, 5)
    b, c = sensor.n_beams, sensor.max_clutter
    count = jax.random.poisson(k_count, params.clutter_rate, (), dtype=jnp.int32)
    return ScanNoise(
        seed=jax.random.bits(k_seed, (), jnp.uint32),
        detect=jax.random.uniform(k_det, (b,), jnp.float32),
        normals=jax.random.normal(k_norm, (b, 2), jnp.float32),
        n_clutter=jnp.minimum(count, c).astype(jnp.int32),
        clutter_u=jax.random.uniform(k_clut, (c, 2), jnp.float32),
    )


def _n_samples(grid: GridSpec, sensor: SensorSpec, ray_step: float) -> int:
    return int(math.ceil(sensor.r_max / (ray_step * grid.resolution)))


def first_hit_samples(origin, cos_a, sin_a, n_samp: int, step: float, grid: GridSpec,
                      is_hit):
    """The first sample along each ray whose cell ``is_hit``, and that cell.

    Ray ``i`` is sampled at ``origin + (k + 1/2) step (cos_a[i], sin_a[i])``, ``k < n_samp``.
    A running minimum of the hit index along the ray, unrolled by 5, so XLA never
    materialises the ``(rays, n_samp)`` samples (as :func:`jaxslam.raycast.depth_buffer`).

    Args:
        origin: ``(2,)``.
        cos_a, sin_a: ``(R,)`` ray directions.
        n_samp, step: samples per ray and their spacing (a.u.).
        grid: the grid geometry.
        is_hit: ``(flat, row, col, inside) -> (R,) bool`` for the cells of one sample (``flat``
            is clipped to 0 outside the grid).

    Returns:
        ``(first (R,) int32, cell (R,) int32)``: ``first == n_samp`` where no sample hits;
        ``cell`` the flat index of the first hit sample's cell (meaningless without a hit).
    """
    def cells_at(k):
        t = (k.astype(jnp.float32) + 0.5) * step
        row, col = grid.cell_of(origin[0] + cos_a * t, origin[1] + sin_a * t)
        inside = grid.contains(row, col)
        return jnp.where(inside, grid.flat_index(row, col), 0), row, col, inside

    def first_hit(k, first):
        return jnp.minimum(first, jnp.where(is_hit(*cells_at(k)), k, n_samp))

    first = jax.lax.fori_loop(0, n_samp, first_hit, jnp.full(cos_a.shape, n_samp, jnp.int32),
                              unroll=5)
    cell = cells_at(jnp.minimum(first, n_samp - 1))[0]
    return first, cell


def _first_returns_flat(pose, thresholds_flat, base, seed, grid: GridSpec, sensor: SensorSpec,
                        ray_step: float):
    """:func:`first_returns` on one map inside a stack: cell ``n`` is ``thresholds_flat[base + n]``."""
    n_samp = _n_samples(grid, sensor, ray_step)
    ang = pose[2] + jnp.asarray(sensor.beam_bearings(), jnp.float32)  # (B,)
    # The robot stands in its own cell, so that cell never returns (the simulator's robot is
    # never inside an occupied cell).
    prow, pcol = grid.cell_of(pose[0], pose[1])

    def drawn_return(flat, row, col, inside):
        own = (row == prow) & (col == pcol)
        return inside & ~own & (hash_bits(seed, flat) < thresholds_flat[base + flat])

    first, cell = first_hit_samples(pose[:2], jnp.cos(ang), jnp.sin(ang), n_samp,
                                    ray_step * grid.resolution, grid, drawn_return)
    hit = first < n_samp
    dx, dy = grid.cell_offset(*grid.unflatten(cell), pose[0], pose[1])
    rng = jnp.sqrt(dx * dx + dy * dy)
    brg = se2.wrap_angle(se2.atan2(dy, dx) - pose[2])
    hit = hit & (rng <= sensor.r_max)
    return hit, jnp.where(hit, rng, 0.0), jnp.where(hit, brg, 0.0), jnp.where(hit, cell, -1)


def first_returns(pose, thresholds, seed, grid: GridSpec, sensor: SensorSpec,
                  ray_step: float = 1.0):
    """The cell each beam returns from on a map drawn with the hash (steps 1-2, before P_d).

    Args:
        pose: ``(3,)`` sensor pose in the map frame.
        thresholds: ``(H, W)`` uint32 from :func:`occupancy_thresholds`.
        seed: uint32 scalar, the map draw.
        grid, sensor: geometry.
        ray_step: sample spacing along a beam, in cells.

    Returns:
        ``(hit (B,) bool, range (B,), bearing (B,), cell (B,) int32)``: whether the beam meets an
        occupied cell whose centre is within ``R_max``, that centre's range and bearing
        (relative to the heading, in (-pi, pi]) and its flat index (-1 for no hit).
    """
    return _first_returns_flat(pose, thresholds.reshape(-1), 0, seed, grid, sensor, ray_step)


def _assemble(hit, rng, brg, noise: ScanNoise, params: Params, sensor: SensorSpec) -> Scan:
    """Steps 2-4: detection, noise, clutter, in the padded layout."""
    detected = hit & (noise.detect < params.p_d)
    ranges = rng + params.sigma_r * noise.normals[:, 0]
    bearings = se2.wrap_angle(brg + params.sigma_b * noise.normals[:, 1])
    c = sensor.max_clutter
    slot = jnp.arange(c, dtype=jnp.int32)
    c_mask = slot < noise.n_clutter
    c_rng = sensor.r_max * jnp.sqrt(noise.clutter_u[:, 0])
    c_brg = jnp.float32(math.pi) - jnp.float32(2.0 * math.pi) * noise.clutter_u[:, 1]
    return Scan(
        ranges=jnp.concatenate([jnp.where(detected, ranges, 0.0), jnp.where(c_mask, c_rng, 0.0)]),
        bearings=jnp.concatenate([jnp.where(detected, bearings, 0.0),
                                  jnp.where(c_mask, c_brg, 0.0)]),
        mask=jnp.concatenate([detected, c_mask]),
    )


def draw_scan(pose, thresholds, noise: ScanNoise, params: Params, spec: FilterSpec,
              ray_step: float = 1.0) -> Scan:
    """One hypothetical scan from the predictive density of a pose and a particle's map.

    Args:
        pose: ``(3,)`` predicted pose.
        thresholds: ``(H, W)`` uint32, the particle's map as :func:`occupancy_thresholds`.
        noise: one :class:`ScanNoise`.
        params: ``p_d``, ``sigma_r``, ``sigma_b`` (``clutter_rate`` entered ``noise``).
        spec: grid and sensor.
        ray_step: sample spacing along a beam, in cells.

    Returns:
        :class:`jaxslam.spec.Scan` of ``(M,)`` arrays.
    """
    hit, rng, brg, _ = first_returns(pose, thresholds, noise.seed, spec.grid, spec.sensor,
                                     ray_step)
    return _assemble(hit, rng, brg, noise, params, spec.sensor)


def draw_scan_in_stack(pose, thresholds_flat, particle, noise: ScanNoise, params: Params,
                       spec: FilterSpec, ray_step: float = 1.0) -> Scan:
    """:func:`draw_scan` on map ``particle`` of a flattened ``(S * H * W,)`` threshold stack.

    Indexing the stack inside the ray march avoids copying the chosen ``(H, W)`` map out of it
    (what ``thresholds[particle]`` under ``vmap`` would do).
    """
    base = particle.astype(jnp.int32) * spec.grid.n_cells
    hit, rng, brg, _ = _first_returns_flat(pose, thresholds_flat, base, noise.seed, spec.grid,
                                           spec.sensor, ray_step)
    return _assemble(hit, rng, brg, noise, params, spec.sensor)


def sample_scan(key, pose, logodds, params: Params, spec: FilterSpec,
                ray_step: float = 1.0) -> Scan:
    """Draw one hypothetical scan from a key (convenience form of :func:`draw_scan`).

    Args:
        key: PRNG key.
        pose: ``(3,)``.
        logodds: ``(H, W)`` the particle's map.
        params, spec, ray_step: as :func:`draw_scan`.
    """
    noise = draw_noise(key, spec.sensor, params)
    return draw_scan(pose, occupancy_thresholds(logodds), noise, params, spec, ray_step)
