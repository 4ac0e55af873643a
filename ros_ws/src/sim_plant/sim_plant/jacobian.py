"""Complex-step differentiation, batched over columns.

Hand-written because no maintained library does batched complex-step Jacobians of numpy code;
it is exact to rounding (no subtractive cancellation), unlike finite differences, and costs one
vectorised evaluation of the function for all columns at once.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

STEP = 1e-30


def complex_step_jacobian(fun: Callable[[np.ndarray], np.ndarray], z: np.ndarray,
                          columns: np.ndarray | None = None) -> np.ndarray:
    """d fun / d z at z. ``fun`` maps (n,) -> (m,) and must also map (n, K) -> (m, K) column-wise
    with complex input. ``columns`` restricts the derivative to those entries of z."""
    z = np.asarray(z, dtype=float)
    cols = np.arange(z.size) if columns is None else np.asarray(columns)
    zz = np.repeat(z[:, None], cols.size, axis=1).astype(complex)
    zz[cols, np.arange(cols.size)] += 1j * STEP
    return np.imag(fun(zz)) / STEP
