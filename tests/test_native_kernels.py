"""The kernels in C (:mod:`hil.native`): the plants' steps and the integer programs'
(:mod:`controllers.fixedpoint.native`) give the Python steps' numbers to the last bit, and
the cache rebuilds what it cannot check.

The bit-for-bit tests need a C compiler (``cc``); the machine CI runs on has gcc. Without one
they are skipped with that reason (the rigs then run their Python steps, which these tests
take as the reference).
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from controllers.fixedpoint.intprogram import IntProgram, ProgramRunner
from controllers.fixedpoint.native import runner
from controllers.fixedpoint.program_io import program_from_dict
from hil import native
from rigs.cmg.plant import CMGFriction, CMGPlant
from rigs.os4.plant import OS4BenchPlant

HAVE_CC = shutil.which("cc") is not None
needs_cc = pytest.mark.skipif(not HAVE_CC, reason="no C compiler (cc) on this machine")


@pytest.fixture
def kernel_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A fresh kernel cache folder for the test (and the loader's memo cleared around it)."""
    folder = tmp_path / "native"
    monkeypatch.setenv("HILGATE_NATIVE_CACHE", str(folder))
    monkeypatch.delenv("HILGATE_NATIVE", raising=False)
    native.load_kernel.cache_clear()
    native.load_c.cache_clear()
    yield folder
    native.load_kernel.cache_clear()
    native.load_c.cache_clear()


def _hex(values: object) -> list[str]:
    return [float(v).hex() for v in values]  # type: ignore[attr-defined]


@needs_cc
def test_cmg_kernel_steps_bit_for_bit_as_python(kernel_cache: Path) -> None:
    """Every brake combination, with and without friction, 1-3 sub-steps, three step sizes,
    random torques (the rotor's large): the C and Python states are equal bit for bit after
    every step."""
    rng = random.Random(7)
    friction = CMGFriction(viscous=(0.01, 0.02, 0.003, 0.0004),
                           coulomb=(0.01, 0.002, 0.003, 0.004), coulomb_velocity=0.05)
    steps = 0
    for fr in (None, friction):
        init = [rng.uniform(-1.0, 1.0) for _ in range(4)] + [rng.uniform(-2.0, 2.0)
                                                             for _ in range(3)] + [40.0]
        c = CMGPlant(friction=fr, state=init)
        py = CMGPlant(friction=fr, state=init, native=False)
        assert c._kernel is not None and py._kernel is None
        for i in range(4000):
            if i % 250 == 0:
                bits = rng.randrange(8)
                for plant in (c, py):
                    for axis in (1, 2, 3):
                        plant.set_brake(axis, bool(bits >> (axis - 1) & 1))
            u = (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2),
                 rng.uniform(-2.0, 2.0))
            dt = (0.00442, 0.001, 0.002)[i % 3]
            sub = 1 + i % 3
            c.step(u, dt, substeps=sub)
            py.step(u, dt, substeps=sub)
            assert _hex(c.state_values) == _hex(py.state_values), (i, fr)
            steps += 1
        assert c.time == py.time
    assert steps == 8000


@needs_cc
def test_os4_kernel_steps_bit_for_bit_as_python(kernel_cache: Path) -> None:
    """Held and released frames, 1, 2 and 4 sub-steps, random PWM duties: the C and Python
    states (attitude, rates, motor speeds and angles) are equal bit for bit after every
    step."""
    rng = random.Random(11)
    for sub in (1, 2, 4):
        c = OS4BenchPlant(initial_angles=(0.3, -0.2, 0.1), hold_s=0.2, substeps=sub,
                          omega0=150.0)
        py = OS4BenchPlant(initial_angles=(0.3, -0.2, 0.1), hold_s=0.2, substeps=sub,
                           omega0=150.0, native=False)
        assert c._kernel is not None and py._kernel is None
        for i in range(1500):
            duty = [rng.randrange(c.mp.pwm_max + 1) for _ in range(4)]
            c.duty, py.duty = list(duty), list(duty)
            c.advance(0.001)
            py.advance(0.001)
            for name in ("eta", "eta_dot", "omega_m", "theta_m"):
                assert _hex(getattr(c, name)) == _hex(getattr(py, name)), (sub, i, name)
        assert c.t == py.t
        assert c.eta != [0.3, -0.2, 0.1]  # released at 0.2 s: the frame moved


@needs_cc
def test_motor_kernel_steps_bit_for_bit_as_python(kernel_cache: Path) -> None:
    """One propulsion group, 1, 2, 4 and 7 sub-steps, two step sizes, random duties (and a
    braking motor, duty 0 from speed): ω_m and θ_m are equal bit for bit after every step;
    the kernel takes a replaced parameter set."""
    from rigs.os4.motor import MotorParams, OS4MotorPlant

    rng = random.Random(5)
    for sub in (1, 2, 4, 7):
        c, py = OS4MotorPlant(substeps=sub, omega0=300.0), \
            OS4MotorPlant(substeps=sub, omega0=300.0, native=False)
        assert c._kernel is not None and py._kernel is None
        for i in range(3000):
            if i % 40 == 0:
                c.duty = py.duty = 0 if i % 400 == 0 else rng.randrange(c.p.pwm_max + 1)
            if i == 1500:
                c.p = py.p = MotorParams(R=0.9, d=1.1e-6)
            dt = 0.001 if i % 3 else 0.0025
            c.advance(dt)
            py.advance(dt)
            assert _hex([c.omega, c.theta]) == _hex([py.omega, py.theta]), (sub, i)
        assert c.theta > 0


@needs_cc
def test_a_second_load_takes_the_cached_library(kernel_cache: Path) -> None:
    lib = native.load_kernel("rigs.cmg", "plant_kernel.c", "cmg_rk4")
    assert lib is not None
    libs = sorted(kernel_cache.glob("*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    native.load_kernel.cache_clear()
    native.load_c.cache_clear()
    assert native.load_kernel("rigs.cmg", "plant_kernel.c", "cmg_rk4") is not None
    assert libs[0].stat().st_mtime_ns == mtime  # not rebuilt
    meta = json.loads(libs[0].with_suffix(".json").read_text())
    assert meta["sha256"] == native._sha256(libs[0])
    assert not list(kernel_cache.glob(".*.tmp"))


@needs_cc
@pytest.mark.parametrize("damage", ["library bytes", "side file", "side file removed"])
def test_a_damaged_entry_is_rebuilt_not_trusted(kernel_cache: Path, damage: str) -> None:
    assert native.load_kernel("rigs.cmg", "plant_kernel.c", "cmg_rk4") is not None
    lib = next(kernel_cache.glob("*.so"))
    meta = lib.with_suffix(".json")
    good = lib.read_bytes()
    if damage == "library bytes":
        # a new file renamed over it: this process has the library mapped, and writing into
        # a mapped library's file crashes the process (the cache itself only ever renames)
        bad = lib.with_name("damaged.bin")
        bad.write_bytes(good[:-16] + b"\0" * 16)
        bad.replace(lib)
    elif damage == "side file":
        meta.write_text(json.dumps({"key": "x", "sha256": "0" * 64}))
    else:
        meta.unlink()
    native.load_kernel.cache_clear()
    native.load_c.cache_clear()
    assert native.load_kernel("rigs.cmg", "plant_kernel.c", "cmg_rk4") is not None
    assert native._sha256(lib) == json.loads(meta.read_text())["sha256"]
    if damage == "library bytes":
        assert lib.read_bytes() != good[:-16] + b"\0" * 16


def test_off_and_no_compiler_fall_back_to_python(kernel_cache: Path,
                                                  monkeypatch: pytest.MonkeyPatch,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    """``HILGATE_NATIVE=off`` loads nothing and writes nothing; a missing compiler is one
    warning; either way the plant runs its Python step."""
    monkeypatch.setenv("HILGATE_NATIVE", "off")
    assert native.load_kernel("rigs.cmg", "plant_kernel.c", "cmg_rk4") is None
    assert CMGPlant()._kernel is None
    assert not kernel_cache.exists()
    native.load_kernel.cache_clear()
    native.load_c.cache_clear()
    monkeypatch.delenv("HILGATE_NATIVE")
    monkeypatch.setenv("CC", str(kernel_cache.parent / "no-such-cc"))
    with caplog.at_level(logging.WARNING, logger="hil.native"):
        assert native.load_kernel("rigs.os4", "plant_kernel.c", "os4_rk4") is None
    assert any("no C compiler" in r.getMessage() for r in caplog.records)
    p = OS4BenchPlant(omega0=100.0)
    assert p._kernel is None
    p.advance(0.001)
    assert p.omega_m[0] != 100.0


@needs_cc
def test_a_failing_build_is_a_warning_and_the_python_step(
        kernel_cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    """A compiler that fails (here a script exiting 1 with a message) leaves no library and
    no temporary file behind."""
    fake = tmp_path / "badcc"
    fake.write_text("#!/bin/sh\necho 'badcc: internal error' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    with caplog.at_level(logging.WARNING, logger="hil.native"):
        assert native.load_kernel("rigs.cmg", "plant_kernel.c", "cmg_rk4") is None
    assert any("badcc: internal error" in r.getMessage() for r in caplog.records)
    assert not list(kernel_cache.glob("*.so")) and not list(kernel_cache.glob(".*"))


def test_an_unreadable_source_or_a_missing_symbol_is_a_warning_and_none(
        kernel_cache: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A kernel file the package does not ship, or a library without the function asked for:
    None (the caller's Python step) and one warning each."""
    with caplog.at_level(logging.WARNING, logger="hil.native"):
        assert native.load_kernel("rigs.cmg", "no_such_kernel.c", "cmg_rk4") is None
        assert any("cannot read its source" in r.getMessage() for r in caplog.records)
        if HAVE_CC:
            assert native.load_kernel("rigs.cmg", "plant_kernel.c", "no_such_fn") is None
            assert any("has no function no_such_fn" in r.getMessage()
                       for r in caplog.records)
            # the checked library is kept (the same source gives it again): not rebuilt by
            # the next process asking, which gets the function it does export
            libs = sorted(kernel_cache.glob("*.so"))
            assert len(libs) == 1
            mtime = libs[0].stat().st_mtime_ns
            native.load_kernel.cache_clear()
            native.load_c.cache_clear()
            assert native.load_kernel("rigs.cmg", "plant_kernel.c", "no_such_fn") is None
            assert native.load_kernel("rigs.cmg", "plant_kernel.c", "cmg_rk4") is not None
            assert libs[0].stat().st_mtime_ns == mtime


@needs_cc
def test_a_killed_builders_old_temporary_files_are_swept(kernel_cache: Path) -> None:
    """A library temporary file an hour old (a builder killed mid-compile) is removed by the
    next build; a young one (a live builder's) is kept."""
    kernel_cache.mkdir(parents=True)
    old = kernel_cache / ".rigs_cmg_plant_kernel-dead.abc123.so.tmp"
    young = kernel_cache / ".rigs_cmg_plant_kernel-live.def456.so.tmp"
    for f in (old, young):
        f.write_bytes(b"partial")
    two_hours_ago = time.time() - 7200
    os.utime(old, (two_hours_ago, two_hours_ago))
    assert native.load_kernel("rigs.cmg", "plant_kernel.c", "cmg_rk4") is not None
    assert not old.exists() and young.exists()


@needs_cc
def test_an_unwritable_cache_is_a_warning_and_the_python_step(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    """A cache folder that cannot be made (its parent is a file: root ignores permission
    bits, not that) leaves the plant on its Python step, with the same numbers."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("HILGATE_NATIVE_CACHE", str(blocker / "native"))
    native.load_kernel.cache_clear()
    native.load_c.cache_clear()
    try:
        with caplog.at_level(logging.WARNING, logger="hil.native"):
            c = CMGPlant(state=[0.0] * 7 + [40.0])
        assert c._kernel is None
        assert any("build failed" in r.getMessage() for r in caplog.records)
        py = CMGPlant(state=[0.0] * 7 + [40.0], native=False)
        for p in (c, py):
            p.step((0.0, 0.0, 0.01, 0.1), 0.00442, substeps=2)
        assert _hex(c.state_values) == _hex(py.state_values)
    finally:
        native.load_kernel.cache_clear()
        native.load_c.cache_clear()


@needs_cc
def test_a_fresh_process_builds_once_and_others_reuse(kernel_cache: Path) -> None:
    """Two processes started together on an empty cache both get a working kernel (atomic
    writes: neither loads half a library), and one library is left."""
    code = ("from rigs.cmg.plant import CMGPlant; p = CMGPlant(state=[0.0] * 7 + [40.0]); "
            "assert p._kernel is not None; p.step((0.0, 0.0, 0.01, 0.1), 0.00442, substeps=2); "
            "print(p.state_values[7].hex())")
    env = {"HILGATE_NATIVE_CACHE": str(kernel_cache), "PATH": "/usr/bin:/bin",
           "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    py = CMGPlant(state=[0.0] * 7 + [40.0], native=False)
    py.step((0.0, 0.0, 0.01, 0.1), 0.00442, substeps=2)
    assert {o[0].strip() for o in outs} == {py.state_values[7].hex()}
    assert len(list(kernel_cache.glob("*.so"))) == 1


GOLDEN = Path(__file__).resolve().parent / "golden"


def _golden_programs() -> list[str]:
    return sorted(p.name[:-len(".program.json")] for p in GOLDEN.glob("*.program.json"))


def _program_inputs(program: IntProgram, rng: random.Random, n: int) -> list[list[int]]:
    """Inputs in their formats (small, and the extremes, which saturate or wrap), and one in
    fifty outside them (the Python executor's ticks)."""
    fmts = program.formats[:program.n_in]
    out = []
    for _ in range(n):
        r = rng.random()
        if r < 0.02:
            out.append([rng.choice((f.min_raw - 1, f.max_raw + 1, 10**15, -(10**15)))
                        for f in fmts])
        elif r < 0.2:
            out.append([rng.choice((f.min_raw, f.max_raw)) for f in fmts])
        else:
            out.append([rng.randrange(f.min_raw // 64, f.max_raw // 64 + 1) for f in fmts])
    return out


def _compare_programs(program: IntProgram, seed: int, n: int) -> int:
    """Steps of the compiled and the Python runner on the same inputs; returns how many ran
    the Python executor because an input was outside its format."""
    rng = random.Random(seed)
    c = runner(program)
    py = runner(program, native=False)
    assert c._kernel is not None and py._kernel is None
    fallbacks = 0
    ns, n_in = program.n_states, program.n_in
    for i, u in enumerate(_program_inputs(program, rng, n)):
        fmts = program.formats[:n_in]
        fallbacks += any(not f.min_raw <= v <= f.max_raw for v, f in zip(u, fmts, strict=True))
        assert c.step_vec(u) == py.step_vec(u), (i, u)
        states = c._regs[n_in:n_in + ns] if c._detached else c._kernel.states()
        assert states == py._regs[n_in:n_in + ns], i
        if i == n // 2:
            c.reset()
            py.reset()
    return fallbacks


@needs_cc
@pytest.mark.parametrize("name", _golden_programs())
def test_program_kernel_steps_bit_for_bit_as_python(kernel_cache: Path, name: str) -> None:
    """Each frozen golden program (SISO and MIMO; nearest, floor and convergent rounding;
    saturation and wrap-around): the generated C, compiled, gives the Python executor's
    outputs and states after every tick, out-of-format inputs and a reset included."""
    doc = json.loads((GOLDEN / f"{name}.program.json").read_text())
    program = program_from_dict(doc["program"])
    assert _compare_programs(program, 3, 3000) > 0


@needs_cc
def test_cmg_hinf_program_kernel_bit_for_bit(kernel_cache: Path) -> None:
    from rigs.cmg.firmware import controller_payload

    program = program_from_dict(controller_payload()["program"])
    assert program.n_states == 11 and program.n_in == 4
    assert _compare_programs(program, 5, 4000) > 0


def test_program_runner_without_kernels_is_the_python_executor(
        kernel_cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HILGATE_NATIVE", "off")
    doc = json.loads((GOLDEN / "ss_mimo.program.json").read_text())
    r = runner(program_from_dict(doc["program"]))
    assert r._kernel is None
    assert r.step_vec([100] * r.program.n_in) == ProgramRunner(
        program_from_dict(doc["program"])).step_vec([100] * r.program.n_in)
