"""Statistics of hil.bench on synthetic data: percentiles, histogram binning, sequence gaps."""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.bench.cli import main
from hil.bench.report import BenchResult, write_result
from hil.bench.stats import histogram, ratio, sequence_gaps, summarize


class TestSummarize:
    def test_one_to_thousand(self) -> None:
        s = summarize(range(1, 1001))
        assert (s.count, s.min, s.max) == (1000, 1, 1000)
        assert (s.p50, s.p90, s.p99, s.p999) == (500, 900, 990, 999)
        assert s.mean == pytest.approx(500.5)

    def test_nearest_rank_is_a_measured_value(self) -> None:
        s = summarize([10.0, 20.0, 30.0, 40.0])
        assert s.p50 == 20.0
        assert s.p90 == 40.0
        assert s.max == 40.0

    def test_order_does_not_matter(self) -> None:
        assert summarize([5, 1, 4, 2, 3]) == summarize([1, 2, 3, 4, 5])

    def test_single_sample(self) -> None:
        s = summarize([7.5])
        assert s.p50 == s.p999 == s.max == s.min == 7.5

    def test_empty_is_nan_and_json_none(self) -> None:
        s = summarize([])
        assert s.count == 0
        assert math.isnan(s.p50)
        d = s.as_dict()
        assert d["p99.9"] is None and d["count"] == 0

    def test_nan_rejected(self) -> None:
        with pytest.raises(ValueError):
            summarize([1.0, float("nan")])

    def test_tail_outlier_shows_in_p999_and_max_only(self) -> None:
        s = summarize([1.0] * 9999 + [5000.0])
        assert s.p99 == 1.0 and s.p999 == 1.0 and s.max == 5000.0

    @given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=200))
    def test_percentiles_are_monotone(self, xs: list[float]) -> None:
        s = summarize(xs)
        assert s.min <= s.p50 <= s.p90 <= s.p99 <= s.p999 <= s.max
        assert s.p50 in xs


class TestHistogram:
    def test_equal_width_bins(self) -> None:
        h = histogram([0, 1, 1.5, 2, 9.99, 10], bins=10, lo=0, hi=10)
        assert h.edges[0] == 0 and h.edges[-1] == 10 and len(h.edges) == 11
        assert h.counts[0] == 1  # 0
        assert h.counts[1] == 2  # 1, 1.5
        assert h.counts[2] == 1  # 2 (left edge belongs to its bin)
        assert h.counts[9] == 2  # 9.99 and the right edge 10
        assert h.total == 6

    def test_out_of_range_counted(self) -> None:
        h = histogram([-1, 0.5, 2, 3], bins=2, lo=0, hi=1)
        assert h.underflow == 1 and h.overflow == 2 and sum(h.counts) == 1

    def test_log_bins(self) -> None:
        h = histogram([1, 10, 100, 1000], bins=3, lo=1, hi=1000, log=True)
        assert h.edges == pytest.approx((1, 10, 100, 1000))
        assert h.counts == (1, 1, 2)

    def test_log_needs_positive_lo(self) -> None:
        with pytest.raises(ValueError):
            histogram([0, 1], bins=2, lo=0, hi=1, log=True)

    def test_constant_sample(self) -> None:
        h = histogram([3.0] * 5, bins=4)
        assert sum(h.counts) == 5

    @given(st.lists(st.floats(0, 1000), max_size=300), st.integers(1, 40))
    def test_every_sample_counted_once(self, xs: list[float], bins: int) -> None:
        h = histogram(xs, bins=bins, lo=100, hi=900)
        assert h.total == len(xs)


class TestSequenceGaps:
    def test_no_loss(self) -> None:
        r = sequence_gaps(list(range(100)))
        assert (r.received, r.missing, r.duplicates, r.reordered) == (100, 0, 0, 0)

    def test_gaps_listed(self) -> None:
        r = sequence_gaps([0, 1, 4, 5, 9])
        assert r.missing == 5
        assert r.gaps == ((2, 2), (6, 3))

    def test_tail_and_head_loss_need_expected_range(self) -> None:
        r = sequence_gaps([3, 4], expected_first=0, expected_last=9)
        assert r.missing == 8
        assert r.gaps == ((0, 3), (5, 5))

    def test_nothing_received(self) -> None:
        r = sequence_gaps([], expected_first=1, expected_last=10)
        assert r.missing == 10 and r.received == 0

    def test_duplicates_and_reordering(self) -> None:
        r = sequence_gaps([0, 2, 1, 2, 3])
        assert r.duplicates == 1 and r.reordered == 1 and r.missing == 0

    def test_wrapping_counter(self) -> None:
        seqs = [(250 + i) % 256 for i in range(20) if i != 10]
        r = sequence_gaps(seqs, modulo=256)
        assert r.missing == 1 and r.gaps == ((260, 1),)

    @given(st.sets(st.integers(0, 500)))
    def test_received_plus_missing_is_range(self, kept: set[int]) -> None:
        r = sequence_gaps(sorted(kept), expected_first=0, expected_last=500)
        assert r.received + r.missing == 501


def test_ratio() -> None:
    assert ratio(30.0, 10.0) == 3.0
    assert ratio(1.0, 0.0) is None


# ------------------------------------------------------------- bench outputs and bad input


class TestBenchOutput:
    """The bench front end: JSON + PNG files, one-line errors; no timing is asserted."""

    def test_write_result_json_and_png(self, tmp_path: Path) -> None:
        result = BenchResult("unit", {"rate_hz": 1000}, series={"lat": [1.0, 2.0, 3.0, 50.0]})
        sink = io.StringIO()
        doc = write_result(result, tmp_path, stdout=sink)
        assert json.loads(sink.getvalue())["summary"]["lat"]["max"] == 50.0
        on_disk = json.loads((tmp_path / "bench-unit.json").read_text())
        assert on_disk["summary"]["lat"]["p50"] == 2.0 and on_disk["unit"] == "us"
        assert (tmp_path / "bench-unit.png").read_bytes()[:4] == b"\x89PNG"
        assert doc["files"]["png"].endswith(".png")

    def test_jitter_short_run(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        status = main(["jitter", "--rate", "2000", "--duration", "0.05", "--floor", "none",
                       "--out", str(tmp_path)])
        assert status == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["ticks"] == 100
        assert doc["summary"]["lateness"]["count"] == 100
        assert {"overruns", "skipped", "realtime"} <= set(doc)
        assert (tmp_path / "bench-jitter.png").exists()

    @pytest.mark.parametrize(
        "argv",
        [
            ["jitter", "--rate", "1e9"],
            ["jitter", "--rate", "-5"],
            ["bus", "--bus", "hilbus:nobody-here"],
            ["bus", "--bus", "nosuchscheme:x"],
            ["bus", "--bus", "hilbus:x", "--max-rate", "1e12"],
            ["mavlink"],
        ],
    )
    def test_bad_input_is_one_error_line(
        self, argv: list[str], capsys: pytest.CaptureFixture[str], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch,
    ) -> None:
        monkeypatch.setenv("HIL_RUNTIME_DIR", str(tmp_path))
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ")
        assert "Traceback" not in err[0]

    def test_bus_bench_starts_its_hub(
        self, tmp_path: Path, capsys: pytest.CaptureFixture[str]
    ) -> None:
        status = main(["bus", "--bus", f"hilbus:bench-test?runtime_dir={tmp_path}", "--start",
                       "--count", "50", "--max-rate", "2000", "--step-seconds", "0.2",
                       "--floor", "none", "--no-plot"])
        assert status == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["summary"]["round_trip"]["count"] == 50
        assert doc["lost_round_trips"] == 0
        assert all(s["silent_loss"] == 0 for s in doc["throughput_steps"])
        assert not (tmp_path / f"hilbus-{os.getuid()}" / "bench-test" / "hub.sock").exists()
