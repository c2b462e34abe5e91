"""How two implementations' (or importers') fault-degree signals are compared.

While the estimation window is young (``fault_degree_status`` 1, estimating) the degree
is the GLS solution of a nuisance block that cannot yet be separated well: its condition
number reaches 1e10, so round-off differences of the inputs (another plant, another
summation order) show at 1e-9 and the mask at a standard error of 1 can fall on
neighbouring steps.  Those steps are compared relative to the standard error, which is
what such a value means; valid steps relative to the signal's scale."""

import numpy as np

#: fault_degree_status of a valid estimate.
VALID = 2


def degree_difference(a, b, status, std):
    """``(valid, estimating)``: the largest ``|a - b| / max|b|`` over valid steps, and the
    largest ``|a - b| / std`` over the other defined steps.  The NaN pattern must agree
    at valid steps."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    valid = np.asarray(status) == VALID
    assert np.array_equal(np.isnan(a[valid]), np.isnan(b[valid])), "undefined valid entries"
    both = ~np.isnan(a) & ~np.isnan(b)
    scale = max(float(np.nanmax(np.abs(b), initial=0.0)), 1e-300)
    d = np.abs(np.where(both, a - b, 0.0))
    v = float(np.max(np.where(valid & both, d, 0.0), initial=0.0)) / scale
    s = np.asarray(std, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = np.where(~valid & both & (s > 0), d / s, 0.0)
    return v, float(np.max(e, initial=0.0))
