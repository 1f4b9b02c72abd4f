"""CIV of one frame pair as a velocity-field dataset (Sec. II of Niebling et al. 2010, Eqs. 1-7).

:func:`civ_pair` runs the stages (:mod:`~grainfall.civ.correlate`, Eqs. 1-5; the masks and the
median test of :mod:`~grainfall.civ.validate`; :mod:`~grainfall.civ.average`, Eqs. 6-7), converts
pixel displacements to velocities (displacement * pixel size * fps / frame gap,
:class:`~grainfall.io.images.Camera`) and returns the velocity-field dataset of
``docs/architecture.md``: dims ``(time, y, x)``, coordinates in m (y up, origin bottom-left),
``ux``, ``uy`` [m/s], ``quality`` (C_max), ``mask`` (True = valid vector; invalid vectors are NaN),
attrs ``source="civ"``, ``spacing``, ``pixel_size``, ``fps``, ``half_window``, ``search``, ...
The field covers the pixels whose whole search area lies inside the image (a margin of ``i + l``
pixels is dropped at every edge).
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from grainfall.civ.average import weighted_average
from grainfall.civ.correlate import box_sum, correlate
from grainfall.civ.options import PAPER_HALF_WINDOW, PAPER_SEARCH, CivOptions
from grainfall.civ.validate import normalized_median_test
from grainfall.io.images import Camera, to_float_frame

__all__ = ["civ_pair", "window_std"]


def civ_pair(
    img1: np.ndarray,
    img2: np.ndarray,
    pixel_size: float,
    fps: float,
    *,
    frame_gap: int = 1,
    half_window: int | tuple[int, ...] = PAPER_HALF_WINDOW,
    search: int = PAPER_SEARCH,
    average_half_window: int | None = None,
    subpixel: bool | str = False,
    zero_mean: bool = False,
    region_mask: np.ndarray | None = None,
    min_std: float | None = None,
    outlier_threshold: float | None = None,
    stride: int = 1,
    passes: int = 1,
    refine_search: int = 1,
    smooth_half_window: int = 1,
    tolerance: float | None = None,
    time: float = 0.0,
    origin: tuple[float, float] = (0.0, 0.0),
) -> xr.Dataset:
    """CIV of one frame pair -> velocity-field dataset (time dim of length 1), Eqs. (1)-(7).

    Parameters
    ----------
    img1, img2:
        Gray frames (row 0 at the top) at ``time`` and ``time + frame_gap / fps``.
    pixel_size:
        Pixel side in the cell plane [m] (paper: 1e-4).
    fps:
        Camera frame rate [1/s].
    frame_gap:
        Frame intervals between the two frames; ``dt = frame_gap / fps`` [s].
    half_window, search:
        ``i`` and ``l`` of Eqs. (1)-(5) [pixels] (paper: 3 and 6); with ``passes > 1``,
        ``half_window`` may give one ``i`` per pass (e.g. ``(8, 5, 3)``, the last repeated).
    average_half_window:
        Half-size of the Eqs. (6)-(7) averaging window [pixels]; default ``half_window``; 0
        disables the averaging.
    subpixel, zero_mean:
        Options beyond the paper, see :func:`~grainfall.civ.correlate.correlate`.
    region_mask:
        Static boolean mask, image shape, True where vectors are wanted (e.g. inside the cell).
    min_std:
        Low-texture mask: zones whose gray-level standard deviation is below this [8-bit gray
        levels; 16-bit frames are scaled to 0-255] are invalid (pixels outside the grains, the
        empty cell); ``None`` = paper (only textureless zones).
    outlier_threshold:
        If set, the normalised median test (threshold, eps = 0.1 px) runs on the raw displacement
        and flagged pixels get zero weight in Eqs. (6)-(7).
    stride:
        Output every ``stride``-th pixel of the dense field (the spacing becomes
        ``stride * pixel_size``); ``grid_stride`` of :class:`~grainfall.civ.options.CivOptions`.
    passes:
        1: the paper's method (bitwise as without the option). More: multi-pass window
        deformation after it (not in the paper, :mod:`~grainfall.civ.multipass`): each later pass
        deforms both frames with the current field, correlates again near zero shift
        (``refine_search`` [pixels]), fits the peak, adds the correction, runs the median test
        and smooths over ``smooth_half_window`` [pixels]; stops early when the rms correction
        falls below ``tolerance`` [pixels] (None: never).
    time:
        Time of the first frame [s].
    origin:
        Cell coordinates [m] of the frame's bottom-left corner.

    The CIV settings are validated as a :class:`~grainfall.civ.options.CivOptions` (an invalid
    one raises :class:`~grainfall.civ.options.CivOptionsError`, a ``ValueError``).
    """
    options = CivOptions(
        half_window=half_window,
        search=search,
        average_half_window=average_half_window,
        subpixel=subpixel,
        zero_mean=zero_mean,
        region_mask=region_mask,
        min_std=min_std,
        outlier_threshold=outlier_threshold,
        grid_stride=stride,
        passes=passes,
        refine_search=refine_search,
        smooth_half_window=smooth_half_window,
        tolerance=tolerance,
    )
    return pair_field(img1, img2, pixel_size, fps, options, frame_gap, time, origin)


def pair_field(
    img1: np.ndarray,
    img2: np.ndarray,
    pixel_size: float,
    fps: float,
    options: CivOptions,
    frame_gap: int = 1,
    time: float = 0.0,
    origin: tuple[float, float] | None = None,
) -> xr.Dataset:
    """:func:`civ_pair` with the settings as a :class:`~grainfall.civ.options.CivOptions`.

    ``pixel_size`` [m], ``fps`` [1/s], ``frame_gap`` [frames], ``time`` [s] of the first frame,
    ``origin`` [m] of the frame's bottom-left corner (None: (0, 0)).
    """
    img1 = np.asarray(img1)
    img2 = np.asarray(img2)
    if img1.ndim != 2 or img2.ndim != 2:
        raise ValueError(f"CIV needs 2-D gray frames, got shapes {img1.shape} and {img2.shape}")
    if img1.shape != img2.shape:
        raise ValueError(f"frames differ in shape: {img1.shape} and {img2.shape}")
    cam = Camera(pixel_size, fps, img1.shape, (0.0, 0.0) if origin is None else origin)
    o = options
    if o.multipass:
        return _multipass_field(img1, img2, cam, o, frame_gap, time)
    res = correlate(img1, img2, o.half_window, o.search, subpixel=o.subpixel, zero_mean=o.zero_mean)
    m = res.margin
    ny, nx = img1.shape
    inner = (slice(m, ny - m), slice(m, nx - m))
    valid = res.valid.copy()
    if o.region_mask is not None:
        rm = o.region_mask
        if rm.shape != img1.shape:
            raise ValueError(f"region_mask shape {rm.shape} differs from the frames' {img1.shape}")
        valid &= rm[inner]
    if o.min_std is not None:
        valid &= window_std(to_float_frame(img1), res.half_window)[inner] >= o.min_std
    if o.outlier_threshold is not None:
        valid &= ~normalized_median_test(res.drow, res.dcol, valid, threshold=o.outlier_threshold)
    ah = o.average_window
    if ah > 0:
        dr, dc, _ = weighted_average(res.drow, res.dcol, res.cmax, valid, ah)
        ok = valid & np.isfinite(dr)
    else:
        dr, dc, ok = res.drow.copy(), res.dcol.copy(), valid.copy()
    dr[~ok] = np.nan
    dc[~ok] = np.nan
    ds = _field_dataset(dr, dc, res.cmax, ok, m, cam, o, frame_gap, time)
    _annotate(ds, cam, frame_gap, o)
    return ds


def _masks(img1: np.ndarray, o: CivOptions, m: int, half: int) -> np.ndarray | None:
    """The region and low-texture masks on the interior grid (margin ``m``), None if neither."""
    ny, nx = img1.shape
    inner = (slice(m, ny - m), slice(m, nx - m))
    valid = None
    if o.region_mask is not None:
        rm = o.region_mask
        if rm.shape != img1.shape:
            raise ValueError(f"region_mask shape {rm.shape} differs from the frames' {img1.shape}")
        valid = rm[inner].copy()
    if o.min_std is not None:
        tex = window_std(to_float_frame(img1), half)[inner] >= o.min_std
        valid = tex if valid is None else valid & tex
    return valid


def _multipass_field(
    img1: np.ndarray, img2: np.ndarray, cam: Camera, o: CivOptions, frame_gap: int, time: float
) -> xr.Dataset:
    """:func:`pair_field` with ``passes > 1`` (:func:`~grainfall.civ.multipass.multipass`)."""
    from grainfall.civ.multipass import multipass

    res = multipass(img1, img2, o, _masks(img1, o, o.margin, o.half_windows[0]))
    ds = _field_dataset(
        res.drow, res.dcol, res.cmax, res.valid, res.margin, cam, o, frame_gap, time
    )
    _annotate(ds, cam, frame_gap, o)
    ds.attrs.update(
        passes_run=len(res.half_windows),
        half_windows=np.array(res.half_windows, dtype=np.int64),
        rms_corrections=np.array(res.rms_corrections, dtype=np.float64),
    )
    ds["quality"].attrs["long_name"] = "correlation at the maximum of the last pass (zero-mean)"
    return ds


def _field_dataset(
    dr: np.ndarray,
    dc: np.ndarray,
    cmax: np.ndarray,
    ok: np.ndarray,
    m: int,
    cam: Camera,
    o: CivOptions,
    frame_gap: int,
    time: float,
) -> xr.Dataset:
    """The dataset of a displacement field [pixels] on the interior grid (margin ``m``)."""
    ny, nx = cam.shape
    stride = o.grid_stride
    rows = np.arange(m, ny - m)
    cols = np.arange(m, nx - m)
    sel = (slice(None, None, stride), slice(None, None, stride))
    rows, cols = rows[::stride], cols[::stride]
    ux, uy = cam.velocity(dr[sel], dc[sel], frame_gap)
    # flip rows so that y increases with the index (origin bottom-left)
    flip = (slice(None, None, -1), slice(None))
    return xr.Dataset(
        {
            "ux": (("time", "y", "x"), ux[flip][None]),
            "uy": (("time", "y", "x"), uy[flip][None]),
            "quality": (("time", "y", "x"), cmax[sel][flip][None]),
            "mask": (("time", "y", "x"), ok[sel][flip][None]),
        },
        coords={
            "time": ("time", [float(time)]),
            "y": ("y", cam.y_of_row(rows)[::-1]),
            "x": ("x", cam.x_of_col(cols)),
        },
    )


def window_std(img: np.ndarray, half: int) -> np.ndarray:
    """Gray-level standard deviation of the ``(2 half + 1)^2`` zone around each pixel [gray
    levels of ``img``]; ``half`` in pixels."""
    n = (2 * half + 1) ** 2
    f = img.astype(np.float64)
    s = box_sum(f, half)
    q = box_sum(f * f, half)
    return np.sqrt(np.maximum(q / n - (s / n) ** 2, 0.0))


def _annotate(ds: xr.Dataset, cam: Camera, frame_gap: int, o: CivOptions) -> None:
    """Units, names and the attributes of the field-dataset contract (docs/architecture.md)."""
    ds["ux"].attrs = {"units": "m/s", "long_name": "CIV velocity, x component"}
    ds["uy"].attrs = {"units": "m/s", "long_name": "CIV velocity, y component (up)"}
    ds["quality"].attrs = {"units": "1", "long_name": "maximum correlation C_max (Eq. 5)"}
    ds["mask"].attrs = {"long_name": "valid vector (True) / masked or invalid (False)"}
    ds["time"].attrs = {"units": "s", "long_name": "time of the first frame of the pair"}
    ds["x"].attrs = {"units": "m", "long_name": "x (cell coordinates)"}
    ds["y"].attrs = {"units": "m", "long_name": "y (cell coordinates, up)"}
    ds.attrs.update(
        source="civ",
        spacing=float(o.grid_stride * cam.pixel_size),
        pixel_size=float(cam.pixel_size),
        fps=float(cam.fps),
        frame_gap=int(frame_gap),
        dt=float(frame_gap / cam.fps),
        half_window=int(o.half_windows[0]),
        search=int(o.search),
        average_half_window=int(o.average_window),
        subpixel=int(bool(o.subpixel)),
        zero_mean=int(bool(o.zero_mean)),
        stride=int(o.grid_stride),
        min_std=float(o.min_std) if o.min_std is not None else -1.0,
        outlier_threshold=float(o.outlier_threshold) if o.outlier_threshold is not None else -1.0,
        method="Niebling et al. PRE 82, 011301 (2010), Sec. II, Eqs. 1-7",
        passes=int(o.passes),
    )
    if o.multipass:
        ds.attrs.update(
            method=f"{ds.attrs['method']}; then multi-pass symmetric window deformation "
            "(cubic B-splines, zero-mean correlation near zero shift, 2-D quadratic peak fit, "
            "normalised median test, light smoothing), grainfall.civ.multipass",
            refine_search=int(o.refine_search),
            smooth_half_window=int(o.smooth_half_window),
            tolerance=float(o.tolerance) if o.tolerance is not None else -1.0,
            outlier_threshold_passes=float(
                o.outlier_threshold if o.outlier_threshold is not None else 2.0
            ),
        )
