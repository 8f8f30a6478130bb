"""Discretization: thin, checked wrappers over python-control ``sample_system``.

The timebase follows python-control: ``dt=0`` continuous, ``dt>0`` sampled (seconds),
``dt=True`` sampled with unspecified period. A continuous system is sampled at ``dt`` seconds;
an already discrete system is returned unchanged if its ``dt`` matches.

Methods: ``"zoh"`` (step invariant), ``"foh"``, ``"tustin"`` (bilinear; with
``prewarp_frequency`` in rad/s the response matches the continuous one exactly at that
frequency), ``"matched"`` (pole-zero matching).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from hil.errors import ParameterError

if TYPE_CHECKING:
    import control

__all__ = ["METHODS", "Method", "as_tf", "discretize", "parse_tf"]

Method = Literal["zoh", "foh", "tustin", "matched"]
METHODS: tuple[str, ...] = ("zoh", "foh", "tustin", "matched")


def _check_finite(sys: control.LTI) -> None:
    import control  # design-time library, loaded on first use

    if isinstance(sys, control.TransferFunction):
        arrays = [np.asarray(a, dtype=float) for row in sys.num for a in row]
        arrays += [np.asarray(a, dtype=float) for row in sys.den for a in row]
    else:
        ss = control.ss(sys)
        arrays = [np.asarray(m, dtype=float) for m in (ss.A, ss.B, ss.C, ss.D)]
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise ParameterError("system coefficients must be finite (NaN/inf found)")


def discretize(
    sys: control.LTI,
    dt: float,
    method: Method = "tustin",
    *,
    prewarp_frequency: float | None = None,
) -> control.LTI:
    """Sample a continuous LTI system at ``dt`` seconds.

    :param sys: continuous (``sys.dt == 0``) python-control ``TransferFunction`` or
        ``StateSpace``; a discrete one with the same ``dt`` is returned as is.
    :param dt: sample period in seconds (> 0, finite).
    :param method: ``"zoh"``, ``"foh"``, ``"tustin"`` or ``"matched"``.
    :param prewarp_frequency: Tustin only: frequency (rad/s, below Nyquist) at which the
        discrete response equals the continuous one.
    :returns: the discrete system, of the same class as ``sys``, with ``dt`` set.
    :raises ParameterError: bad ``dt``, method, prewarp frequency or non-finite coefficients.
    """
    import control  # design-time library, loaded on first use

    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not math.isfinite(dt) or dt <= 0:
        raise ParameterError(f"dt must be a finite number of seconds > 0, got {dt!r}")
    if method not in METHODS:
        raise ParameterError(f"method must be one of {METHODS}, got {method!r}")
    _check_finite(sys)
    if sys.dt is not None and sys.dt is not True and sys.dt != 0:
        if math.isclose(float(sys.dt), dt, rel_tol=1e-12):
            return sys
        raise ParameterError(f"system is already discrete with dt={sys.dt}, asked for dt={dt}")
    if prewarp_frequency is not None:
        if method != "tustin":
            raise ParameterError("prewarp_frequency applies to method='tustin' only")
        w = float(prewarp_frequency)
        if not math.isfinite(w) or not 0 < w < math.pi / dt:
            raise ParameterError(
                f"prewarp_frequency must be in (0, pi/dt = {math.pi / dt:.6g}) rad/s, got {w}"
            )
        return control.sample_system(sys, dt, method="tustin", prewarp_frequency=w)
    return control.sample_system(sys, dt, method=method)


def parse_tf(text: str) -> tuple[list[float], list[float]]:
    """Parse ``"b0 b1 ...; a0 a1 ..."`` (descending powers; commas or spaces) into lists.

    :raises ParameterError: malformed text or non-finite coefficients.
    """
    parts = text.split(";")
    if len(parts) != 2:
        raise ParameterError(f"transfer function must be 'num;den', got {text!r}")
    out: list[list[float]] = []
    for part in parts:
        toks = part.replace(",", " ").split()
        if not toks:
            raise ParameterError(f"empty polynomial in {text!r}")
        try:
            vals = [float(t) for t in toks]
        except ValueError as exc:
            raise ParameterError(f"bad coefficient in {text!r}: {exc}") from exc
        if not all(math.isfinite(v) for v in vals):
            raise ParameterError(f"coefficients must be finite in {text!r}")
        out.append(vals)
    return out[0], out[1]


def as_tf(
    num: Sequence[float], den: Sequence[float], dt: float | bool = 0, **kwargs: Any
) -> control.TransferFunction:
    """A SISO python-control transfer function from coefficient lists (descending powers).

    :param dt: python-control timebase (0 continuous, seconds if sampled).
    :raises TypeError: unknown keyword arguments.
    :raises ParameterError: non-finite coefficients or a zero leading denominator.
    """
    import control  # design-time library, loaded on first use

    if kwargs:
        raise TypeError(f"as_tf() got unexpected keyword arguments: {sorted(kwargs)}")
    n = np.asarray(num, dtype=float)
    d = np.asarray(den, dtype=float)
    if not (np.all(np.isfinite(n)) and np.all(np.isfinite(d))):
        raise ParameterError("transfer function coefficients must be finite")
    d = np.trim_zeros(d, "f")
    if d.size == 0:
        raise ParameterError("denominator is zero")
    return control.tf(n, d, dt)
