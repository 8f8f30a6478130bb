"""CMG controller firmware: the ECP Model 750 procedure of seed paper 001 on one MCU node.

Procedure (ticks counted from ARM; the firmware's own schedule, ``AUTO`` = 1):

1. Spin-up: gimbals 1 and 2 braked, an integer PI (:class:`controllers.pid.IntPID`, Q7.8
   gains ``KP_S``/``KI_S``) on the rotor rate (encoder 4 differenced modulo 2^32, counts per
   tick) drives motor 1 to ``SPD_RPM``; motor 2 is off.
2. At ``T_BRK`` (s, default 10) the brakes are released — only once the rotor is within
   ``SPD_TOL`` counts/tick of its set-point (otherwise the release waits).
3. At ``T_SW`` (s, default 15) the H∞ loop-shaping controller takes over both motors
   (two-input form ``K2d`` of :mod:`rigs.cmg.design`, in encoder/DAC counts). The switch
   is bumpless: the controller starts from a zero state and acts on deviations from the angles
   measured at the switch, ``[r2−y2₀, r1−y1₀, y2−y2₀, y1−y1₀]``, the references start at the
   measured angles, and the speed loop's last motor-1 command is held as a constant offset (the
   torque that kept the rotor at speed, i.e. its friction when there is some).
4. References ``REF1``/``REF2`` (Q15.16 rad, absolute gimbal angles) take effect when written.

Controller realization: ``CTRL`` = 0 runs the 11-state controller as the fixed-point
toolchain's scaled state space (24-bit words, 24-bit coefficients, 62-bit accumulators,
integer only in the tick) in **canonical block-modal coordinates**
(:func:`controllers.minreal.modal_ss`, then ``form="given"``); ``CTRL`` = 1 runs the same
deviation form in floats (double), for comparison. A change applies at the next switch to H∞.

Why canonical (2026-12-17): the toolchain's own modal form took the eigensolver's eigenvectors
as they came, and ``K2d`` has a double eigenvalue at z = 1 (the two integrators of W1, an
eigenspace in which any basis is an eigenbasis), two pairs of near-coincident poles (the
notch weight's 0.95673 / 0.91529 next to K∞'s 0.95566 / 0.91540, the first of each nearly
unobservable: its output coefficient a small difference of large ones) and decoupled channels
whose structural zeros come out as round-off (1e-16..1e-35), which the 62-bit accumulators
keep as terms. A one-ulp change of ``K2d`` (another CPU, another BLAS path) then rotated the
integrators' basis, flipped eigenvector signs, moved the nearly unobservable coefficients by
~1e-7 of themselves and made round-off terms appear or vanish: 40–45 of ~60 integers changed
(the number of terms 50–67, coefficients by up to 1e8 counts) in random one-ulp trials,
though the builds on this machine agreed by luck. The canonical coordinates fix each of those
choices by a rule (the integrators' basis by their B columns, exactly 1.0 on the diagonal;
near-coincident poles as one 2×2 block in an orthonormal basis; signs and complex phases by
the first significant B entry; round-off of structural zeros set to 0: 43 terms), the states
are pre-scaled to their bounds over :func:`_range_excitation` (the toolchain's rescale is then
the identity to round-off, so the exact 1.0 stays a power of two), and the whole build runs on
one BLAS thread (``threadpoolctl``), like the UGV's. A one-ulp change now moves the float
coefficients by < 1e-3 of a coefficient LSB and no integer (``tests/test_cmg_design_threads.py``;
``benchmarks/bench_design_threads.py --ulp-trials``).

Bad input: ``REF1``/``REF2`` outside the gimbal travel allowed here (θ1 ±1.0 rad, θ2 ±0.6 rad;
assumption A: the paper gives no travel; θ2 is kept well inside the ECP gimbal-2 stops and
both inside the region where the linear design holds) are refused by the parameter store
(PARAM_RESP OUT_OF_RANGE); a brake release (NODE_CMD 32, arg 0) while the rotor is not at
speed, or a switch to H∞ (NODE_CMD 33, arg 2) with the brakes on, is DENIED; an encoder
sample that moved more than a gimbal (``JMP_G``, counts/tick on the 81504 counts/rad
encoders 1–2, scaled for encoder 3) or the rotor (``JMP_R``) can physically move in one tick
is flagged (counted, CMG_DAC flags bit 3, CMG_TLM_STATE.enc_jumps) and not integrated: that
sample's increment is replaced by the previous one.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Sequence
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any

from controllers.cache import cached_design
from controllers.fixedpoint.native import runner
from controllers.fixedpoint.program_io import program_from_dict
from controllers.pid import IntPID, PIDGains
from firmware_sim.eeprom import (
    PTYPE_INT16,
    PTYPE_INT32,
    PTYPE_UINT8,
    PTYPE_UINT16,
    ParamDef,
    ParamStore,
)
from firmware_sim.node import AckResult, CycleModel, McuNode, NodeState
from hil.protocol.codec import Frame
from rigs.cmg.params import RPM, TS, CMGParams

if TYPE_CHECKING:  # design time: numpy, python-control, scipy (a node runs the cached program)
    import control as ct
    import numpy as np

    from controllers.fixedpoint.realizations import LinearRealization
    from firmware_sim.float_twin import FloatStateSpace
    from rigs.cmg.design import CMGHinfDesign

__all__ = [
    "REF1_MAX_RAD",
    "REF2_MAX_RAD",
    "CMGCommand",
    "CMGController",
    "CMGMode",
    "build_fixed_controller",
    "canonical_coordinates",
    "canonical_counts",
    "controller_payload",
    "hinf_design",
    "realize",
    "rpm_from_counts",
]

_P = CMGParams()
K_E1, K_E2, K_E3, K_E4 = (round(v) for v in (_P.k_e1, _P.k_e2, _P.k_e3, _P.k_e4))
"""Encoder gains, counts/rad (paper: 2547·32, 2547·32, 3883·32, 1061·32)."""

REF1_MAX_RAD = 1.0
"""|θ1| reference limit, rad (assumption A, see the module docstring)."""
REF2_MAX_RAD = 0.6
"""|θ2| reference limit, rad (assumption A)."""
REF_FRAC = 16
"""REF1/REF2 are Q15.16 rad."""

DAC_MAX = 32767
FLAG_ARMED, FLAG_FAULT, FLAG_HINF, FLAG_JUMP = 1, 2, 4, 8
BRAKES_12 = 3
_U32 = 1 << 32

_TABLE = (
    ParamDef("REF1", PTYPE_INT32, 0, -round(REF1_MAX_RAD * 2**REF_FRAC),
             round(REF1_MAX_RAD * 2**REF_FRAC), REF_FRAC, doc="θ1 reference, rad (Q15.16)"),
    ParamDef("REF2", PTYPE_INT32, 0, -round(REF2_MAX_RAD * 2**REF_FRAC),
             round(REF2_MAX_RAD * 2**REF_FRAC), REF_FRAC, doc="θ2 reference, rad (Q15.16)"),
    ParamDef("CTRL", PTYPE_UINT8, 0, 0, 1, doc="H∞ realization: 0 fixed point, 1 float"),
    ParamDef("AUTO", PTYPE_UINT8, 1, 0, 1, doc="1: brake release and switch on schedule"),
    ParamDef("T_BRK", PTYPE_UINT16, 10 * 256, 0, 65535, 8, doc="brake release time, s (Q8.8)"),
    ParamDef("T_SW", PTYPE_UINT16, 15 * 256, 0, 65535, 8, doc="switch to H∞ time, s (Q8.8)"),
    ParamDef("SPD_RPM", PTYPE_UINT16, 400, 0, 1000, doc="rotor speed set-point, rpm"),
    ParamDef("SPD_TOL", PTYPE_UINT16, 63, 1, 5000, doc="at-speed band, counts/tick"),
    ParamDef("KP_S", PTYPE_INT16, 17101, 0, 32767, 8, doc="speed PI kp, DAC/(count/tick)"),
    ParamDef("KI_S", PTYPE_INT16, 76, 0, 32767, 8, doc="speed PI ki, DAC/(count/tick)/tick"),
    ParamDef("JMP_G", PTYPE_UINT16, 3600, 1, 65535, doc="gimbal jump limit, counts/tick"),
    ParamDef("JMP_R", PTYPE_UINT16, 16000, 1, 65535, doc="rotor jump limit, counts/tick"),
    ParamDef("TLM_DIV", PTYPE_UINT8, 10, 0, 255, doc="ticks between CMG telemetry (0 off)"),
    ParamDef("STAT_DIV", PTYPE_UINT16, 100, 0, 10000, doc="ticks between NODE_STATUS"),
)


class CMGMode(enum.IntEnum):
    """CMG_TLM_STATE.mode."""

    IDLE = 0
    SPEED = 1
    HINF = 2


class CMGCommand(enum.IntEnum):
    """CMG commands on NODE_CMD (answered with CMD_ACK of the same command)."""

    BRAKE = 32  # arg 0 release gimbals 1-2, 1 engage
    MODE = 33  # arg 1 speed loop, 2 H∞


@functools.cache
def hinf_design() -> CMGHinfDesign:
    """The paper's H∞ design at 400 rpm, Ts = 4.42 ms (computed once per process)."""
    from rigs.cmg.design import cmg_hinf_design

    with _one_blas_thread():
        return cmg_hinf_design(Ts=TS)


def _one_blas_thread() -> AbstractContextManager[object]:
    """A context running OpenBLAS (numpy's and scipy's) on one thread: the design's floats
    must not depend on the thread count (module docstring, "Controller realization")."""
    import scipy.linalg  # noqa: F401  (load scipy's OpenBLAS before limiting its pool)
    from threadpoolctl import threadpool_limits

    limit: AbstractContextManager[object] = threadpool_limits(limits=1, user_api="blas")
    return limit


def _range_excitation(design: CMGHinfDesign) -> np.ndarray:
    """Controller inputs (counts) for the fixed-point range analysis: the deviation-form
    inputs of the paper's procedure run in floats, scaled so the references reach the
    travel limits (REF1_MAX_RAD / 0.3 rad), i.e. the worst reference steps the node accepts."""
    import numpy as np

    from rigs.cmg.sim import simulate_procedure  # development-time model, not per tick

    run = simulate_procedure(design=design)
    m = run.mode == 1
    k0 = int(np.argmax(m))
    y1, y2 = run.counts[:, 0].astype(float), run.counts[:, 1].astype(float)
    r1, r2 = run.ref[:, 0] * K_E1, run.ref[:, 1] * K_E2
    u = np.column_stack([r2 - y2[k0], r1 - y1[k0], y2 - y2[k0], y1 - y1[k0]])[m]
    scale = max(REF1_MAX_RAD / 0.3, REF2_MAX_RAD / 0.2)
    return np.asarray(u * scale, dtype=float)


def canonical_coordinates(k: ct.StateSpace, u: np.ndarray
                          ) -> tuple[ct.StateSpace, dict[str, Any]]:
    """``k`` (the controller in counts) in canonical block-modal coordinates
    (:func:`controllers.minreal.modal_ss`), each state scaled to its bound over the input
    sequence ``u`` (counts, shape (n, 4)), and the modal facts. The scaling makes the
    toolchain's own rescale the identity to round-off (so the integrators' exact 1.0 stays a
    power of two, whatever the last bits of the bounds)."""
    import control as ct
    import numpy as np

    from controllers.minreal import modal_ss

    km, facts = modal_ss(k)
    a, b, c, d = (np.asarray(m, dtype=float) for m in (km.A, km.B, km.C, km.D))
    x = np.zeros(a.shape[0])
    bx = np.zeros(a.shape[0])
    for uk in u:
        x = a @ x + b @ uk
        bx = np.maximum(bx, np.abs(x))
    s = np.where(bx > 0.0, bx, 1.0)
    a2 = a * s[None, :] / s[:, None]
    np.fill_diagonal(a2, np.diag(a))  # a diagonal similarity leaves the diagonal as it is
    return ct.ss(a2, b / s[:, None], c * s[None, :], d, km.dt), facts


@functools.cache
def canonical_counts() -> tuple[ct.StateSpace, dict[str, Any], np.ndarray]:
    """:func:`canonical_coordinates` of the design's ``K2d`` in counts over
    :func:`_range_excitation`, with the excitation (once per process, one BLAS thread)."""
    from rigs.cmg.design import controller_in_counts

    with _one_blas_thread():
        design = hinf_design()
        u = _range_excitation(design)
        k, facts = canonical_coordinates(controller_in_counts(design.K2d), u)
    return k, facts, u


def realize(k: ct.StateSpace, u: np.ndarray) -> LinearRealization:
    """The toolchain's fixed-point state space of ``k`` in the coordinates it is given
    (24-bit states and coefficients, 62-bit accumulators, inputs Q23.0, outputs Q15.0
    saturating, ranges over ``u`` with one guard bit)."""
    from controllers.fixedpoint import QFormat, state_space

    return state_space(k, form="given", word=24, coef_word=24, acc_word=62,
                       in_format=QFormat(24, 0), out_format=QFormat(16, 0), ranges="sim",
                       u_sim=u, guard_bits=1)


@functools.cache
def build_fixed_controller() -> LinearRealization:
    """The H∞ controller ``K2d`` in counts as the toolchain's fixed-point state space.

    24-bit states and coefficients, 62-bit accumulators, inputs Q23.0 (encoder counts),
    outputs Q15.0 (DAC counts, saturating); the canonical modal coordinates of
    :func:`canonical_counts` (``form="given"``), ranges from :func:`_range_excitation` with one
    guard bit; built with one BLAS thread.
    """
    k, _, u = canonical_counts()
    with _one_blas_thread():
        return realize(k, u)


#: Modules whose source computes the controller (part of the design cache key).
DESIGN_MODULES = (
    "rigs.cmg.design", "rigs.cmg.firmware", "rigs.cmg.sim", "rigs.cmg.plant", "rigs.cmg.params",
    "controllers.hinf", "controllers.minreal", "controllers.fixedpoint.statespace",
    "controllers.fixedpoint.program", "controllers.fixedpoint.intprogram",
    "controllers.fixedpoint.linear", "controllers.fixedpoint.realizations",
    "controllers.fixedpoint.qformat", "controllers.fixedpoint.analysis",
)


def _build_payload() -> dict[str, Any]:
    """The payload, computed with one BLAS thread (module docstring)."""
    with _one_blas_thread():
        return _payload()


def _payload() -> dict[str, Any]:
    import numpy as np

    from controllers.fixedpoint.program_io import program_to_dict
    from rigs.cmg.design import controller_in_counts

    real = build_fixed_controller()
    k = controller_in_counts(hinf_design().K2d)
    mats = {n: np.asarray(getattr(k, n), dtype=float).tolist() for n in ("A", "B", "C", "D")}
    return {"kind": real.kind, "program": program_to_dict(real.program), "k2d": mats,
            "dt": float(k.dt), "design": _design_facts(real)}


def _design_facts(real: LinearRealization) -> dict[str, Any]:
    """The design's facts for the run report: margins, orders, removed poles, discretization
    and the fixed-point realization (formats, headroom, pole displacement)."""
    import numpy as np

    from controllers.fixedpoint.analysis import realization_facts

    d = hinf_design()
    info = d.info
    return {
        "controller": "hinf_loop_shaping",
        "eps_max": float(info.emax), "eps": float(info.eps), "gamma_min": float(info.gamma_min),
        "gamma": float(info.gamma),
        "omega_rad_s": float(d.omega), "omega_nut_rad_s": float(d.omega_nut),
        "order": {"controller": int(d.K.nstates), "controller_discrete": int(d.K2d.nstates),
                  "shaped_plant": int(d.Gs.nstates), "shaped_plant_full": int(d.Gs_full.nstates),
                  "plant": int(d.G.nstates)},
        "removed_poles": [[float(p.real), float(p.imag)] for p in np.asarray(d.removed_poles)],
        "Ts_s": float(d.Ts), "discretization": "tustin",
        "prewarp_rad_s": float(d.omega_nut),
        "realization": {**realization_facts(real), "modal": canonical_counts()[1]},
    }


@functools.cache
def controller_payload() -> dict[str, Any]:
    """The fixed-point program and the float twin's matrices, from the design cache.

    Building them (H∞ synthesis, the float run of the procedure for the ranges, the canonical
    modal realization) takes seconds and python-control; the cache (:mod:`controllers.cache`) keys
    them by the sample period, the library versions and the design code's digest.
    """
    res = cached_design("cmg_hinf", {"Ts": TS}, DESIGN_MODULES, _build_payload)
    payload: dict[str, Any] = res.payload
    return payload


def _wrap32(v: int) -> int:
    v &= _U32 - 1
    return v - _U32 if v >= 1 << 31 else v


def _sat(v: int, lim: int) -> int:
    return -lim if v < -lim else lim if v > lim else v


def _secs_to_ticks(raw_q8: int, period_s: float) -> int:
    """Q8.8 seconds → ticks (configuration time, not in the tick)."""
    return round(raw_q8 / 256.0 / period_s)


class CMGController(McuNode):
    """The CMG controller node (see the module docstring)."""

    firmware = "cmg_controller"
    tick_frames = ("CMG_SAMPLE",)

    def __init__(self, node_id: int, params: ParamStore, period_s: float = TS, **kw: Any)\
            -> None:
        # Assumption A: a Cortex-M3-class MCU at 72 MHz (single-cycle 32×32 multiply; a
        # 24×24→62-bit MAC ≈ 4 cycles), not the PIC16 default: the ECP rig ran on a PC.
        kw.setdefault("cycles", CycleModel(f_cy_hz=72e6, tick_base=300, per_rx_frame=60,
                                           per_tx_frame=60, mul16=4, alu32=1))
        super().__init__(node_id, params, period_s, **kw)
        payload = controller_payload()
        # the program runs as its generated C where that builds (the same bits)
        self.fixed = runner(program_from_dict(payload["program"]), payload["kind"])
        self.floating: FloatStateSpace | None = None
        self.hinf: Any = self.fixed
        self.mode = CMGMode.IDLE
        self.brakes = BRAKES_12
        self.ticks_armed = 0
        self.sample_seq = 0
        self.sample_brakes = BRAKES_12
        self._raw = [0, 0, 0, 0]
        self._fresh = [False, False]
        self._last_raw: list[int] | None = None
        self.delta = [0, 0, 0, 0]
        self.pos = [0, 0, 0]
        self.speed = 0  # rotor rate, counts/tick
        self.enc_jumps = 0
        self.enc_stale = 0
        self._jump_now = False
        self.ref = [0, 0]  # θ1, θ2 references, counts
        self.y0 = [0, 0]  # θ1, θ2 at the switch, counts
        self.u_hold = 0
        self.dac3 = 0
        self.dac4 = 0
        #: multiply-accumulates of one H∞ tick: the program's terms (43 for the shipped
        #: design), each costed as the UGV controller costs its own (4 × mul16)
        self.macs = sum(len(st.terms) for st in self.fixed.program.statements)
        self._cache()
        self.pid = IntPID(PIDGains(self.params.get("KP_S"), self.params.get("KI_S"), 0, 8),
                          out_min=-DAC_MAX, out_max=DAC_MAX, i_limit=DAC_MAX, d_shift=0)

    @staticmethod
    def table() -> Sequence[ParamDef]:
        return _TABLE

    # --- parameters --------------------------------------------------------------------
    def _cache(self) -> None:
        p = self.params.get
        self.t_brk = _secs_to_ticks(p("T_BRK"), self.period_s)
        self.t_sw = _secs_to_ticks(p("T_SW"), self.period_s)
        self.spd_ref = round(p("SPD_RPM") * RPM * K_E4 * self.period_s)
        self.spd_tol = p("SPD_TOL")
        self.jmp = [p("JMP_G"), p("JMP_G"), p("JMP_G") * K_E3 // K_E1, p("JMP_R")]
        self.auto = bool(p("AUTO"))
        self.tlm_div = p("TLM_DIV")
        self.stat_div = p("STAT_DIV")

    def status_divider(self) -> int:
        return int(self.stat_div)

    @staticmethod
    def ref_counts(raw_q16: int, k_e: int) -> int:
        """Q15.16 rad → encoder counts, rounded (integer arithmetic)."""
        return (raw_q16 * k_e + (1 << (REF_FRAC - 1))) >> REF_FRAC

    def on_param_changed(self, d: ParamDef) -> None:
        p = self.params.get
        if d.name == "REF1":
            self.ref[0] = self.ref_counts(p("REF1"), K_E1)
        elif d.name == "REF2":
            self.ref[1] = self.ref_counts(p("REF2"), K_E2)
        elif d.name in ("KP_S", "KI_S"):
            self.pid.set_gains(PIDGains(p("KP_S"), p("KI_S"), 0, 8))
        self._cache()

    # --- commands ---------------------------------------------------------------------
    def _on_command(self, f: Frame) -> None:
        cmd, seq, arg = f["command"], f["seq"], f["arg"]
        if cmd == CMGCommand.BRAKE:
            result = self.command_brake(engage=arg != 0)
        elif cmd == CMGCommand.MODE:
            result = self.command_mode(CMGMode.HINF if arg == 2 else CMGMode.SPEED)
        else:
            super()._on_command(f)
            return
        self.send("CMD_ACK", command=cmd, seq=seq, result=int(result))

    @property
    def at_speed(self) -> bool:
        """Rotor within SPD_TOL counts/tick of its set-point."""
        return abs(self.speed - self.spd_ref) <= self.spd_tol

    def command_brake(self, *, engage: bool) -> AckResult:
        """Engage (always allowed; leaves H∞ for the speed loop) or release the gimbal brakes
        (DENIED unless armed with the rotor at speed)."""
        if engage:
            self.brakes = BRAKES_12
            if self.mode == CMGMode.HINF:
                self._enter_speed()
            return AckResult.ACCEPTED
        if self.state != NodeState.ARMED or not self.at_speed:
            return AckResult.DENIED
        self.brakes = 0
        return AckResult.ACCEPTED

    def command_mode(self, mode: CMGMode) -> AckResult:
        """Switch to H∞ (DENIED unless armed, brakes released, rotor at speed) or back to the
        speed loop (DENIED unless armed)."""
        if self.state != NodeState.ARMED:
            return AckResult.DENIED
        if mode == CMGMode.HINF:
            if self.brakes or not self.at_speed:
                return AckResult.DENIED
            if self.mode != CMGMode.HINF:
                self._enter_hinf()
        elif self.mode == CMGMode.HINF:
            self._enter_speed()
        return AckResult.ACCEPTED

    def _enter_hinf(self) -> None:
        if self.params.get("CTRL") == 1:
            if self.floating is None:
                from firmware_sim.float_twin import FloatStateSpace  # numpy: only when chosen

                self.floating = FloatStateSpace(controller_payload()["k2d"], DAC_MAX)
            self.hinf = self.floating
        else:
            self.hinf = self.fixed
        self.hinf.reset()
        self.y0 = [self.pos[0], self.pos[1]]
        self.ref = list(self.y0)
        self.u_hold = self.dac4
        self.mode = CMGMode.HINF

    def _enter_speed(self) -> None:
        self.pid.reset()
        self.mode = CMGMode.SPEED

    def on_arm(self) -> None:
        self.pid.reset()
        self.ticks_armed = 0
        self.mode = CMGMode.SPEED
        self.brakes = BRAKES_12

    # --- sensor frames -------------------------------------------------------------------
    def on_frame(self, frame: Frame) -> bool:
        if frame.name == "CMG_ENC12":
            self._raw[0], self._raw[1] = frame["enc1"], frame["enc2"]
            self._fresh[0] = True
            return True
        if frame.name == "CMG_ENC34":
            self._raw[2], self._raw[3] = frame["enc3"], frame["enc4"]
            self._fresh[1] = True
            return True
        if frame.name == "CMG_SAMPLE":
            self.sample_seq = frame["seq"]
            self.sample_brakes = frame["brakes"]
            self._integrate()
            return True
        return False

    def _integrate(self) -> None:
        """Difference the encoders (modulo 2^32), reject impossible jumps, integrate."""
        self._jump_now = False
        if not (self._fresh[0] and self._fresh[1]):
            self.enc_stale += 1  # a sample marker without its encoder frames: hold
            self._fresh = [False, False]
            return
        self._fresh = [False, False]
        raw = self._raw
        if self._last_raw is None:
            self._last_raw = list(raw)
            self.pos = [raw[0], raw[1], raw[2]]
            return
        for i in range(4):
            d = _wrap32(raw[i] - self._last_raw[i])
            if abs(d) > self.jmp[i]:
                self.enc_jumps += 1
                self._jump_now = True
                d = self.delta[i]  # not integrated: continue at the last rate
            self.delta[i] = d
            if i < 3:
                self.pos[i] += d
        self._last_raw = list(raw)
        self.speed = self.delta[3]

    # --- the tick ------------------------------------------------------------------------
    def safe_outputs(self) -> None:
        self.dac3 = self.dac4 = 0
        self.pid.reset()
        self.mode = CMGMode.IDLE
        self.brakes = BRAKES_12
        if not self.in_tick:
            self._send_dac()

    def _send_dac(self) -> None:
        flags = ((FLAG_ARMED if self.state == NodeState.ARMED else 0)
                 | (FLAG_FAULT if self.state == NodeState.FAULT else 0)
                 | (FLAG_HINF if self.mode == CMGMode.HINF else 0)
                 | (FLAG_JUMP if self._jump_now else 0))
        self.send_actuator("CMG_DAC", seq=self.sample_seq, dac3=self.dac3, dac4=self.dac4,
                           brakes=self.brakes, flags=flags)

    def control(self) -> int:
        cycles = 0
        if self.state == NodeState.ARMED:
            self.ticks_armed += 1
            if self.auto:
                if self.brakes and self.ticks_armed >= self.t_brk and self.at_speed:
                    self.brakes = 0
                if (self.mode == CMGMode.SPEED and self.ticks_armed >= self.t_sw
                        and not self.brakes and self.at_speed):
                    self._enter_hinf()
            if self.mode == CMGMode.HINF:
                y1, y2 = self.pos[0], self.pos[1]
                a, b = self.y0
                u4, u3 = self.hinf.step_vec([self.ref[1] - b, self.ref[0] - a, y2 - b, y1 - a])
                self.dac4 = _sat(u4 + self.u_hold, DAC_MAX)
                self.dac3 = _sat(u3, DAC_MAX)
                cycles = self.macs * 4 * self.cycles.mul16 + 40 * self.cycles.alu32
            else:
                self.mode = CMGMode.SPEED
                self.dac4 = self.pid.step(self.spd_ref, self.speed)
                self.dac3 = 0
                cycles = 3 * self.cycles.mul16 + 14 * self.cycles.alu32
        else:
            self.dac3 = self.dac4 = 0
            if self.state != NodeState.FAULT:
                self.mode = CMGMode.IDLE
        if self.tlm_div and self.ticks % self.tlm_div == 0:
            self.send("CMG_TLM_ANG", theta1=_wrap32(self.pos[0]), theta2=_wrap32(self.pos[1]))
            self.send("CMG_TLM_REF", ref1=_wrap32(self.ref[0]), ref2=_wrap32(self.ref[1]))
            self.send("CMG_TLM_STATE", seq=self.sample_seq, speed=_sat(self.speed, 32767),
                      mode=int(self.mode), brakes=self.brakes,
                      enc_jumps=min(self.enc_jumps, 0xFFFF))
        self._send_dac()
        return cycles


def rpm_from_counts(speed_counts_per_tick: float, period_s: float = TS) -> float:
    """Rotor rate in counts/tick → rpm."""
    return speed_counts_per_tick / (K_E4 * period_s) / RPM if period_s > 0 else math.nan
