"""Realizations by name, from keyword arguments or a scenario-style dict.

>>> from controllers.fixedpoint import get_controller
>>> c = get_controller("pid", kp=4096, ki=41, kd=0, frac=12, out_min=-1000, out_max=1000)
>>> c.step(100, 0), c.step(100, 10)
(101, 92)
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from typing import Any

import control
import numpy as np

from hil.errors import ParameterError

from .discretization import as_tf, discretize, parse_tf
from .pid import FixedPID
from .protocols import FirmwareController, MimoController
from .qformat import QFormat
from .realizations import LinearRealization, df1, df2t, sos
from .statespace import state_space

__all__ = [
    "REALIZATIONS",
    "ErrorFeedback",
    "FirmwareController",
    "MimoController",
    "controller_from_dict",
    "get_controller",
    "get_realization",
    "parse_qformat",
    "realization_from_dict",
]


class ErrorFeedback:
    """Run a single-input realization on the error ``sat(setpoint - measurement)``.

    The error is saturated to the realization's input format; setpoint and measurement are raw
    integers in that format, the output is raw in the realization's output format.
    """

    __slots__ = ("_hi", "_lo", "realization")

    def __init__(self, realization: LinearRealization) -> None:
        if realization.n_inputs != 1 or realization.n_outputs != 1:
            raise ParameterError("ErrorFeedback needs a single-input single-output realization")
        self.realization = realization
        self._lo = realization.in_format.min_raw
        self._hi = realization.in_format.max_raw

    def step(self, setpoint: int, measurement: int) -> int:
        """One tick on raw ints."""
        e = setpoint - measurement
        e = self._lo if e < self._lo else self._hi if e > self._hi else e
        return self.realization.step(e)

    def reset(self) -> None:
        """Zero the realization's states."""
        self.realization.reset()


_Q_RE = re.compile(r"^(U?)Q(-?\d+)\.(-?\d+)$")


def parse_qformat(spec: Any) -> QFormat:
    """A :class:`QFormat` from a QFormat, ``"Q3.12"``/``"UQ8.8"`` or ``{word, frac, signed}``."""
    if isinstance(spec, QFormat):
        return spec
    if isinstance(spec, str):
        m = _Q_RE.match(spec.strip())
        if not m:
            raise ParameterError(f"bad Q format {spec!r} (expected e.g. 'Q0.15' or 'UQ8.8')")
        signed = m.group(1) == ""
        ib, fb = int(m.group(2)), int(m.group(3))
        return QFormat(ib + fb + (1 if signed else 0), fb, signed)
    if isinstance(spec, Mapping):
        bad = sorted(set(spec) - {"word", "frac", "signed"})
        if bad:
            raise TypeError(f"Q format got unexpected keys: {bad}")
        return QFormat(int(spec["word"]), int(spec["frac"]), bool(spec.get("signed", True)))
    raise ParameterError(f"cannot read a Q format from {spec!r}")


def _design(name: str, params: dict[str, Any]) -> Any:
    """Pop the design keys from ``params`` and return a discrete design for the builders."""
    tf_text = params.pop("tf", None)
    num, den = params.pop("num", None), params.pop("den", None)
    mats = [params.pop(k, None) for k in ("A", "B", "C", "D")]
    sosm = params.pop("sos_matrix", None)
    dt = params.pop("dt", None)
    domain = params.pop("domain", "z")
    method = params.pop("method", "tustin")
    prewarp = params.pop("prewarp_frequency", None)
    if domain not in ("s", "z"):
        raise ParameterError(f"domain must be 's' or 'z', got {domain!r}")
    if sosm is not None:
        if domain != "z":
            raise ParameterError("sos_matrix is discrete (domain 'z')")
        return np.asarray(sosm, dtype=float)
    sys: control.LTI
    if tf_text is not None:
        num, den = parse_tf(str(tf_text))
    if num is not None or den is not None:
        if num is None or den is None:
            raise ParameterError(f"{name}: give both num and den")
        sys = as_tf(num, den, 0 if domain == "s" else (dt if dt else True))
    elif any(m is not None for m in mats):
        if any(m is None for m in mats):
            raise ParameterError(f"{name}: give all of A, B, C, D")
        sys = control.ss(
            *(np.atleast_2d(np.asarray(m, dtype=float)) for m in mats),
            0 if domain == "s" else (dt if dt else True),
        )
    else:
        raise ParameterError(f"{name}: no design given (tf, num/den, A/B/C/D or sos_matrix)")
    if domain == "s":
        if dt is None:
            raise ParameterError(f"{name}: a continuous design (domain 's') needs dt")
        sys = discretize(sys, float(dt), method, prewarp_frequency=prewarp)
    return sys


def _linear(builder: Callable[..., LinearRealization]) -> Callable[..., LinearRealization]:
    def make(**params: Any) -> LinearRealization:
        p = dict(params)
        design = _design(builder.__name__, p)
        for key in ("in_format", "out_format"):
            if p.get(key) is not None:
                p[key] = parse_qformat(p[key])
        return builder(design, **p)

    make.__name__ = builder.__name__
    make.__doc__ = builder.__doc__
    return make


def _make_pid(**params: Any) -> FixedPID:
    p = dict(params)
    units = p.pop("units", "raw")
    if units == "raw":
        return FixedPID(p.pop("kp"), p.pop("ki"), p.pop("kd"), **p)
    if units == "continuous":
        return FixedPID.from_continuous(p.pop("kp"), p.pop("ki"), p.pop("kd"), **p)
    raise ParameterError(f"pid units must be 'raw' or 'continuous', got {units!r}")


def _make_intpid(**params: Any) -> Any:
    from controllers.pid import IntPID, PIDGains

    p = dict(params)
    known = {"kp", "ki", "kd", "frac_bits", "out_min", "out_max", "i_limit", "d_shift"}
    bad = sorted(set(p) - known)
    if bad:
        raise TypeError(f"intpid got unexpected keyword arguments: {bad}")
    gains = PIDGains(p.pop("kp"), p.pop("ki"), p.pop("kd"), p.pop("frac_bits", 12))
    return IntPID(gains, **p)


REALIZATIONS: Mapping[str, Callable[..., Any]] = {
    "pid": _make_pid,
    "intpid": _make_intpid,
    "df1": _linear(df1),
    "df2t": _linear(df2t),
    "sos": _linear(sos),
    "ss": _linear(state_space),
    "state_space": _linear(state_space),
}


def get_realization(name: str, **params: Any) -> Any:
    """Build the realization called ``name`` (see :data:`REALIZATIONS`) from ``params``.

    Linear realizations take a design (``tf="b0 b1;a0 a1"``, ``num``/``den``, ``A``..``D`` or
    ``sos_matrix``; ``domain="s"`` with ``dt``, ``method``, ``prewarp_frequency`` discretizes
    first) plus the builder's keywords (formats as ``"Q0.15"`` strings or dicts allowed).
    ``"pid"`` takes :class:`FixedPID` arguments (``units="continuous"`` for real gains);
    ``"intpid"`` builds a ``controllers.pid.IntPID``.

    :raises ParameterError: unknown name or bad values; :raises TypeError: unknown keywords.
    """
    try:
        make = REALIZATIONS[name]
    except KeyError:
        raise ParameterError(
            f"unknown realization {name!r}; known: {sorted(REALIZATIONS)}"
        ) from None
    return make(**params)


def get_controller(name: str, **params: Any) -> FirmwareController:
    """Like :func:`get_realization`, wrapped as a :class:`FirmwareController` (SISO linear
    realizations act on the saturated error)."""
    r = get_realization(name, **params)
    if isinstance(r, LinearRealization):
        return ErrorFeedback(r)
    if not isinstance(r, FirmwareController):
        raise ParameterError(f"realization {name!r} is not a firmware controller")
    return r


def _split(spec: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    if not isinstance(spec, Mapping):
        raise ParameterError(f"realization spec must be a mapping, got {type(spec).__name__}")
    d = dict(spec)
    name = d.pop("realization", None) or d.pop("type", None)
    if not isinstance(name, str):
        raise ParameterError("realization spec needs a 'realization' (or 'type') name")
    params = d.pop("params", None)
    if params is not None:
        if not isinstance(params, Mapping):
            raise ParameterError("'params' must be a mapping")
        d.update(params)
    return name, d


def realization_from_dict(spec: Mapping[str, Any]) -> Any:
    """``{"realization": "sos", "tf": "...", "word": 16, ...}`` (as a scenario YAML gives it)."""
    name, params = _split(spec)
    return get_realization(name, **params)


def controller_from_dict(spec: Mapping[str, Any]) -> FirmwareController:
    """Like :func:`realization_from_dict`, as a :class:`FirmwareController`."""
    name, params = _split(spec)
    return get_controller(name, **params)
