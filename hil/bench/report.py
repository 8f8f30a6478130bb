"""Bench results: one JSON document per run (stdout and a file) and a PNG histogram."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from hil.bench.stats import histogram, summarize

__all__ = ["BenchResult", "Progress", "cpu_model", "emit_json", "source_trees", "write_result"]


@dataclass
class BenchResult:
    """What one bench measured.

    :param bench: the bench's name (``jitter``, ``bus``...).
    :param config: the parameters it ran with.
    :param series: named samples in µs, summarized and drawn.
    :param extra: other JSON-ready figures (counts, throughput, floor, ratios).
    """

    bench: str
    config: dict[str, Any]
    series: dict[str, Sequence[float]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)

    def summaries(self) -> dict[str, dict[str, float | int | None]]:
        """Summary (count, p50/p90/p99/p99.9, max; µs) of every series."""
        return {name: summarize(values).as_dict() for name, values in self.series.items()}

    def as_dict(self) -> dict[str, Any]:
        """The JSON document (samples are not included, only their summaries)."""
        return {
            "bench": self.bench,
            "unit": "us",
            "config": self.config,
            "summary": self.summaries(),
            **self.extra,
            "interrupted": self.interrupted,
            "notes": self.notes,
        }


def _clean(obj: Any) -> Any:
    if isinstance(obj, float) and (math.isnan(obj) or math.isinf(obj)):
        return None
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def _plot(result: BenchResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, v in result.series.items() if len(v)]
    if not names:
        return
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.8 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=True):
        values = result.series[name]
        s = summarize(values)
        lo = min(0.0, s.min)
        h = histogram(values, bins=100, lo=lo, hi=max(s.p999, lo + 1.0))
        widths = [b - a for a, b in zip(h.edges, h.edges[1:], strict=False)]
        ax.bar(h.edges[:-1], h.counts, width=widths, align="edge", color="tab:blue")
        ax.set_yscale("log")
        for label, x, style in (("p50", s.p50, "-"), ("p99", s.p99, "--"), ("p99.9", s.p999, ":")):
            ax.axvline(x, color="tab:red", linestyle=style, label=f"{label} {x:.1f} µs")
        ax.set_title(f"{result.bench}: {name} (n={s.count}, max {s.max:.1f} µs, "
                     f"{h.overflow} above p99.9 range)", fontsize=9)
        ax.set_xlabel("µs")
        ax.set_ylabel("count")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_result(
    result: BenchResult,
    out_dir: Path | None,
    *,
    stem: str | None = None,
    plot: bool = True,
    stdout: TextIO | None = None,
) -> dict[str, Any]:
    """Print the JSON document to stdout; with ``out_dir``, also write ``STEM.json`` and
    ``STEM.png`` there (``STEM`` defaults to ``bench-<name>``). Returns the document."""
    doc = _clean(result.as_dict())
    stream = stdout if stdout is not None else sys.stdout
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        base = out_dir / (stem or f"bench-{result.bench}")
        doc["files"] = {"json": str(base.with_suffix(".json"))}
        if plot and result.series:
            _plot(result, base.with_suffix(".png"))
            doc["files"]["png"] = str(base.with_suffix(".png"))
        base.with_suffix(".json").write_text(json.dumps(doc, indent=2) + "\n")
    stream.write(json.dumps(doc, indent=2) + "\n")
    stream.flush()
    return dict(doc)


class Progress:
    """Rate-limited progress lines on stderr (at most one per ``every_s`` s)."""

    def __init__(self, label: str, total: float, *, every_s: float = 1.0,
                 stream: TextIO | None = None) -> None:
        self.label = label
        self.total = total
        self.every_ns = int(every_s * 1e9)
        self._stream = stream if stream is not None else sys.stderr
        self._next = time.monotonic_ns() + self.every_ns

    def update(self, done: float, unit: str = "") -> None:
        """Report ``done`` of ``total`` if a line is due."""
        now = time.monotonic_ns()
        if now >= self._next:
            self._next = now + self.every_ns
            self._stream.write(f"{self.label}: {done:.0f}/{self.total:.0f}{unit}\n")
            self._stream.flush()


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else the platform's processor string), which
    every benchmark figure is reported next to."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def emit_json(doc: Mapping[str, Any], out: Path | None = None, *, indent: int = 2) -> int:
    """A benchmark's result: JSON on standard output and, with ``out``, in that file; 0 (the
    benchmark's exit status)."""
    text = json.dumps(doc, indent=indent)
    print(text)
    if out:
        out.write_text(text + "\n")
    return 0


def source_trees(ap: argparse.ArgumentParser, root: Path, *, repeat: int,
                 baseline: Path | None) -> dict[str, Path]:
    """The trees a before/after benchmark runs, ``{"baseline": ..., "this": root}`` (only
    ``"this"`` without a baseline), after the checks its arguments share: ``--repeat`` ≥ 1 and
    ``--baseline`` a source tree. A bad value is ``ap.error`` (one line, exit 2)."""
    if repeat < 1:
        ap.error("--repeat must be >= 1")
    if baseline is None:
        return {"this": root}
    if not (baseline / "hil" / "cli.py").is_file():
        ap.error("--baseline must be a source tree (with hil/cli.py)")
    return {"baseline": baseline.resolve(), "this": root}
