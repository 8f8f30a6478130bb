"""Statistics of latency samples: percentiles, histograms, sequence gaps (pure, no I/O).

Samples are plain numbers in whatever unit the caller uses (the benches use µs); nothing here
converts units.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = [
    "PERCENTILES",
    "GapReport",
    "Histogram",
    "Summary",
    "histogram",
    "ratio",
    "sequence_gaps",
    "summarize",
]

#: The percentiles every summary reports, with their JSON names.
PERCENTILES: tuple[tuple[str, float], ...] = (
    ("p50", 50.0),
    ("p90", 90.0),
    ("p99", 99.0),
    ("p99.9", 99.9),
)


@dataclass(frozen=True)
class Summary:
    """Order statistics of a sample (same unit as the samples; NaN for an empty sample).

    Percentiles use the nearest-rank definition (the smallest sample with at least ``p``% of the
    samples at or below it), so every reported figure is a value that was actually measured.
    """

    count: int
    mean: float
    min: float
    p50: float
    p90: float
    p99: float
    p999: float
    max: float

    def as_dict(self) -> dict[str, float | int | None]:
        """JSON-ready dict (``p99.9`` key; NaN → None)."""
        out: dict[str, float | int | None] = {}
        for k, v in asdict(self).items():
            key = "p99.9" if k == "p999" else k
            out[key] = None if isinstance(v, float) and math.isnan(v) else v
        return out


def _nearest_rank(sorted_values: np.ndarray, p: float) -> float:
    n = len(sorted_values)
    rank = max(1, math.ceil(p / 100.0 * n - 1e-9))
    return float(sorted_values[min(rank, n) - 1])


def summarize(values: Iterable[float]) -> Summary:
    """Count, mean, min, p50/p90/p99/p99.9 (nearest rank) and max of ``values``.

    NaN samples are rejected.

    :raises ValueError: a sample is NaN.
    """
    arr = np.sort(np.asarray(list(values), dtype=np.float64))
    if arr.size == 0:
        nan = float("nan")
        return Summary(0, nan, nan, nan, nan, nan, nan, nan)
    if np.isnan(arr).any():
        raise ValueError("samples contain NaN")
    p = [_nearest_rank(arr, q) for _, q in PERCENTILES]
    return Summary(
        int(arr.size), float(arr.mean()), float(arr[0]), p[0], p[1], p[2], p[3], float(arr[-1])
    )


@dataclass(frozen=True)
class Histogram:
    """Counts in bins ``[edges[i], edges[i+1])`` (the last bin also holds its right edge);
    samples outside ``[edges[0], edges[-1]]`` are counted in ``underflow`` / ``overflow``."""

    edges: tuple[float, ...]
    counts: tuple[int, ...]
    underflow: int = 0
    overflow: int = 0

    @property
    def total(self) -> int:
        """Every sample, in range or not."""
        return sum(self.counts) + self.underflow + self.overflow

    def as_dict(self) -> dict[str, object]:
        """JSON-ready dict."""
        return {
            "edges": list(self.edges),
            "counts": list(self.counts),
            "underflow": self.underflow,
            "overflow": self.overflow,
        }


def histogram(
    values: Iterable[float],
    *,
    bins: int = 50,
    lo: float | None = None,
    hi: float | None = None,
    log: bool = False,
) -> Histogram:
    """Bin ``values`` into ``bins`` equal-width (or, with ``log``, log-spaced) bins on
    ``[lo, hi]`` (default: the sample's min and max).

    :raises ValueError: ``bins < 1``, ``hi <= lo``, or ``log`` with ``lo <= 0``.
    """
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    arr = np.asarray(list(values), dtype=np.float64)
    if lo is None:
        lo = float(arr.min()) if arr.size else 0.0
    if hi is None:
        hi = float(arr.max()) if arr.size else 1.0
    if hi <= lo:
        hi = lo + 1.0  # a constant sample: one unit-wide range
    if log:
        if lo <= 0:
            raise ValueError(f"log bins need lo > 0, got {lo}")
        edges = np.geomspace(lo, hi, bins + 1)
    else:
        edges = np.linspace(lo, hi, bins + 1)
    under = int((arr < lo).sum())
    over = int((arr > hi).sum())
    inside = arr[(arr >= lo) & (arr <= hi)]
    idx = np.searchsorted(edges, inside, side="right") - 1
    idx = np.clip(idx, 0, bins - 1)  # the right edge belongs to the last bin
    counts = np.bincount(idx, minlength=bins)
    return Histogram(
        tuple(float(e) for e in edges), tuple(int(c) for c in counts), under, over
    )


@dataclass(frozen=True)
class GapReport:
    """Sequence numbers received versus sent.

    ``missing`` counts numbers in ``[first, last]`` (or ``[expected_first, expected_last]``) never
    received; ``duplicates`` counts repeats; ``reordered`` counts arrivals lower than one already
    seen; ``gaps`` lists the missing runs as ``(first_missing, length)``.
    """

    received: int
    missing: int
    duplicates: int
    reordered: int
    gaps: tuple[tuple[int, int], ...] = field(default=())

    def as_dict(self) -> dict[str, object]:
        """JSON-ready dict (at most the first 100 gaps)."""
        return {
            "received": self.received,
            "missing": self.missing,
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "gaps": [list(g) for g in self.gaps[:100]],
        }


def sequence_gaps(
    seqs: Sequence[int],
    *,
    expected_first: int | None = None,
    expected_last: int | None = None,
    modulo: int | None = None,
) -> GapReport:
    """Count missing, duplicated and reordered sequence numbers in arrival order ``seqs``.

    :param expected_first: first number sent (default: the smallest received).
    :param expected_last: last number sent (default: the largest received), so tail losses
        count.
    :param modulo: the counter wraps at this value (e.g. 256 for a one-byte counter); the
        numbers are unwrapped assuming fewer than ``modulo / 2`` are lost in a row.
    :raises ValueError: ``modulo < 2``.
    """
    if modulo is not None and modulo < 2:
        raise ValueError(f"modulo must be >= 2, got {modulo}")
    values = list(seqs)
    if modulo is not None and values:
        unwrapped = [values[0]]
        for s in values[1:]:
            prev = unwrapped[-1]
            delta = (s - prev) % modulo
            if delta > modulo // 2:
                delta -= modulo
            unwrapped.append(prev + delta)
        values = unwrapped
    if not values:
        if expected_first is not None and expected_last is not None:
            n = max(0, expected_last - expected_first + 1)
            return GapReport(0, n, 0, 0, ((expected_first, n),) if n else ())
        return GapReport(0, 0, 0, 0)
    seen: set[int] = set()
    duplicates = reordered = 0
    highest = values[0] - 1
    for s in values:
        if s in seen:
            duplicates += 1
            continue
        seen.add(s)
        if s < highest:
            reordered += 1
        highest = max(highest, s)
    first = min(seen) if expected_first is None else expected_first
    last = max(seen) if expected_last is None else expected_last
    gaps: list[tuple[int, int]] = []
    run_start: int | None = None
    for s in range(first, last + 1):
        if s not in seen:
            if run_start is None:
                run_start = s
        elif run_start is not None:
            gaps.append((run_start, s - run_start))
            run_start = None
    if run_start is not None:
        gaps.append((run_start, last + 1 - run_start))
    missing = sum(n for _, n in gaps)
    return GapReport(len(seen), missing, duplicates, reordered, tuple(gaps))


def ratio(ours: float, floor: float) -> float | None:
    """``ours / floor``, or None when the floor is zero, negative or NaN."""
    if not floor > 0 or math.isnan(ours):
        return None
    return ours / floor
