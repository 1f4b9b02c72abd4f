"""The experiment directory: a camera recording analysed like a run (issue 12, docs/experiments.md).

``grainfall civ FRAMES --pixel-size P --fps F --t0 T0 --out EXP`` (the writer is
:func:`grainfall.civ.experiment.make_experiment`) writes::

    EXP/
      experiment.json  kind = "experiment", version, git revision, created, command, status
                       (running | finished | partial), camera (pixel size [m], fps [1/s], frame
                       shape, origin [m]), t0 [s], the cell box, frames (count, sources, bad
                       ones), pairs, CIV options, gray calibration, front options, statistics
      system.toml      the physical system (a grainfall Config: the preset, the cell's width and
                       height measured from the frames, the frame interval)
      civ.nc           the velocity-field dataset of docs/architecture.md, source = "civ", one
                       time slice per pair at the time of its first frame from the flip, with
                       rho_d (the gray-level density of that frame) and frame_pair
      pairs/, report.json   CIV pair files (reused by a re-run) and the batch report
      density.nc       rho_d (time, y, x): the gray-level density of every frame, bin x bin blocks
      front.nc         per frame: front_y, interface_y, top_y [m] and the row profile of rho_d
      analysis/, figures/   created on demand

Times are measured from the flip (``t = k / fps - t0`` for frame ``k``), coordinates in m with y
up and the origin at the bottom-left corner of the cell, as in a run directory. The gray-level
density (Sec. IV of Niebling et al. 2010: "we estimated the density field from the pixel gray
values") is linear in the gray level, 0 for the empty cell and 1 for the dense packing
(:class:`GrayCalibration`). This module reads experiment directories (:func:`open_experiment`,
:func:`open_dataset` for runs and experiments alike) and holds the image measures that need only
numpy: the gray calibration, the density maps and profiles, the front and its statistics.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grainfall.errors import RunDirectoryError
from grainfall.io.images import Camera, to_float_frame

__all__ = [
    "linear_slope",
    "KIND",
    "EXPERIMENT_FILE",
    "SYSTEM_FILE",
    "FIELDS_FILE",
    "DENSITY_FILE",
    "FRONT_FILE",
    "ExperimentError",
    "GrayCalibration",
    "calibrate_gray",
    "block_mean",
    "row_profile",
    "detect_front",
    "front_statistics",
    "Experiment",
    "open_experiment",
    "open_dataset",
    "is_experiment",
    "provenance",
    "json_ready",
]

KIND = "experiment"
EXPERIMENT_FILE = "experiment.json"
SYSTEM_FILE = "system.toml"
FIELDS_FILE = "civ.nc"
DENSITY_FILE = "density.nc"
FRONT_FILE = "front.nc"

#: The gray levels of the packing and of the empty cell must differ by at least this much.
MIN_CONTRAST = 4.0


class ExperimentError(RunDirectoryError):
    """A path that is not a (complete) experiment directory, or a recording that cannot make one."""


# =============================================================================================
# The gray-level density (Sec. IV)
# =============================================================================================
@dataclass(frozen=True)
class GrayCalibration:
    """The linear map from gray level to density: ``rho_d = (g - empty) / (dense - empty)``.

    ``empty`` and ``dense`` are the gray levels (0-255 scale, :func:`~grainfall.io.images.\
to_float_frame`) of the empty cell and of the dense packing; the map is the same for a
    front-lit view (grains brighter than the background) and a back-lit one (darker).
    ``method`` is ``"given"`` or ``"auto"`` (:func:`calibrate_gray`), ``frame`` the frame index it
    was measured on, ``window`` the side [pixels] of the smoothing used to measure it.
    """

    empty: float
    dense: float
    method: str = "given"
    frame: int | None = None
    window: int = 7

    def __post_init__(self) -> None:
        for name in ("empty", "dense"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 <= v <= 255):
                raise ValueError(f"gray_{name}: must be a gray level in [0, 255], got {v!r}")
        if abs(self.dense - self.empty) < MIN_CONTRAST:
            raise ValueError(
                f"gray_dense {self.dense:g} and gray_empty {self.empty:g}: must differ by at "
                f"least {MIN_CONTRAST:g} gray levels (the packing must be told from the empty cell)"
            )

    def density(self, frame: np.ndarray) -> np.ndarray:
        """The per-pixel density proxy of a gray frame (float32, linear, not clipped: averages
        of it are the proxy of the averaged gray level)."""
        g = to_float_frame(frame)
        return ((g - np.float32(self.empty)) / np.float32(self.dense - self.empty)).astype(
            np.float32
        )

    def to_dict(self) -> dict[str, Any]:
        """The calibration as plain data (experiment.json)."""
        return asdict(self)


def _otsu(values: np.ndarray) -> float:
    """Otsu's threshold of a 1-D sample (256 bins over its range)."""
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        return lo
    hist, edges = np.histogram(values, bins=256, range=(lo, hi))
    mids = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * mids)
    mean0 = m0 / np.maximum(w0, 1)
    mean1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mean0 - mean1) ** 2
    return float(mids[int(np.argmax(between[:-1]))]) if hist.size > 1 else lo


def calibrate_gray(
    frame: np.ndarray,
    region: np.ndarray | None = None,
    window: int = 7,
    frame_index: int | None = 0,
) -> GrayCalibration:
    """The gray levels of the empty cell and of the dense packing, measured on one frame.

    The frame (the first one by default: the packing just after the flip, above the empty part
    of the cell) is smoothed over ``window`` x ``window`` pixels and split in two classes by
    Otsu's threshold; the class with the stronger grain-scale texture (the local standard
    deviation of the raw gray levels) is the packing, the other the empty cell, and each gray
    level is its class' mean away from the edge between them (the classes eroded by the window):
    the mean, because the density proxy is linear and averaged. ``region`` (bool, frame shape)
    limits it to the cell.

    Raises ``ValueError`` if the frame does not show both (contrast below :data:`MIN_CONTRAST`
    gray levels, or one class under 2 % of the pixels): give the gray levels instead.
    """
    from scipy.ndimage import uniform_filter

    g = to_float_frame(frame).astype(np.float64)
    w = max(1, int(window))
    mean = uniform_filter(g, w, mode="nearest")
    var = np.maximum(uniform_filter(g * g, w, mode="nearest") - mean * mean, 0.0)
    sel = np.ones(g.shape, bool) if region is None else np.asarray(region, bool)
    m, s = mean[sel], np.sqrt(var[sel])
    where = f"frame {frame_index}" if frame_index is not None else "the calibration frame"
    hint = "give the gray levels (--gray-empty, --gray-dense) or another --calibration-frame"
    if m.size < 16:
        raise ValueError(f"{where}: too few pixels in the cell to calibrate the gray levels")
    thr = _otsu(m)
    low, high = m <= thr, m > thr
    if min(low.mean(), high.mean()) < 0.02:
        raise ValueError(f"{where} does not show both the packing and the empty cell; {hint}")
    a, b = _class_mean(mean, sel, mean <= thr, w), _class_mean(mean, sel, mean > thr, w)
    if b - a < MIN_CONTRAST:
        raise ValueError(
            f"{where}: the packing and the empty cell differ by {b - a:.1f} gray levels only "
            f"(need {MIN_CONTRAST:g}); {hint}"
        )
    dense_high = float(np.median(s[high])) >= float(np.median(s[low]))
    empty, dense = (a, b) if dense_high else (b, a)
    return GrayCalibration(empty, dense, "auto", frame_index, w)


def _class_mean(smooth: np.ndarray, region: np.ndarray, cls: np.ndarray, window: int) -> float:
    """Mean of the smoothed gray levels of one class, away from its edges (the class eroded by
    the smoothing window, so that the smeared edge between packing and empty cell is left out;
    the whole class if the erosion leaves too little)."""
    from scipy.ndimage import binary_erosion

    mask = cls & region
    inner = binary_erosion(mask, iterations=max(1, window // 2 + 1)) if window > 1 else mask
    use = inner if inner.sum() >= max(16, 0.1 * mask.sum()) else mask
    return float(smooth[use].mean())


def block_mean(a: np.ndarray, bin_size: int) -> np.ndarray:
    """Means of ``bin_size`` x ``bin_size`` blocks of a 2-D array (the last, partial blocks
    included; NaN pixels left out)."""
    b = max(1, int(bin_size))
    rows, cols = a.shape
    nr, nc = -(-rows // b), -(-cols // b)
    pad = np.full((nr * b, nc * b), np.nan, np.float64)
    pad[:rows, :cols] = a
    blocks = pad.reshape(nr, b, nc, b)
    with np.errstate(invalid="ignore"):
        return np.nanmean(blocks, axis=(1, 3))


def row_profile(density: np.ndarray, smooth: int = 3) -> np.ndarray:
    """Row means of a density map (rows in image order, NaN pixels left out), smoothed by a
    running mean over ``smooth`` rows (1: none)."""
    with np.errstate(invalid="ignore"):
        prof = np.nanmean(np.asarray(density, np.float64), axis=1)
    k = max(1, int(smooth))
    if k > 1 and prof.size >= k:
        from scipy.ndimage import uniform_filter1d

        prof = uniform_filter1d(prof, k, mode="nearest")
    return prof


def detect_front(profile: np.ndarray, y: np.ndarray, threshold: float = 0.3) -> tuple[float, float]:
    """``(front_y, top_y)`` [m] of one density profile: the lower edge of the lowest row and the
    upper edge of the highest row whose mean density reaches ``threshold`` ("the lowest dense
    row": the bottom of the falling material, or of the sediment once it has landed; and the top
    of the material). ``y`` [m] are the rows' centres (any order); NaN if no row is dense."""
    prof = np.asarray(profile, np.float64)
    y = np.asarray(y, np.float64)
    dense = np.nonzero(prof >= threshold)[0]
    if dense.size == 0:
        return float("nan"), float("nan")
    half = 0.5 * abs(float(y[1] - y[0])) if y.size > 1 else 0.0
    yd = y[dense]
    return float(yd.min() - half), float(yd.max() + half)


def linear_slope(t: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of ``v(t)`` [units of v per unit of t] and its standard error (NaN
    with fewer than 2, resp. 3, finite points)."""
    ok = np.isfinite(t) & np.isfinite(v)
    t, v = t[ok], v[ok]
    if t.size < 2 or np.ptp(t) <= 0:
        return float("nan"), float("nan")
    tm = t - t.mean()
    sxx = float(np.sum(tm * tm))
    b = float(np.sum(tm * (v - v.mean())) / sxx)
    if t.size < 3:
        return b, float("nan")
    res = v - v.mean() - b * tm
    return b, math.sqrt(float(np.sum(res * res)) / (t.size - 2) / sxx)


def front_statistics(
    time: np.ndarray,
    front_y: np.ndarray,
    interface_y: np.ndarray | None = None,
    top_y: np.ndarray | None = None,
    bottom: float = 0.0,
    margin: float = 2.8e-4,
) -> dict[str, float]:
    """The statistics of a front series (times [s] from the flip), the same for an experiment's
    frames and a simulation's rendered snapshots.

    - ``impact_time`` [s]: when the front first comes within ``margin`` [m] (default two grain
      diameters of 140 um) of the ``bottom`` [m], interpolated between frames (NaN: never);
    - ``front_speed`` [m/s]: the least-squares descent speed of ``front_y`` from the flip to the
      impact (every frame at t >= 0 before it; the whole series after the flip without impact),
      with ``front_speed_err``, its standard error;
    - ``interface_speed`` [m/s]: the least-squares rise speed of ``interface_y`` (the paper's
      "interface between the top layer and the dynamic zone") over the same frames;
    - ``top_speed`` [m/s]: the descent speed of ``top_y`` over the same frames.
    """
    t = np.asarray(time, np.float64)
    f = np.asarray(front_y, np.float64)
    after = t >= 0
    low = after & np.isfinite(f) & (f <= bottom + margin)
    out: dict[str, float] = {"impact_time": float("nan")}
    window = after.copy()
    if low.any():
        k = int(np.argmax(low))
        window &= t < t[k]
        prev = np.nonzero(window & np.isfinite(f))[0]
        ti = float(t[k])
        if prev.size:
            j = int(prev[-1])
            level = bottom + margin
            frac = (f[j] - level) / (f[j] - f[k]) if f[j] != f[k] else 1.0
            ti = float(t[j] + np.clip(frac, 0.0, 1.0) * (t[k] - t[j]))
        out["impact_time"] = ti
    s, e = linear_slope(t[window], f[window])
    out["front_speed"], out["front_speed_err"] = -s, e
    if interface_y is not None:
        s, e = linear_slope(t[window], np.asarray(interface_y, np.float64)[window])
        out["interface_speed"], out["interface_speed_err"] = s, e
    if top_y is not None:
        s, e = linear_slope(t[window], np.asarray(top_y, np.float64)[window])
        out["top_speed"], out["top_speed_err"] = -s, e
    out["fall_frames"] = float(np.count_nonzero(window & np.isfinite(f)))
    return out


# =============================================================================================
# Reading an experiment directory
# =============================================================================================
def is_experiment(path: str | Path) -> bool:
    """Whether ``path`` holds an experiment directory (an ``experiment.json`` of that kind)."""
    p = Path(path) / EXPERIMENT_FILE
    try:
        return json.loads(p.read_text()).get("kind") == KIND
    except (OSError, ValueError, AttributeError):
        return False


class Experiment:
    """An experiment directory opened for reading; the attributes a run's readers use.

    ``path``; ``meta`` (experiment.json); ``config`` (the physical system, a
    :class:`grainfall.config.Config` whose ``width``, ``height`` [m] are the cell's, measured as
    pixels x pixel size); ``camera`` (:class:`~grainfall.io.images.Camera`, its origin the cell
    coordinates of the frame's bottom-left corner); ``t0`` [s]; ``fields`` (the CIV velocity-field
    dataset, lazy); ``density`` (rho_d of every frame, lazy); ``front`` (the front series,
    loaded); ``statistics`` (a dict); ``analysis_dir`` and ``figures_dir`` (created on demand);
    ``particles`` and ``fluid`` are None (a recording has no grains or gas to read).
    """

    kind = KIND
    particles = None
    fluid = None

    def __init__(self, path: str | Path) -> None:
        from grainfall.config import ConfigError, load_config

        self.path = Path(path)
        meta_file = self.path / EXPERIMENT_FILE
        hint = "give a directory written by `grainfall civ ... --t0 T0 --out EXP`"
        if not self.path.is_dir():
            raise ExperimentError(f"{self.path}: no such directory; {hint}")
        try:
            self.meta: dict[str, Any] = json.loads(meta_file.read_text())
        except FileNotFoundError:
            raise ExperimentError(f"{self.path}: not an experiment directory (no "
                                  f"{EXPERIMENT_FILE}); {hint}") from None  # fmt: skip
        except (OSError, ValueError) as err:
            raise ExperimentError(f"{meta_file}: cannot be read ({err}); the experiment "
                                  "directory is damaged: make it again") from err  # fmt: skip
        if not isinstance(self.meta, dict) or self.meta.get("kind") != KIND:
            raise ExperimentError(f"{meta_file}: not of kind {KIND!r}; {hint}")
        try:
            self.config = load_config(self.path / SYSTEM_FILE)
        except (OSError, ConfigError) as err:
            raise ExperimentError(
                f"{self.path / SYSTEM_FILE}: cannot be read ({err}); the experiment directory is "
                "damaged: make it again"
            ) from err
        cam = self.meta["camera"]
        self.camera = Camera(float(cam["pixel_size"]), float(cam["fps"]),
                             tuple(cam["frame_shape"]), tuple(cam["origin"]))  # fmt: skip
        self.t0 = float(self.meta.get("t0", 0.0))
        self._fields: Any = None
        self._density: Any = None
        self._front: Any = None

    def _open(self, name: str) -> Any:
        import xarray as xr

        p = self.path / name
        if not p.exists():
            raise ExperimentError(f"{p} does not exist: the experiment was not finished "
                                  "(run the same `grainfall civ` command again)")  # fmt: skip
        return xr.open_dataset(p, engine="h5netcdf")

    @property
    def width(self) -> float:
        """Cell width [m]."""
        return float(self.config.width)

    @property
    def height(self) -> float:
        """Cell height [m]."""
        return float(self.config.height)

    @property
    def fields(self) -> Any:
        """The CIV velocity-field dataset (civ.nc; dims time, y, x; times from the flip)."""
        if self._fields is None:
            self._fields = self._open(FIELDS_FILE)
        return self._fields

    @property
    def density(self) -> Any:
        """The gray-level density of every frame (density.nc: ``rho_d`` (time, y, x))."""
        if self._density is None:
            self._density = self._open(DENSITY_FILE)
        return self._density

    @property
    def front(self) -> Any:
        """The front series (front.nc: ``front_y``, ``interface_y``, ``top_y`` [m] over time and
        the density ``profile`` (time, y)), loaded."""
        if self._front is None:
            with self._open(FRONT_FILE) as ds:
                self._front = ds.load()
        return self._front

    @property
    def statistics(self) -> dict[str, float]:
        """The front statistics measured from the images (:func:`front_statistics`)."""
        stats = self.meta.get("statistics") or {}
        return {k: float("nan") if v is None else float(v) for k, v in stats.items()}

    @property
    def analysis_dir(self) -> Path:
        """EXP/analysis, created on demand."""
        p = self.path / "analysis"
        p.mkdir(exist_ok=True)
        return p

    @property
    def figures_dir(self) -> Path:
        """EXP/figures, created on demand."""
        p = self.path / "figures"
        p.mkdir(exist_ok=True)
        return p

    def analysis_is_current(self) -> bool:
        """Whether EXP/analysis holds an analysis of the directory as it is now: ``summary.nc``
        exists, is at least as new as experiment.json, civ.nc and front.nc (rewritten by a re-run
        of ``grainfall civ``) and was written by this grainfall version; the rule of
        :meth:`grainfall.io.rundir.Run.analysis_is_current`."""
        from grainfall.io.rundir import summary_is_current

        return summary_is_current(self.path / "analysis" / "summary.nc", self.inputs)

    @property
    def inputs(self) -> list[Path]:
        """The files an analysis of this directory is computed from: experiment.json, civ.nc and
        front.nc (rewritten by a re-run of ``grainfall civ``)."""
        return [self.path / n for n in (EXPERIMENT_FILE, FIELDS_FILE, FRONT_FILE)]

    def close(self) -> None:
        """Close the open datasets."""
        for ds in (self._fields, self._density):
            if ds is not None:
                ds.close()
        self._fields = self._density = None

    def __enter__(self) -> Experiment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Experiment({str(self.path)!r}, status={self.meta.get('status')!r})"


def open_experiment(path: str | Path) -> Experiment:
    """Open an experiment directory (written by ``grainfall civ ... --t0``) for reading.

    Raises :class:`ExperimentError` (a :class:`~grainfall.errors.RunDirectoryError`) naming the
    path for a directory that is not one or is damaged."""
    return Experiment(path)


def open_dataset(path: str | Path) -> Any:
    """A run directory (:func:`grainfall.io.rundir.open_run`) or an experiment directory
    (:func:`open_experiment`), whichever ``path`` holds; both have ``path``, ``config`` (with
    ``width``, ``height`` [m]), ``meta``, ``analysis_dir``, ``figures_dir``, and ``kind``
    (``"run"`` for a run, via ``getattr(obj, "kind", "run")``)."""
    if is_experiment(path):
        return open_experiment(path)
    from grainfall.io.rundir import open_run

    return open_run(path)


def provenance() -> dict[str, Any]:
    """``package``, ``version``, ``git_revision`` and ``created`` (now, ISO 8601): a meta file's."""
    import time

    from grainfall._version import __version__
    from grainfall.io.rundir import git_revision

    return {"package": "grainfall", "version": __version__, "git_revision": git_revision(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}  # fmt: skip


def json_ready(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with numpy scalars and arrays made JSON-friendly, non-finite floats as None."""

    def conv(v: Any) -> Any:
        if isinstance(v, Mapping):
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, list | tuple | np.ndarray):
            return [conv(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    return conv(dict(data))
