"""The by-part sampler (:mod:`hil.bench.split`) and ``bench_step``'s summary of it."""

from __future__ import annotations

import importlib.util
import json
import signal
import sys
import time
from pathlib import Path
from types import ModuleType

import pytest

from hil.bench.split import PartSampler, part_of

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("path", "part"), [
    ("rigs/os4/plant.py", "rig"),
    ("rigs/template/firmware.py", "rig"),
    ("controllers/pid.py", "rig"),
    ("hil/protocol/codec.py", "codec"),
    ("hil/bus/ordered.py", "bus"),
    ("hil/plants/runner.py", "plant runner"),
    ("firmware_sim/node.py", "node runtime"),
    ("gateway/canside.py", "gateway"),
    ("hil/rig/buslogger.py", "logger"),
    ("hil/rig/inprocess.py", "other framework"),
    ("benchmarks/bench_step.py", "other"),
])
def test_part_of_names_the_part_by_folder(path: str, part: str) -> None:
    assert part_of(path) == part


def _module(root: Path, rel: str, text: str) -> ModuleType:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    name = "split_probe_" + rel.replace("/", "_").removesuffix(".py")
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BUSY = '''
import json

def spin(seconds, time):
    """Python work for ``seconds`` of CPU; half of it inside json (outside the tree)."""
    end = time.process_time() + seconds
    doc = {"k%d" % i: list(range(20)) for i in range(50)}
    n = 0
    while time.process_time() < end:
        n += sum(i * i for i in range(200))
        json.dumps(doc)
    return n
'''


def test_the_sampler_gives_each_part_its_cpu_time(tmp_path: Path) -> None:
    """Code in ``rigs/`` run three times as long as code in ``hil/bus/`` gets about three
    times the share; the time spent in the standard library (``json``) goes to the tree's
    frame that called it, so nothing counts as outside the tree."""
    rig = _module(tmp_path, "rigs/probe/work.py", BUSY)
    bus = _module(tmp_path, "hil/bus/work.py", BUSY)
    sampler = PartSampler(tmp_path, interval_s=0.0005)
    with sampler:
        for _ in range(3):
            rig.spin(0.15, time)
            bus.spin(0.05, time)
    shares = sampler.shares()
    assert sum(sampler.samples.values()) > 300
    assert set(shares) <= {"rig", "bus", "sampler"}
    assert shares["rig"] == pytest.approx(0.75, abs=0.12)
    assert shares["bus"] == pytest.approx(0.25, abs=0.12)


def test_the_sampler_counts_code_outside_the_tree_as_such(tmp_path: Path) -> None:
    (tmp_path / "hil").mkdir()
    outside = _module(tmp_path / "elsewhere", "work.py", BUSY)
    with PartSampler(tmp_path / "hil", interval_s=0.0005) as sampler:
        outside.spin(0.1, time)
    assert sampler.shares().get("outside the tree", 0.0) > 0.9


def test_stop_puts_the_previous_handler_and_timer_back_and_is_idempotent(
        tmp_path: Path) -> None:
    """What the sampler found (a handler, a timer armed for 100 s: a test timeout, say) is
    there again after it, the timer less the time that passed; nothing armed stays
    unarmed."""
    outer_handler = signal.getsignal(signal.SIGALRM)
    outer_timer = signal.setitimer(signal.ITIMER_REAL, 0.0, 0.0)  # pytest-timeout's, if any
    fired: list[int] = []
    try:
        signal.signal(signal.SIGALRM, lambda signum, frame: fired.append(signum))
        before = signal.getsignal(signal.SIGALRM)
        signal.setitimer(signal.ITIMER_REAL, 100.0, 0.0)
        sampler = PartSampler(tmp_path)
        sampler.start()
        sampler.start()  # no second handler over the first
        assert signal.getsignal(signal.SIGALRM) == sampler._handler
        assert signal.getitimer(signal.ITIMER_REAL)[1] == pytest.approx(sampler.interval_s)
        time.sleep(0.05)
        sampler.stop()
        sampler.stop()
        assert signal.getsignal(signal.SIGALRM) == before
        delay, interval = signal.getitimer(signal.ITIMER_REAL)
        assert 99.0 < delay < 99.96 and interval == 0.0
        assert not fired
        signal.setitimer(signal.ITIMER_REAL, 0.0, 0.0)
        with PartSampler(tmp_path):
            pass
        assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    finally:
        signal.signal(signal.SIGALRM, outer_handler)
        signal.setitimer(signal.ITIMER_REAL, *outer_timer)
    assert PartSampler(tmp_path).shares() == {}


@pytest.mark.parametrize("interval", [0.0, -1.0, float("nan")])
def test_a_bad_interval_is_refused(tmp_path: Path, interval: float) -> None:
    with pytest.raises(ValueError, match="interval_s must be > 0"):
        PartSampler(tmp_path, interval_s=interval)


def _bench_step() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_step_for_split",
                                                  ROOT / "benchmarks" / "bench_step.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_split_summary_takes_median_shares_and_applies_them() -> None:
    """Three sampled runs: each part's median share, renormalized, applied to the plain runs'
    median µs per step; the rig's µs bound the rate (period / rig µs)."""
    runs = [{"split": {"samples": 900, "period_us": 1000.0,
                       "shares": {"rig": r, "codec": 1.0 - r}}} for r in (0.2, 0.25, 0.3)]
    runs.append({"error": "worker died"})
    doc = _bench_step().split_summary(runs, 40.0)
    assert doc["runs_ok"] == 3 and doc["runs"] == 4 and doc["errors"] == ["worker died"]
    assert doc["share_by_part"] == {"codec": 0.75, "rig": 0.25}
    assert doc["rig_us_per_step"] == 10.0 and doc["framework_us_per_step"] == 30.0
    assert doc["rate_if_framework_free"] == 100.0
    assert doc["rate_if_rig_free"] == pytest.approx(33.3)
    json.dumps(doc)
    assert "share_by_part" not in _bench_step().split_summary([{"error": "x"}], 40.0)
