"""Boolean constructor parameters of what the name tables build (plants, firmwares) take only
true or false (:func:`hil.registry.check_switches`)."""

from __future__ import annotations

from pathlib import Path

import pytest

import firmware_sim.runner as runner
from firmware_sim.eeprom import ParamStore
from hil.errors import ConfigError
from hil.registry import check_switches
from rigs.template.firmware import PController


class _Switched(PController):
    """The template's P loop with a boolean option and a numeric one (for the check only)."""

    def __init__(self, node_id: int, params: ParamStore, period_s: float = 1e-3,
                 verbose: bool = False, gain: float = 1.0) -> None:
        super().__init__(node_id, params, period_s)
        self.verbose, self.gain = verbose, gain


@pytest.mark.parametrize("bad", ["off", "false", 0, 1, 0.5, None, [True]])
def test_a_non_boolean_value_is_refused_naming_the_key(bad: object) -> None:
    with pytest.raises(ConfigError, match=r"^firmware x: verbose must be true or false, got "):
        check_switches("firmware x", _Switched, {"gain": 2.0, "verbose": bad})


def test_booleans_and_other_parameters_pass() -> None:
    check_switches("firmware x", _Switched, {"verbose": True, "gain": 0})  # gain: not a bool
    check_switches("firmware x", _Switched, {"verbose": False})
    check_switches("firmware x", _Switched, {"unknown": "off"})  # the constructor refuses it
    check_switches("builtin", dict, {"a": "off"})  # no signature to read: nothing to say


def test_make_node_checks_the_firmware_options(monkeypatch: pytest.MonkeyPatch,
                                               tmp_path: Path) -> None:
    """A scenario node's ``verbose: "off"`` is one clear error before anything is built (its
    parameter store file is not written); ``verbose: false`` builds the node."""
    monkeypatch.setattr(runner, "firmware_class", lambda name: _Switched)
    store = tmp_path / "eeprom_node1.json"
    with pytest.raises(ConfigError, match="firmware switched: verbose must be true or false, "
                                          "got 'off'"):
        runner.make_node("switched", 1, store=store, options={"verbose": "off"})
    assert not store.exists()
    node = runner.make_node("switched", 1, store=store, options={"verbose": False})
    assert isinstance(node, _Switched) and node.verbose is False
