"""Float64 NumPy references of the filter's pieces, written from the note and ``docs/model.md``.

Nothing here imports from ``jaxslam`` (except plain value objects in the callers); loops
are used where they make the reference obviously right. :func:`particle_step` is the reference
of one particle's whole step (move, eq. 3, visibility, eq. 4, eq. 2), checked against
:func:`jaxslam.filter.particle_step` in ``tests/jaxslam/test_filter_reference.py``. (The speed
benchmark, ``benchmarks/filter_step.py``, has its own vectorised NumPy step, checked by
``tests/jaxslam/test_benchmark_reference.py``.)
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import logsumexp as np_lse


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def pseudo_angle(dy, dx):
    """Diamond angle in [0, 4): written case by case."""
    dy = float(dy)
    dx = float(dx)
    a = abs(dx) + abs(dy)
    if a == 0:
        return 0.0
    if dx >= 0 and dy >= 0:
        p = dy / a
    elif dx < 0 and dy >= 0:
        p = 1 + (-dx) / a
    elif dx < 0 and dy < 0:
        p = 2 + (-dy) / a
    else:
        p = 3 + dx / a
    return 0.0 if p >= 4 else p


def bin_direction(b, n_bins):
    p = 4.0 * (b + 0.5) / n_bins
    q = int(p)
    f = p - q
    v = [(1 - f, f), (-f, 1 - f), (-(1 - f), -f), (f, -(1 - f))][q]
    n = math.hypot(*v)
    return v[0] / n, v[1] / n


def depth_buffer(x, y, opaque, res, ox, oy, r_max, n_bins, ray_step=1.0):
    """First opaque cell centre range per bin (the polar depth buffer of ``docs/model.md``)."""
    h, w = opaque.shape
    step = ray_step * res
    n_samp = int(math.ceil(r_max / step))
    depth = np.full(n_bins, np.inf)
    for b in range(n_bins):
        ux, uy = bin_direction(b, n_bins)
        for k in range(n_samp):
            s = (k + 0.5) * step
            j = int(math.floor((x + s * ux - ox) / res))
            i = int(math.floor((y + s * uy - oy) / res))
            if 0 <= i < h and 0 <= j < w and opaque[i, j]:
                cx = ox + (j + 0.5) * res - x
                cy = oy + (i + 0.5) * res - y
                depth[b] = min(depth[b], math.hypot(cx, cy))
    return depth


def widen(depth, half_width):
    """Circular minimum over 2 half_width + 1 neighbouring bins."""
    n = len(depth)
    return np.array([min(depth[(b + k) % n] for k in range(-half_width, half_width + 1))
                     for b in range(n)])


def endpoint_cells(pose, ranges, bearings, mask, shape, res, ox, oy):
    """Cells holding the end point of a return."""
    out = np.zeros(shape, bool)
    for rho, b, m in zip(ranges, bearings, mask):
        if m:
            i, j = end_cell(pose, rho, b, res, ox, oy)
            if 0 <= i < shape[0] and 0 <= j < shape[1]:
                out[i, j] = True
    return out


def visibility(x, y, depth, shape, res, ox, oy, r_max, slack=0.0):
    """Cells whose centre is within R_max and not beyond its bin's depth + res / 2 + slack."""
    h, w = shape
    n_bins = depth.shape[0]
    vis = np.zeros(shape, bool)
    for i in range(h):
        for j in range(w):
            dx = ox + (j + 0.5) * res - x
            dy = oy + (i + 0.5) * res - y
            r = math.hypot(dx, dy)
            b = min(int(math.floor(pseudo_angle(dy, dx) * n_bins / 4)), n_bins - 1)
            vis[i, j] = r <= r_max and r <= depth[b] + 0.5 * res + slack
    return vis


def log_gauss2(rho, b, rho_n, b_n, sr, sb):
    er = (rho - rho_n) / sr
    eb = wrap(b - b_n) / sb
    return -0.5 * (er * er + eb * eb) - math.log(2 * math.pi * sr * sb)


def end_cell(pose, rho, b, res, ox, oy):
    """(row, col) of the cell holding the end point of a return."""
    x, y, phi = pose
    return (int(math.floor((y + rho * math.sin(phi + b) - oy) / res)),
            int(math.floor((x + rho * math.cos(phi + b) - ox) / res)))


def clutter_density(rho, p):
    """lambda c(z) with c uniform over the disc: rho / (pi R_max^2)."""
    return p["clutter_rate"] * max(rho, 1e-6) / (math.pi * p["r_max"] ** 2)


def ratio_sum(pose, ranges, bearings, mask, shape, res, ox, oy, p, gate=2):
    """S_n = sum_z g_n(z) / (lambda c(z)) over the (2 gate + 1)^2 cells around each return."""
    h, w = shape
    S = np.zeros(shape)
    x, y, phi = pose
    for rho, b, m in zip(ranges, bearings, mask):
        if not m:
            continue
        i0, j0 = end_cell(pose, rho, b, res, ox, oy)
        lam_c = clutter_density(rho, p)
        for i in range(i0 - gate, i0 + gate + 1):
            for j in range(j0 - gate, j0 + gate + 1):
                if not (0 <= i < h and 0 <= j < w):
                    continue
                cx = ox + (j + 0.5) * res - x
                cy = oy + (i + 0.5) * res - y
                g = math.exp(log_gauss2(rho, b, math.hypot(cx, cy), math.atan2(cy, cx) - phi,
                                        p["sigma_r"], p["sigma_b"]))
                S[i, j] += g / lam_c
    return S


def map_update(logodds, vis, S, p):
    """Eq. 2 in its original probability form, then back to log-odds, clamped."""
    r = 1.0 / (1.0 + np.exp(-logodds))
    alpha = np.where(vis, p["p_d"] * (1.0 - S), 0.0)
    r_new = (1 - alpha) * r / (1 - alpha * r)
    lo = np.log(r_new) - np.log1p(-r_new)
    return np.clip(lo, -p["clamp"], p["clamp"])


def eq4_occupancy(logodds, occupancy="map"):
    """The ``r`` eq. 4 scores a return on: ``sigmoid(l)`` (``"map"``) or ``min(1, 2 sigmoid(l))``
    (``"not-free"``)."""
    r = 1.0 / (1.0 + math.exp(-logodds))
    if occupancy == "not-free":
        return min(1.0, 2.0 * r)
    if occupancy != "map":
        raise ValueError(occupancy)
    return r


def log_likelihood(pose, logodds, depth, ranges, bearings, mask, res, ox, oy, p, slack=None,
                   occupancy="map"):
    """Eq. 4 with the nearest cell, summed over the returns (``occupancy``: eq4_occupancy's).

    ``slack=None``: d = P_d for every cell within R_max; otherwise the cell must also be no
    further than its bin's depth + res / 2 + slack.
    """
    h, w = logodds.shape
    x, y, phi = pose
    n_bins = depth.shape[0]
    total = 0.0
    for rho, b, m in zip(ranges, bearings, mask):
        if not m:
            continue
        i, j = end_cell(pose, rho, b, res, ox, oy)
        lam_c = clutter_density(rho, p)
        if not (0 <= i < h and 0 <= j < w):
            total += math.log(lam_c)
            continue
        cx = ox + (j + 0.5) * res - x
        cy = oy + (i + 0.5) * res - y
        rn = math.hypot(cx, cy)
        bb = min(int(math.floor(pseudo_angle(cy, cx) * n_bins / 4)), n_bins - 1)
        visible = rn <= p["r_max"] and (slack is None or rn <= depth[bb] + 0.5 * res + slack)
        d = p["p_d"] if visible else 0.0
        r = eq4_occupancy(logodds[i, j], occupancy)
        g = math.exp(log_gauss2(rho, b, rn, math.atan2(cy, cx) - phi, p["sigma_r"], p["sigma_b"]))
        total += math.log((1 - d * r) * lam_c + d * r * g)
    return total


def bilinear_log_likelihood(pose, logodds, ranges, bearings, mask, res, ox, oy, p,
                            occupancy="map"):
    """Eq. 4 with the bracket interpolated bilinearly over the four cells around each end
    point (cell centres at integer cell coordinates), no occlusion test, summed over the
    returns: ``sum_z log sum_c w_c ([1 - d r_c] lambda c + d r_c g_c)``."""
    h, w = logodds.shape
    x, y, phi = pose
    total = 0.0
    for rho, b, m in zip(ranges, bearings, mask):
        if not m:
            continue
        fc = (x + rho * math.cos(phi + b) - ox) / res - 0.5
        fr = (y + rho * math.sin(phi + b) - oy) / res - 0.5
        c0, r0 = math.floor(fc), math.floor(fr)
        tc, tr = fc - c0, fr - r0
        lam_c = clutter_density(rho, p)
        bracket = 0.0
        for i, j, wt in ((r0, c0, (1 - tr) * (1 - tc)), (r0, c0 + 1, (1 - tr) * tc),
                         (r0 + 1, c0, tr * (1 - tc)), (r0 + 1, c0 + 1, tr * tc)):
            cx = ox + (j + 0.5) * res - x
            cy = oy + (i + 0.5) * res - y
            rn = math.hypot(cx, cy)
            inside = 0 <= i < h and 0 <= j < w
            d = p["p_d"] if inside and rn <= p["r_max"] else 0.0
            r = eq4_occupancy(logodds[i, j], occupancy) if inside else 0.0
            g = math.exp(log_gauss2(rho, b, rn, math.atan2(cy, cx) - phi, p["sigma_r"],
                                    p["sigma_b"]))
            bracket += wt * ((1 - d * r) * lam_c + d * r * g)
        total += math.log(bracket)
    return total


def systematic(u, weights, n):
    """Systematic resampling with offset u in [0, 1): loop over the pointers."""
    cdf = np.cumsum(weights) / np.sum(weights)
    out = []
    i = 0
    for k in range(n):
        ptr = (k + u) / n
        while i < len(cdf) - 1 and cdf[i] <= ptr:
            i += 1
        out.append(i)
    return np.array(out)


def move(pose, control, normals, a):
    d, dphi = control
    sd = a[0] * abs(d) + a[1] * abs(dphi)
    sp = a[2] * abs(d) + a[3] * abs(dphi)
    d = d + sd * normals[0]
    dphi = dphi + sp * normals[1]
    x, y, phi = pose
    mid = phi + dphi / 2
    return np.array([x + d * math.cos(mid), y + d * math.sin(mid), float(wrap(phi + dphi))])


def near_returns(pose, ranges, bearings, mask, shape, res, ox, oy, n_bins, footprint, band):
    """Cells whose centre range is within ``band`` of the shortest return range of their bin
    (each return binned by its map-frame direction), the bins min-widened over ``footprint``."""
    ret = np.full(n_bins, np.inf)
    for rho, b, m in zip(ranges, bearings, mask):
        if m:
            a = pose[2] + b
            k = min(int(math.floor(pseudo_angle(math.sin(a), math.cos(a)) * n_bins / 4)),
                    n_bins - 1)
            ret[k] = min(ret[k], rho)
    ret = widen(ret, footprint)
    out = np.zeros(shape, bool)
    for i in range(shape[0]):
        for j in range(shape[1]):
            dx = ox + (j + 0.5) * res - pose[0]
            dy = oy + (i + 0.5) * res - pose[1]
            k = min(int(math.floor(pseudo_angle(dy, dx) * n_bins / 4)), n_bins - 1)
            out[i, j] = abs(math.hypot(dx, dy) - ret[k]) <= band
    return out


def particle_step(pose, logodds, normals, control, ranges, bearings, mask, res, ox, oy, p,
                  n_bins, opaque_logodds=0.0, footprint=3, update_slack=0.02, gate=2,
                  miss_band=0.0):
    """Move, S_n, visibility, eq. 4, eq. 2 with the filter's default options.

    Opaque: prior log-odds above the threshold or holding a return's end point; the depth
    buffer min-widened over ``footprint`` bins; eq. 4 without the occlusion test; the update
    in cells up to ``update_slack`` behind the depth; with ``miss_band > 0`` the cells of
    :func:`near_returns` keep their prior where eq. 2 would lower them (``S_n < 1``).
    """
    new_pose = move(pose, control, normals, p["motion_noise"])
    S = ratio_sum(new_pose, ranges, bearings, mask, logodds.shape, res, ox, oy, p, gate=gate)
    opaque = (logodds > opaque_logodds) | endpoint_cells(new_pose, ranges, bearings, mask,
                                                         logodds.shape, res, ox, oy)
    depth = widen(depth_buffer(new_pose[0], new_pose[1], opaque, res, ox, oy, p["r_max"],
                               n_bins), footprint)
    ll = log_likelihood(new_pose, logodds, depth, ranges, bearings, mask, res, ox, oy, p)
    vis = visibility(new_pose[0], new_pose[1], depth, logodds.shape, res, ox, oy, p["r_max"],
                     slack=update_slack)
    new_map = map_update(logodds, vis, S, p)
    if miss_band > 0:
        near = near_returns(new_pose, ranges, bearings, mask, logodds.shape, res, ox, oy,
                            n_bins, footprint, miss_band)
        new_map = np.where(near & vis & (S < 1.0), np.clip(logodds, -p["clamp"], p["clamp"]),
                           new_map)
    return new_pose, new_map, ll


def divergence_per_draw(log_lik, log_w, alpha):
    """``D_alpha(Z^j)`` per draw straight from the definition (eq. 7 and ``docs/model.md``):
    ``(log gamma_alpha - alpha log gamma_1) / (alpha - 1)``, the KL divergence at ``alpha = 1``."""
    ll = np.asarray(log_lik, np.float64)
    lw = np.asarray(log_w, np.float64)
    lw = lw - np_lse(lw)
    g1 = np_lse(lw[:, None] + ll, axis=0)
    if alpha == 1.0:
        pi = np.exp(lw[:, None] + ll - g1)
        return np.sum(pi * (ll - g1), axis=0)  # KL(pi || w)
    ga = np_lse(lw[:, None] + alpha * ll, axis=0)
    return (ga - alpha * g1) / (alpha - 1.0)
