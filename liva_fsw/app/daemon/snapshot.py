"""What the daemon tells the outside: the ``status`` reply and the decimated telemetry snapshot
(one dict per zenoh topic: state, reference, error, F_hat, effort, pwm, health, timing)."""
from __future__ import annotations

from typing import TYPE_CHECKING

from liva_fsw.app.daemon.state import Mode

if TYPE_CHECKING:
    from liva_fsw.app.daemon.loop import Daemon


def status(d: Daemon, now: float) -> dict:
    healthy, why = d.health(now)
    return {
        "vehicle_id": d.cfg.vehicle_id, "t": now, "mode": d.sm.mode.value,
        "action": d.action or "", "allowed": d.sm.allowed_events(),
        "healthy": healthy, "health": why,
        "failsafes": {k: v for k, v in d.failsafes.health().items()},
        "mission": {"trajectory": d.mission_kind, "status": d.mission_status,
                    "t": (now - d.t_mission0) if d.t_mission0 is not None and d.sm.mode == Mode.MISSION else None,
                    "completed": d.missions_completed},
        "controller": d.cfg.controller, "gains": d.gains.as_dict(),
        "timing": d.stats.summary_every(now), "clock": d.clock.kind,
        "pwm_us": d.last_pwm.tolist(),
        "commands": {"received": d.intake.stats.received, "applied": d.intake.stats.applied,
                     "refused": dict(d.intake.stats.refused), "waiting": d.intake.pending()},
        "log": log_health(d),
        "live": d.live_url or "",
        "metrics": d.metrics_list[-1].result() if d.metrics_list else None,
    }


def log_health(d: Daemon) -> dict:
    """The flight log's health for status and telemetry: ok, state (off | writing | failed |
    closed), file, bytes, the last error (a full disk) and ticks dropped."""
    rec = d.log
    if rec is None or rec.log_sink is None:
        return {"ok": not d.log_health_note, "state": "off", "error": d.log_health_note}
    h = rec.health
    if d.log_health_note and h.get("ok", True):
        h["note"] = d.log_health_note
    return h


def telemetry(d: Daemon, now: float) -> dict:
    o = d.last_out
    out_pwm = d.thrusters.output()
    health = {"imu_age_s": now - d._att_t, "pos_age_s": now - d._pos_t, "link_ok": d.out.link_ok,
              "link": d.out.link_detail, "failsafes": d.failsafes.health(),
              "drivers": {"attitude": d.attitude.stats(), "position": d.position.stats(),
                          "thrusters": d.thrusters.stats()},
              "log": log_health(d)}
    base = {"t": now, "mode": d.sm.mode.value}
    snap = {
        "state": {**base, "action": d.action or "", "t_mission": d.t_mission_now,
                  "eta_hat": o.eta_hat if o else None, "eta_dot_hat": o.eta_dot_hat if o else None,
                  "ok": bool(o.ok) if o else False},
        "reference": {**base, "r": d.last_ref[0], "r_dot": d.last_ref[1], "r_ddot": d.last_ref[2]},
        "error": {**base, "e": o.e if o else None},
        "F_hat": {**base, "F_hat": o.F_hat if o else None},
        "effort": {**base, "u": o.u if o else None, "tau_c": o.tau_c if o else None,
                   "thrust_n": o.thrust_n if o else None, "saturated": o.saturated.tolist() if o else None},
        "pwm": {**base, "pwm_us": d.last_pwm, "pwm_out_us": out_pwm},
        "health": {**base, **health},
        "timing": {**base, **d.stats.summary_every(now), "clock": d.clock.kind},
    }
    eta_true = d.backend.true_eta()
    if eta_true is not None:
        snap["state"]["eta_true"] = eta_true
    return snap
