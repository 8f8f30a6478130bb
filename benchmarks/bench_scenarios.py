"""Per shipped scenario: the multi-process lockstep run against ``--inprocess``, in one run.

For each scenario and each repeat, two commands as a user types them, each in its own
``python -m hil.cli run NAME --out DIR`` process:

``multi``
    ``--lockstep`` on a fresh hilmesh channel (``hilmesh:inp_b_...``): plant, one ``hil mcu``
    per node, gateway, the orchestrator.
``inproc``
    ``--inprocess``: everything in that one process.
``hosted`` (with ``--hosts VALUE``, e.g. ``--hosts 1``)
    as ``multi``, with ``--hosts VALUE``: the nodes in node-host processes (``hil mcu-host``,
    :mod:`firmware_sim.host`) instead of one ``hil mcu`` each; ``hosted_speedup`` = multi
    timeline wall / hosted timeline wall of the same repeat, ``hosted_efficiency`` = hosted
    rate / inproc rate, ``hosted_identical`` its comparison with the in-process run.

Measured per run: ``total_wall_s`` (command start to exit, monotonic), ``timeline_wall_s``
(``metrics.json`` ``run.wall_s``: the timeline, start-up and report excluded), ``rate`` =
simulated s / timeline wall s, ``cpu_s`` (user + system CPU of the command and every process
it started, ``resource.getrusage(RUSAGE_CHILDREN)``), and per process (``/proc`` polled every
50 ms by PID): ``start_to_ready_s`` (the process's start time from ``/proc/PID/stat`` to the
stage line ``hil run`` prints when it saw that process ready, both on CLOCK_BOOTTIME; an
upper bound, the orchestrator notices the processes in order), ``peak_rss_mb``
(``VmHWM``, MB = 10^6 bytes) and ``cpu_s`` (user + system, the last poll before it ended:
start-up included; a host's role is ``mcu-host N+M...``). ``efficiency`` = multi rate /
inproc rate of the same repeat.
``identical``: ``timeseries.csv`` and ``plant.csv`` byte-identical, ``can.log`` identical
(single node) or identical per step and node ID (:func:`hil.rig.inprocess.compare_runs`).

The JSON has the CPU model, the core count, the load average before and after, the UTC date;
medians over ``--repeat N``. ``--profile`` adds a cProfile of one in-process timeline per
scenario (run in this process), its CPU time grouped by module.

Usage::

    python benchmarks/bench_scenarios.py [--repeat 3] [--scenarios a,b] [--profile]
        [--out scenarios.json] [--port P] [--channel-prefix NAME] [--baseline DIR]
        [--hosts 1]

``--baseline DIR`` (a checkout of another commit) runs both modes with that tree too, in each
repeat right before this tree's, and reports both trees' medians.

Targets (issue 16): os4_motor_step total <= 3 s; node start to ready <= 0.5 s; node peak
RSS <= 60 MB; OS4 multi-process >= 5x; CMG multi-process timeline >= 20x; motor in-process
>= 50x; OS4 in-process >= 20x; efficiency >= 0.5 motor, >= 0.3 OS4.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import os
import platform
import pstats
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from hil.bench.report import cpu_model, emit_json, source_trees

ROOT = Path(__file__).resolve().parent.parent
PORT0 = 46680  # default first UDP port (--port): the runs use PORT .. PORT + 5
#: the modes of one repeat, in the order they run (``hosted`` only with ``--hosts``)
MODES = ("multi", "hosted", "inproc")



def boottime() -> float:
    """Seconds since boot (CLOCK_BOOTTIME, the clock /proc/PID/stat start times use)."""
    return time.clock_gettime(time.CLOCK_BOOTTIME)


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            text = (task / "children").read_text().split()
            out.extend(int(x) for x in text)
    except OSError:
        pass
    return out


def _role(pid: int) -> str:
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return ""
    words = [a.decode(errors="replace") for a in args]
    if "run" in words:
        return "hil run"
    if "hil.rig.sidejobs" in words:
        return "side jobs"
    if "mcu-host" in words:
        return "mcu-host " + "+".join(words[i + 1].rpartition(":")[2]
                                      for i, w in enumerate(words[:-1]) if w == "--node")
    for i, w in enumerate(words):
        if w == "mcu" and "--node" in words:
            return f"node{words[words.index('--node') + 1]}"
        if w in ("plant", "gateway") and i > 0 and words[i - 1] in ("hil.cli", "-m"):
            return w
    return words[-1] if words else ""


class ProcWatch:
    """Polls a process tree in a thread: each PID's role, start (boot s) and peak RSS (MB)."""

    def __init__(self, root: int) -> None:
        self.root = root
        self.procs: dict[int, dict[str, Any]] = {}
        self._stop = threading.Event()
        self._tick = os.sysconf("SC_CLK_TCK")
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self, pid: int) -> None:
        rec = self.procs.get(pid)
        if rec is None:
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                return
            rec = self.procs[pid] = {"start_boot_s": int(fields[19]) / self._tick}
        else:
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                return
        rec["cpu_s"] = (int(fields[11]) + int(fields[12])) / self._tick  # utime + stime
        # again at every sample: a child seen between fork and exec still has its parent's
        # command line
        rec["role"] = _role(pid) or rec.get("role", "")
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    rec["peak_rss_mb"] = int(line.split()[1]) * 1024 / 1e6
        except OSError:
            pass

    def _run(self) -> None:
        while not self._stop.is_set():
            todo = [self.root]
            while todo:
                pid = todo.pop()
                self._sample(pid)
                todo.extend(_children(pid))
            self._stop.wait(0.05)

    def stop(self) -> None:
        """Stop polling."""
        self._stop.set()
        self._thread.join(2.0)


#: stage line → the role it says is ready
def _ready_role(text: str) -> str | None:
    if " plant up " in text:
        return "plant"
    if " node " in text and " up (" in text:
        return "node" + text.split(" node ", 1)[1].split()[0]
    if " gateway up " in text:
        return "gateway"
    if "vehicle ready" in text:
        return "hil run"
    return None


def run_once(name: str, mode: str, out: Path, port: int, tree: Path = ROOT,
             prefix: str = "inp_b", hosts: str = "1") -> dict[str, Any]:
    """One ``hil run`` in ``mode`` (multi | hosted | inproc) with the code of ``tree``; its
    figures (see the module doc). ``prefix`` starts the hilmesh channel's name; ``hosts`` is
    the hosted mode's ``--hosts``."""
    # not -q: the stage lines on stderr are the ready stamps (stdout, a few lines, is read
    # at the end)
    cmd = [sys.executable, "-m", "hil.cli", "run", name, "--out", str(out), "--mavlink",
           f"udpin:127.0.0.1:{port}"]
    channel = None
    if mode in ("multi", "hosted"):
        from hil.bus.mesh import MeshChannel

        channel = MeshChannel(f"{prefix}_{name}_{os.getpid()}_{port}").start()
        cmd += ["--lockstep", "--bus", channel.conn]
        if mode == "hosted":
            cmd += ["--hosts", hosts]
    else:
        cmd += ["--inprocess"]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    watch = ProcWatch(proc.pid)
    ready: dict[str, float] = {}
    err: list[str] = []
    assert proc.stderr is not None
    for line in proc.stderr:
        err.append(line)
        role = _ready_role(line)
        if role is not None:
            ready.setdefault(role, boottime())
    stdout = proc.stdout.read() if proc.stdout else ""
    code = proc.wait()
    total = time.monotonic() - t0
    watch.stop()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if channel is not None:
        channel.close()
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    res: dict[str, Any] = {"exit": code, "total_wall_s": total, "cpu_s": cpu}
    if code not in (0, 1):
        res["error"] = "".join(err[-3:]).strip() + stdout[-300:]
        return res
    m = json.loads((out / "metrics.json").read_text())
    run = m["run"]
    res["timeline_wall_s"] = run["wall_s"]
    if "timeline_cpu_s" in run:  # in-process: the timeline's CPU time (one process)
        res["timeline_cpu_s"] = run["timeline_cpu_s"]
    res["passed"] = bool(m["pass"])
    res["frames_logged"] = run["frames_logged"]
    res["logger_dropped"] = run.get("logger_dropped")
    procs = {}
    for rec in watch.procs.values():
        role = rec["role"]
        if not role or role.endswith("python"):
            continue
        ent: dict[str, Any] = {"peak_rss_mb": round(rec.get("peak_rss_mb", 0.0), 1),
                               "cpu_s": round(rec.get("cpu_s", 0.0), 2)}
        if role in ready:
            ent["start_to_ready_s"] = round(ready[role] - rec["start_boot_s"], 3)
        procs[role] = ent
    if mode == "inproc":
        procs["hil run"]["build_s"] = run.get("start_s")
    res["processes"] = procs
    return res


def profile_inprocess(name: str, port: int, tmp: Path, sim_s: float) -> dict[str, Any]:
    """cProfile of one in-process timeline (``sim_s`` simulated s of ``name``, run in this
    process): CPU s per step without and with the profiler, tottime grouped by module."""
    from hil.rig.inprocess import InProcessRig
    from hil.rig.scenario import load_scenario, resolve_settings

    sc = load_scenario(name)
    sc = dataclasses.replace(sc, duration_s=min(sc.duration_s, sim_s))
    out = tmp / f"prof_{name}"
    out.mkdir(parents=True)
    rig = InProcessRig(sc, resolve_settings(sc, cli={"mavlink": f"udpin:127.0.0.1:{port}"}),
                       out)
    rig.start(lambda text: None)
    try:
        assert rig.gcs is not None and rig.logger is not None
        rig.gcs.fetch_params()
        rig.logger.start_recording()
        results: dict[str, Any] = {}
        for s in sc.timeline:
            k = round(s.t * sc.rate_hz)
            if k < sc.steps:
                rig.run_until(k)
                rig.do(s, results)
        start = rig.plant.step if rig.plant else 0
        half = start + (sc.steps - start) // 2
        c0 = time.process_time()
        rig.run_until(half)
        plain = (time.process_time() - c0) / max(1, half - start)
        prof = cProfile.Profile()
        c0 = time.process_time()
        prof.enable()
        rig.run_until(sc.steps)
        prof.disable()
        profiled = (time.process_time() - c0) / max(1, sc.steps - half)
    finally:
        rig.close()
    st = pstats.Stats(prof)
    by_module: dict[str, float] = defaultdict(float)
    total = 0.0
    rows = []
    for (file, line, func), (_cc, nc, tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        total += tt
        rel = file.replace(str(ROOT) + "/", "")
        mod = rel if not rel.startswith("/") and not rel.startswith("~") else (
            "python: " + Path(file).parent.name + "/" + Path(file).name
            if "site-packages" in file else "python builtins/stdlib")
        by_module[mod] += tt
        rows.append((tt, f"{rel}:{line}({func})", nc, ct))
    rows.sort(reverse=True)
    return {
        "scenario": name, "steps_profiled": sc.steps - half,
        "cpu_us_per_step": round(plain * 1e6, 1),
        "cpu_us_per_step_profiled": round(profiled * 1e6, 1),
        "cpu_share_by_module": {k: round(v / total, 3) for k, v in sorted(
            by_module.items(), key=lambda kv: -kv[1])[:15]},
        "top_functions": [{"function": f, "tottime_share": round(tt / total, 3), "calls": nc}
                          for tt, f, nc, _ct in rows[:15]],
    }


def _median(xs: list[float]) -> float | None:
    return round(statistics.median(xs), 4) if xs else None


def summarize(name: str, sim_s: float, reps: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over the repeats of one scenario."""
    out: dict[str, Any] = {"simulated_s": sim_s}
    for mode in [m for m in MODES if any(m in r for r in reps)]:
        ok = [r[mode] for r in reps if "timeline_wall_s" in r[mode]]
        roles: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for r in ok:
            for role, p in r["processes"].items():
                for k in ("peak_rss_mb", "start_to_ready_s", "cpu_s"):
                    if k in p:
                        roles[role][k].append(p[k])
        out[mode] = {
            "runs_ok": len(ok), "runs": len(reps),
            "total_wall_s": _median([r["total_wall_s"] for r in ok]),
            "timeline_wall_s": _median([r["timeline_wall_s"] for r in ok]),
            "rate": _median([sim_s / r["timeline_wall_s"] for r in ok]),
            "cpu_s": _median([r["cpu_s"] for r in ok]),
            "timeline_cpu_s": _median([r["timeline_cpu_s"] for r in ok
                                       if "timeline_cpu_s" in r]),
            "rate_per_cpu_s": _median([sim_s / r["timeline_cpu_s"] for r in ok
                                       if r.get("timeline_cpu_s")]),
            "passed": all(r["passed"] for r in ok) if ok else None,
            "processes": {role: {k: _median(v) for k, v in d.items()}
                          for role, d in sorted(roles.items())},
            "errors": [r[mode]["error"] for r in reps if "error" in r[mode]],
        }
    effs = [r["efficiency"] for r in reps if r.get("efficiency") is not None]
    out["efficiency"] = _median(effs)
    out["identical"] = [r.get("identical") for r in reps]
    if any("hosted" in r for r in reps):
        for key in ("hosted_speedup", "hosted_efficiency"):
            out[key] = _median([r[key] for r in reps if r.get(key) is not None])
        out["hosted_identical"] = [r.get("hosted_identical") for r in reps]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per scenario and mode")
    ap.add_argument("--scenarios", help="comma-separated names (default: every shipped one)")
    ap.add_argument("--profile", action="store_true", help="add a cProfile per scenario")
    ap.add_argument("--profile-seconds", type=float, default=1.0,
                    help="simulated s profiled per scenario (default 1)")
    ap.add_argument("--port", type=int, default=PORT0,
                    help=f"first of the 6 loopback UDP ports used (default {PORT0})")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("--baseline", type=Path,
                    help="a baseline source tree: each repeat also runs both modes with it "
                    "(alternating); its medians under 'baseline' beside this tree's")
    ap.add_argument("--hosts", help="also run each scenario with hil run --hosts HOSTS "
                    "(mode 'hosted', this tree only), e.g. 1: every node in one host process")
    ap.add_argument("--channel-prefix", default="inp_b",
                    help="start of the hilmesh channel names (default inp_b)")
    a = ap.parse_args(argv)
    if not 1024 <= a.port <= 65530:
        ap.error("--port must be 1024..65530")
    trees = source_trees(ap, ROOT, repeat=a.repeat, baseline=a.baseline)
    from hil.rig.inprocess import compare_runs
    from hil.rig.scenario import builtin_scenarios, load_scenario

    names = a.scenarios.split(",") if a.scenarios else builtin_scenarios()
    doc: dict[str, Any] = {
        "benchmark": "bench_scenarios", "date_utc": time.strftime("%Y-%m-%d %H:%M",
                                                                  time.gmtime()),
        "cpu_model": cpu_model(), "cpus": os.cpu_count(),
        "loadavg_before": os.getloadavg(), "python": platform.python_version(),
        # set (as on the CI machines): no __pycache__ is written, so every process compiles
        # the project's modules from source at each start (about 0.1-0.2 s each)
        "pythondontwritebytecode": bool(os.environ.get("PYTHONDONTWRITEBYTECODE")),
        "repeat": a.repeat, "hosts": a.hosts, "scenarios": {},
        "trees": {k: str(v) for k, v in trees.items()},
    }
    tmp = Path(tempfile.mkdtemp(prefix="inp_bench_"))
    try:
        for name in names:
            sc = load_scenario(name)
            reps: dict[str, list[dict[str, Any]]] = {label: [] for label in trees}
            for i in range(a.repeat):
                for label, tree in trees.items():
                    rep: dict[str, Any] = {}
                    modes = MODES if a.hosts and label == "this" else ("multi", "inproc")
                    for j, mode in enumerate(modes):
                        rep[mode] = run_once(name, mode, tmp / f"{name}_{i}_{mode}",
                                             a.port + j, tree, a.channel_prefix,
                                             a.hosts or "1")
                        print(f"{name} #{i} {label} {mode}: {json.dumps(rep[mode])}",
                              file=sys.stderr, flush=True)
                    m, p = rep["multi"], rep["inproc"]
                    if "timeline_wall_s" in m and "timeline_wall_s" in p:
                        rep["efficiency"] = p["timeline_wall_s"] / m["timeline_wall_s"]
                        rep["identical"] = compare_runs(tmp / f"{name}_{i}_multi",
                                                        tmp / f"{name}_{i}_inproc")
                    h = rep.get("hosted", {})
                    if "timeline_wall_s" in h and "timeline_wall_s" in m:
                        rep["hosted_speedup"] = m["timeline_wall_s"] / h["timeline_wall_s"]
                    if "timeline_wall_s" in h and "timeline_wall_s" in p:
                        rep["hosted_efficiency"] = p["timeline_wall_s"] / h["timeline_wall_s"]
                        rep["hosted_identical"] = compare_runs(tmp / f"{name}_{i}_hosted",
                                                               tmp / f"{name}_{i}_inproc")
                    reps[label].append(rep)
                    for mode in modes:
                        shutil.rmtree(tmp / f"{name}_{i}_{mode}", ignore_errors=True)
            if a.baseline is None:
                doc["scenarios"][name] = summarize(name, sc.duration_s, reps["this"])
            else:
                doc["scenarios"][name] = {label: summarize(name, sc.duration_s, r)
                                          for label, r in reps.items()}
            if a.profile:  # this tree's code (run in this process)
                doc["scenarios"][name]["profile"] = profile_inprocess(
                    name, a.port + 5, tmp, a.profile_seconds)
            if a.out is not None:  # what is measured so far (a long run stopped keeps it)
                a.out.write_text(json.dumps({**doc, "partial": True}, indent=1))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    doc["loadavg_after"] = os.getloadavg()
    return emit_json(doc, a.out, indent=1)


if __name__ == "__main__":
    sys.exit(main())
