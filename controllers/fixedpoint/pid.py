"""Toolchain PID: parallel form, filtered derivative on measurement, anti-windup, bumpless.

:class:`FixedPID` generalizes :class:`controllers.pid.IntPID` to any data / accumulator word
and adds back-calculation anti-windup. With ``data_word=16, acc_word=32,
anti_windup="clamping"`` it computes exactly IntPID's bits (proved in
``tests/test_fixedpoint_pid.py`` over >= 100k random vectors); the C export computes the same.

Gains ``kp, ki, kd`` (and ``kb``) are raw integers in Q(``frac``) (real gain ``raw/2**frac``),
each within the data word. Setpoint and measurement are raw data-word integers (counts); the
output is clamped to ``[out_min, out_max]`` (counts). One step (``satD``/``satA`` saturate to
the data / accumulator word; ``>>`` floors):

1. ``e = satD(sp - y)``; on the first step after reset ``y_prev = y``
2. ``p = satA(kp * e)``
3. ``ic = clamp(i + ki * e, -i_lim, i_lim)`` with ``i_lim = min(i_limit << frac, A_max)``
4. ``dr = satA(-kd * satD(y - y_prev))``; ``d = satA(d + ((dr - d) >> d_shift))``
   (``d = dr`` when ``d_shift == 0``)
5. ``acc = satA(p + ic + d)``; ``u = min(acc + 2**(frac-1), A_max) >> frac``
6. ``out = clamp(u, out_min, out_max)``
7. anti-windup, ``"clamping"``: ``i = ic`` unless the output saturated and ``e`` pushes
   further (then ``i`` keeps its value); ``"backcalc"``:
   ``i = clamp(satA(ic + kb * (out - u)), -i_lim, i_lim)``.

:meth:`FixedPID.set_gains` is bumpless: ``i = clamp(satA(i + (kp_old - kp_new) * e_prev))``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from hil.errors import ParameterError

if TYPE_CHECKING:
    from .qformat import IntArray

__all__ = ["FixedPID", "FloatPIDTwin"]

_AW_MODES = ("clamping", "backcalc")


def _check_int(name: str, v: object) -> int:
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
        raise ParameterError(f"{name} must be an int, got {v!r}")
    return int(v)


class FixedPID:
    """Integer PID of the toolchain (see the module docstring for the exact arithmetic).

    :param kp: proportional gain, raw Q(frac), output counts per count of error.
    :param ki: integral gain per tick, raw Q(frac).
    :param kd: derivative gain (per tick), raw Q(frac).
    :param frac: fraction bits of the gains, 1..data_word-1.
    :param data_word: word of setpoint, measurement, error and gains (bits).
    :param acc_word: word of products, integrator and accumulator (bits, <= 62).
    :param out_min: lowest output (counts).
    :param out_max: highest output (counts).
    :param i_limit: integrator bound in output counts.
    :param d_shift: derivative filter shift (pole ``1 - 2**-d_shift``); 0: no filter.
    :param anti_windup: ``"clamping"`` (conditional integration) or ``"backcalc"``.
    :param kb: back-calculation gain, raw Q(frac) (``"backcalc"`` only).
    :raises ParameterError: out-of-range values; :raises TypeError: unknown keywords.
    """

    __slots__ = (
        "_amax",
        "_amin",
        "_backcalc",
        "_d",
        "_dmax",
        "_dmin",
        "_e_prev",
        "_half",
        "_i",
        "_i_lim",
        "_primed",
        "_y_prev",
        "acc_word",
        "d_shift",
        "data_word",
        "frac",
        "kb",
        "kd",
        "ki",
        "kp",
        "out_max",
        "out_min",
    )

    def __init__(
        self,
        kp: int,
        ki: int,
        kd: int,
        *,
        frac: int = 12,
        data_word: int = 16,
        acc_word: int = 32,
        out_min: int = 0,
        out_max: int = 1023,
        i_limit: int = 1023,
        d_shift: int = 2,
        anti_windup: str = "clamping",
        kb: int = 0,
        **kwargs: Any,
    ) -> None:
        if kwargs:
            raise TypeError(f"FixedPID() got unexpected keyword arguments: {sorted(kwargs)}")
        data_word = _check_int("data_word", data_word)
        acc_word = _check_int("acc_word", acc_word)
        if not 2 <= data_word <= 31:
            raise ParameterError(f"data_word must be 2..31, got {data_word}")
        if not data_word <= acc_word <= 62:
            raise ParameterError(f"acc_word must be data_word..62, got {acc_word}")
        frac = _check_int("frac", frac)
        if not 1 <= frac <= data_word - 1:
            raise ParameterError(f"frac must be 1..{data_word - 1}, got {frac}")
        if anti_windup not in _AW_MODES:
            raise ParameterError(f"anti_windup must be one of {_AW_MODES}, got {anti_windup!r}")
        out_min, out_max = _check_int("out_min", out_min), _check_int("out_max", out_max)
        if out_min >= out_max:
            raise ParameterError(f"out_min ({out_min}) must be < out_max ({out_max})")
        d_shift = _check_int("d_shift", d_shift)
        if not 0 <= d_shift <= data_word - 1:
            raise ParameterError(f"d_shift must be 0..{data_word - 1}, got {d_shift}")
        self.data_word, self.acc_word, self.frac = data_word, acc_word, frac
        self._dmin, self._dmax = -(1 << (data_word - 1)), (1 << (data_word - 1)) - 1
        self._amin, self._amax = -(1 << (acc_word - 1)), (1 << (acc_word - 1)) - 1
        self._half = 1 << (frac - 1)
        self.out_min, self.out_max = out_min, out_max
        self.d_shift = d_shift
        self._backcalc = anti_windup == "backcalc"
        self.kp = self.ki = self.kd = self.kb = 0
        self._set_raw(kp, ki, kd, kb)
        self._i = 0
        self._i_lim = 0
        self.set_i_limit(i_limit)
        self._d = 0
        self._y_prev = 0
        self._e_prev = 0
        self._primed = False

    @classmethod
    def from_intpid(cls, pid: Any) -> FixedPID:
        """The FixedPID computing the same bits as a ``controllers.pid.IntPID``.

        The IntPID's current state (integrator, derivative filter, history) is copied too.
        """
        g = pid.gains
        f = cls(
            g.kp,
            g.ki,
            g.kd,
            frac=g.frac_bits,
            out_min=pid.out_min,
            out_max=pid.out_max,
            d_shift=pid.d_shift,
        )
        f._i_lim = pid._i_lim
        f._i, f._d, f._y_prev, f._e_prev, f._primed = (
            pid._i,
            pid._d,
            pid._y_prev,
            pid._e_prev,
            pid._primed,
        )
        return f

    @classmethod
    def from_continuous(
        cls,
        kp: float,
        ki: float,
        kd: float,
        *,
        dt: float,
        tf: float = 0.0,
        frac: int = 12,
        **kwargs: Any,
    ) -> FixedPID:
        """Quantize a continuous parallel PID ``kp + ki/s + kd s/(tf s + 1)`` sampled at ``dt``.

        :param kp: proportional gain (output counts per count).
        :param ki: integral gain (1/s).
        :param kd: derivative gain (s).
        :param dt: sample period (s).
        :param tf: derivative filter time constant (s); mapped to the nearest ``d_shift``.
        :raises ParameterError: NaN/inf or a gain that does not fit Q(frac) in the data word.
        """
        vals = {"kp": kp, "ki": ki * dt, "kd": kd / dt if dt > 0 else math.nan}
        if not (math.isfinite(dt) and dt > 0 and math.isfinite(tf) and tf >= 0):
            raise ParameterError(f"dt must be > 0 and tf >= 0, finite (got dt={dt}, tf={tf})")
        word = int(kwargs.get("data_word", 16))
        lim = (1 << (word - 1)) - 1
        raws: dict[str, int] = {}
        for name, v in vals.items():
            if not math.isfinite(v):
                raise ParameterError(f"{name} must be finite, got {v}")
            raw = round(v * (1 << frac))
            if abs(raw) > lim:
                raise ParameterError(
                    f"{name} = {v:.6g} per tick needs {raw} in Q{word - 1 - frac}.{frac}, beyond "
                    f"±{lim} by {math.log2(abs(raw) / lim):.2f} bits: lower frac"
                )
            raws[name] = raw
        d_shift = 0 if tf == 0 else max(0, round(math.log2((tf + dt) / dt)))
        kwargs.setdefault("d_shift", d_shift)
        return cls(raws["kp"], raws["ki"], raws["kd"], frac=frac, **kwargs)

    # -- parameters ------------------------------------------------------------------------
    def _set_raw(self, kp: int, ki: int, kd: int, kb: int) -> None:
        vals = {}
        for name, v in (("kp", kp), ("ki", ki), ("kd", kd), ("kb", kb)):
            v = _check_int(name, v)
            if not self._dmin <= v <= self._dmax:
                raise ParameterError(
                    f"{name}={v} does not fit the {self.data_word}-bit data word "
                    f"(Q{self.data_word - 1 - self.frac}.{self.frac})"
                )
            vals[name] = v
        self.kp, self.ki, self.kd, self.kb = vals["kp"], vals["ki"], vals["kd"], vals["kb"]

    @property
    def integrator(self) -> int:
        """Integrator state, Q(frac) output counts (acc word)."""
        return self._i

    @property
    def i_lim(self) -> int:
        """Integrator bound in Q(frac) (acc word)."""
        return self._i_lim

    def set_i_limit(self, i_limit: int) -> None:
        """Set the integrator bound (output counts, >= 0)."""
        i_limit = _check_int("i_limit", i_limit)
        if i_limit < 0:
            raise ParameterError(f"i_limit must be >= 0, got {i_limit}")
        self._i_lim = min(i_limit << self.frac, self._amax)
        self._i = max(-self._i_lim, min(self._i_lim, self._i))

    def set_gains(self, kp: int, ki: int, kd: int, kb: int | None = None) -> None:
        """Change the raw gains bumplessly (the integrator absorbs the proportional jump)."""
        old_kp = self.kp
        self._set_raw(kp, ki, kd, self.kb if kb is None else kb)
        if self._primed:
            v = self._i + (old_kp - self.kp) * self._e_prev
            v = self._amin if v < self._amin else self._amax if v > self._amax else v
            self._i = max(-self._i_lim, min(self._i_lim, v))

    def reset(self) -> None:
        """Zero the states (integrator, derivative filter, history)."""
        self._i = 0
        self._d = 0
        self._primed = False

    # -- scalar path -------------------------------------------------------------------------
    def step(self, setpoint: int, measurement: int) -> int:
        """One control step on raw ints; returns the output in counts."""
        dmin, dmax, amin, amax = self._dmin, self._dmax, self._amin, self._amax
        e = setpoint - measurement
        e = dmin if e < dmin else dmax if e > dmax else e
        if not self._primed:
            self._y_prev = measurement
            self._primed = True
        p = self.kp * e
        p = amin if p < amin else amax if p > amax else p
        ic = self._i + self.ki * e
        lim = self._i_lim
        ic = -lim if ic < -lim else lim if ic > lim else ic
        dy = measurement - self._y_prev
        dy = dmin if dy < dmin else dmax if dy > dmax else dy
        dr = -self.kd * dy
        dr = amin if dr < amin else amax if dr > amax else dr
        d = self._d + ((dr - self._d) >> self.d_shift) if self.d_shift else dr
        d = amin if d < amin else amax if d > amax else d
        self._d = d
        acc = p + ic + d
        acc = amin if acc < amin else amax if acc > amax else acc
        r = acc + self._half
        u = (amax if r > amax else r) >> self.frac
        if u > self.out_max:
            out = self.out_max
        elif u < self.out_min:
            out = self.out_min
        else:
            out = u
        if self._backcalc:
            v = ic + self.kb * (out - u)
            v = amin if v < amin else amax if v > amax else v
            self._i = -lim if v < -lim else lim if v > lim else v
        elif out == u or (u > self.out_max and e <= 0) or (u < self.out_min and e >= 0):
            self._i = ic
        self._y_prev = measurement
        self._e_prev = e
        return out

    # -- vectorized path -----------------------------------------------------------------------
    def simulate(self, setpoint: npt.ArrayLike, measurement: npt.ArrayLike) -> IntArray:
        """Run from reset (not touching :meth:`step`'s state) over open-loop sequences.

        :param setpoint: raw ints, shape (..., n) (time last; broadcast with measurement).
        :param measurement: raw ints, shape (..., n).
        :returns: outputs (counts), bit-identical to calling :meth:`step` per sample.
        """
        sp, y = np.broadcast_arrays(
            np.asarray(setpoint, dtype=np.int64), np.asarray(measurement, dtype=np.int64)
        )
        shape = sp.shape[:-1]
        n = sp.shape[-1]
        dmin, dmax, amin, amax = self._dmin, self._dmax, self._amin, self._amax
        lim = self._i_lim
        kp, ki, kd, kb = (np.int64(v) for v in (self.kp, self.ki, self.kd, self.kb))
        i = np.zeros(shape, dtype=np.int64)
        d = np.zeros(shape, dtype=np.int64)
        out = np.zeros(sp.shape, dtype=np.int64)
        y_prev = y[..., 0] if n else np.zeros(shape, dtype=np.int64)
        sh, fr = np.int64(self.d_shift), np.int64(self.frac)
        for k in range(n):
            yk = y[..., k]
            e = np.clip(sp[..., k] - yk, dmin, dmax)
            p = np.clip(kp * e, amin, amax)
            ic = np.clip(i + ki * e, -lim, lim)
            dr = np.clip(-kd * np.clip(yk - y_prev, dmin, dmax), amin, amax)
            d = np.clip(d + ((dr - d) >> sh) if self.d_shift else dr, amin, amax)
            acc = np.clip(p + ic + d, amin, amax)
            u = np.minimum(acc + np.int64(self._half), amax) >> fr
            o = np.clip(u, self.out_min, self.out_max)
            if self._backcalc:
                i = np.clip(np.clip(ic + kb * (o - u), amin, amax), -lim, lim)
            else:
                keep = ((u > self.out_max) & (e > 0)) | ((u < self.out_min) & (e < 0))
                i = np.where(keep, i, ic)
            out[..., k] = o
            y_prev = yk
        return out

    def twin(self) -> FloatPIDTwin:
        """The same controller in floating point (real gains, no rounding)."""
        s = 1.0 / (1 << self.frac)
        return FloatPIDTwin(
            self.kp * s,
            self.ki * s,
            self.kd * s,
            out_min=float(self.out_min),
            out_max=float(self.out_max),
            i_limit=self._i_lim * s,
            d_shift=self.d_shift,
            kb=self.kb * s if self._backcalc else None,
        )

    def __repr__(self) -> str:
        aw = "backcalc" if self._backcalc else "clamping"
        return (
            f"<FixedPID kp={self.kp} ki={self.ki} kd={self.kd} Q{self.data_word - 1 - self.frac}."
            f"{self.frac} acc={self.acc_word} out=[{self.out_min},{self.out_max}] {aw}>"
        )


class FloatPIDTwin:
    """Float version of :class:`FixedPID` with the same structure (the analysis reference).

    Gains are real (output units per input unit); ``kb=None`` selects clamping anti-windup.
    """

    __slots__ = (
        "_d",
        "_i",
        "_y_prev",
        "alpha",
        "i_limit",
        "kb",
        "kd",
        "ki",
        "kp",
        "out_max",
        "out_min",
    )

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        *,
        out_min: float,
        out_max: float,
        i_limit: float,
        d_shift: int = 2,
        kb: float | None = None,
    ) -> None:
        self.kp, self.ki, self.kd, self.kb = kp, ki, kd, kb
        self.out_min, self.out_max, self.i_limit = out_min, out_max, i_limit
        self.alpha = 1.0 / (1 << d_shift)
        self._i = 0.0
        self._d = 0.0
        self._y_prev: float | None = None

    def reset(self) -> None:
        """Zero the states."""
        self._i = 0.0
        self._d = 0.0
        self._y_prev = None

    def step(self, setpoint: float, measurement: float) -> float:
        """One step; returns the (unrounded) clamped output."""
        e = setpoint - measurement
        if self._y_prev is None:
            self._y_prev = measurement
        lim = self.i_limit
        ic = self._i + self.ki * e
        ic = -lim if ic < -lim else lim if ic > lim else ic
        dr = -self.kd * (measurement - self._y_prev)
        self._d += self.alpha * (dr - self._d)
        u = self.kp * e + ic + self._d
        out = self.out_max if u > self.out_max else self.out_min if u < self.out_min else u
        if self.kb is not None:
            v = ic + self.kb * (out - u)
            self._i = -lim if v < -lim else lim if v > lim else v
        elif not ((u > self.out_max and e > 0) or (u < self.out_min and e < 0)):
            self._i = ic
        self._y_prev = measurement
        return out
