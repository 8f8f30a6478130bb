"""``hil report``: metrics.json and the figures of a run directory rebuilt from its files.

Reads ``scenario.yaml`` (the copy every run writes), ``can.log``, ``params.json`` and the
previous ``metrics.json`` (its ``run`` section: mode, GCS answers, read-backs), and runs the
plant model's analysis again as the orchestrator does at the end of a run — nothing reruns.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hil.analysis import RunContext, analyzer_for
from hil.errors import ConfigError
from hil.protocol.codec import Codec
from hil.rig.outputs import LoggedFrame, write_json
from hil.rig.replay import log_messages
from hil.rig.scenario import load_scenario

__all__ = ["logged_frames", "rebuild_report"]

_SEQ_FRAMES = ("MOTOR_SPEED", "CMG_SAMPLE")


def logged_frames(path: Path, period_s: float, lockstep: bool) -> list[LoggedFrame]:
    """``can.log`` as the logger's frames: in lockstep the stamp is ``step · period_s`` (s);
    in real time the step is unwrapped from the 16-bit ``seq`` of the plant's sample frames
    and SIM_STATUS, as the run's bus logger did."""
    codec = Codec()
    names = {m.name for m in codec.messages}
    seq_bases = {codec.frame_id(n, 0) for n in _SEQ_FRAMES if n in names}
    status_id = codec.frame_id("SIM_STATUS", 0)
    step = 0
    out = []
    for m in log_messages(path):
        if lockstep:
            step = round(m.timestamp / period_s)
        elif m.arbitration_id & ~0xF in seq_bases and len(m.data) >= 2:
            delta = (m.data[0] | m.data[1] << 8) - step & 0xFFFF
            step += delta if delta < 0x8000 else delta - 0x10000
        elif m.arbitration_id == status_id and len(m.data) >= 5:
            step = int.from_bytes(bytes(m.data[1:5]), "little")
        out.append(LoggedFrame(m.timestamp, step, m))
    return out


def _read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable: {exc}") from None
    return doc if isinstance(doc, dict) else {}


def rebuild_report(run_dir: Path) -> dict[str, Any]:
    """Rebuild ``metrics.json`` (and the analysis's figures and time series) in ``run_dir``;
    returns the metrics.

    :raises ConfigError: not a run directory, or no scenario copy in it.
    """
    if not (run_dir / "can.log").is_file():
        raise ConfigError(f"{run_dir}: not a run directory (no can.log)")
    if not (run_dir / "scenario.yaml").is_file():
        raise ConfigError(f"{run_dir}: no scenario.yaml (runs before this version did not "
                          "copy their scenario)")
    sc = load_scenario(run_dir / "scenario.yaml")
    old = _read_json(run_dir / "metrics.json")
    run = dict(old.get("run", {})) if isinstance(old.get("run"), dict) else {}
    mode = str(run.get("mode", sc.mode))
    lockstep = mode == "lockstep"
    results = {**run, "params": _read_json(run_dir / "params.json")}
    frames = logged_frames(run_dir / "can.log", sc.period_s, lockstep)
    metrics: dict[str, Any] = analyzer_for(sc.plant_model).analyze(
        RunContext(sc, frames, run_dir, results, lockstep))
    run["frames_logged"] = len(frames)
    metrics["run"] = run
    metrics["report"] = {"rebuilt_by": "hil report", "frames": len(frames), "mode": mode}
    write_json(run_dir / "metrics.json", metrics)
    return metrics
