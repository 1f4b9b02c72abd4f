"""Correlation image velocimetry (CIV), Sec. II of Niebling et al., PRE 82, 011301 (2010).

The package by stage (docs/civ.md):

* :mod:`~grainfall.civ.options` -- :class:`CivOptions`, every CIV setting with the paper's
  defaults, and the fingerprint of pair files;
* :mod:`~grainfall.civ.correlate` -- Eqs. (1)-(5): the normalised cross-correlation search, the
  sub-pixel fits (Numba kernels), :func:`correlate`;
* :mod:`~grainfall.civ.validate` -- the normalised median test, outlier replacement;
* :mod:`~grainfall.civ.average` -- Eqs. (6)-(7): the correlation-weighted running average;
* :mod:`~grainfall.civ.deform`, :mod:`~grainfall.civ.residual`, :mod:`~grainfall.civ.multipass`
  -- multi-pass window deformation (``passes > 1``, beyond the paper): B-spline deformation of
  both frames, the correlation near zero shift, the pass loop;
* :mod:`~grainfall.civ.dataset` -- :func:`civ_pair`: one pair -> velocity-field dataset;
* :mod:`~grainfall.civ.batch` -- :func:`run_pairs`, the pair loop (serial or on an executor),
  and its wrappers :func:`civ_sequence`, :func:`civ_batch`;
* :mod:`~grainfall.civ.check` -- the CIV test of Figs. 3-4 (:func:`civ_test`).

Thread settings: :func:`grainfall.parallel.set_threads`.
"""

from grainfall.civ.average import correlation_weight, weighted_average
from grainfall.civ.batch import BatchReport, civ_batch, civ_sequence, run_pairs
from grainfall.civ.check import CivTestResult, civ_test, civ_test_run, select_pair, simulation_field
from grainfall.civ.correlate import CorrelationResult, correlate
from grainfall.civ.dataset import civ_pair
from grainfall.civ.options import PAPER_HALF_WINDOW, PAPER_SEARCH, CivOptions, CivOptionsError
from grainfall.civ.validate import normalized_median_test, replace_outliers

__all__ = [
    "PAPER_HALF_WINDOW",
    "PAPER_SEARCH",
    "CivOptions",
    "CivOptionsError",
    "CorrelationResult",
    "correlation_weight",
    "correlate",
    "weighted_average",
    "normalized_median_test",
    "replace_outliers",
    "civ_pair",
    "run_pairs",
    "civ_sequence",
    "civ_batch",
    "BatchReport",
    "CivTestResult",
    "civ_test",
    "civ_test_run",
    "simulation_field",
    "select_pair",
]
