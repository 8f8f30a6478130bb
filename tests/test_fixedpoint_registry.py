"""Registry, firmware protocol, analysis and the report command."""

from __future__ import annotations

from pathlib import Path

import control
import numpy as np
import pytest

from controllers.fixedpoint import (
    ErrorFeedback,
    FirmwareController,
    FixedPID,
    closed_loop_compare,
    controller_from_dict,
    df2t,
    get_controller,
    get_realization,
    limit_cycle_search,
    parse_qformat,
    pole_zero_report,
    realization_from_dict,
)
from controllers.fixedpoint.report import main as report_main
from controllers.pid import IntPID
from hil.errors import ParameterError


def test_registry_names_and_protocol() -> None:
    pid = get_controller("pid", kp=4096, ki=41, kd=0, frac=12, out_min=-1000, out_max=1000)
    assert isinstance(pid, FixedPID) and isinstance(pid, FirmwareController)
    ip = get_controller("intpid", kp=2000, ki=30, kd=9000, frac_bits=12)
    assert isinstance(ip, IntPID) and isinstance(ip, FirmwareController)
    sos = get_controller("sos", tf="1 0.5; 1 -0.9", in_format="Q0.15", word=16)
    assert isinstance(sos, ErrorFeedback)
    sos.step(100, 0)
    sos.reset()
    ss = get_realization("ss", tf="1;0.01 1", domain="s", dt=0.001, method="zoh")
    assert ss.order == 1
    with pytest.raises(ParameterError):
        get_realization("nope")
    with pytest.raises(TypeError):
        get_realization("sos", tf="1;1 -0.5", bogus=1)
    with pytest.raises(TypeError):
        get_realization("intpid", kp=1, ki=1, kd=1, bogus=1)


def test_from_dict_like_yaml() -> None:
    spec = {"realization": "pid", "params": {"kp": 2000, "ki": 30, "kd": 9000}}
    a = controller_from_dict(spec)
    c = realization_from_dict(
        {
            "type": "df1",
            "num": [0.1, 0.1],
            "den": [1.0, -0.8],
            "out_format": {"word": 16, "frac": 12},
        }
    )
    assert c.out_format.frac == 12
    assert a.step(10, 0) == FixedPID(2000, 30, 9000).step(10, 0)
    with pytest.raises(ParameterError):
        realization_from_dict({"kp": 1})


def test_parse_qformat() -> None:
    assert parse_qformat("Q0.15").word == 16
    assert parse_qformat("UQ8.8").word == 16 and not parse_qformat("UQ8.8").signed
    with pytest.raises(ParameterError):
        parse_qformat("Q15")
    with pytest.raises(TypeError):
        parse_qformat({"word": 16, "frac": 3, "sign": True})


def test_pole_report_and_limit_cycle() -> None:
    r, th = 0.98, 0.3
    den = [1.0, -2 * r * np.cos(th), r * r]
    real = df2t(([0.01, 0.0, 0.0], den), rounding="nearest")
    pz = pole_zero_report(real)
    assert pz.stable and pz.max_pole_shift < 1e-3
    lc = limit_cycle_search(real, trials=8, steps=500)
    assert lc.trials == 8
    flo = df2t(([0.01, 0.0, 0.0], den), rounding="floor")
    lc2 = limit_cycle_search(flo, trials=8, steps=500)
    assert lc2.found in (True, False)
    assert limit_cycle_search(real, trials=4, steps=200, seed=1) == limit_cycle_search(
        real, trials=4, steps=200, seed=1
    )


def test_closed_loop_compare() -> None:
    plant = control.tf([50.0], [0.05, 1.0, 0.0])  # motor: counts per duty count
    pid = FixedPID.from_continuous(0.8, 2.0, 0.005, dt=0.001, tf=0.002, out_min=-1000, out_max=1000)
    twin = pid.twin()
    res = closed_loop_compare(
        pid, twin.step, plant, 0.001, n=1500, setpoint=200.0, disturbance=50.0
    )
    assert abs(res.y_float[740] - 200.0) < 5.0
    assert res.max_abs_diff < 10.0


def test_report_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = report_main(
        [
            "report",
            "--realization",
            "sos",
            "--tf",
            "9.87e4;1 444 9.87e4",
            "--domain",
            "s",
            "--dt",
            "0.001",
            "--word",
            "16",
            "--steps",
            "200",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "quantized poles" in out and "headroom" in out
    assert (tmp_path / "report.png").stat().st_size > 1000
    assert report_main(["report", "--tf", "1 nan;1 2"]) == 2
    y = tmp_path / "c.yaml"
    y.write_text("realization: df2t\ntf: '0.1 0.1; 1 -0.8'\nword: 16\n", encoding="utf-8")
    assert report_main(["report", "--yaml", str(y)]) == 0
