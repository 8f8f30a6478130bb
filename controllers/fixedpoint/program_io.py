"""Integer programs as plain data: an exact, JSON-ready description and its validated inverse.

Golden files of generated C are produced from this frozen form (issue 20), and the CMG and UGV
design caches carry their controllers in it. No numpy: a node rebuilds its program from the
cache with this module and :mod:`.intprogram` alone.
"""

from __future__ import annotations

from hil.errors import ParameterError

from .intprogram import IntProgram, IntStatement, IntTerm
from .qformat import QFormat, check_overflow_mode, check_rounding_mode

__all__ = ["program_from_dict", "program_to_dict"]


def program_to_dict(program: IntProgram) -> dict[str, object]:
    """A JSON-ready, exact description of ``program`` (integers and names only).

    Golden files of generated C are produced from this frozen form, so they do not depend on
    the floating-point library or the CPU that designed the coefficients.
    """
    return {
        "registers": [
            {"name": n, "kind": k, "word": f.word, "frac": f.frac, "signed": f.signed}
            for n, k, f in zip(program.names, program.kinds, program.formats, strict=True)
        ],
        "statements": [
            {
                "target": st.target,
                "acc_frac": st.acc_frac,
                "acc_word": st.acc_word,
                "terms": [[t.src, t.coef, t.rshift, t.name] for t in st.terms],
            }
            for st in program.statements
        ],
        "state_next": list(program.state_next),
        "outputs": list(program.outputs),
        "rounding": program.rounding,
        "overflow": program.overflow,
    }


def _int(v: object, what: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool):
        raise ParameterError(f"program: {what} must be an integer, got {v!r}")
    return v


def program_from_dict(data: dict[str, object]) -> IntProgram:
    """Rebuild an :class:`IntProgram` from :func:`program_to_dict` output (validated).

    :raises ParameterError: a missing key, a non-integer field, or an index out of range.
    """
    try:
        return _program_from_dict(data)
    except (KeyError, IndexError, TypeError) as exc:
        raise ParameterError(f"program: malformed description ({type(exc).__name__}: {exc})"
                             ) from None


def _program_from_dict(data: dict[str, object]) -> IntProgram:
    regs = data["registers"]
    sts = data["statements"]
    state_next = data["state_next"]
    outputs = data["outputs"]
    rounding = check_rounding_mode(str(data["rounding"]))
    overflow = check_overflow_mode(str(data["overflow"]))
    if not (isinstance(regs, list) and isinstance(sts, list) and isinstance(state_next, list)
            and isinstance(outputs, list)):
        raise ParameterError("program: registers, statements, state_next, outputs must be lists")
    n = len(regs)

    def index(v: object, what: str) -> int:
        i = _int(v, what)
        if not 0 <= i < n:
            raise ParameterError(f"program: {what} {i} out of range 0..{n - 1}")
        return i

    names, kinds, formats = [], [], []
    for r in regs:
        if not isinstance(r, dict):
            raise ParameterError(f"program: register must be a mapping, got {r!r}")
        names.append(str(r["name"]))
        kinds.append(str(r["kind"]))
        formats.append(QFormat(_int(r["word"], "word"), _int(r["frac"], "frac"),
                               bool(r.get("signed", True))))
    statements = []
    for st in sts:
        if not isinstance(st, dict) or not isinstance(st.get("terms"), list):
            raise ParameterError(f"program: statement must be a mapping with terms, got {st!r}")
        terms = tuple(
            IntTerm(index(t[0], "term source"), _int(t[1], "coef"), _int(t[2], "rshift"),
                    str(t[3]))
            for t in st["terms"]
        )
        statements.append(IntStatement(index(st["target"], "target"), terms,
                                       _int(st["acc_frac"], "acc_frac"),
                                       _int(st["acc_word"], "acc_word")))
    return IntProgram(
        names=tuple(names),
        kinds=tuple(kinds),
        formats=tuple(formats),
        statements=tuple(statements),
        state_next=tuple(index(i, "state_next") for i in state_next),
        outputs=tuple(index(i, "output") for i in outputs),
        rounding=rounding,
        overflow=overflow,
    )
