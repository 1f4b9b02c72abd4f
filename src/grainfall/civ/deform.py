"""Image deformation for multi-pass CIV (beyond Niebling et al. 2010): B-spline interpolation.

The later passes of :mod:`~grainfall.civ.multipass` correlate frames deformed with the current
displacement field, symmetrically (Wereley & Meinhart, Exp. Fluids 31, 258, 2001; Scarano,
Meas. Sci. Technol. 13, R1, 2002)::

    s1'(y) = s1(y - d(y) / 2),        s2'(y) = s2(y + d(y) / 2)

``d`` being the displacement of the grains that are at ``y`` half-way between the frames. The
frames are interpolated with cubic B-splines (Unser, IEEE Signal Process. Mag. 16(6), 22, 1999):
:func:`spline_coefficients` is the recursive prefilter (mirror boundaries), applied once per
frame; :func:`deform` evaluates the spline at the displaced positions (4 x 4 taps), the same as
``scipy.ndimage.map_coordinates(order=3, mode="mirror")``, in a parallel Numba kernel.

Also here: bilinear sampling of a field at displaced positions (:func:`resample_field`, used to
move a field between the first-frame and the half-way positions) and the filling of invalid
vectors by their nearest valid neighbour (:func:`fill_invalid`), so that a frame can be deformed
everywhere. Pixel units, row 0 at the top of the image.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = ["spline_coefficients", "deform", "deform_pair", "resample_field", "fill_invalid"]

_POLE = math.sqrt(3.0) - 2.0  # the pole of the cubic B-spline prefilter


@njit(cache=True)
def _prefilter_line(c, n, z, horizon):
    """In-place cubic B-spline prefilter of ``c[:n]`` (mirror boundaries, gain 6)."""
    if n < 2:
        return
    # causal initialisation: sum of z^k c[k] over the horizon (mirror-symmetric extension)
    zk = z
    s = c[0]
    for k in range(1, min(horizon, n)):
        s += zk * c[k]
        zk *= z
    c[0] = s
    for k in range(1, n):
        c[k] += z * c[k - 1]
    c[n - 1] = (z / (z * z - 1.0)) * (c[n - 1] + z * c[n - 2])
    for k in range(n - 2, -1, -1):
        c[k] = z * (c[k + 1] - c[k])
    for k in range(n):
        c[k] *= 6.0


@njit(parallel=True, cache=True)
def _prefilter_2d(img, out):
    """Cubic B-spline coefficients of ``img`` (float64 work, float32 out): the recursion along
    each row, then down the columns in blocks of 64 columns (vectorised across them)."""
    ny, nx = img.shape
    z = -0.2679491924311228  # sqrt(3) - 2
    horizon = 40  # |z|^40 ~ 1e-23: exact to float64 precision
    work = np.empty((ny, nx))
    for r in prange(ny):
        line = work[r]
        for c in range(nx):
            line[c] = img[r, c]
        _prefilter_line(line, nx, z, horizon)
    nblk = (nx + 63) // 64
    for ib in prange(nblk):
        c0 = ib * 64
        c1 = min(nx, c0 + 64)
        w = c1 - c0
        acc = np.zeros(w)
        zk = 1.0
        for k in range(min(horizon, ny)):
            for j in range(w):
                acc[j] += zk * work[k, c0 + j]
            zk *= z
        for j in range(w):
            work[0, c0 + j] = acc[j]
        for r in range(1, ny):
            for j in range(w):
                work[r, c0 + j] += z * work[r - 1, c0 + j]
        if ny > 1:
            g = z / (z * z - 1.0)
            for j in range(w):
                work[ny - 1, c0 + j] = g * (work[ny - 1, c0 + j] + z * work[ny - 2, c0 + j])
        for r in range(ny - 2, -1, -1):
            for j in range(w):
                work[r, c0 + j] = z * (work[r + 1, c0 + j] - work[r, c0 + j])
        for r in range(ny):
            for j in range(w):
                out[r, c0 + j] = 6.0 * work[r, c0 + j] if ny > 1 else work[r, c0 + j]


@njit(cache=True, inline="always")
def _mirror(k, n):
    """Mirror index (``scipy.ndimage`` mode ``"mirror"``: no edge repeat) into ``[0, n)``."""
    if n == 1:
        return 0
    period = 2 * (n - 1)
    k = abs(k) % period
    return period - k if k >= n else k


@njit(cache=True, inline="always")
def _spline_at(coef, y, x):
    """The cubic B-spline with coefficients ``coef`` at the point ``(y, x)`` [pixels]."""
    ny, nx = coef.shape
    fy = math.floor(y)
    fx = math.floor(x)
    t = y - fy
    t2 = t * t
    t3 = t2 * t
    u = 1.0 - t
    wy0 = u * u * u * (1.0 / 6.0)
    wy1 = (3.0 * t3 - 6.0 * t2 + 4.0) * (1.0 / 6.0)
    wy3 = t3 * (1.0 / 6.0)
    wy2 = 1.0 - wy0 - wy1 - wy3
    t = x - fx
    t2 = t * t
    t3 = t2 * t
    u = 1.0 - t
    wx0 = u * u * u * (1.0 / 6.0)
    wx1 = (3.0 * t3 - 6.0 * t2 + 4.0) * (1.0 / 6.0)
    wx3 = t3 * (1.0 / 6.0)
    wx2 = 1.0 - wx0 - wx1 - wx3
    iy = int(fy)
    ix = int(fx)
    if iy >= 1 and iy + 2 < ny and ix >= 1 and ix + 2 < nx:  # inside: no index folding
        r0, r1, r2, r3 = iy - 1, iy, iy + 1, iy + 2
        k0, k1, k2, k3 = ix - 1, ix, ix + 1, ix + 2
    else:
        r0, r1 = _mirror(iy - 1, ny), _mirror(iy, ny)
        r2, r3 = _mirror(iy + 1, ny), _mirror(iy + 2, ny)
        k0, k1 = _mirror(ix - 1, nx), _mirror(ix, nx)
        k2, k3 = _mirror(ix + 1, nx), _mirror(ix + 2, nx)
    s0 = wx0 * coef[r0, k0] + wx1 * coef[r0, k1] + wx2 * coef[r0, k2] + wx3 * coef[r0, k3]
    s1 = wx0 * coef[r1, k0] + wx1 * coef[r1, k1] + wx2 * coef[r1, k2] + wx3 * coef[r1, k3]
    s2 = wx0 * coef[r2, k0] + wx1 * coef[r2, k1] + wx2 * coef[r2, k2] + wx3 * coef[r2, k3]
    s3 = wx0 * coef[r3, k0] + wx1 * coef[r3, k1] + wx2 * coef[r3, k2] + wx3 * coef[r3, k3]
    return wy0 * s0 + wy1 * s1 + wy2 * s2 + wy3 * s3


@njit(parallel=True, fastmath=True, cache=True)
def _deform_nb(coef, drow, dcol, scale, out):
    """``out[r, c] = spline(r + scale * drow[r, c], c + scale * dcol[r, c])``."""
    ny, nx = out.shape
    for r in prange(ny):
        for c in range(nx):
            out[r, c] = _spline_at(coef, r + scale * drow[r, c], c + scale * dcol[r, c])


@njit(parallel=True, fastmath=True, cache=True)
def _deform_pair_nb(coef1, coef2, drow, dcol, out1, out2):
    """Symmetric deformation: ``out1 = s1(y - d/2)``, ``out2 = s2(y + d/2)`` in one sweep."""
    ny, nx = out1.shape
    for r in prange(ny):
        for c in range(nx):
            hr = 0.5 * drow[r, c]
            hc = 0.5 * dcol[r, c]
            out1[r, c] = _spline_at(coef1, r - hr, c - hc)
            out2[r, c] = _spline_at(coef2, r + hr, c + hc)


def spline_coefficients(img: np.ndarray) -> np.ndarray:
    """Cubic B-spline coefficients of a frame (mirror boundaries), float32, same shape.

    ``img`` in any gray units; the spline through the coefficients interpolates ``img`` exactly
    at the pixel centres (``scipy.ndimage.spline_filter(img, 3, mode="mirror")``).
    """
    f = np.ascontiguousarray(img, dtype=np.float64)
    if f.ndim != 2:
        raise ValueError(f"expected a 2-D frame, got shape {f.shape}")
    out = np.empty(f.shape, np.float32)
    _prefilter_2d(f, out)
    return out


def _field(d: np.ndarray | float, shape: tuple[int, ...]) -> np.ndarray:
    return np.ascontiguousarray(np.broadcast_to(np.asarray(d, dtype=np.float64), shape))


def deform(
    coef: np.ndarray, drow: np.ndarray | float, dcol: np.ndarray | float, scale: float = 1.0
) -> np.ndarray:
    """The frame of spline coefficients ``coef`` sampled at ``y + scale * d(y)`` (float32).

    ``drow``, ``dcol``: the displacement [pixels] at every pixel (arrays of the frame shape, or
    scalars); ``scale`` = 0.5 and -0.5 give the two halves of the symmetric deformation.
    """
    shape = coef.shape
    out = np.empty(shape, np.float32)
    _deform_nb(np.ascontiguousarray(coef), _field(drow, shape), _field(dcol, shape), scale, out)
    return out


def deform_pair(
    coef1: np.ndarray, coef2: np.ndarray, drow: np.ndarray, dcol: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric deformation of a frame pair: ``s1(y - d/2)``, ``s2(y + d/2)`` (float32).

    ``coef1``, ``coef2``: :func:`spline_coefficients` of the two frames; ``drow``, ``dcol``: the
    half-way displacement field [pixels] at every pixel of the frame.
    """
    shape = coef1.shape
    o1 = np.empty(shape, np.float32)
    o2 = np.empty(shape, np.float32)
    _deform_pair_nb(coef1, coef2, _field(drow, shape), _field(dcol, shape), o1, o2)
    return o1, o2


@njit(parallel=True, fastmath=True, cache=True)
def _resample_nb(fr, fc, pr, pc, sign, iters, out_r, out_c):
    """Fixed point ``D(y) = f(y + sign * D(y) / 2)`` of a field ``f`` (bilinear, clamped)."""
    ny, nx = fr.shape
    for r in prange(ny):
        for c in range(nx):
            dr = pr[r, c]
            dc = pc[r, c]
            for _ in range(iters):
                y = min(max(r + 0.5 * sign * dr, 0.0), ny - 1.0)
                x = min(max(c + 0.5 * sign * dc, 0.0), nx - 1.0)
                iy = min(int(y), ny - 2) if ny > 1 else 0
                ix = min(int(x), nx - 2) if nx > 1 else 0
                ty = y - iy
                tx = x - ix
                iy1 = min(iy + 1, ny - 1)
                ix1 = min(ix + 1, nx - 1)
                w00 = (1.0 - ty) * (1.0 - tx)
                w01 = (1.0 - ty) * tx
                w10 = ty * (1.0 - tx)
                w11 = ty * tx
                dr = w00 * fr[iy, ix] + w01 * fr[iy, ix1] + w10 * fr[iy1, ix] + w11 * fr[iy1, ix1]
                dc = w00 * fc[iy, ix] + w01 * fc[iy, ix1] + w10 * fc[iy1, ix] + w11 * fc[iy1, ix1]
            out_r[r, c] = dr
            out_c[r, c] = dc


def resample_field(
    drow: np.ndarray, dcol: np.ndarray, sign: float, iterations: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Move a displacement field between the first-frame and the half-way positions [pixels].

    ``sign = +1``: from the half-way field ``d`` to the first-frame field ``D(x) = d(x + D(x)/2)``
    (the displacement of the grain that is at ``x`` in the first frame); ``sign = -1``: the
    inverse, ``d(y) = D(y - d(y)/2)``. Fixed-point iterations with bilinear interpolation of the
    (finite, filled) field, positions clamped to the grid.
    """
    fr = np.ascontiguousarray(drow, dtype=np.float64)
    fc = np.ascontiguousarray(dcol, dtype=np.float64)
    out_r = np.empty(fr.shape)
    out_c = np.empty(fr.shape)
    _resample_nb(fr, fc, fr, fc, float(sign), int(iterations), out_r, out_c)
    return out_r, out_c


@njit(cache=True)
def _fill_nb(fr, fc, ok, rows, cols, iterations):
    """Fill the listed invalid pixels, front by front: each sweep gives every pixel with a valid
    (or already filled) 8-neighbour the mean of those; ``ok`` is updated. Returns how many
    listed pixels are still unfilled after ``iterations`` sweeps."""
    ny, nx = fr.shape
    n = rows.size
    left = n
    new_r = np.empty(n)
    new_c = np.empty(n)
    got = np.zeros(n, np.bool_)
    for _ in range(iterations):
        if left == 0:
            break
        for t in range(n):
            got[t] = False
            r = rows[t]
            c = cols[t]
            if ok[r, c]:
                continue
            sr = 0.0
            sc = 0.0
            k = 0
            for p in range(max(0, r - 1), min(ny, r + 2)):
                for q in range(max(0, c - 1), min(nx, c + 2)):
                    if ok[p, q]:
                        sr += fr[p, q]
                        sc += fc[p, q]
                        k += 1
            if k:
                new_r[t] = sr / k
                new_c[t] = sc / k
                got[t] = True
        for t in range(n):
            if got[t]:
                fr[rows[t], cols[t]] = new_r[t]
                fc[rows[t], cols[t]] = new_c[t]
                ok[rows[t], cols[t]] = True
                left -= 1
    return left


def fill_invalid(
    drow: np.ndarray,
    dcol: np.ndarray,
    valid: np.ndarray,
    reach: int | None = None,
    out: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A field [pixels] with every invalid vector replaced from its valid neighbours.

    Fronts of invalid pixels next to valid ones take the mean of their valid (or already filled)
    8-neighbours, front after front; with ``reach`` [pixels], only that many fronts, the pixels
    further than ``reach`` from any valid vector get the median of the others (enough for a
    deformation whose zones reach that far), else until all are filled. Zero everywhere if no
    vector is valid. ``out``: two float64 arrays (or views) of the field's shape written instead
    of new copies. (The deformation needs a displacement at every pixel; the filled values never
    become vectors of the result.)
    """
    if out is None:
        out = (np.empty(np.shape(drow)), np.empty(np.shape(drow)))
    dr, dc = out
    dr[...] = drow
    dc[...] = dcol
    ok = np.asarray(valid, dtype=bool) & np.isfinite(dr) & np.isfinite(dc)
    if ok.all():
        return dr, dc
    if not ok.any():
        dr[...] = 0.0
        dc[...] = 0.0
        return dr, dc
    rows, cols = np.nonzero(~ok)
    sweeps = int(reach) if reach is not None else rows.size
    left = _fill_nb(dr, dc, ok, rows.astype(np.int64), cols.astype(np.int64), max(sweeps, 1))
    if left:  # far from any valid vector: the median of the (valid and filled) field
        dr[~ok] = np.median(dr[ok])
        dc[~ok] = np.median(dc[ok])
    return dr, dc
