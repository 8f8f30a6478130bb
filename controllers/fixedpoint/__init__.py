"""Fixed-point controller toolchain: design -> discretize -> Q-format realization -> C.

Pipeline::

    sysd = discretize(control.tf([...], [...]), dt=1e-3, method="tustin")   # python-control dt
    real = sos(sysd, word=16, in_format=QFormat(16, 15))    # or df1, df2t, state_space
    real.step(raw_in) -> raw_out           # per tick, Python ints
    real.simulate(raw_array) -> raw_array  # vectorized (numpy int64), same bits
    pole_zero_report(real); error_stats(real, u); limit_cycle_search(real)
    export_c(real, "ctl")                  # C99 header + source computing the same bits

Firmware binding (for ``firmware_sim`` nodes)
---------------------------------------------
A node gets a controller by name, from keyword arguments or from the mapping a scenario YAML
gives::

    from controllers.fixedpoint import controller_from_dict, get_controller
    ctl = controller_from_dict({"realization": "pid", "kp": 4096, "ki": 41, "kd": 0,
                                "frac": 12, "out_min": 0, "out_max": 1023})
    ctl = get_controller("sos", tf="1 0.5; 1 -0.9", in_format="Q0.15", word=16)
    duty = ctl.step(setpoint_raw, measurement_raw)   # every tick
    ctl.reset()                                      # on (re)start

Every result satisfies :class:`FirmwareController` (``step(setpoint: int, measurement: int)
-> int`` and ``reset() -> None``); single-input linear realizations are wrapped in
:class:`ErrorFeedback` (they act on ``sat(setpoint - measurement)`` in their input format).
Multi-input state-space realizations satisfy :class:`MimoController` (``step_vec(list[int])
-> list[int]``, ``reset()``): use :func:`get_realization` for them. Names: ``pid``
(:class:`FixedPID`), ``intpid`` (``controllers.pid.IntPID`` itself), ``df1``, ``df2t``,
``sos``, ``ss``/``state_space``.

``controllers.pid.IntPID`` *is* the toolchain PID for ``data_word=16, acc_word=32,
anti_windup="clamping"``: ``FixedPID.from_intpid(pid)`` computes the same bits, and
``export_c(FixedPID.from_intpid(pid), "pid")`` is its C.

Errors: :class:`hil.errors.RealizationError` (overflow unavoidable, coefficient underflow,
quantized realization unstable; the message names the signal or coefficient and by how
much), :class:`hil.errors.ParameterError` (bad values, NaN/inf), :class:`TypeError`
(unknown keyword arguments).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .analysis import (
        ClosedLoopResult,
        ErrorStats,
        LimitCycleResult,
        PoleZeroReport,
        closed_loop_compare,
        error_stats,
        limit_cycle_search,
        pole_zero_report,
    )
    from .cexport import CSource, export_c, export_program_c, write_c
    from .discretization import as_tf, discretize, parse_tf
    from .intprogram import IntProgram
    from .pid import FixedPID, FloatPIDTwin
    from .program import OverflowRefusal, UnstableRefusal
    from .program_io import program_from_dict, program_to_dict
    from .qformat import QFormat
    from .realizations import LinearRealization, df1, df2t, sos
    from .registry import (
        REALIZATIONS,
        ErrorFeedback,
        FirmwareController,
        MimoController,
        controller_from_dict,
        get_controller,
        get_realization,
        parse_qformat,
        realization_from_dict,
    )
    from .statespace import state_space

# Submodule -> the names it provides. Imported on first use (PEP 562), so a firmware process
# that needs one executor does not load python-control and scipy (the design-time libraries).
_LAZY: dict[str, tuple[str, ...]] = {
    "analysis": (
        "ClosedLoopResult",
        "ErrorStats",
        "LimitCycleResult",
        "PoleZeroReport",
        "closed_loop_compare",
        "error_stats",
        "limit_cycle_search",
        "pole_zero_report",
    ),
    "cexport": (
        "CSource",
        "export_c",
        "export_program_c",
        "write_c",
    ),
    "discretization": (
        "as_tf",
        "discretize",
        "parse_tf",
    ),
    "pid": (
        "FixedPID",
        "FloatPIDTwin",
    ),
    "intprogram": ("IntProgram",),
    "program": (
        "OverflowRefusal",
        "UnstableRefusal",
    ),
    "program_io": (
        "program_from_dict",
        "program_to_dict",
    ),
    "qformat": ("QFormat",),
    "realizations": (
        "LinearRealization",
        "df1",
        "df2t",
        "sos",
    ),
    "registry": (
        "ErrorFeedback",
        "FirmwareController",
        "MimoController",
        "REALIZATIONS",
        "controller_from_dict",
        "get_controller",
        "get_realization",
        "parse_qformat",
        "realization_from_dict",
    ),
    "statespace": ("state_space",),
}
_WHERE = {name: mod for mod, names in _LAZY.items() for name in names}


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_WHERE])


__all__ = [
    "REALIZATIONS",
    "CSource",
    "ClosedLoopResult",
    "ErrorFeedback",
    "ErrorStats",
    "FirmwareController",
    "FixedPID",
    "FloatPIDTwin",
    "IntProgram",
    "LimitCycleResult",
    "LinearRealization",
    "MimoController",
    "OverflowRefusal",
    "PoleZeroReport",
    "QFormat",
    "UnstableRefusal",
    "as_tf",
    "closed_loop_compare",
    "controller_from_dict",
    "df1",
    "df2t",
    "discretize",
    "error_stats",
    "export_c",
    "export_program_c",
    "get_controller",
    "get_realization",
    "limit_cycle_search",
    "parse_qformat",
    "parse_tf",
    "pole_zero_report",
    "program_from_dict",
    "program_to_dict",
    "realization_from_dict",
    "sos",
    "state_space",
    "write_c",
]
