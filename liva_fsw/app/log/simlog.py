"""The same view for the fast simulator: a ``liva-fsw sim`` run written through the recorder as a
typed flight log with the daemon's channels (so a simulated flight and a real one look the same in
Foxglove), and served live by replaying that log (``liva-fsw sim --serve``).

The fast simulator runs the compiled loop (sim/runner.py) and keeps every tick's arrays; they are
handed to the recorder tick by tick as the daemon hands its own.  What the simulator does not
keep (eta_dot_hat, tau_c, r_dot, sensor ages, loop timing) is NaN or zero in the log.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from liva_fsw.app.daemon.flight_metrics import MissionMetrics
from liva_fsw.app.log.recorder import McapSink, Recorder, SinkRates
from liva_fsw.app.log.setup import scene_setup

T0 = 1.0       # the log's time of mission t = 0 (a daemon log starts its mission after boot too)


class _ConstRef:
    """The run's reference as ``eval(t)`` for the reference path (sampled from the logged r)."""

    def __init__(self, t, ref):
        self.t, self.ref = t, ref

    def eval(self, t):
        k = int(np.clip(np.searchsorted(self.t, t), 0, len(self.t) - 1))
        out = np.full((3, 6), np.nan)
        out[0] = self.ref[k]
        return out


def write_sim_log(run, path: str | Path, vehicle, *, scenario: str = "", rates: SinkRates | None = None) -> Path:
    """Write a :class:`liva_fsw.sim.runner.RunResult` as a typed flight log at ``path``."""
    path = Path(path)
    lg = run.log
    n = run.n
    K_T = vehicle.allocator.K_T
    meta = {"vehicle_id": "sim", "controller": run.controller, "control_rate_hz": 1.0 / run.dt,
            "esc_rate_hz": 1.0 / run.dt, "clock": "sim", "K_T": json.dumps(np.asarray(K_T).tolist()),
            "scenario": scenario or run.scenario, "seed": str(run.seed), "source": "liva-fsw sim (fast simulator)",
            "thrusters": json.dumps(list(vehicle.thruster_names))}
    sink = McapSink(path, rates or SinkRates(), fsync=False, metadata=meta)
    rec = Recorder([sink], scene_setup(None), control_rate_hz=1.0 / run.dt, block_when_full=True)
    t = run.t[:n]
    rec.mission(T0, _ConstRef(t, lg["ref"][:n]), float(t[-1] + run.dt) if n else 0.0)
    mm = MissionMetrics(1, K_T, 1.0 / run.dt, truth=True)
    nan6 = np.full(6, np.nan)
    zeros6 = np.zeros(6)
    for k in range(n):
        eta_hat = lg["eta_hat"][k]
        ref = lg["ref"][k]
        e = eta_hat - ref
        e[3:] = (e[3:] + math.pi) % (2 * math.pi) - math.pi
        sat = lg["sat"][k] > 0.5
        out = SimpleNamespace(ok=True, eta_hat=eta_hat, eta_dot_hat=nan6, e=e, F_hat=lg["F_hat"][k], u=lg["u"][k],
                              tau_c=nan6, thrust_n=lg["thrust_cmd"][k], pwm_us=lg["pwm"][k], saturated=sat)
        r3 = np.stack([ref, nan6, nan6])
        tk = T0 + float(t[k])
        rec.tick((tk, float(t[k]), "mission", "", lg["eta_meas"][k], out, r3, lg["pwm"][k], None, 0.0, 0.0,
                  0.0, 0.0, lg["eta"][k], 0, 0))
        mm.add(float(t[k]), lg["eta"][k], ref, lg["u_thruster"][k] * K_T)
        if k % int(round(1.0 / run.dt)) == 0:
            rec.metrics(tk, mm)
    mm.end(run.status == "ok")
    end = T0 + (float(t[-1]) if n else 0.0)
    rec.metrics(end, mm)
    rec.tick((end + run.dt, -1.0, "armed", "", lg["eta_meas"][n - 1] if n else zeros6, None,
              np.zeros((3, 6)), lg["pwm"][n - 1] if n else zeros6, None, 0.0, 0.0, 0.0, 0.0, None, 0, 0))
    rec.event(T0, f"liva-fsw sim: {run.scenario} / {run.controller}, seed {run.seed}, {n * run.dt:g} s", name="sim")
    rec.close()
    return path
