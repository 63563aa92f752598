"""Benchmark "loop": the flight daemon's control loop on the simulated backend in real time,
beside the machine's own latency benchmark (cyclictest, rt-tests) at the same priority.

For each scheduling the machine permits -- normal (SCHED_OTHER) and, where permitted, SCHED_FIFO
at ``RT_PRIORITY`` for the control thread (``[daemon] rt_priority``) -- the run measures, back to
back:

* ``cyclictest``: ``cyclictest -i1000 -l N -q -h H`` (``-p RT_PRIORITY`` for FIFO, ``-a CPU``
  when the loop is pinned): the wake-up latency of a plain C thread sleeping to absolute 1 kHz
  deadlines, p50 / p99 / max from its histogram;
* an empty loop: the daemon's own absolute-deadline wait (``RealClock.wait_until``) with no work,
  on a thread with the same settings: what Python and the wait cost by themselves;
* the daemon at 1 kHz flying the r1 tracking mission with the simulated clock at wall-clock rate
  (``clock = "realtime"``: the world is anchored to ``time.monotonic()`` and caught up on the loop
  thread before each tick), with the flight log and the zenoh telemetry on (a unix socket, nobody
  subscribed), for 60 s (10 s with ``--quick``):

  - ``lateness_us``: tick start - its absolute deadline (p50, p99, max), and ``lateness_p99_ratio_to_cyclictest``;
  - ``tick_us``: the whole pass of one tick -- sample intake, estimate, control, allocation, PWM,
    output and applied command, failsafes, log record and telemetry hand-off (p50, p99);
    the simulated world's physics, caught up before each tick, is reported apart; ``tick_cpu_us``
    the loop thread's own CPU time over the same pass (the rest of ``tick_us`` is what other
    threads and jobs took of the core meanwhile);
  - ``skipped_pct``: deadlines skipped (missed, never burst through) out of all deadlines;
  - period error between consecutive ticks that ran; overruns (a pass longer than the period);
  - CPU of the loop thread and of the process.

cyclictest holds a PM QoS CPU latency request of 0 us (``/dev/cpu_dma_latency``) for its run by
default; the empty loop and the daemon hold the daemon's own (``[daemon] cpu_latency_us``, default
0 us, ``clock.CpuLatencyRequest``), so the three wake from the same idle states.  Where the device
cannot be opened, each says so (``cpu_latency``, ``thread``).

Then the daemon at 200 Hz with the best scheduling.  Every section carries the machine's load
average (1 min) when it started and ended: the machine may be shared, so read the figures with it.

cyclictest comes from the ``rt-tests`` package: when it is missing and this runs as root with
apt-get, the set-up installs it (``apt-get install -y rt-tests``; set ``LIVA_FSW_BENCH_NO_INSTALL=1``
to forbid that); otherwise the comparison is skipped with a message saying why.

Run: ``liva-fsw bench loop`` (``--quick`` for 10 s per run).
"""
from __future__ import annotations

import dataclasses
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

RT_PRIORITY = 80           # the control thread's SCHED_FIFO priority here (cyclictest's too)


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _q(a, p):
    return round(float(np.percentile(a, p)), 1) if len(a) else None


def _say(msg: str) -> None:
    print(f"[bench loop] {msg}", file=sys.stderr, flush=True)


# -- set-up ----------------------------------------------------------------------------------
def cyclictest_path() -> tuple[str | None, str]:
    """(path to cyclictest or None, how it was found or why not)."""
    p = shutil.which("cyclictest")
    if p:
        return p, "found"
    if os.environ.get("LIVA_FSW_BENCH_NO_INSTALL"):
        return None, "cyclictest (rt-tests) missing; install not permitted (LIVA_FSW_BENCH_NO_INSTALL)"
    if not hasattr(os, "geteuid") or os.geteuid() != 0 or not shutil.which("apt-get"):
        return None, "cyclictest (rt-tests) missing and this is not root with apt-get: install rt-tests to compare"
    _say("cyclictest missing: apt-get install -y rt-tests")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in (["apt-get", "install", "-y", "-q", "rt-tests"],
                ["sh", "-c", "apt-get update -q && apt-get install -y -q rt-tests"]):
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if r.returncode == 0 and shutil.which("cyclictest"):
            return shutil.which("cyclictest"), "installed by the benchmark (apt-get install rt-tests)"
    return None, f"cyclictest (rt-tests) missing; apt-get install failed: {(r.stderr or r.stdout).strip()[-200:]}"


def fifo_permitted(priority: int) -> tuple[bool, str]:
    """Whether a thread may take SCHED_FIFO ``priority`` here (tried on a throw-away thread)."""
    res = {}

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            res["ok"] = True
        except (AttributeError, PermissionError, OSError) as exc:
            res["ok"], res["why"] = False, str(exc)
    th = threading.Thread(target=probe)
    th.start()
    th.join()
    return res["ok"], res.get("why", "")


# -- cyclictest --------------------------------------------------------------------------------
def run_cyclictest(path: str, seconds: float, priority: int, cpus: tuple[int, ...] = (),
                   hist_us: int = 20000) -> dict:
    """cyclictest at 1 kHz for ``seconds``: latency p50 / p99 / max [us] from its histogram."""
    n = int(seconds * 1000)
    cmd = [path, "-i1000", f"-l{n}", "-q", f"-h{hist_us}"]
    if priority:
        cmd.append(f"-p{priority}")
    if cpus:
        cmd.append(f"-a{cpus[0]}")
    l0 = _load()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        return {"command": " ".join(cmd[1:]), "error": (r.stderr or r.stdout).strip()[-300:]}
    counts = np.zeros(hist_us + 1)
    overflow = 0
    mx = None
    for line in r.stdout.splitlines():
        if line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
        elif line.startswith("# Max Latencies:"):
            mx = int(line.split(":")[1].split()[0])
        elif line and not line.startswith("#"):
            a, b = line.split()[:2]
            counts[int(a)] += int(b)
    counts[hist_us] += overflow
    cum = np.cumsum(counts)
    total = cum[-1]

    def pct(p):
        return int(np.searchsorted(cum, p / 100 * total)) if total else None
    return {"command": "cyclictest " + " ".join(cmd[1:]), "policy": f"SCHED_FIFO {priority}" if priority else "SCHED_OTHER",
            "samples": int(total), "latency_us": {"median": pct(50), "p99": pct(99), "max": mx},
            "load_avg_1min_before": l0, "load_avg_1min_after": _load()}


# -- the empty loop ----------------------------------------------------------------------------
def empty_loop(seconds: float, priority: int, cpus: tuple[int, ...] = (), rate_hz: float = 1000.0,
               cpu_latency_us: int = 0) -> dict:
    """The daemon's wait (RealClock.wait_until, its default spin) on its own thread with the same
    real-time settings and no work: lateness of each wake-up against its absolute deadline.  It
    holds the daemon's default PM QoS CPU latency request (``[daemon] cpu_latency_us``, -1: none)
    as the daemon and cyclictest do."""
    from liva_fsw.app.daemon.clock import CpuLatencyRequest, RealClock, realtime_setup
    period = 1.0 / rate_hz
    late: list[float] = []
    skipped = [0]
    notes: list[str] = []

    def run():
        notes.extend(realtime_setup(priority, cpus))
        if req is not None:
            notes.append(req.open())
        clock = RealClock()
        t_next = clock.now() + period
        t_end = t_next + seconds
        while t_next < t_end:
            clock.wait_until(t_next)
            lt = clock.now() - t_next
            if lt >= period:
                skipped[0] += int(lt // period)
                t_next += int(lt // period) * period
            late.append(lt)
            t_next += period
    l0 = _load()
    req = CpuLatencyRequest(cpu_latency_us) if cpu_latency_us >= 0 else None
    th = threading.Thread(target=run, name="bench-empty-loop")
    th.start()
    th.join()
    if req is not None:
        req.close()
    a = np.array(late) * 1e6
    return {"rate_hz": rate_hz, "seconds": seconds, "ticks": len(a), "skipped_deadlines": skipped[0],
            "lateness_us": {"median": _q(a, 50), "p99": _q(a, 99), "max": round(float(a.max()), 1)},
            "thread": notes, "load_avg_1min_before": l0, "load_avg_1min_after": _load()}


# -- the daemon --------------------------------------------------------------------------------
def daemon_run(rate_hz: float, duration_s: float, tmp: Path, priority: int, cpus: tuple[int, ...] = ()) -> dict:
    from liva_fsw.app.daemon import Daemon, run_daemon
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.sim.backend import SimBackend

    cfg = load_daemon_config(None)
    tag = f"{int(rate_hz)}{'f' if priority else 'n'}"
    cfg = cfg.with_(
        control_rate_hz=rate_hz, esc_rate_hz=min(cfg.esc_rate_hz, rate_hz), vehicle_id=f"bench{tag}",
        rt_priority=priority, cpu_affinity=tuple(cpus),
        mission=dataclasses.replace(cfg.mission, duration_s=duration_s),
        telemetry=dataclasses.replace(cfg.telemetry, listen=(f"unixsock-stream/{tmp}/z{tag}.sock",)),
        sim=dataclasses.replace(cfg.sim, clock="realtime", auto_arm=True, exit_when_done=True,
                                auto_start_after_s=0.2),
        log=dataclasses.replace(cfg.log, dir=str(tmp)))
    d = Daemon(cfg, backend=SimBackend(cfg), log_path=tmp / f"bench{tag}.mcap", record_timing=True, quiet=True)
    l0 = _load()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    w0 = time.monotonic()
    code = run_daemon(d)
    wall = time.monotonic() - w0
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu_proc = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    err = np.abs(np.array(d.stats.all_err)) * 1e6
    late = np.array(d.stats.all_late) * 1e6
    work = np.array(d.stats.all_cmp) * 1e6
    work_cpu = np.array(d.stats.all_cpu) * 1e6
    deadlines = d.stats.ticks + d.stats.skipped
    return {
        "rate_hz": rate_hz, "esc_rate_hz": cfg.esc_rate_hz, "exit_code": code, "wall_s": round(wall, 2),
        "policy": f"SCHED_FIFO {priority}" if priority else "SCHED_OTHER", "control_thread": d.realtime_notes,
        "other_threads": d.realtime_notes_process, "cpu_latency": d.cpu_latency_note,
        "ticks": d.stats.ticks, "deadlines": deadlines,
        "skipped_deadlines": d.stats.skipped, "skipped_pct": round(100 * d.stats.skipped / max(1, deadlines), 3),
        "lateness_us": {"median": _q(late, 50), "p99": _q(late, 99),
                        "max": round(float(late.max()), 1) if len(late) else None},
        "tick_us": {"median": _q(work, 50), "p99": _q(work, 99)},
        "tick_cpu_us": {"median": _q(work_cpu, 50), "p99": _q(work_cpu, 99)},
        "period_error_us": {"median": _q(err, 50), "p99": _q(err, 99),
                            "max": round(float(err.max()), 1) if len(err) else None},
        "overruns": d.stats.overruns,
        # the log and telemetry threads standing aside before deadlines / handing a pass the GIL back
        "gil_gate": ({"guard_us": round(d.gate.guard_s * 1e6, 1), "waits": d.gate.waits,
                      "waited_ms": round(d.gate.waited_s * 1e3, 1), "yields_to_pass": d.gate.yields}
                     if d.gate is not None else "off"),
        "cpu_process_pct": round(100 * cpu_proc / wall, 1),
        "sim_physics_pct_of_wall": round(100 * d.physics_s / wall, 1),
        "log_bytes": d.log_path.stat().st_size if d.log_path and d.log_path.exists() else 0,
        "mission_completed": d.missions_completed,
        "load_avg_1min_before": l0, "load_avg_1min_after": _load(),
    }


def bench(args) -> dict:
    quick = getattr(args, "quick", False)
    duration = 10.0 if quick else 60.0
    ct_s = 5.0 if quick else 20.0
    tmp = Path(tempfile.mkdtemp(prefix="lzb"))
    ct, ct_how = cyclictest_path()
    fifo, why = fifo_permitted(RT_PRIORITY)
    ncpu = os.cpu_count() or 1
    cpus = (ncpu - 1,) if ncpu > 1 else ()
    out = {"what": "control loop at 1 kHz (sim backend, realtime clock, log + telemetry on) beside cyclictest",
           "mission_s_per_run": duration, "cpus": ncpu, "load_avg_1min_before": _load(),
           "cyclictest": ct_how if ct else f"skipped: {ct_how}",
           "fifo": f"SCHED_FIFO {RT_PRIORITY} permitted" if fifo else f"skipped: SCHED_FIFO not permitted ({why})",
           "runs": {}}
    schedules = [("normal", 0, ())] + ([("fifo", RT_PRIORITY, cpus)] if fifo else [])
    for name, prio, cp in schedules:
        r = {}
        if ct:
            _say(f"{name}: cyclictest {ct_s:g} s")
            r["cyclictest"] = run_cyclictest(ct, ct_s, prio, cp)
        _say(f"{name}: empty loop {ct_s / 2:g} s")
        r["empty_loop_1000Hz"] = empty_loop(ct_s / 2, prio, cp)
        _say(f"{name}: daemon 1 kHz {duration:g} s")
        r["daemon_1000Hz"] = dm = daemon_run(1000.0, duration, tmp, prio, cp)
        c99 = r.get("cyclictest", {}).get("latency_us", {}).get("p99")
        if c99:
            r["lateness_p99_ratio_to_cyclictest"] = round(dm["lateness_us"]["p99"] / max(c99, 1), 2)
        out["runs"][name] = r
    name, prio, cp = schedules[-1]
    _say(f"{name}: daemon 200 Hz {duration:g} s")
    out["runs"][name]["daemon_200Hz"] = daemon_run(200.0, duration, tmp, prio, cp)
    out["load_avg_1min_after"] = _load()
    return out
