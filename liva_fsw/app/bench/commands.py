"""``liva-fsw bench commands``: hostile operator commands against the daemon (issue 11).

Figures (real time, this machine, with the load average beside them):

* ``payload``: a real-time simulated daemon in its own process (``liva-fsw run --sim --realtime
  --wait-for-gcs --stay --no-log``) over zenoh on a unix socket.  Three windows of the same length
  -- no payload (the baseline of this loaded machine), right after a 1 MB ``set_gains`` payload,
  right after a 50 MB one -- each with the deadlines skipped (% of all), the tick period error p99
  and the loop's maximum lateness so far, and the daemon's RSS (``/proc``) before and after; the
  1 MB reply's time and length (the old daemon parsed it and echoed it: reply, stderr, log,
  events; RSS +394 MB, 60 % of the deadlines skipped) and what the 50 MB request got (zenoh's
  ``max_message_size`` drops it before Python sees it: no reply).
* ``toggles``: 1000 ``arm``/``disarm`` toggles sent at 1 kHz (one every 1 ms, without waiting for
  replies) to an in-process real-time daemon: how many were accepted, refused (by reason: the rate
  limit, ...), the state transitions they made and whether the accepted ones were applied in the
  order sent (old daemon: 773 transitions, out of order).
* ``stall_then_arm``: the in-process daemon on the fast simulated clock, armed, then twenty 1 s
  stalls (simulated time jumping ahead of the loop) a few ticks apart, then ``disarm`` and
  ``arm``: the observer's largest value, the re-initialisations, and whether arming succeeded
  (old daemon: the observer reached 5e206, then non-finite, and arming was refused forever).

Run: ``liva-fsw bench commands`` (``--quick``: shorter windows).
"""
from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return round(int(line.split()[1]) / 1024, 1)
    return float("nan")


def payload(window_ticks: int = 5000) -> dict:
    from liva_fsw.app.telemetry import GroundStation
    sock_dir = tempfile.mkdtemp(prefix="liva-bcmd-")
    ep = f"unixsock-stream/{sock_dir}/z.sock"
    cmd = [sys.executable, "-m", "liva_fsw", "run", "--sim", "--realtime", "--wait-for-gcs", "--stay",
           "--no-log", "--no-live", "--vehicle-id", "bench-cmd", "--listen", ep]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    gs = None
    out: dict = {"load_start": _load(), "window_ticks": window_ticks}
    try:
        gs = GroundStation("bench-cmd", (ep,))
        t_end = time.monotonic() + 120
        while not gs.alive(timeout=0.5):
            if proc.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError("the daemon did not come up: " + (proc.stderr.read() or "")[-400:])

        def status():
            time.sleep(0.02)                      # inside the status rate limit
            ok, st = gs.request("status")
            if not ok:
                raise RuntimeError(f"status refused: {st}")
            return st

        def window(ticks: int) -> dict:
            a = status()
            while status()["timing"]["ticks"] < a["timing"]["ticks"] + ticks:
                time.sleep(0.2)
            b = status()
            n = b["timing"]["ticks"] - a["timing"]["ticks"]
            sk = b["timing"]["skipped"] - a["timing"]["skipped"]
            return {"ticks": n, "skipped_pct": round(100.0 * sk / (n + sk), 2) if n + sk else None,
                    "period_err_p99_us": round(b["timing"].get("period_err_p99_us", float("nan")), 1),
                    "max_late_us_so_far": round(b["timing"].get("max_late_us", float("nan")), 1),
                    "rss_mb": _rss_mb(proc.pid), "load": _load()}

        while status()["timing"]["ticks"] < 3000:    # settled: kernels warm, start-up allocations done
            time.sleep(0.2)
        out["baseline"] = window(window_ticks)
        one_mb = b'{"axis": "x", "gains": {"K_P": "' + b"A" * 1_000_000 + b'"}}'
        t0 = time.monotonic()
        ok, reply = gs.request("set_gains", one_mb, timeout=10)
        out["one_mb"] = {"bytes": len(one_mb), "accepted": ok, "reply_ms": round((time.monotonic() - t0) * 1e3, 1),
                         "reply_chars": len(json.dumps(reply)), "reply": reply.get("error", "")[:160]}
        out["after_one_mb"] = window(window_ticks)
        fifty = b"[" + b"1," * 25_000_000 + b"1]"
        t0 = time.monotonic()
        ok, reply = gs.request("set_gains", fifty, timeout=5)
        out["fifty_mb"] = {"bytes": len(fifty), "accepted": ok, "reply_ms": round((time.monotonic() - t0) * 1e3, 1),
                           "reply": str(reply.get("error", ""))[:160]}
        del fifty, one_mb
        out["after_fifty_mb"] = window(window_ticks)
        c = status()["commands"]
        out["daemon_commands"] = c
        out["rss_growth_mb"] = round(out["after_fifty_mb"]["rss_mb"] - out["baseline"]["rss_mb"], 1)
    finally:
        if gs is not None:
            gs.close()
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        out["daemon_exit"] = proc.returncode
        out["stderr_longest_line_chars"] = max((len(x) for x in (err or "").splitlines()), default=0)
        out["stderr_echoed_payload"] = "AAAA" in (err or "")
    out["load_end"] = _load()
    return out


def _daemon(vehicle_id: str, clock: str, listen=()):
    from liva_fsw.app.daemon import Daemon
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.sim.backend import SimBackend
    cfg = load_daemon_config(None)
    cfg = cfg.with_(vehicle_id=vehicle_id,
                    telemetry=dataclasses.replace(cfg.telemetry, listen=tuple(listen), enabled=bool(listen)),
                    sim=dataclasses.replace(cfg.sim, auto_arm=False, exit_when_done=False, clock=clock),
                    log=dataclasses.replace(cfg.log, enabled=False),
                    live=dataclasses.replace(cfg.live, enabled=False))
    return Daemon(cfg, backend=SimBackend(cfg), quiet=True)


def toggles(n: int = 1000, rate_hz: float = 1000.0) -> dict:
    from liva_fsw.app.daemon import run_daemon
    from liva_fsw.app.telemetry import GroundStation
    sock_dir = tempfile.mkdtemp(prefix="liva-bcmd-")
    ep = f"unixsock-stream/{sock_dir}/z.sock"
    d = _daemon("bench-toggle", "realtime", (ep,))
    res: dict = {}
    th = threading.Thread(target=lambda: res.__setitem__("code", run_daemon(d)), daemon=True)
    th.start()
    out: dict = {"load_start": _load(), "sent": n, "send_rate_hz": rate_hz}
    t_end = time.monotonic() + 60
    while not (d.ready and d.telemetry is not None and d.health(d.clock.now())[0]):
        if not th.is_alive() or time.monotonic() > t_end:
            raise RuntimeError("the daemon did not come up healthy")
        time.sleep(0.05)
    gs = GroundStation("bench-toggle", (ep,))
    replies: list = []
    lock = threading.Lock()
    try:
        def cb(i):
            def f(ok, reply):
                with lock:
                    replies.append((i, ok, reply))
            return f
        period = 1.0 / rate_hz
        t0 = t_next = time.monotonic()
        for i in range(n):
            gs.request_async("arm" if i % 2 == 0 else "disarm", {}, cb(i), timeout=20)
            t_next += period
            dt = t_next - time.monotonic()
            if dt > 0:
                time.sleep(dt)
        out["send_s"] = round(time.monotonic() - t0, 3)
        t_end = time.monotonic() + 30
        while len(replies) < n and time.monotonic() < t_end:
            time.sleep(0.05)
        accepted = sorted(i for i, ok, _ in replies if ok)
        refused: dict = {}
        examples: dict = {}
        for _, ok, r in replies:
            if not ok:
                e = r.get("error", "")
                kind = ("rate limit" if "rate limit" in e else "out of order" if "out of order" in e
                        else "state" if "not allowed" in e or "cannot" in e or "state" in e else "other")
                refused[kind] = refused.get(kind, 0) + 1
                examples.setdefault(kind, e[:120])
        trans = [tr for tr in d.sm.history if tr.event in ("arm", "disarm")]
        out.update({
            "replies": len(replies), "accepted": len(accepted), "refused": refused, "refused_examples": examples,
            "transitions": len(trans),
            "transitions_match_accepted_in_order": [tr.event for tr in trans] ==
            ["arm" if i % 2 == 0 else "disarm" for i in accepted],
            "accepted_alternate": all((b - a) % 2 == 1 for a, b in zip(accepted, accepted[1:])),
            "limits": {"rate_hz": d.cfg.telemetry.commands.rate_hz, "burst": d.cfg.telemetry.commands.burst},
        })
    finally:
        gs.close()
        d._loop.call_soon_threadsafe(d.request_stop, "bench done")
        th.join(30)
    out["load_end"] = _load()
    return out


def stall_then_arm(stalls: int = 20, stall_s: float = 1.0) -> dict:
    import numpy as np
    from liva_fsw.app.daemon import new_event_loop
    d = _daemon("bench-stall", "fast")
    out: dict = {"load_start": _load(), "stalls": stalls, "stall_s": stall_s}

    async def until(pred, sim_s):
        t_end = d.clock.now() + sim_s
        while not pred():
            if d.clock.now() > t_end:
                return False
            await asyncio.sleep(0)
        return True

    def healthy():
        return d.health(d.clock.now())[0]

    async def script():
        await until(healthy, 2.0)
        await d.command("arm", {})
        obs_max = 0.0
        for _ in range(stalls):
            ticks = d.stats.ticks
            d.backend.advance_to(d.clock.now() + stall_s)
            await until(lambda: d.stats.ticks > ticks + 2, 1.0)
            obs_max = max(obs_max, float(np.nanmax(np.abs(d.pipe.obs))))
            out["observer_finite"] = out.get("observer_finite", True) and bool(np.all(np.isfinite(d.pipe.obs)))
        await d.command("disarm", {})
        t0 = d.clock.now()
        out["healthy_again"] = await until(healthy, 2.0)
        out["healthy_after_sim_s"] = round(d.clock.now() - t0, 3)
        try:
            out["arm_reply"] = (await d.command("arm", {}))["mode"]
        except Exception as exc:
            out["arm_reply"] = f"refused: {exc}"
        out["observer_abs_max"] = obs_max

    async def main():
        task = asyncio.create_task(d.run())
        try:
            while not d.ready:
                await asyncio.sleep(0.001)
            await script()
        finally:
            d.request_stop("bench done")
        return await task

    loop = new_event_loop()
    try:
        out["exit_code"] = loop.run_until_complete(main())
    finally:
        loop.close()
    out.update({"stall_faults": d.stalls, "reinitialisations": d.reinits, "load_end": _load()})
    return out


def bench(args) -> dict:
    quick = bool(getattr(args, "quick", False))
    res = {"stall_then_arm": stall_then_arm(5 if quick else 20)}
    res["toggles"] = toggles(300 if quick else 1000)
    res["payload"] = payload(2000 if quick else 5000)
    return res
