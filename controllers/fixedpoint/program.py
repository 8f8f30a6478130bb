"""Linear realizations as integer programs: one executor, one scaling analysis, one C emitter.

Every linear structure (direct forms, biquad cascade, state space) is a *signal graph*: a list
of registers (inputs, delay states, computed nodes) and, per sample, an ordered list of
multiply-accumulate statements, each writing one node::

    acc  = sum_j (coef_j * reg[src_j]) >> rshift_j      exact, int64 (checked < 2**62)
    acc  = overflow(acc, acc_word)                      accumulator width, once after the sum
    node = overflow(round(acc / 2**(acc_frac - frac_node)), word_node)

after which every state takes the value of its source register (a node, an input or another
state: delay lines are copies). A raw register value ``r`` in a format with ``frac`` fraction
bits means ``r * 2**-frac``; a term's real weight is ``coef * 2**(frac_src - acc_frac - rshift)``.
``rshift`` is non-zero only for exact power-of-two weights (pre-shifts).

:class:`FloatGraph` is the same graph with real weights (the design); :func:`quantize_graph`
chooses node formats from L1 bounds (or simulated ranges) and turns it into an
:class:`IntProgram`.

This module is the design side and imports numpy. The integer program itself and its executor
(:class:`IntProgram`, :class:`ProgramRunner`) live in :mod:`.intprogram`, which does not, so a
firmware node imports that; they are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from hil.errors import ParameterError, RealizationError

from .intprogram import IntProgram, IntStatement, IntTerm, ProgramRunner
from .linear import FloatArray, LinearModel, register_rows
from .qformat import Overflow, QFormat, Rounding

__all__ = [
    "FloatArray",
    "FloatGraph",
    "IntProgram",
    "IntStatement",
    "IntTerm",
    "LinearModel",
    "OverflowRefusal",
    "ProgramRunner",
    "Register",
    "quantize_graph",
]

_INT64_SAFE = 1 << 62


class OverflowRefusal(RealizationError):
    """Overflow cannot be avoided in the requested word lengths."""


class UnstableRefusal(RealizationError):
    """The quantized realization is unstable although the design is stable."""


@dataclass(frozen=True)
class Register:
    """A named signal: ``kind`` is ``"input"``, ``"state"`` or ``"node"``."""

    name: str
    kind: str


@dataclass(frozen=True)
class FloatStatement:
    """``target = sum(weight * reg[src])`` with real weights; ``names`` label coefficients."""

    target: int
    terms: tuple[tuple[int, float, str], ...]

@dataclass
class FloatGraph:
    """A real-weighted signal graph (the design a realization stands for)."""

    registers: list[Register] = field(default_factory=list)
    statements: list[FloatStatement] = field(default_factory=list)
    state_next: list[int] = field(default_factory=list)
    outputs: list[int] = field(default_factory=list)

    def add(self, name: str, kind: str) -> int:
        """Append a register; inputs first, then states, then nodes."""
        self.registers.append(Register(name, kind))
        return len(self.registers) - 1

    @property
    def n_in(self) -> int:
        """Number of inputs."""
        return sum(1 for r in self.registers if r.kind == "input")

    @property
    def n_states(self) -> int:
        """Number of states."""
        return sum(1 for r in self.registers if r.kind == "state")

    def row_matrix(self) -> FloatArray:
        """Every register as a row over [states; inputs]."""
        return register_rows(
            self.n_in,
            self.n_states,
            len(self.registers),
            [(s.target, [(src, w) for src, w, _ in s.terms]) for s in self.statements],
        )

    def model(self) -> LinearModel:
        """The state-space model of the graph."""
        rows = self.row_matrix()
        ns = self.n_states
        nxt = rows[self.state_next] if self.state_next else np.zeros((0, rows.shape[1]))
        out = rows[self.outputs]
        return LinearModel(nxt[:, :ns], nxt[:, ns:], out[:, :ns], out[:, ns:])

    def l1_bounds(self, u_max: Sequence[float], *, max_terms: int = 200_000) -> FloatArray:
        """Worst-case |register| for inputs bounded by ``u_max`` (sum of L1 norms).

        :raises RealizationError: if an impulse response does not decay (pole on or outside
            the unit circle): no bounded-input bound exists; use simulated ranges.
        """
        rows = self.row_matrix()
        m = self.model()
        ns = self.n_states
        if m.spectral_radius >= 1.0 - 1e-12 and ns:
            raise RealizationError(
                f"L1 scaling impossible: a pole has |z| = {m.spectral_radius:.6g} >= 1, so "
                "some state is unbounded for a bounded input; give simulated ranges instead"
            )
        rx, ru = rows[:, :ns], rows[:, ns:]
        acc = np.abs(ru).copy()
        x = m.B.copy()
        ref = max(float(np.max(np.abs(x))) if x.size else 0.0, 1e-300)
        for _ in range(max_terms):
            if not ns:
                break
            acc += np.abs(rx @ x)
            x = m.A @ x
            if float(np.max(np.abs(x))) < 1e-14 * ref:
                break
        return np.asarray(acc @ np.asarray(u_max, dtype=float), dtype=float)

    def simulate_float(self, u: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Real-valued response to ``u`` (shape (n, n_in)): (outputs (n, n_out), all registers)."""
        uu = np.asarray(u, dtype=float).reshape(-1, self.n_in)
        rows = self.row_matrix()
        m = self.model()
        ns = self.n_states
        x = np.zeros(ns)
        regs = np.zeros((uu.shape[0], len(self.registers)))
        for k in range(uu.shape[0]):
            v = np.concatenate([x, uu[k]])
            regs[k] = rows @ v
            x = m.A @ x + m.B @ uu[k]
        return regs[:, self.outputs], regs

def _check_int64(prog_formats: Sequence[QFormat], st: IntStatement, names: Sequence[str]) -> None:
    bound = 0
    for t in st.terms:
        f = prog_formats[t.src]
        bound += (abs(t.coef) * max(-f.min_raw, f.max_raw)) >> t.rshift
    if bound >= _INT64_SAFE:
        raise OverflowRefusal(
            f"statement for {names[st.target]!r}: worst-case accumulator 2**{math.log2(bound):.1f}"
            f" exceeds the int64 guard 2**62 by {math.log2(bound) - 62:.1f} bits; use a shorter "
            "coefficient or state word"
        )


def _is_pow2(w: float) -> int | None:
    m, e = math.frexp(abs(w))
    return e - 1 if m == 0.5 else None


def quantize_statement(
    fs: FloatStatement,
    formats: Sequence[QFormat],
    names: Sequence[str],
    *,
    coef_word: int,
    acc_word: int,
) -> IntStatement:
    """Quantize one statement: choose the accumulator fraction bits and integer coefficients.

    The accumulator format is the finest that (a) keeps every non-power-of-two coefficient
    within ``coef_word`` bits and (b) holds the target's full range in ``acc_word`` bits. Each
    coefficient keeps full ``coef_word`` precision; a coefficient finer than the accumulator
    has its product pre-shifted (floor) into it. Terms contributing less than one
    accumulator LSB are dropped.
    """
    tgt = formats[fs.target]
    cmax = (1 << (coef_word - 1)) - 1
    a = tgt.frac + (acc_word - tgt.word)
    finest = math.ldexp(1.0, -a)  # one LSB of the finest accumulator this target allows
    # a term below one LSB of the finest accumulator is dropped below (and would overflow
    # ``log2`` here when its coefficient is a subnormal round-off, ~1e-310): it never sets ``a``
    regular = [(src, w, nm) for src, w, nm in fs.terms if w != 0.0 and _is_pow2(w) is None
               and abs(w) * max(-formats[src].min_value, formats[src].max_value) >= finest]
    for src, w, _ in regular:
        k = formats[src].frac + math.floor(math.log2(cmax / abs(w)))
        while abs(round(math.ldexp(w, k - formats[src].frac))) > cmax:
            k -= 1
        a = min(a, k)
    terms = []
    for src, w, nm in fs.terms:
        if w == 0.0:
            continue
        fsrc = formats[src].frac
        p2 = _is_pow2(w)
        if p2 is not None:
            e = a - fsrc + p2
            sign = 1 if w > 0 else -1
            if e >= 0:
                terms.append(IntTerm(src, sign << e, 0, nm))
            else:
                terms.append(IntTerm(src, sign, -e, nm))
            continue
        src_max = max(-formats[src].min_value, formats[src].max_value)
        if abs(w) * src_max < math.ldexp(1.0, -a):
            continue  # contributes less than one accumulator LSB: dropped
        # full coefficient precision; the product is pre-shifted into the accumulator format
        k = fsrc + math.floor(math.log2(cmax / abs(w)))
        while abs(round(math.ldexp(w, k - fsrc))) > cmax:
            k -= 1
        c = round(math.ldexp(w, k - fsrc))
        sh = k - a
        if sh > 62:
            continue
        terms.append(IntTerm(src, c, max(0, sh), nm))
    return IntStatement(fs.target, tuple(terms), a, acc_word)


def quantize_graph(
    graph: FloatGraph,
    in_formats: Sequence[QFormat],
    *,
    word: int,
    coef_word: int,
    acc_word: int,
    rounding: Rounding,
    overflow: Overflow,
    bounds: Sequence[float] | FloatArray,
    fixed_formats: dict[int, QFormat] | None = None,
    allow_saturation: bool = False,
    guard_bits: int = 0,
) -> tuple[IntProgram, FloatArray]:
    """Choose node formats from ``bounds`` and quantize every statement.

    :param bounds: worst-case |value| of each register (real units), e.g. from
        :meth:`FloatGraph.l1_bounds`.
    :param fixed_formats: register index -> format imposed by the caller (e.g. the output in
        DAC counts); if its bound exceeds the format the design is refused unless
        ``allow_saturation``.
    :returns: the program and the headroom (bits) of every register.
    :raises RealizationError: overflow unavoidable, coefficient underflow, int64 guard.
    """
    regs = graph.registers
    names = [r.name for r in regs]
    n = len(regs)
    fixed = dict(fixed_formats or {})
    fmts: list[QFormat | None] = [None] * n
    for i, f in enumerate(in_formats):
        fmts[i] = f
    for s in graph.statements:
        t = s.target
        if t in fixed:
            f = fixed[t]
            if bounds[t] > f.max_value and not allow_saturation:
                short = math.log2(bounds[t] / f.max_value)
                raise OverflowRefusal(
                    f"{names[t]!r} can reach ±{bounds[t]:.6g} but {f.name} holds "
                    f"±{f.max_value:.6g}: overflow unavoidable, {short:.2f} bits short "
                    "(pass allow_saturation=True to saturate instead)"
                )
            fmts[t] = f
        else:
            fmts[t] = QFormat.for_range(float(bounds[t]), word, guard_bits=guard_bits)
    n_in = graph.n_in
    # states copy their source register: same format
    pending = list(range(len(graph.state_next)))
    for _ in range(len(pending) + 1):
        left: list[int] = []
        for k in pending:
            sf = fmts[graph.state_next[k]]
            if sf is None:
                left.append(k)
            else:
                fmts[n_in + k] = sf
        pending = left
        if not pending:
            break
    if any(f is None for f in fmts):
        raise RealizationError("internal: a register has no format (cyclic state copies)")
    formats: list[QFormat] = [f for f in fmts if f is not None]
    stmts = []
    for s in graph.statements:
        st = quantize_statement(s, formats, names, coef_word=coef_word, acc_word=acc_word)
        _check_int64(formats, st, names)
        stmts.append(st)
    headroom = np.array([formats[i].headroom_bits(float(bounds[i])) for i in range(n)])
    prog = IntProgram(
        tuple(names),
        tuple(r.kind for r in regs),
        tuple(formats),
        tuple(stmts),
        tuple(graph.state_next),
        tuple(graph.outputs),
        rounding,
        overflow,
    )
    return prog, headroom


def check_finite(values: npt.ArrayLike, what: str) -> FloatArray:
    """Return ``values`` as a float array, refusing NaN/inf with :class:`ParameterError`."""
    a = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"{what} must be finite (NaN/inf found)")
    return a
