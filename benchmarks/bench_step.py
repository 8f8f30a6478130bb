"""Per-step CPU of the in-process lockstep timeline: this tree against a baseline tree.

For each scenario and each repeat, one worker process per tree (``PYTHONPATH`` = that tree,
the two alternating, the baseline first in even repeats and second in odd ones) builds the
in-process rig (:class:`hil.rig.inprocess.InProcessRig`), fetches the parameters and runs the
scenario's whole timeline as ``hil run --inprocess`` does, the report phase left out. Measured:
``cpu_us_per_step`` = ``time.process_time()`` of the timeline (this one process runs plant,
nodes, gateway and logger) / simulated steps, µs; ``wall_us_per_step`` the same on the
monotonic clock; ``rate_cpu`` = simulated s / timeline CPU s. Each worker also gives the
SHA-256 of the frames it logged (step, ID, data), so the JSON says whether the two trees moved
the same frames (``same_frames``).

``speedup`` = baseline median / this tree's median (CPU per step); ``speedup_of_min`` the same
of the fastest runs (on a shared machine the other jobs only ever add CPU time: caches, the
sibling hyper-thread). ``--profile`` adds, for this
tree, a cProfile of one whole timeline per scenario: tottime shares grouped by module and the
top functions (the profiler's own overhead inflates the small calls; the shares are the
guide, not the absolute times).

``template_floor`` (in the defaults) is the framework's floor: the template rig
(``rigs/template``: a first-order lag, an integer P loop, one sensor and one actuator frame a
step) registered as a third-party rig is (a ``hilgate.rigs`` entry point in a temporary
folder on the workers' path), its ``template_step`` run for 5 s instead of 0.5. Its own work
(an ``exp``, a multiply and a shift) is nearly nothing, so its µs per step is what the plant
runner, codec, in-memory bus, node runtime, gateway CAN side and CAN logger cost any one-node
1 kHz rig; a rig's in-process rate cannot exceed 1 / (that floor).

``--split`` adds, for this tree, ``--repeat`` more runs per scenario with a sampler
(:class:`hil.bench.split.PartSampler`: the running frame every 0.25 ms, weighted by the CPU
time used since the last sample) and reports CPU per step by part of the tree: the rig's own
code (``rigs/``, ``controllers/``: its firmware, plant and gateway extension) against the
framework's (codec, bus, plant runner, node runtime, gateway, logger), the shares' medians
applied to the median µs per step of the runs without the sampler. ``rate_if_framework_free``
is the step period over the rig's own µs: the rate no exchange, however cheap, can exceed
while the rig's code runs as it is.

The JSON has the CPU model, the core count, the load average before and after each scenario,
the UTC date and every sample.

Usage::

    python benchmarks/bench_step.py --baseline DIR [--repeat 3] [--scenarios a,b]
        [--profile] [--split] [--port P] [--out step.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ("os4_motor_step", "os4_recovery_pd", "cmg_ecp750", "template_floor")
FLOOR = "template_floor"
FLOOR_DURATION_S = 5.0  # the template's 0.5 s is mostly its first steps


def _floor_setup(tmp: Path) -> tuple[Path, Path]:
    """The ``template_floor`` files in ``tmp``: a folder with the template rig's entry point
    (as ``tests/test_template_rig.py`` registers it) and its scenario at 5 s."""
    site = tmp / "floor_site"
    info = site / "hilgate_template_rig-0.0.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hilgate-template-rig\n"
                                   "Version: 0.0\n")
    (info / "entry_points.txt").write_text("[hilgate.rigs]\ntemplate = rigs.template\n")
    text = (ROOT / "rigs" / "template" / "scenarios" / "template_step.yaml").read_text()
    if "duration_s: 0.5\n" not in text:
        raise SystemExit("bench_step: the template scenario no longer reads duration_s: 0.5")
    scenario = tmp / "template_floor.yaml"
    scenario.write_text(text.replace("duration_s: 0.5\n", f"duration_s: {FLOOR_DURATION_S}\n"))
    return site, scenario
PORT0 = 46360  # default first UDP port (--port): the workers use PORT .. PORT + 2


def run_timeline(name: str, port: int, out: Path, profile: bool,
                 split: bool = False) -> dict[str, Any]:
    """The worker: one in-process timeline of ``name`` in this process (see the module doc);
    ``split``: sample the timeline by part (:class:`hil.bench.split.PartSampler`)."""
    import cProfile
    import pstats

    from hil.rig.inprocess import InProcessRig
    from hil.rig.scenario import load_scenario, resolve_settings

    sc = load_scenario(name)
    rig = InProcessRig(sc, resolve_settings(sc, cli={"mavlink": f"udpin:127.0.0.1:{port}"}),
                       out)
    rig.start(lambda text: None)
    groups: dict[int, list[Any]] = {}
    for s in sc.timeline:
        groups.setdefault(round(s.t * sc.rate_hz), []).append(s)
    prof = cProfile.Profile() if profile else None
    sampler = None
    if split:  # (imported here: a baseline tree without the module runs the plain timeline)
        from hil.bench.split import PartSampler

        sampler = PartSampler(ROOT)
    try:
        assert rig.gcs is not None and rig.logger is not None
        rig.gcs.fetch_params()
        rig.logger.start_recording()
        results: dict[str, Any] = {}
        if prof is not None:
            prof.enable()
        if sampler is not None:
            sampler.start()
        w0, c0 = time.monotonic(), time.process_time()
        for k in sorted(groups):
            rig.run_until(k)
            for s in groups[k]:
                rig.do(s, results)
        rig.run_until(sc.steps)
        cpu, wall = time.process_time() - c0, time.monotonic() - w0
        if prof is not None:
            prof.disable()
        frames = list(rig.logger.frames)
    finally:
        if sampler is not None:
            sampler.stop()
        rig.close()
    digest = hashlib.sha256()
    for f in frames:
        digest.update(f"{f.step} {f.message.arbitration_id:x} {bytes(f.message.data).hex()}\n"
                      .encode())
    doc: dict[str, Any] = {
        "steps": sc.steps, "simulated_s": sc.duration_s, "frames": len(frames),
        "frames_sha256": digest.hexdigest(),
        "cpu_us_per_step": round(cpu / sc.steps * 1e6, 1),
        "wall_us_per_step": round(wall / sc.steps * 1e6, 1),
        "rate_cpu": round(sc.duration_s / cpu, 2),
    }
    if prof is not None:
        doc["profile"] = _by_module(pstats.Stats(prof))
    if sampler is not None:
        doc["split"] = {"samples": sum(sampler.samples.values()),
                        "shares": {k: round(v, 4) for k, v in sampler.shares().items()},
                        "period_us": round(sc.duration_s / sc.steps * 1e6, 3)}
    return doc


def _by_module(st: Any) -> dict[str, Any]:
    """tottime shares of a profile by module (this tree's files by path, the rest by package)
    and the top functions."""
    by_module: dict[str, float] = defaultdict(float)
    rows = []
    total = 0.0
    for (file, line, func), (_cc, nc, tt, _ct, _callers) in st.stats.items():
        total += tt
        rel = file.replace(str(ROOT) + "/", "")
        if "site-packages" in file:
            mod = "python: " + Path(file).parent.name + "/" + Path(file).name
        elif rel.startswith(("/", "~", "<")):
            mod = "python builtins/stdlib"
        else:
            mod = rel
        by_module[mod] += tt
        rows.append((tt, f"{rel}:{line}({func})", nc))
    rows.sort(reverse=True)
    total = total or 1.0
    return {
        "cpu_share_by_module": {k: round(v / total, 3) for k, v in sorted(
            by_module.items(), key=lambda kv: -kv[1])[:20]},
        "top_functions": [{"function": f, "tottime_share": round(tt / total, 3), "calls": nc}
                          for tt, f, nc in rows[:25]],
    }


def worker(tree: Path, name: str, port: int, out: Path, profile: bool,
           site: Path | None = None, split: bool = False) -> dict[str, Any]:
    """Run :func:`run_timeline` in a fresh process on ``tree``'s code (``site``: a folder put
    before it on the path, for the floor's entry point)."""
    path = str(tree) if site is None else os.pathsep.join([str(site), str(tree)])
    env = {**os.environ, "PYTHONPATH": path, "MPLBACKEND": "Agg"}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name,
           "--port", str(port), "--worker-out", str(out)]
    if profile:
        cmd.append("--profile")
    if split:
        cmd.append("--split")
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True,
                          timeout=900, check=False)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["exit "
                                                               f"{proc.returncode}"])[-1]}
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--baseline", type=Path, help="a baseline source tree (with hil/cli.py)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per scenario and tree (>= 1)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS),
                    help=f"comma-separated names (default {','.join(SCENARIOS)})")
    ap.add_argument("--profile", action="store_true",
                    help="add a cProfile of this tree per scenario")
    ap.add_argument("--split", action="store_true",
                    help="add, for this tree, --repeat sampled runs per scenario: CPU per "
                         "step by part (the rig's own code against the framework's)")
    ap.add_argument("--port", type=int, default=PORT0,
                    help=f"first of the 3 loopback UDP ports used (default {PORT0})")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if not 1024 <= a.port <= 65530:
        ap.error("--port must be 1024..65530")
    if a.worker:
        assert a.worker_out is not None
        a.worker_out.mkdir(parents=True, exist_ok=True)
        print(json.dumps(run_timeline(a.worker, a.port, a.worker_out, a.profile, a.split)))
        return 0
    from hil.bench.report import cpu_model, emit_json, source_trees

    trees = source_trees(ap, ROOT, repeat=a.repeat, baseline=a.baseline)
    doc: dict[str, Any] = {
        "benchmark": "bench_step", "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "cpu_model": cpu_model(), "cpus": os.cpu_count(), "python": platform.python_version(),
        "loadavg_before": os.getloadavg(), "repeat": a.repeat,
        "trees": {k: str(v) for k, v in trees.items()}, "scenarios": {},
    }
    with tempfile.TemporaryDirectory(prefix="stp_bench_") as tmp:
        site, floor = _floor_setup(Path(tmp))
        for name in a.scenarios.split(","):
            run_name, run_site = (str(floor), site) if name == FLOOR else (name, None)
            samples: dict[str, list[dict[str, Any]]] = {label: [] for label in trees}
            load0 = os.getloadavg()
            for i in range(a.repeat):
                order = list(trees) if i % 2 == 0 else list(reversed(trees))
                for j, label in enumerate(order):
                    r = worker(trees[label], run_name, a.port + j,
                               Path(tmp) / f"{name}_{i}_{label}", False, run_site)
                    print(f"{name} #{i} {label}: {json.dumps(r)}", file=sys.stderr, flush=True)
                    samples[label].append(r)
            entry: dict[str, Any] = {"loadavg_before": load0, "loadavg_after": os.getloadavg()}
            for label, rs in samples.items():
                ok = [r for r in rs if "error" not in r]
                entry[label] = {
                    "runs_ok": len(ok), "runs": len(rs),
                    "cpu_us_per_step": _median([r["cpu_us_per_step"] for r in ok]),
                    "cpu_us_per_step_min": min((r["cpu_us_per_step"] for r in ok), default=None),
                    "wall_us_per_step": _median([r["wall_us_per_step"] for r in ok]),
                    "rate_cpu": _median([r["rate_cpu"] for r in ok]),
                    "samples_cpu_us_per_step": [r.get("cpu_us_per_step") for r in rs],
                    "frames_sha256": sorted({r["frames_sha256"] for r in ok}),
                    "errors": [r["error"] for r in rs if "error" in r],
                }
            if "baseline" in entry:
                b, t = entry["baseline"], entry["this"]
                entry["same_frames"] = (len(b["frames_sha256"]) == 1
                                        and b["frames_sha256"] == t["frames_sha256"])
                if b["cpu_us_per_step"] and t["cpu_us_per_step"]:
                    entry["speedup"] = round(b["cpu_us_per_step"] / t["cpu_us_per_step"], 3)
                    entry["speedup_of_min"] = round(
                        b["cpu_us_per_step_min"] / t["cpu_us_per_step_min"], 3)
            if a.profile:
                prof = worker(ROOT, run_name, a.port + 2, Path(tmp) / f"{name}_profile", True,
                              run_site)
                entry["profile_this"] = {k: prof.get(k) for k in (
                    "cpu_us_per_step", "profile", "error") if k in prof}
            if a.split:
                runs = [worker(ROOT, run_name, a.port + 2, Path(tmp) / f"{name}_split_{i}",
                               False, run_site, split=True) for i in range(a.repeat)]
                entry["split_this"] = split_summary(runs, entry["this"]["cpu_us_per_step"])
                print(f"{name} split: {json.dumps(entry['split_this'])}", file=sys.stderr,
                      flush=True)
            doc["scenarios"][name] = entry
    doc["loadavg_after"] = os.getloadavg()
    return emit_json(doc, a.out, indent=1)


def split_summary(runs: list[dict[str, Any]], cpu_us: float | None) -> dict[str, Any]:
    """The sampled runs of one scenario (``run_timeline(split=True)``), summarized: the median
    share of each part (``hil.bench.split.PARTS``), those shares applied to ``cpu_us`` (this
    tree's median CPU µs per step, from its runs without the sampler), the rig's own code
    (``rig``) against the rest (the framework), and the rate either would allow alone:
    ``rate_if_framework_free`` = step period / the rig's µs (no exchange can make the run
    faster than its own code), ``rate_if_rig_free`` = period / the framework's µs."""
    ok = [r["split"] for r in runs if "split" in r]
    doc: dict[str, Any] = {"runs_ok": len(ok), "runs": len(runs),
                           "samples": [s["samples"] for s in ok],
                           "errors": [r["error"] for r in runs if "error" in r]}
    if not ok or not cpu_us:
        return doc
    parts = sorted({p for s in ok for p in s["shares"]})
    shares = {p: statistics.median(s["shares"].get(p, 0.0) for s in ok) for p in parts}
    total = sum(shares.values()) or 1.0
    shares = {p: v / total for p, v in sorted(shares.items(), key=lambda kv: -kv[1])}
    rig = shares.get("rig", 0.0) * cpu_us
    framework = cpu_us - rig
    period = ok[0]["period_us"]
    doc.update({
        "share_by_part": {p: round(v, 3) for p, v in shares.items()},
        "us_per_step_by_part": {p: round(v * cpu_us, 1) for p, v in shares.items()},
        "rig_us_per_step": round(rig, 1), "framework_us_per_step": round(framework, 1),
        "period_us": period,
        "rate_if_framework_free": round(period / rig, 1) if rig > 0 else None,
        "rate_if_rig_free": round(period / framework, 1) if framework > 0 else None,
    })
    return doc


def _median(xs: list[float]) -> float | None:
    return round(statistics.median(xs), 1) if xs else None


if __name__ == "__main__":
    sys.exit(main())
