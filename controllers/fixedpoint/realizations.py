"""Linear fixed-point realizations: direct form I, direct form II transposed, biquad cascade,
scaled state space (:mod:`.statespace`).

Each builder takes a *discrete* design (python-control ``TransferFunction``/``StateSpace`` with
``dt > 0`` or ``dt=True``, or ``(num, den)`` in descending powers of z), picks Q formats for
every internal signal from worst-case bounds, quantizes the coefficients and returns a
:class:`LinearRealization` whose ``step``/``simulate`` compute exactly what the exported C does.

Common keyword arguments (unknown ones raise :class:`TypeError`):

``in_format``
    :class:`QFormat` of the input (default Q0.15 in 16 bits).
``word``, ``coef_word``, ``acc_word``
    signal/state word, coefficient word (default ``word``), accumulator word (default
    ``2 * word``), in bits.
``out_format``
    impose the output format (e.g. ``QFormat(16, 0)`` for DAC counts); refused if the bound
    does not fit, unless ``allow_saturation=True``.
``rounding``, ``overflow``
    ``"floor" | "nearest" | "convergent"`` and ``"saturate" | "wrap"``.
``u_max``
    input bound in real units (default: the input format's full range).
``ranges``
    ``"l1"`` (guaranteed: sum of |impulse response|) or ``"sim"`` (max over ``u_sim``, real
    units, times ``2**guard_bits``), for designs with poles on the unit circle.
``guard_bits``
    extra integer bits above the bound.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import control
import numpy as np
import numpy.typing as npt
import scipy.linalg
import scipy.signal

from controllers.minreal import single_linkage
from hil.errors import ParameterError

from .program import (
    FloatArray,
    FloatGraph,
    FloatStatement,
    IntProgram,
    LinearModel,
    UnstableRefusal,
    check_finite,
    quantize_graph,
)
from .qformat import (
    QFormat,
    check_overflow_mode,
    check_rounding_mode,
)

if TYPE_CHECKING:
    from .qformat import IntArray

__all__ = [
    "LinearRealization",
    "RealizeOptions",
    "df1",
    "df2t",
    "sos",
]

_DEFAULT_IN = QFormat(16, 15)


@dataclass(frozen=True)
class RealizeOptions:
    """Validated word lengths and policies shared by every linear builder."""

    in_format: QFormat = _DEFAULT_IN
    word: int = 16
    coef_word: int = 16
    acc_word: int = 32
    out_format: QFormat | None = None
    rounding: str = "nearest"
    overflow: str = "saturate"
    u_max: float | None = None
    ranges: str = "l1"
    u_sim: tuple[float, ...] | None = None
    guard_bits: int = 0
    allow_saturation: bool = False

    @classmethod
    def from_kwargs(cls, func: str, kwargs: dict[str, Any]) -> RealizeOptions:
        """Parse keyword arguments, rejecting unknown ones with :class:`TypeError`."""
        known = set(cls.__dataclass_fields__)
        bad = sorted(set(kwargs) - known)
        if bad:
            raise TypeError(f"{func}() got unexpected keyword arguments: {bad}")
        kw = dict(kwargs)
        word = int(kw.get("word", 16))
        kw.setdefault("coef_word", word)
        kw.setdefault("acc_word", min(2 * word, 62))
        if kw.get("u_sim") is not None:
            kw["u_sim"] = tuple(float(v) for v in np.asarray(kw["u_sim"], dtype=float).ravel())
        opts = cls(**kw)
        opts.validate()
        return opts

    def validate(self) -> None:
        """Raise :class:`ParameterError` on inconsistent options."""
        if not isinstance(self.in_format, QFormat):
            raise ParameterError(f"in_format must be a QFormat, got {self.in_format!r}")
        for name in ("word", "coef_word", "acc_word"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 2 <= v <= 62:
                raise ParameterError(f"{name} must be an int in 2..62, got {v!r}")
        if self.acc_word < self.word:
            raise ParameterError(f"acc_word ({self.acc_word}) must be >= word ({self.word})")
        check_rounding_mode(self.rounding)
        check_overflow_mode(self.overflow)
        if self.ranges not in ("l1", "sim"):
            raise ParameterError(f"ranges must be 'l1' or 'sim', got {self.ranges!r}")
        if self.ranges == "sim" and not self.u_sim:
            raise ParameterError("ranges='sim' needs u_sim (an input sequence, real units)")
        if self.u_max is not None and (not math.isfinite(self.u_max) or self.u_max <= 0):
            raise ParameterError(f"u_max must be finite and > 0, got {self.u_max}")
        if self.u_sim is not None and not all(math.isfinite(v) for v in self.u_sim):
            raise ParameterError("u_sim must be finite")


class LinearRealization:
    """A quantized linear realization: scalar ``step`` and vectorized ``simulate``.

    Raw integers in and out: the input is in :attr:`in_format`, the output in
    :attr:`out_format` (``raw * 2**-frac`` real units).
    """

    def __init__(
        self,
        kind: str,
        graph: FloatGraph,
        program: IntProgram,
        bounds: FloatArray,
        headroom: FloatArray,
        options: RealizeOptions,
    ) -> None:
        self.kind = kind
        self.graph = graph
        self.program = program
        self.bounds = bounds
        self.headroom = headroom
        self.options = options
        self._code = program.compiled()
        self._regs = [0] * len(program.names)
        self._n_in = program.n_in
        self._out = program.outputs

    # -- introspection ---------------------------------------------------------------
    @property
    def in_format(self) -> QFormat:
        """Format of input 0."""
        return self.program.formats[0]

    @property
    def out_format(self) -> QFormat:
        """Format of output 0."""
        return self.program.formats[self.program.outputs[0]]

    @property
    def n_inputs(self) -> int:
        """Number of inputs."""
        return self._n_in

    @property
    def n_outputs(self) -> int:
        """Number of outputs."""
        return len(self._out)

    @property
    def order(self) -> int:
        """Number of state registers."""
        return self.program.n_states

    def design_model(self) -> LinearModel:
        """The unquantized design as a state-space model of this structure."""
        return self.graph.model()

    def quantized_model(self) -> LinearModel:
        """The model of the quantized coefficients."""
        return self.program.model()

    def formats(self) -> dict[str, QFormat]:
        """Register name -> Q format."""
        return dict(zip(self.program.names, self.program.formats, strict=True))

    def min_headroom(self) -> float:
        """Smallest headroom (bits) over all nodes."""
        idx = [s.target for s in self.program.statements]
        return float(np.min(self.headroom[idx])) if idx else math.inf

    # -- scalar path ---------------------------------------------------------------------
    def reset(self) -> None:
        """Zero every state."""
        self._regs = [0] * len(self.program.names)

    @property
    def state(self) -> list[int]:
        """Raw state registers (in their own formats)."""
        return self._regs[self._n_in : self._n_in + self.program.n_states]

    def set_state(self, values: Sequence[int]) -> None:
        """Load raw state values (each must fit its format)."""
        ns = self.program.n_states
        if len(values) != ns:
            raise ParameterError(f"expected {ns} states, got {len(values)}")
        for k, v in enumerate(values):
            f = self.program.formats[self._n_in + k]
            if not f.contains(int(v)):
                raise ParameterError(
                    f"state {self.program.names[self._n_in + k]}={v} outside {f.name}"
                )
            self._regs[self._n_in + k] = int(v)

    def step(self, x: int) -> int:
        """One sample of a single-input realization: raw input -> raw output."""
        regs = self._regs
        regs[0] = x
        self.program.step_regs(regs, self._code)
        return regs[self._out[0]]

    def step_vec(self, u: Sequence[int]) -> list[int]:
        """One sample of a multi-input realization."""
        regs = self._regs
        regs[: self._n_in] = list(u)
        self.program.step_regs(regs, self._code)
        return [regs[o] for o in self._out]

    # -- vectorized path -----------------------------------------------------------------
    def simulate(self, u: npt.ArrayLike) -> IntArray:
        """Run from zero state (not touching :meth:`step`'s state), bit-identical to ``step``.

        :param u: raw inputs; SISO: shape (..., n) (time last, leading axes are independent
            runs); MIMO: shape (..., n, n_in).
        :returns: raw outputs, shape (..., n) for SISO, (..., n, n_out) otherwise.
        """
        a = np.asarray(u, dtype=np.int64)
        siso = self._n_in == 1 and self.n_outputs == 1
        if siso:
            a = a[..., None]
        y, _ = self.program.simulate_regs(a)
        return y[..., 0] if siso else y

    def simulate_float(self, u: npt.ArrayLike) -> FloatArray:
        """The unquantized design's response to real-valued ``u`` ((n,) or (n, n_in))."""
        y, _ = self.graph.simulate_float(u)
        return y[:, 0] if y.shape[1] == 1 and np.ndim(u) == 1 else y

    def __repr__(self) -> str:
        return (
            f"<LinearRealization {self.kind} order={self.order} in={self.in_format.name} "
            f"out={self.out_format.name} headroom>={self.min_headroom():.2f} bits>"
        )


# -- design input normalisation -----------------------------------------------------------


def _tf_coeffs(design: Any) -> tuple[FloatArray, FloatArray]:
    if isinstance(design, tuple) and len(design) == 2:
        num = check_finite(design[0], "numerator").ravel()
        den = check_finite(design[1], "denominator").ravel()
    elif isinstance(design, control.LTI):
        _check_discrete(design)
        tf = control.tf(design)
        if tf.ninputs != 1 or tf.noutputs != 1:
            raise ParameterError("this structure is single-input single-output; use state_space")
        num = check_finite(tf.num[0][0], "numerator").ravel()
        den = check_finite(tf.den[0][0], "denominator").ravel()
    else:
        raise ParameterError(f"design must be (num, den) or a discrete LTI system, got {design!r}")
    den = np.trim_zeros(den, "f")
    if den.size == 0 or den[0] == 0:
        raise ParameterError("denominator is zero")
    num = np.trim_zeros(num, "f")
    if num.size == 0:
        num = np.zeros(1)
    if num.size > den.size:
        raise ParameterError("improper transfer function (numerator degree > denominator)")
    # pad numerator to den length (causal, delays at the front)
    num = np.concatenate([np.zeros(den.size - num.size), num])
    return num / den[0], den / den[0]


def _check_discrete(sys: control.LTI) -> None:
    if sys.dt == 0 or sys.dt is None:
        raise ParameterError(
            "design is continuous (dt=0): discretize it first (controllers.fixedpoint.discretize)"
        )


def _finish(
    kind: str, graph: FloatGraph, opts: RealizeOptions, in_formats: list[QFormat]
) -> LinearRealization:
    n_in = graph.n_in
    u_max = [
        opts.u_max if opts.u_max is not None else max(-f.min_value, f.max_value) for f in in_formats
    ]
    if opts.ranges == "l1":
        bounds = graph.l1_bounds(u_max)
    else:
        assert opts.u_sim is not None
        u = np.asarray(opts.u_sim, dtype=float).reshape(-1, n_in)
        _, regs = graph.simulate_float(u)
        bounds = np.max(np.abs(regs), axis=0)
    # every output of a MIMO realization gets out_format (not only the first)
    fixed = {o: opts.out_format for o in graph.outputs} if opts.out_format is not None else None
    prog, headroom = quantize_graph(
        graph,
        in_formats,
        word=opts.word,
        coef_word=opts.coef_word,
        acc_word=opts.acc_word,
        rounding=check_rounding_mode(opts.rounding),
        overflow=check_overflow_mode(opts.overflow),
        bounds=bounds,
        fixed_formats=fixed,
        allow_saturation=opts.allow_saturation,
        guard_bits=opts.guard_bits,
    )
    real = LinearRealization(kind, graph, prog, bounds, headroom, opts)
    check_quantized_stability(real)
    return real


def check_quantized_stability(real: LinearRealization) -> None:
    """Refuse a realization whose quantized poles left the stability region of the design.

    :raises UnstableRefusal: naming the coefficient whose quantization moves the dominant pole
        the most, and by how much.
    """
    rd = real.design_model().spectral_radius
    rq = real.quantized_model().spectral_radius
    limit = 1.0 - 1e-12 if rd < 1.0 - 1e-12 else 1.0 + 1e-9
    if rq < limit:
        return
    # sensitivity: apply one coefficient's quantization error at a time
    prog, graph = real.program, real.graph
    worst = ("?", 0.0, 0.0, 0.0)
    for fs, qs in zip(graph.statements, prog.statements, strict=True):
        qw = {t.name: prog.weight(qs, t) for t in qs.terms}
        for i, (src, w, nm) in enumerate(fs.terms):
            if nm not in qw or qw[nm] == w:
                continue
            terms = list(fs.terms)
            terms[i] = (src, qw[nm], nm)
            g2 = FloatGraph(
                graph.registers,
                [
                    FloatStatement(s.target, tuple(terms)) if s is fs else s
                    for s in graph.statements
                ],
                graph.state_next,
                graph.outputs,
            )
            r = g2.model().spectral_radius
            if r - rd > worst[1]:
                worst = (nm, r - rd, w, qw[nm])
    raise UnstableRefusal(
        f"quantized {real.kind} realization is unstable: max |pole| {rq:.9g} (design {rd:.9g}); "
        f"most sensitive coefficient {worst[0]}: {worst[2]:.9g} -> {worst[3]:.9g} "
        f"(error {worst[3] - worst[2]:.3g}) moves the pole radius by {worst[1]:.3g}; "
        "use more coefficient bits or another structure (sos, state_space)"
    )


# -- structures ------------------------------------------------------------------------------


def df1(design: Any, **kwargs: Any) -> LinearRealization:
    """Direct form I: ``y = sum b_k x[n-k] - sum a_k y[n-k]``, one rounding per sample.

    States are the input and output delay lines (in the input and output formats).
    :raises RealizationError: see the module docstring; :raises TypeError: unknown keywords.
    """
    opts = RealizeOptions.from_kwargs("df1", kwargs)
    b, a = _tf_coeffs(design)
    n = a.size - 1
    g = FloatGraph()
    x = g.add("x", "input")
    xs = [g.add(f"x{k}", "state") for k in range(1, n + 1)]
    ys = [g.add(f"y{k}", "state") for k in range(1, n + 1)]
    y = g.add("y", "node")
    terms = [(x, float(b[0]), "b0")]
    terms += [(xs[k - 1], float(b[k]), f"b{k}") for k in range(1, n + 1)]
    terms += [(ys[k - 1], -float(a[k]), f"a{k}") for k in range(1, n + 1)]
    g.statements.append(FloatStatement(y, tuple(terms)))
    g.state_next = [x, *xs[:-1], y, *ys[:-1]] if n else []
    g.outputs = [y]
    return _finish("df1", g, opts, [opts.in_format])


def df2t(design: Any, **kwargs: Any) -> LinearRealization:
    """Direct form II transposed: ``y = b0 x + s1``, ``s_k' = b_k x - a_k y + s_{k+1}``.

    The ``s_k`` states each get a format from their own L1 bound (``word`` bits).
    """
    opts = RealizeOptions.from_kwargs("df2t", kwargs)
    b, a = _tf_coeffs(design)
    n = a.size - 1
    g = FloatGraph()
    x = g.add("x", "input")
    ss = [g.add(f"s{k}", "state") for k in range(1, n + 1)]
    y = g.add("y", "node")
    sn = [g.add(f"s{k}_next", "node") for k in range(1, n + 1)]
    g.statements.append(
        FloatStatement(y, ((x, float(b[0]), "b0"), *(((ss[0], 1.0, "s1"),) if n else ())))
    )
    for k in range(1, n + 1):
        terms = [(x, float(b[k]), f"b{k}"), (y, -float(a[k]), f"a{k}")]
        if k < n:
            terms.append((ss[k], 1.0, f"s{k + 1}"))
        g.statements.append(FloatStatement(sn[k - 1], tuple(terms)))
    g.state_next = sn
    g.outputs = [y]
    return _finish("df2t", g, opts, [opts.in_format])


def _sos_matrix(design: Any, pairing: str) -> FloatArray:
    if isinstance(design, np.ndarray) and design.ndim == 2 and design.shape[1] == 6:
        m = check_finite(design, "sos")
        if np.any(m[:, 3] == 0):
            raise ParameterError("sos rows need a0 != 0")
        return np.asarray(m / m[:, 3:4], dtype=float)
    b, a = _tf_coeffs(design)
    z, p, k = scipy.signal.tf2zpk(b, a)
    z, p = merge_root_clusters(z), merge_root_clusters(p)
    return np.asarray(scipy.signal.zpk2sos(z, p, k, pairing=pairing), dtype=float)


# Relative accuracy assumed of a designed polynomial's coefficients (c2d, ss2tf round-off).
DESIGN_RTOL = 1e-9


def merge_root_clusters(roots: npt.NDArray[np.complex128]) -> npt.NDArray[np.complex128]:
    """Replace each numerically split multiple root by its centroid.

    A polynomial whose coefficients carry a relative error δ has its m-fold roots split into
    m roots about ``δ**(1/m)`` apart: the four zeros at z = -1 of a 4th-order low-pass from
    ``control.c2d`` (δ ≈ 1e-10) come out 2.7e-3 apart, and the split depends on the LAPACK
    build and the CPU (a 46-LSB difference in a 16-bit biquad coefficient between two hosts).
    The centroid of the cluster is accurate to O(δ). Roots within 5e-2 of each other (single
    linkage) are candidates; a cluster of m roots is merged only if every member lies within
    ``3 * DESIGN_RTOL**(1/m) * max(1, |c|)`` of its centroid c. Merging moves the polynomial's
    coefficients by at most about ``3**m * DESIGN_RTOL`` (1e-8 for m = 2), far below a 16- or
    24-bit coefficient's LSB, so nothing a realization could represent is lost. Clusters are
    closed under conjugation, so the result keeps conjugate symmetry.
    """
    r = np.asarray(roots, dtype=complex).ravel()
    out = r.copy()
    for members in single_linkage(r.size, lambda i, j: bool(
            abs(r[i] - r[j]) < 5e-2 * max(1.0, abs(r[i]), abs(r[j])))):
        m = len(members)
        if m < 2:
            continue
        c = complex(np.mean(r[members]))
        tol = 3.0 * DESIGN_RTOL ** (1.0 / m) * max(1.0, abs(c))
        if float(np.max(np.abs(r[members] - c))) > tol:
            continue
        if abs(c.imag) <= tol:
            c = complex(c.real, 0.0)
        out[members] = c
    return out


def sos(design: Any, *, pairing: str = "nearest", **kwargs: Any) -> LinearRealization:
    """Cascade of direct-form-I biquads (second-order sections).

    Poles and zeros are paired and ordered by :func:`scipy.signal.zpk2sos` (``pairing=
    "nearest"``: each pole pair with the nearest zeros; sections ordered with the poles
    closest to the unit circle last, which keeps the high-Q sections' noise gain at the end of
    the chain). Every section output gets its own Q format from its L1 bound, so gain is
    distributed by power-of-two scaling. ``design`` may also be an (n, 6) SOS array.
    """
    opts = RealizeOptions.from_kwargs("sos", kwargs)
    if pairing not in ("nearest", "keep_odd", "minimal"):
        raise ParameterError(f"pairing must be nearest, keep_odd or minimal, got {pairing!r}")
    m = _sos_matrix(design, pairing)
    g = FloatGraph()
    x = g.add("x", "input")
    nsec = m.shape[0]
    st = []
    for i in range(nsec):
        st.append(
            [
                g.add(f"s{i}.x1", "state"),
                g.add(f"s{i}.x2", "state"),
                g.add(f"s{i}.y1", "state"),
                g.add(f"s{i}.y2", "state"),
            ]
        )
    nxt: list[int] = []
    src = x
    for i in range(nsec):
        b0, b1, b2, _, a1, a2 = (float(v) for v in m[i])
        yi = g.add(f"s{i}.y", "node")
        x1, x2, y1, y2 = st[i]
        g.statements.append(
            FloatStatement(
                yi,
                (
                    (src, b0, f"s{i}.b0"),
                    (x1, b1, f"s{i}.b1"),
                    (x2, b2, f"s{i}.b2"),
                    (y1, -a1, f"s{i}.a1"),
                    (y2, -a2, f"s{i}.a2"),
                ),
            )
        )
        nxt += [src, x1, yi, y1]
        src = yi
    g.state_next = nxt
    g.outputs = [src]
    return _finish("sos", g, opts, [opts.in_format])
