"""The CIV settings in one typed, frozen object: :class:`CivOptions`.

Every parameter of the method of Sec. II of Niebling et al., PRE 82, 011301 (2010) (Eqs. 1-7) and
of the options beyond the paper, with the paper's defaults (zones of ``(2i+1)^2`` pixels,
``i = 3``; shifts up to ``l = 6`` pixels; integer displacements; no zone means subtracted). The
camera (pixel size, frame rate, origin) is not a CIV option: it is given next to the options.

:meth:`CivOptions.fingerprint` is the reuse signature of pair files (``pairs/pair_*.nc``): a pair
file is reused when its ``options`` attribute equals the fingerprint of the run asking for it.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from grainfall.errors import GrainfallError

PAPER_HALF_WINDOW = 3  #: i, Sec. II: correlation zones of (2i+1)^2 = 7 x 7 pixels
PAPER_SEARCH = 6  #: l, Sec. II: shifts |dx|, |dy| <= 6 pixels

#: Options added with the multi-pass method and their defaults: they enter the fingerprint of a
#: pair file only when they differ from these, so that older pair files stay reusable.
MULTIPASS_DEFAULTS: dict[str, Any] = {
    "passes": 1,
    "refine_search": 1,
    "smooth_half_window": 1,
    "tolerance": None,
}

#: With an integer ``half_window`` i, the passes after the first use zones of half-size i + this.
REFINE_WIDENING = 1

#: Sub-pixel methods: True and "gauss9"/"gauss2d" = 2-D Gaussian fit, "gauss3" = three-point fits.
SUBPIXEL_METHODS: dict[bool | str, int] = {True: 2, "gauss9": 2, "gauss2d": 2, "gauss3": 1}

__all__ = [
    "PAPER_HALF_WINDOW",
    "PAPER_SEARCH",
    "SUBPIXEL_METHODS",
    "MULTIPASS_DEFAULTS",
    "REFINE_WIDENING",
    "CivOptions",
    "CivOptionsError",
]


class CivOptionsError(GrainfallError, ValueError):
    """Invalid CIV options; the message names the field and the allowed range."""


def _format_error(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(options)"
        if e["type"] == "extra_forbidden":
            allowed = ", ".join(CivOptions.model_fields)
            lines.append(f"  {key}: not a CIV option (the options are: {allowed})")
            continue
        msg = e["msg"].removeprefix("Value error, ")
        ctx = e.get("ctx") or {}
        bounds = [
            f"{sym} {ctx[name]}"
            for name, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))
            if name in ctx
        ]
        if bounds:
            msg += f" (allowed: {' and '.join(bounds)})"
        lines.append(f"  {key}: {msg}; got {e.get('input')!r}")
    return "invalid CIV options:\n" + "\n".join(lines)


class CivOptions(BaseModel):
    """The CIV settings (Sec. II, Eqs. 1-7); the defaults are the paper's.

    Frozen: change a copy with :meth:`replace`. Invalid values raise :class:`CivOptionsError`
    (a ``ValueError``) naming the field and the allowed range.
    """

    model_config = ConfigDict(
        frozen=True, extra="forbid", allow_inf_nan=False, arbitrary_types_allowed=True
    )

    half_window: int | tuple[int, ...] = Field(
        PAPER_HALF_WINDOW,
        description="i of Eq. (2): zones of (2i+1)^2 pixels [pixels]; with several passes, one "
        "per pass (the last one repeated), or one i: i + 1 after pass 1",
    )
    search: int = Field(
        PAPER_SEARCH, ge=0, description="l of Eq. (5): shifts |dx|, |dy| <= l are tried [pixels]"
    )
    average_half_window: int | None = Field(
        None,
        ge=0,
        description="half-size of the Eqs. (6)-(7) window [pixels]; None: half_window; 0: off",
    )
    subpixel: bool | str = Field(
        False,
        description="sub-pixel peak fit (not in the paper): False, True/'gauss9'/'gauss2d' "
        "(2-D Gaussian), 'gauss3' (three-point fits)",
    )
    zero_mean: bool = Field(False, description="subtract the zone means (not in the paper)")
    region_mask: np.ndarray | None = Field(
        None, description="static boolean mask, frame shape, True where vectors are wanted"
    )
    min_std: float | None = Field(
        None, ge=0.0, description="zones below this gray-level std are invalid [8-bit levels]"
    )
    outlier_threshold: float | None = Field(
        None, gt=0.0, description="normalised median test threshold on the raw displacement [-]"
    )
    grid_stride: int = Field(1, ge=1, description="output every n-th pixel of the dense field [-]")
    passes: int = Field(
        1,
        ge=1,
        description="1: the paper's method; more: window-deformation passes after it (not in the "
        "paper, grainfall.civ.multipass)",
    )
    refine_search: int = Field(
        1,
        ge=1,
        description="later passes: correlations at shifts |dx|, |dy| <= this around zero, the "
        "maximum over one pixel less, the peak fit on the 3 x 3 around it [pixels]",
    )
    smooth_half_window: int = Field(
        1, ge=0, description="half-size of the smoothing after each later pass [pixels]; 0: off"
    )
    tolerance: float | None = Field(
        None, gt=0.0, description="stop the passes when the rms correction is below [pixels]"
    )

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as err:
            raise CivOptionsError(_format_error(err)) from None

    @field_validator("subpixel", mode="before")
    @classmethod
    def _check_subpixel(cls, v: Any) -> Any:
        if isinstance(v, str) and v in SUBPIXEL_METHODS:
            return v
        if v is None or (isinstance(v, bool | int | np.integer | np.bool_) and v in (0, 1)):
            return bool(v)
        raise ValueError("must be False, True, 'gauss3', 'gauss9' or 'gauss2d'")

    @field_validator("half_window", mode="before")
    @classmethod
    def _check_half_window(cls, v: Any) -> Any:
        if isinstance(v, str):
            v = [p for p in v.replace(" ", "").split(",") if p]
        if isinstance(v, list | tuple | np.ndarray):
            try:
                vals = tuple(int(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError("must be an integer or a list of integers, one per pass") from None
            if not vals:
                raise ValueError("needs at least one value")
            v = vals[0] if len(vals) == 1 else vals
        items = v if isinstance(v, tuple) else (v,)
        for x in items:
            if isinstance(x, bool) or not isinstance(x, int | np.integer) or x < 1:
                raise ValueError("must be >= 1 (an integer, or one per pass)")
        return tuple(int(x) for x in v) if isinstance(v, tuple) else int(v)

    @model_validator(mode="after")
    def _check_passes(self) -> CivOptions:
        if isinstance(self.half_window, tuple) and len(self.half_window) > self.passes:
            raise ValueError(
                f"half_window gives {len(self.half_window)} zone sizes for {self.passes} pass(es): "
                f"give passes >= {len(self.half_window)} (or one half_window per pass)"
            )
        return self

    @field_validator("region_mask", mode="before")
    @classmethod
    def _check_mask(cls, v: Any) -> Any:
        if v is None:
            return None
        mask = np.array(v, dtype=bool)  # a copy: the options never share the caller's array
        if mask.ndim != 2:
            raise ValueError(f"must be a 2-D boolean array of the frame shape, got {mask.ndim}-D")
        mask.setflags(write=False)
        return mask

    # -- equality and hashing (the mask compares by value) --------------------------------------
    def _key(self) -> tuple[Any, ...]:
        m = self.region_mask
        mask = None if m is None else (m.shape, np.packbits(m).tobytes())
        fields = CivOptions.model_fields
        return tuple(mask if k == "region_mask" else getattr(self, k) for k in fields)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CivOptions):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    # -- derived values ---------------------------------------------------------------------------
    @property
    def average_window(self) -> int:
        """Half-size of the Eqs. (6)-(7) window actually used [pixels] (0: no averaging)."""
        if self.average_half_window is None:
            return self.half_windows[0]
        return self.average_half_window

    @property
    def multipass(self) -> bool:
        """True with more than one pass (window deformation, not the paper's method alone)."""
        return self.passes > 1

    @property
    def half_windows(self) -> tuple[int, ...]:
        """``i`` of every pass [pixels], ``passes`` values: a tuple ``half_window`` as given (a
        short one repeats its last); an integer ``i``: ``i`` for pass 1 (the paper's zones) and
        ``i + 1`` for the later passes (:data:`REFINE_WIDENING`: less noise in their sub-pixel
        fits, measured better on every test case of docs/civ.md)."""
        if isinstance(self.half_window, tuple):
            hw = self.half_window
        else:
            hw = (self.half_window, self.half_window + REFINE_WIDENING)
        return tuple(hw[min(k, len(hw) - 1)] for k in range(self.passes))

    @property
    def margin(self) -> int:
        """Pixels dropped at every edge of the frame: ``i + l`` of pass 1 [pixels]."""
        return self.half_windows[0] + self.search

    def replace(self, **changes: Any) -> CivOptions:
        """A copy with ``changes`` (validated); the fields given explicitly stay explicit."""
        given = {k: getattr(self, k) for k in self.model_fields_set}
        return CivOptions(**{**given, **changes})

    def fingerprint(
        self, pixel_size: float, fps: float, origin: tuple[float, float] | None = None
    ) -> str:
        """The reuse signature of a pair file computed with these options and this camera.

        JSON (sorted keys) of ``pixel_size`` [m], ``fps`` [1/s], ``grid_stride``, the fields given
        explicitly when the options were made (``model_fields_set``) and ``origin`` [m] if given:
        the signature the pair loops wrote before :class:`CivOptions` existed, so their pair files
        stay reusable. Hence ``CivOptions()`` and ``CivOptions(half_window=3)`` compute the same
        field but have different fingerprints (as ``civ_batch(...)`` and
        ``civ_batch(..., half_window=3)`` had). Values are in the field's type (``min_std=4`` is
        ``4.0``); a region mask enters as a SHA-256 digest of its shape and bits; the multi-pass
        options (``passes``, ``refine_search``, ``smooth_half_window``, ``tolerance``) only when
        they differ from their defaults (:data:`MULTIPASS_DEFAULTS`), a ``half_window`` per pass
        as a list.
        """
        sig: dict[str, Any] = {"pixel_size": pixel_size, "fps": fps}
        for k in self.model_fields_set:
            v = getattr(self, k)
            if k in MULTIPASS_DEFAULTS and v == MULTIPASS_DEFAULTS[k]:
                continue  # the multi-pass options enter only when not at their defaults
            if k == "region_mask" and v is not None:
                h = hashlib.sha256(repr(v.shape).encode() + np.packbits(v).tobytes())
                v = f"sha256:{h.hexdigest()}"
            sig[k] = v
        sig["grid_stride"] = self.grid_stride
        if origin is not None:
            sig["origin"] = origin
        return json.dumps(sig, sort_keys=True, default=str)

    @classmethod
    def from_kwargs(
        cls, kwargs: dict[str, Any], where: str, options: CivOptions | None = None
    ) -> CivOptions:
        """The options of a wrapper (``civ_sequence``, ``civ_batch``, ``civ_on_cluster``):
        ``options`` if given, else made from the wrapper's ``**kwargs`` (not both).

        An unknown keyword is a ``TypeError`` naming it, as for any Python function.
        """
        if options is not None:
            if kwargs:
                raise TypeError(f"{where}(): give the CIV settings as options= or as keywords")
            if not isinstance(options, CivOptions):
                raise TypeError(f"{where}(): options must be a CivOptions, not {options!r}")
            return options
        unknown = sorted(set(kwargs) - set(cls.model_fields))
        if unknown:
            raise TypeError(f"{where}() got an unexpected keyword argument {unknown[0]!r}")
        return cls(**kwargs)
