"""Pacer logic on a fake clock: absolute deadlines, sleep-then-spin, overruns, skips, RT rules."""

from __future__ import annotations

import os

import pytest

from hil.timing import Pacer, RealtimeSession


class FakeClock:
    """A monotonic ns clock that advances only by sleeps, spins (``tick_ns`` per read), and
    work the test injects."""

    def __init__(self, tick_ns: int = 1_000, oversleep_ns: int = 0) -> None:
        self.now = 1_000_000_000
        self.tick_ns = tick_ns
        self.oversleep_ns = oversleep_ns
        self.sleeps: list[float] = []
        self.reads = 0

    def clock(self) -> int:
        self.reads += 1
        self.now += self.tick_ns
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += int(s * 1e9) + self.oversleep_ns

    def work(self, ns: int) -> None:
        self.now += ns


def make(fc: FakeClock, period_ns: int = 1_000_000, **kw: object) -> Pacer:
    return Pacer(period_ns, clock=fc.clock, sleep=fc.sleep, realtime=False, **kw)  # type: ignore[arg-type]


def test_deadlines_are_absolute_no_drift() -> None:
    fc = FakeClock()
    p = make(fc)
    t0 = p.t0_ns
    for k in range(1, 101):
        fc.work(300_000)  # the loop's work
        p.wait()
        assert fc.now >= t0 + k * 1_000_000
        assert fc.now - (t0 + k * 1_000_000) < 10_000  # woke on its deadline, not work + period
    assert p.overruns == 0 and p.skipped == 0


def test_sleeps_until_margin_then_spins() -> None:
    fc = FakeClock(tick_ns=1_000)
    p = make(fc, spin_margin_ns=200_000)
    p.wait()
    assert len(fc.sleeps) == 1
    assert fc.sleeps[0] == pytest.approx(800e-6, abs=5e-6)  # 1 ms period - 200 µs margin
    assert fc.reads > 50  # then spun on the clock


def test_oversleep_beyond_margin_is_lateness() -> None:
    fc = FakeClock(tick_ns=1_000, oversleep_ns=500_000)
    p = make(fc, spin_margin_ns=200_000)
    late = p.wait()
    assert 290_000 <= late <= 320_000  # overslept 500 µs past the 200 µs margin
    assert p.overruns == 0  # a late wake is lateness, not an overrun


def test_sleep_only_mode() -> None:
    fc = FakeClock()
    p = make(fc, spin_margin_ns=0)
    p.wait()
    assert fc.sleeps[0] == pytest.approx(1e-3, abs=5e-6)


def test_overrun_counted_and_whole_periods_skipped() -> None:
    fc = FakeClock()
    p = make(fc)
    fc.work(3_500_000)  # missed the deadline by 2.5 periods
    late = p.wait()
    assert p.overruns == 1
    assert p.skipped == 2
    assert late == pytest.approx(2_500_000, abs=5_000)  # vs the deadline it missed
    assert not fc.sleeps  # no bursting, no waiting while late
    assert p.next_deadline_ns > fc.now  # back on the grid
    p.wait()
    assert p.overruns == 1


def test_remaining_ns() -> None:
    fc = FakeClock(tick_ns=0)
    p = make(fc)
    assert p.remaining_ns() == 1_000_000
    fc.work(1_500_000)
    assert p.remaining_ns() == -500_000


def test_bad_period() -> None:
    with pytest.raises(ValueError):
        Pacer(0)


def test_realtime_caps_spin_and_sleeps_when_overrunning() -> None:
    fc = FakeClock()
    p = Pacer(
        100_000, spin_margin_ns=1_000_000, clock=fc.clock, sleep=fc.sleep, realtime=True,
        rt_min_sleep_ns=50_000,
    )
    assert p.spin_margin_ns == 50_000  # never more than half a period of spinning
    fc.work(250_000)
    p.wait()  # overrun at RT priority: still blocks once
    assert fc.sleeps == [pytest.approx(50e-6)]
    assert p.overruns == 1


def test_realtime_session_nothing_requested() -> None:
    with RealtimeSession() as rep:
        assert rep.notes == ()
        assert not rep.memory_locked and not rep.latency_hold
    assert "policy" in rep.as_dict()


def test_realtime_session_refusal_is_noted(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    session = RealtimeSession(80, cpus=[0])
    rep = session.start()
    session.close()
    session.close()  # idempotent
    assert not rep.realtime
    assert any("SCHED_FIFO 80 refused" in n for n in rep.notes)
    assert any("affinity" in n for n in rep.notes)


def test_realtime_session_bad_priority() -> None:
    with pytest.raises(ValueError):
        RealtimeSession(0)
