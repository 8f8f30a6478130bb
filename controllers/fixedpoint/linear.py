"""The real-valued linear model behind a signal graph or an integer program (design time).

:class:`LinearModel` is ``x[k+1] = A x[k] + B u[k]; y[k] = C x[k] + D u[k]``;
:func:`register_rows` expresses every register of a graph as a linear function of
[states; inputs]. Both need numpy: the design toolchain (:mod:`.program`) imports this module at
its top, the firmware-side executor (:mod:`.intprogram`) only when a model is asked for.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["FloatArray", "LinearModel", "register_rows"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class LinearModel:
    """x[k+1] = A x[k] + B u[k]; y[k] = C x[k] + D u[k] (real-valued)."""

    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: FloatArray

    @property
    def poles(self) -> npt.NDArray[np.complex128]:
        """Eigenvalues of A."""
        if self.A.size == 0:
            return np.zeros(0, dtype=np.complex128)
        return np.asarray(np.linalg.eigvals(self.A), dtype=np.complex128)

    @property
    def spectral_radius(self) -> float:
        """max |pole| (0 for a static gain)."""
        p = self.poles
        return float(np.max(np.abs(p))) if p.size else 0.0


def register_rows(
    n_in: int,
    n_st: int,
    n_reg: int,
    statements: Sequence[tuple[int, Sequence[tuple[int, float]]]],
) -> FloatArray:
    """Each register as a linear function of [states; inputs] (one row per register)."""
    rows = np.zeros((n_reg, n_st + n_in))
    for i in range(n_in):
        rows[i, n_st + i] = 1.0
    for k in range(n_st):
        rows[n_in + k, k] = 1.0
    for target, terms in statements:
        r = np.zeros(n_st + n_in)
        for src, w in terms:
            r += w * rows[src]
        rows[target] = r
    return rows
