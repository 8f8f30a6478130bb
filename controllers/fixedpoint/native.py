"""A frozen integer program's step in C: the code :mod:`controllers.fixedpoint.cexport`
generates for it (the C a user puts on the MCU), built once per machine by
:func:`hil.native.load_c` and called through :mod:`ctypes` by the
:class:`~controllers.fixedpoint.intprogram.ProgramRunner` that :func:`runner` makes (what the
CMG and UGV firmwares run).

The generated step computes what :meth:`IntProgram.step_regs` computes, bit for bit, as long as
no 64-bit intermediate overflows: the toolchain checks that they stay below 2**62 for inputs in
their Q formats (``tests/test_cexport.py`` compiles and runs it against the Python executor).
So a step whose inputs are all inside their formats runs here; any other step (an input out of
its format, which the C word could not even hold) runs the Python executor on the same states,
copied out of the kernel, and back once every state is inside its format again (a state that
copies an input keeps an out-of-format value until it is shifted out), so the registers never
diverge. No compiler, a failed build
or ``HILGATE_NATIVE=off``: :func:`program_kernel` returns None and the runner stays in Python.

The CMG's H∞ program (11 states, 4 inputs, 43 terms): 10.3 µs a tick in Python, about 2 µs
through the kernel (2-vCPU AMD EPYC, 2026-12-18).
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence
from typing import Any

from hil.native import load_c

from .cexport import export_program_c
from .intprogram import IntProgram, ProgramRunner

__all__ = ["ProgramKernel", "program_kernel", "runner"]

#: the C name of every program kernel (the cache entry is named by its text's hash)
C_NAME = "hilprog"


class ProgramKernel:
    """One program's compiled step and the C struct holding its states (raw, their Q
    formats)."""

    __slots__ = ("_fn", "_hi", "_lo", "_n_in", "_n_out", "_ns", "_shi", "_siso", "_slo",
                 "_state", "_u", "_y")

    def __init__(self, lib: ctypes.CDLL, program: IntProgram) -> None:
        wide = any(f.word > 32 for f in program.formats)
        word: Any = ctypes.c_int64 if wide else ctypes.c_int32
        self._n_in, self._n_out = program.n_in, len(program.outputs)
        self._ns = program.n_states
        self._siso = self._n_in == 1 and self._n_out == 1
        self._state: Any = (word * max(self._ns, 1))()
        self._u: Any = (word * max(self._n_in, 1))()
        self._y: Any = (word * max(self._n_out, 1))()
        fmts = program.formats[:self._n_in]
        self._lo = [f.min_raw for f in fmts]
        self._hi = [f.max_raw for f in fmts]
        sfmts = program.formats[self._n_in:self._n_in + self._ns]
        self._slo = [f.min_raw for f in sfmts]
        self._shi = [f.max_raw for f in sfmts]
        if self._siso:
            fn = getattr(lib, f"{C_NAME}_step")
            fn.restype = word
            fn.argtypes = [ctypes.POINTER(word), word]
        else:
            fn = getattr(lib, f"{C_NAME}_step_vec")
            fn.restype = None
        self._fn = fn

    def reset(self) -> None:
        """Zero every state."""
        ctypes.memset(self._state, 0, ctypes.sizeof(self._state))

    def states(self) -> list[int]:
        """The states, raw."""
        return list(self._state[:self._ns])

    def set_states(self, values: Sequence[int]) -> bool:
        """Set the states (raw) and return True, when each is inside its Q format; else
        False and nothing set (a state that copies an input, as a direct form's delay line
        does, keeps an out-of-format input: the Python executor holds it, unbounded)."""
        lo, hi = self._slo, self._shi
        for i, v in enumerate(values):
            if not lo[i] <= v <= hi[i]:
                return False
        self._state[:self._ns] = list(values)
        return True

    def step_vec(self, u: Sequence[int]) -> list[int] | None:
        """One sample: raw inputs in, raw outputs out; None (nothing done) when an input is
        outside its Q format (the caller runs the Python executor)."""
        lo, hi = self._lo, self._hi
        for i, v in enumerate(u):
            if not lo[i] <= v <= hi[i]:
                return None
        if self._siso:
            return [self._fn(self._state, u[0])]
        buf = self._u
        buf[:self._n_in] = u
        self._fn(self._state, buf, self._y)
        return self._y[:self._n_out]  # type: ignore[no-any-return]


def program_kernel(program: IntProgram) -> ProgramKernel | None:
    """The compiled step of ``program`` (see the module docstring), or None."""
    src = export_program_c(program, "program", C_NAME)
    symbol = f"{C_NAME}_step" if program.n_in == 1 and len(program.outputs) == 1 \
        else f"{C_NAME}_step_vec"
    lib = load_c("controllers_fixedpoint_program",
                 ((f"{C_NAME}.h", src.header), (f"{C_NAME}.c", src.source)),
                 f"{C_NAME}.c", symbol)
    return None if lib is None else ProgramKernel(lib, program)


def runner(program: IntProgram, kind: str = "program", *,
           native: bool = True) -> ProgramRunner:
    """A :class:`ProgramRunner` of ``program`` with its compiled step when it builds
    (``native`` False, or no kernel: the Python executor, the same bits)."""
    return ProgramRunner(program, kind, kernel=program_kernel(program) if native else None)
