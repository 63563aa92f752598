"""Benchmark "log": what the flight log and the live view cost the control loop, and what they write.

* ``handoff_us``: the loop thread's cost of the one statement of ``Daemon._control_loop`` that feeds
  the recorder (building the tick tuple: a copy of eta_meas, the thrusters' reported output, the
  simulated truth; and ``Recorder.tick``), timed call by call at the control rate (1 kHz) for
  ``duration`` seconds while the recorder's thread writes the MCAP log and a live server runs
  (nobody subscribed, then one client subscribed to every channel): median, p99, max;
* ``metrics_add_us``: the in-flight metrics accumulator's call per mission tick;
* ``first_format_handoff_us``: the same for the first log format's hand-off (a TickRecord on a
  SimpleQueue), for comparison;
* ``recorder_cpu_pct``: the recorder thread's CPU time over wall time;
* ``log_bytes_per_min``: what the typed log wrote per minute of ticks, per channel.

Run: ``liva-fsw bench log`` (``--quick``: 3 s per case).
"""
from __future__ import annotations

import dataclasses
import json
import os
import queue
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _stats(a) -> dict:
    a = np.asarray(a) * 1e6
    return {"median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 1), "n": int(a.size)}


def _thread_cpu(th: threading.Thread) -> float:
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(th.ident))
    except (AttributeError, OSError):
        return float("nan")


def _daemon(tmp: Path):
    from liva_fsw.app.daemon import Daemon
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.sim.backend import SimBackend
    cfg = load_daemon_config(None)
    cfg = cfg.with_(telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                    live=dataclasses.replace(cfg.live, port=0),
                    log=dataclasses.replace(cfg.log, dir=str(tmp), recover_on_start=False))
    d = Daemon(cfg, backend=SimBackend(cfg), log_path=tmp / "bench.mcap", quiet=True)
    for drv in (d.thrusters, d.attitude, d.position):
        drv.open()
    return d


def _pace(duration_s: float, rate_hz: float, step) -> list:
    times = []
    period = 1.0 / rate_hz
    t_next = time.perf_counter()
    end = t_next + duration_s
    while True:
        t_next += period
        now = time.perf_counter()
        if now >= end:
            return times
        if t_next > now:
            time.sleep(t_next - now)
        times.append(step())


def bench(args) -> dict:
    from liva_fsw.app.daemon.flight_metrics import MissionMetrics
    from liva_fsw.app.log.setup import recorder_for

    dur = 3.0 if getattr(args, "quick", False) else 20.0
    tmp = Path(tempfile.mkdtemp(prefix="liva-bench-log-"))
    d = _daemon(tmp)
    d.clock.now()
    rec = recorder_for(d)
    d.log = rec
    ref = np.zeros((3, 6))
    out = d.pipe.tick(1.0, ref, dt=1e-3, hold=True)
    d.last_out, d.last_ref, d.last_pwm = out, ref, out.pwm_us
    d.t_mission_now, d._att_t, d._pos_t = 0.0, 0.999, 0.999
    k = [0]

    def handoff():
        k[0] += 1
        now = 1.0 + k[0] * 1e-3
        t0 = time.perf_counter()
        # the statement of Daemon._control_loop, verbatim
        d.log.tick((now, d.t_mission_now, d.sm.mode.value, d.action or "", d.eta_meas.copy(),
                    d.last_out, d.last_ref, d.last_pwm, d.thrusters.output(),
                    now - d._att_t, now - d._pos_t, 1e-4, 0.0,
                    d.backend.true_eta(), d.stats.skipped, d.stats.overruns))
        return time.perf_counter() - t0

    out_json: dict = {"control_rate_hz": 1000.0, "duration_s_per_case": dur, "cpus": os.cpu_count()}
    import gc
    import sys
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(d.cfg.gil_switch_interval_s)      # as the daemon runs
    gc.collect()
    gc.freeze()
    # back to back (no pacing: the cost itself, warm caches)
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        handoff()
    out_json["handoff_back_to_back_us_mean"] = round((time.perf_counter() - t0) / n * 1e6, 3)
    cpu0, w0 = _thread_cpu(rec._thread), time.monotonic()
    h = _pace(dur, 1000.0, handoff)
    cpu1, w1 = _thread_cpu(rec._thread), time.monotonic()
    out_json["handoff_us_live_unwatched"] = _stats(h)
    out_json["recorder_cpu_pct_live_unwatched"] = round(100 * (cpu1 - cpu0) / (w1 - w0), 1)
    # one client subscribed to every channel
    client = _subscribe_all(rec.live.url, len(rec.live.ch)) if rec.live is not None else None
    try:
        cpu0, w0 = _thread_cpu(rec._thread), time.monotonic()
        h = _pace(dur, 1000.0, handoff)
        cpu1, w1 = _thread_cpu(rec._thread), time.monotonic()
    finally:
        if client is not None:
            client["stop"].set()
            client["thread"].join(5)
    out_json["handoff_us_live_watched"] = _stats(h)
    out_json["recorder_cpu_pct_live_watched"] = round(100 * (cpu1 - cpu0) / (w1 - w0), 1)
    out_json["live_messages_received"] = client["n"] if client else 0
    out_json["dropped_ticks"] = rec.dropped
    # the metrics accumulator
    mm = MissionMetrics(1, d.vehicle.allocator.K_T, 1000.0, truth=True)
    eta = np.zeros(6)

    ticks = k[0]
    k2 = [0]

    def add():
        t0 = time.perf_counter()
        mm.add(k2[0] * 1e-3, eta, ref[0], out.thrust_n)
        k2[0] += 1
        return time.perf_counter() - t0
    out_json["metrics_add_us"] = _stats(_pace(min(dur, 5.0), 1000.0, add))
    rec.close()
    sys.setswitchinterval(old_switch)
    for drv in (d.thrusters, d.attitude, d.position):
        drv.close()
    size = d.log_path.stat().st_size
    out_json["log_bytes_per_min_of_ticks"] = round(size / (ticks * 1e-3) * 60)
    out_json["first_format_handoff_us"], out_json["first_format_writer_cpu_pct"] = _first_format(dur, out, tmp)
    from liva_fsw.app.log.reader import read_flight
    fl = read_flight(d.log_path)
    out_json["channels"] = {t: {"messages": c["messages"], "payload_bytes": c["bytes"], "schema": c["schema"]}
                            for t, c in fl.channels.items()}
    out_json["ticks_handed_over"] = ticks
    try:
        out_json["load_avg_1min"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    return out_json


def _first_format(dur: float, out, tmp: Path) -> dict:
    """The first format's hand-off (TickRecord on a SimpleQueue) with its writer thread running."""
    from liva_fsw.app.flightlog import FlightLog, TickRecord
    log = FlightLog(tmp / "first.mcap", fsync=False)
    eta = np.zeros(6)
    ref = np.zeros((3, 6))
    k = [0]

    def step():
        k[0] += 1
        now = k[0] * 1e-3
        t0 = time.perf_counter()
        log.tick(TickRecord(now, now, 1e-3, "mission", "", eta.copy(), out, ref, out.pwm_us, None, 0.0, 0.0,
                            1e-4, 0.0, eta.copy()))
        return time.perf_counter() - t0
    try:
        cpu0, w0 = _thread_cpu(log._thread), time.monotonic()
        st = _stats(_pace(dur, 1000.0, step))
        cpu1, w1 = _thread_cpu(log._thread), time.monotonic()
        return st, round(100 * (cpu1 - cpu0) / (w1 - w0), 1)
    finally:
        log.close()


def _subscribe_all(url: str, n_channels: int) -> dict:
    """A Foxglove-protocol client in a thread, subscribed to every advertised channel."""
    from websockets.sync.client import connect
    state = {"n": 0, "stop": threading.Event()}
    ws = connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], max_size=None, compression=None,
                 ping_interval=None).__enter__()
    chans = []
    t_end = time.monotonic() + 10
    while len(chans) < n_channels and time.monotonic() < t_end:
        try:
            m = ws.recv(timeout=0.5)
        except TimeoutError:
            continue
        if isinstance(m, str):
            j = json.loads(m)
            if j["op"] == "advertise":
                chans += [c["id"] for c in j["channels"]]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i + 1, "channelId": c} for i, c in enumerate(chans)]}))

    def run():
        while not state["stop"].is_set():
            try:
                m = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:     # noqa: BLE001 - the server went away
                return
            if isinstance(m, bytes) and m[:1] == b"\x01":
                state["n"] += 1
        ws.close()
    state["thread"] = threading.Thread(target=run, daemon=True)
    state["thread"].start()
    return state
