"""Frozen integer programs and their tick-by-tick executor: what a firmware node runs.

An :class:`IntProgram` (registers with Q formats, multiply-accumulate statements, state
copies; :mod:`controllers.fixedpoint.program` explains the signal graph and builds programs
from designs) runs on Python ints in :meth:`IntProgram.step_regs`; :class:`ProgramRunner`
holds its registers between ticks. Nothing here imports numpy at module level: a node whose
program comes from the design cache (:func:`controllers.fixedpoint.program_io.program_from_dict`)
starts without numpy, python-control or scipy. :meth:`IntProgram.model` and
:meth:`IntProgram.simulate_regs` (design and analysis) import numpy when called.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .qformat import (
    Overflow,
    QFormat,
    Rounding,
    overflow_array,
    overflow_int,
    shift_round_array,
    shift_round_int,
)

if TYPE_CHECKING:
    from .linear import LinearModel
    from .native import ProgramKernel
    from .qformat import IntArray

__all__ = ["IntProgram", "IntStatement", "IntTerm", "ProgramRunner"]


@dataclass(frozen=True)
class IntTerm:
    """``(coef * reg[src]) >> rshift``; ``name`` labels the coefficient."""

    src: int
    coef: int
    rshift: int
    name: str


@dataclass(frozen=True)
class IntStatement:
    """One multiply-accumulate statement of an :class:`IntProgram`."""

    target: int
    terms: tuple[IntTerm, ...]
    acc_frac: int
    acc_word: int

    @property
    def acc_min(self) -> int:
        """Lowest accumulator value."""
        return -(1 << (self.acc_word - 1))

    @property
    def acc_max(self) -> int:
        """Highest accumulator value."""
        return (1 << (self.acc_word - 1)) - 1


@dataclass(frozen=True)
class IntProgram:
    """An integer realization: registers with Q formats, statements, state copies."""

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    formats: tuple[QFormat, ...]
    statements: tuple[IntStatement, ...]
    state_next: tuple[int, ...]
    outputs: tuple[int, ...]
    rounding: Rounding
    overflow: Overflow

    @property
    def n_in(self) -> int:
        """Number of inputs."""
        return self.kinds.count("input")

    @property
    def n_states(self) -> int:
        """Number of states."""
        return self.kinds.count("state")

    def weight(self, st: IntStatement, t: IntTerm) -> float:
        """Real weight of a quantized term."""
        return math.ldexp(float(t.coef), self.formats[t.src].frac - st.acc_frac - t.rshift)

    def model(self) -> LinearModel:
        """Linear model of the quantized coefficients (rounding ignored; imports numpy)."""
        import numpy as np

        from .linear import LinearModel, register_rows

        n_in, ns = self.n_in, self.n_states
        rows = register_rows(
            n_in,
            ns,
            len(self.names),
            [(s.target, [(t.src, self.weight(s, t)) for t in s.terms]) for s in self.statements],
        )
        nxt = rows[list(self.state_next)] if self.state_next else np.zeros((0, rows.shape[1]))
        out = rows[list(self.outputs)]
        return LinearModel(nxt[:, :ns], nxt[:, ns:], out[:, :ns], out[:, ns:])

    def compiled(
        self,
    ) -> tuple[tuple[int, tuple[tuple[int, int, int], ...], int, int, int, int, int], ...]:
        """Statements as plain tuples for the scalar executor."""
        out = []
        for s in self.statements:
            f = self.formats[s.target]
            out.append(
                (
                    s.target,
                    tuple((t.src, t.coef, t.rshift) for t in s.terms),
                    s.acc_min,
                    s.acc_max,
                    s.acc_frac - f.frac,
                    f.min_raw,
                    f.max_raw,
                )
            )
        return tuple(out)

    def step_regs(
        self,
        regs: list[int],
        code: tuple[tuple[int, tuple[tuple[int, int, int], ...], int, int, int, int, int], ...],
    ) -> None:
        """Run one sample in place on ``regs`` (inputs already written)."""
        rnd, ovf = self.rounding, self.overflow
        for target, terms, alo, ahi, rs, lo, hi in code:
            acc = 0
            for src, c, sh in terms:
                acc += (c * regs[src]) >> sh if sh else c * regs[src]
            if acc < alo or acc > ahi:
                acc = overflow_int(acc, alo, ahi, ovf)
            v = shift_round_int(acc, rs, rnd) if rs else acc
            if v < lo or v > hi:
                v = overflow_int(v, lo, hi, ovf)
            regs[target] = v
        n_in = self.n_in
        new = [regs[i] for i in self.state_next]
        regs[n_in : n_in + len(new)] = new

    def simulate_regs(
        self, u: IntArray, *, record: bool = False
    ) -> tuple[IntArray, list[IntArray]]:
        """Vectorized run from zero state: ``u`` is (..., n, n_in) int64; returns outputs
        (..., n, n_out) and, if ``record``, the per-sample registers (..., n_reg).

        Imports numpy (design and analysis time; a node runs :meth:`step_regs`)."""
        import numpy as np

        u = np.asarray(u, dtype=np.int64)
        batch = u.shape[:-2]
        n = u.shape[-2]
        n_in = self.n_in
        regs: list[IntArray] = [np.zeros(batch, dtype=np.int64) for _ in self.names]
        outs = np.zeros((*batch, n, len(self.outputs)), dtype=np.int64)
        rnd, ovf = self.rounding, self.overflow
        code = self.compiled()
        hist: list[IntArray] = []
        for k in range(n):
            for i in range(n_in):
                regs[i] = u[..., k, i]
            for target, terms, alo, ahi, rs, lo, hi in code:
                acc = np.zeros(batch, dtype=np.int64)
                for src, c, sh in terms:
                    p = regs[src] * np.int64(c)
                    acc = acc + (p >> np.int64(sh) if sh else p)
                acc = overflow_array(acc, alo, ahi, ovf)
                v = shift_round_array(acc, rs, rnd) if rs else acc
                regs[target] = overflow_array(v, lo, hi, ovf)
            for j, o in enumerate(self.outputs):
                outs[..., k, j] = regs[o]
            new = [regs[i] for i in self.state_next]
            regs[n_in : n_in + len(new)] = new
            if record:
                hist.append(np.stack(regs, axis=-1))
        return outs, hist


class ProgramRunner:
    """Executes a frozen :class:`IntProgram` tick by tick: what a firmware node runs.

    Bit-identical to :meth:`LinearRealization.step_vec` of the realization the program came
    from (the same statements, the same executor), with nothing of the design toolchain
    imported: a node built from a cached program starts without python-control or scipy.
    Satisfies :class:`controllers.fixedpoint.protocols.MimoController`.
    """

    __slots__ = ("_code", "_detached", "_kernel", "_n_in", "_out", "_regs", "kind",
                 "program")

    def __init__(self, program: IntProgram, kind: str = "program", *,
                 kernel: ProgramKernel | None = None) -> None:
        self.program = program
        self.kind = kind
        self._code = program.compiled()
        self._regs = [0] * len(program.names)
        self._n_in = program.n_in
        self._out = program.outputs
        #: the program's generated C, compiled (:func:`controllers.fixedpoint.native.runner`
        #: gives it; the same bits); None: this Python executor runs every tick
        self._kernel = kernel
        #: the states are in :attr:`_regs`, out of the kernel's formats (see step_vec)
        self._detached = False

    def reset(self) -> None:
        """Zero every register (inputs, states, nodes)."""
        self._regs = [0] * len(self.program.names)
        self._detached = False
        if self._kernel is not None:
            self._kernel.reset()

    def step_vec(self, u: Sequence[int]) -> list[int]:
        """One sample: raw inputs in (their Q formats), raw outputs out."""
        kernel = self._kernel
        regs = self._regs
        n_in = self._n_in
        ns = self.program.n_states
        if kernel is not None and not self._detached:
            y = kernel.step_vec(u)
            if y is not None:
                return y
            # an input outside its format: this executor, on the kernel's states
            regs[n_in:n_in + ns] = kernel.states()
        regs[:n_in] = list(u)
        self.program.step_regs(regs, self._code)
        if kernel is not None:  # back to the kernel once its words can hold every state
            self._detached = not kernel.set_states(regs[n_in:n_in + ns])
        return [regs[o] for o in self._out]

    def states(self) -> list[int]:
        """The state registers, raw (wherever they are held: the kernel or this executor)."""
        n_in, ns = self._n_in, self.program.n_states
        if self._kernel is not None and not self._detached:
            return self._kernel.states()
        return self._regs[n_in:n_in + ns]

    def step(self, x: int) -> int:
        """One sample of a single-input single-output program."""
        return self.step_vec([x])[0]
