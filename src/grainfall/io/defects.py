"""The defects of a real camera recording, applied to rendered frames (issue 12).

:func:`grainfall.io.render.render_frame` draws an ideal plate-side view; a high-speed camera
adds, in this order (the order light and electrons meet them):

1. **uneven illumination** - a fixed, smooth multiplicative field (lamps off-centre and the
   lens' vignetting): gray ``* (1 + illumination * f(x, y))`` with ``f`` between -1/2 and 1/2
   (peak-to-peak ``illumination``, relative);
2. **a slowly varying background** - stray light that drifts in space and time: a sum of four
   smooth waves, ``background_drift`` gray levels rms, changing over ``drift_period`` [s];
3. **blur** - a Gaussian of ``blur`` pixels (optics, motion during the exposure);
4. **noise** - additive Gaussian noise of ``noise`` gray levels, new in every frame;
5. **quantisation** - rounded and clipped to 8 bits (every rendered frame), or coarser with
   ``bits`` < 8 (the low bits of the converter lost);
6. **dead pixels** - a fraction ``dead_pixels`` of the pixels stuck dark (0) or hot (255),
   the same ones in every frame.

All defects are off by default (a frame is then bitwise the one rendered before they existed).
The fixed ones (illumination, the background's pattern, the dead pixels) come from the camera's
``seed``, the same for every frame of a recording; the noise from the frame's ``noise_seed``; the
drift follows the frame's time [s]. :data:`CAMERA_PRESETS` names sets of values: ``"ideal"``
(all off) and ``"realistic"`` (a fair stand-in for the paper's 8-bit, 512 x 1024 recordings).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

__all__ = ["CameraDefects", "CAMERA_PRESETS", "camera_defects", "illumination_field"]

#: Seed offsets of the camera's fixed patterns (kept apart from the per-grain shades' seed).
_ILLUMINATION_SEED, _BACKGROUND_SEED, _DEAD_SEED = 7_919, 7_927, 7_933


@dataclass(frozen=True)
class CameraDefects:
    """What a camera does to an ideal frame (all off by default; SI units, gray levels 0-255).

    Parameters
    ----------
    blur:
        Standard deviation of a Gaussian blur [pixels], >= 0.
    noise:
        Standard deviation of additive Gaussian noise [gray levels], >= 0.
    illumination:
        Peak-to-peak relative variation of a smooth multiplicative illumination field [-], in
        [0, 1): 0.2 means the gray levels vary by +-10 % over the frame.
    background_drift:
        Rms amplitude of the slowly varying additive background [gray levels], >= 0.
    drift_period:
        Time scale of the background's drift [s], > 0.
    dead_pixels:
        Fraction of pixels stuck dark (0) or hot (255), in [0, 0.1].
    bits:
        Bit depth of the converter, 1-8; 8 is the frames' 8-bit quantisation, fewer bits keep
        only the high bits of each gray level.
    """

    blur: float = 0.0
    noise: float = 0.0
    illumination: float = 0.0
    background_drift: float = 0.0
    drift_period: float = 0.5
    dead_pixels: float = 0.0
    bits: int = 8

    def __post_init__(self) -> None:
        checks = {
            "blur": (self.blur >= 0, ">= 0 pixels"),
            "noise": (self.noise >= 0, ">= 0 gray levels"),
            "illumination": (0 <= self.illumination < 1, "in [0, 1) (relative)"),
            "background_drift": (self.background_drift >= 0, ">= 0 gray levels"),
            "drift_period": (self.drift_period > 0, "> 0 s"),
            "dead_pixels": (0 <= self.dead_pixels <= 0.1, "in [0, 0.1] (a fraction)"),
        }
        for name, (ok, allowed) in checks.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"camera defect {name}: must be a number {allowed}, got {v!r}")
            if not (math.isfinite(float(v)) and ok):
                raise ValueError(f"camera defect {name}: must be {allowed}, got {v!r}")
        if isinstance(self.bits, bool) or not isinstance(self.bits, int | np.integer):
            raise ValueError(f"camera defect bits: must be an integer 1-8, got {self.bits!r}")
        if not 1 <= int(self.bits) <= 8:
            raise ValueError(f"camera defect bits: must be an integer 1-8, got {self.bits!r}")

    @property
    def active(self) -> bool:
        """True if any defect is switched on."""
        return self != CameraDefects(drift_period=self.drift_period)

    def replace(self, **changes: Any) -> CameraDefects:
        """A copy with ``changes`` (None values are ignored: "not given")."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        """The values as a plain dict (for meta files)."""
        return asdict(self)

    # ------------------------------------------------------------------------------------------
    def before_blur(self, img: np.ndarray, seed: int, time: float) -> np.ndarray:
        """Steps 1-2: the illumination field and the drifting background on an ideal frame
        ``img`` (float gray levels, ``(rows, cols)``) at ``time`` [s]."""
        if self.illumination > 0:
            img = img * (1.0 + self.illumination * illumination_field(img.shape, seed))
        if self.background_drift > 0:
            img = img + self.background_drift * _drift(img.shape, seed, time, self.drift_period)
        return img

    def after_quantisation(self, img: np.ndarray, seed: int) -> np.ndarray:
        """Steps 5-6 on an 8-bit frame: coarser quantisation (``bits`` < 8), dead pixels."""
        if self.bits < 8:
            drop = 8 - int(self.bits)
            img = ((img >> drop) << drop).astype(np.uint8)
        if self.dead_pixels > 0:
            rows, cols, stuck = dead_pixel_map(img.shape, self.dead_pixels, seed)
            img = img.copy()
            img[rows, cols] = stuck
        return img


#: Named sets of defects for ``render_frame(defects=...)`` and ``grainfall render --camera``.
CAMERA_PRESETS: dict[str, CameraDefects] = {
    "ideal": CameraDefects(),
    "realistic": CameraDefects(
        blur=0.6,
        noise=2.5,
        illumination=0.25,
        background_drift=4.0,
        drift_period=0.5,
        dead_pixels=1e-4,
        bits=8,
    ),
}


def camera_defects(defects: CameraDefects | str | None = None, **given: Any) -> CameraDefects:
    """The defects of a frame: a preset name (:data:`CAMERA_PRESETS`) or a
    :class:`CameraDefects` (None: all off), with the values ``given`` (not None) replacing its
    own. Raises ``ValueError`` for an unknown preset or a value out of range (naming it)."""
    if defects is None:
        base = CameraDefects()
    elif isinstance(defects, CameraDefects):
        base = defects
    elif isinstance(defects, str):
        if defects not in CAMERA_PRESETS:
            allowed = ", ".join(CAMERA_PRESETS)
            raise ValueError(f"camera preset {defects!r}: unknown (allowed: {allowed})")
        base = CAMERA_PRESETS[defects]
    else:
        raise TypeError(f"defects: a preset name or CameraDefects, not {type(defects).__name__}")
    known = {f.name for f in fields(CameraDefects)}
    unknown = set(given) - known
    if unknown:
        raise TypeError(f"unknown camera defect(s): {', '.join(sorted(unknown))}")
    return base.replace(**given)


# ---------------------------------------------------------------------------------------------
# the fixed patterns
# ---------------------------------------------------------------------------------------------
def illumination_field(shape: tuple[int, int], seed: int) -> np.ndarray:
    """The camera's illumination pattern ``f`` (``(rows, cols)``, min -1/2, max +1/2): a
    vignetting (darker towards the corners) plus a tilt in a random direction (the lamp off
    the axis), both from ``seed``."""
    rng = np.random.default_rng(seed + _ILLUMINATION_SEED)
    rows, cols = shape
    yy, xx = _unit_grid(rows, cols)
    angle = rng.uniform(0, 2 * np.pi)
    f = -(xx**2 + yy**2) + 0.8 * (np.cos(angle) * xx + np.sin(angle) * yy)
    span = float(f.max() - f.min())
    if span <= 0:  # a single pixel
        return np.zeros(shape)
    return (f - f.min()) / span - 0.5


def _unit_grid(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres scaled to [-1, 1] along the longer side (square pixels)."""
    half = 0.5 * max(rows, cols)
    y = (np.arange(rows) + 0.5 - 0.5 * rows) / half
    x = (np.arange(cols) + 0.5 - 0.5 * cols) / half
    return y[:, None], x[None, :]


def _drift(shape: tuple[int, int], seed: int, time: float, period: float) -> np.ndarray:
    """Unit-rms smooth background at ``time`` [s]: four plane waves of one to two periods over
    the frame, each turning at a rate around ``1 / period``."""
    rng = np.random.default_rng(seed + _BACKGROUND_SEED)
    yy, xx = _unit_grid(*shape)
    out = np.zeros(shape)
    n_modes = 4
    for _ in range(n_modes):
        k = np.pi * rng.uniform(0.5, 1.0)  # one to two periods over [-1, 1]
        th = rng.uniform(0, 2 * np.pi)
        omega = 2 * np.pi / period * rng.uniform(0.5, 1.5)
        phase = rng.uniform(0, 2 * np.pi)
        out += np.cos(k * (np.cos(th) * xx + np.sin(th) * yy) + omega * time + phase)
    return out * math.sqrt(2.0 / n_modes)


def dead_pixel_map(
    shape: tuple[int, int], fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stuck pixels of a camera: ``(rows, cols, values)``, ``round(fraction * pixels)`` of
    them (at least one when ``fraction`` > 0), half dark (0) and half hot (255), from ``seed``."""
    rng = np.random.default_rng(seed + _DEAD_SEED)
    n_pix = int(shape[0]) * int(shape[1])
    n = min(n_pix, max(1, int(round(fraction * n_pix))))
    flat = rng.choice(n_pix, n, replace=False)
    values = np.where(rng.random(n) < 0.5, 0, 255).astype(np.uint8)
    return flat // shape[1], flat % shape[1], values
