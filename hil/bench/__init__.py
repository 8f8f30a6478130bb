"""``hil bench``: latency and jitter measurements with the machine's floor in the same run."""

from hil.bench.stats import GapReport, Histogram, Summary, histogram, sequence_gaps, summarize

__all__ = ["GapReport", "Histogram", "Summary", "histogram", "sequence_gaps", "summarize"]
