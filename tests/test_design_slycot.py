"""The CMG and UGV controllers do not depend on whether slycot is installed.

python-control takes slycot's routines when slycot is importable (``dcgain`` and frequency
responses: ``tb05ad``; ``tf2ss``: ``td04ad``; ``tf(ss)``: ``tb04ad``) and numpy/scipy otherwise,
and their last bits differ. A runtime-only install has no slycot, a test install has it: the
CMG's payload came out 2dd9a6c5 with it and 664c69c2 without (2026-12-18), a different
controller. Each rig's design is built here in two fresh processes with empty design caches,
one with slycot hidden from imports, and the integer program and the float twin must be equal.
(The UGV's realization report still differs in its pole and zero facts below 1e-6: python-control's
``zeros`` is slycot's ``ab08nd`` when installed; the design cache keys slycot's presence.)
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from design_builds import run_fresh

CODE = """
import importlib.util, json, sys
if sys.argv[1] == "hidden":
    real = importlib.util.find_spec
    importlib.util.find_spec = (
        lambda name, *a, **k: None if name.split(".")[0] == "slycot" else real(name, *a, **k))
    sys.modules["slycot"] = None
from {module} import controller_payload
p = controller_payload()
print(json.dumps({{"slycot": "slycot" in sys.modules and sys.modules["slycot"] is not None,
                  "controller": {pick}}}, sort_keys=True))
"""

RIGS = {
    "cmg": ("rigs.cmg.firmware", "{k: p[k] for k in ('program', 'k2d')}"),
    "ugv": ("rigs.ugv.realize", "{law: {k: p[law][k] for k in ('program', 'kd', 'kind')}"
                                " for law in ('rfl', 'jacobian')}"),
}


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("slycot") is None,
                    reason="slycot not installed: nothing to compare against")
@pytest.mark.parametrize("rig", sorted(RIGS))
def test_the_controller_is_the_same_with_and_without_slycot(tmp_path: Path, rig: str) -> None:
    module, pick = RIGS[rig]
    out = run_fresh(CODE.format(module=module, pick=pick), ("installed", "hidden"),
                    lambda mode: tmp_path / f"{rig}_{mode}")
    assert out["hidden"]["slycot"] is False
    assert out["installed"]["controller"] == out["hidden"]["controller"]
