"""The on-disk design cache: hits, checked entries, rebuilds; the CMG node on the cached program."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from controllers.cache import cached_design


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("HILGATE_DESIGN_CACHE", str(tmp_path))
    return tmp_path


class Counter:
    def __init__(self, payload: object) -> None:
        self.calls = 0
        self.payload = payload

    def __call__(self) -> object:
        self.calls += 1
        return self.payload


MODS = ("controllers.cache",)


def test_hit_after_build_with_the_same_bits(cache: Path) -> None:
    build = Counter({"x": [0.1, 1 / 3, 2.0**-40], "n": 7})
    a = cached_design("t", {"Ts": 0.001}, MODS, build)
    b = cached_design("t", {"Ts": 0.001}, MODS, build)
    assert (a.status, b.status, build.calls) == ("built", "hit", 1)
    assert b.payload == a.payload and b.payload["x"][1] == 1 / 3  # exact float round trip


def test_other_inputs_are_another_entry(cache: Path) -> None:
    build = Counter([1])
    cached_design("t", {"Ts": 0.001}, MODS, build)
    assert cached_design("t", {"Ts": 0.002}, MODS, build).status == "built"
    assert build.calls == 2 and len(list(cache.glob("t-*.json"))) == 2


@pytest.mark.parametrize("damage", ["truncate", "payload", "key", "garbage"])
def test_damaged_entry_is_rebuilt_never_trusted(cache: Path, damage: str) -> None:
    build = Counter({"v": 1})
    first = cached_design("t", {"a": 1}, MODS, build)
    assert first.path is not None
    text = first.path.read_text()
    doc = json.loads(text)
    if damage == "truncate":
        first.path.write_text(text[: len(text) // 2])
    elif damage == "payload":
        doc["payload"] = {"v": 2}  # digest no longer matches
        first.path.write_text(json.dumps(doc))
    elif damage == "key":
        doc["key"]["inputs"] = {"a": 2}
        first.path.write_text(json.dumps(doc))
    else:
        first.path.write_bytes(b"\x00\xff" * 10)
    again = cached_design("t", {"a": 1}, MODS, build)
    assert again.status == "rebuilt" and again.payload == {"v": 1} and build.calls == 2
    assert cached_design("t", {"a": 1}, MODS, build).status == "hit"  # rewritten valid


def test_code_change_changes_the_key(cache: Path, tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    mod = tmp_path / "mod_for_cache_test.py"
    mod.write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    build = Counter(0)
    cached_design("t", {}, ["mod_for_cache_test"], build)
    mod.write_text("X = 2\n")
    assert cached_design("t", {}, ["mod_for_cache_test"], build).status == "built"
    assert build.calls == 2


def test_cache_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HILGATE_DESIGN_CACHE", "off")
    build = Counter(1)
    assert cached_design("t", {}, MODS, build).path is None
    assert cached_design("t", {}, MODS, build).status == "built" and build.calls == 2


def test_unwritable_cache_still_returns_the_design(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("HILGATE_DESIGN_CACHE", str(blocker / "sub"))
    assert cached_design("t", {}, MODS, Counter(5)).payload == 5


def test_cmg_node_program_is_the_realization_bit_for_bit(cache: Path) -> None:
    from controllers.fixedpoint.program import ProgramRunner
    from controllers.fixedpoint.program_io import program_from_dict
    from rigs.cmg import firmware as fw

    fw.controller_payload.cache_clear()
    payload = fw.controller_payload()
    fw.controller_payload.cache_clear()
    assert fw.controller_payload() == payload  # second call: from the cache file
    real = fw.build_fixed_controller()
    runner = ProgramRunner(program_from_dict(payload["program"]), payload["kind"])
    rng = np.random.default_rng(5)
    real.reset()
    for _ in range(3000):
        u = [int(v) for v in rng.integers(-4000, 4000, size=4)]
        assert runner.step_vec(u) == real.step_vec(u)
    fw.controller_payload.cache_clear()


def test_blas_threads_of_a_build(monkeypatch: pytest.MonkeyPatch) -> None:
    """With ``HILGATE_DESIGN_BLAS_THREADS=1`` the build sees every BLAS pool (numpy's and
    scipy's) at one thread, and afterwards they are back at their own counts; unset or ``0``
    leaves them alone; a bad value is one ConfigError."""
    from threadpoolctl import threadpool_info

    from controllers.cache import blas_threads
    from hil.errors import ConfigError

    def blas() -> list[int]:
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    before = blas()
    assert before, "no BLAS pool found"
    seen: list[list[int]] = []
    monkeypatch.setenv("HILGATE_DESIGN_CACHE", "off")
    monkeypatch.setenv("HILGATE_DESIGN_BLAS_THREADS", "1")

    def build() -> int:
        import scipy.linalg  # noqa: F401 - its own OpenBLAS: limited too

        seen.append(blas())
        return 1

    cached_design("t", {}, MODS, build)
    assert len(seen[0]) >= len(before) and set(seen[0]) == {1}
    assert set(blas()) == set(before)  # every pool back to its own count
    for value in (None, "0"):
        if value is None:
            monkeypatch.delenv("HILGATE_DESIGN_BLAS_THREADS")
        else:
            monkeypatch.setenv("HILGATE_DESIGN_BLAS_THREADS", value)
        with blas_threads():
            assert set(blas()) == set(before)
    monkeypatch.setenv("HILGATE_DESIGN_BLAS_THREADS", "two")
    with pytest.raises(ConfigError, match="HILGATE_DESIGN_BLAS_THREADS"):
        cached_design("t", {}, MODS, lambda: 1)


def test_slycot_installed_or_not_are_two_entries(cache: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """python-control's results depend on whether slycot is installed: a design built without
    it (a runtime-only install) is not served where it is installed (a test install), nor the
    other way round, though both use one cache folder."""
    import importlib.metadata

    real = importlib.metadata.version

    def without_slycot(lib: str) -> str:
        if lib == "slycot":
            raise importlib.metadata.PackageNotFoundError(lib)
        return real(lib)

    def with_slycot(lib: str) -> str:
        return "0.6.0" if lib == "slycot" else real(lib)

    with_build, without_build = Counter({"x": 1}), Counter({"x": 2})
    monkeypatch.setattr(importlib.metadata, "version", with_slycot)
    assert cached_design("s", {}, MODS, with_build).payload == {"x": 1}
    monkeypatch.setattr(importlib.metadata, "version", without_slycot)
    r = cached_design("s", {}, MODS, without_build)
    assert (r.status, r.payload, without_build.calls) == ("built", {"x": 2}, 1)
    monkeypatch.setattr(importlib.metadata, "version", with_slycot)
    r = cached_design("s", {}, MODS, with_build)
    assert (r.status, r.payload, with_build.calls) == ("hit", {"x": 1}, 1)
    assert len(list(cache.glob("s-*.json"))) == 2
