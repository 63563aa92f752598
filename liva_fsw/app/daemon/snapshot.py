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
    """The telemetry snapshot of the tick at ``now`` (topic -> dict)."""
    return telemetry_from(d, capture(d, now))


def capture(d: Daemon, now: float) -> tuple:
    """What of the tick at ``now`` the telemetry snapshot needs, taken on the loop's thread at the
    tick (references to the tick's own arrays, which nobody changes afterwards, and a few
    numbers): cheap, so that :func:`telemetry_from` can build the dicts on the telemetry
    publisher's thread, off the loop."""
    return (now, d.sm.mode._value_, d.action or "", d.t_mission_now, d.last_out, d.last_ref, d.last_pwm,
            d.thrusters.output(), now - d._att_t, now - d._pos_t, d.out.link_ok, d.out.link_detail,
            d.backend.true_eta())


def telemetry_from(d: Daemon, cap: tuple) -> dict:
    """The snapshot (one dict per topic) of a tick :func:`capture` took.  The tick's values come
    from the capture; the health and timing summaries (failsafe reasons, driver counters, the
    log's health, the loop statistics, at most a second old) are read when this runs."""
    (now, mode, action, t_mission, o, ref, pwm, out_pwm, imu_age, pos_age, link_ok, link_detail,
     eta_true) = cap
    health = {"imu_age_s": imu_age, "pos_age_s": pos_age, "link_ok": link_ok,
              "link": link_detail, "failsafes": d.failsafes.health(),
              "drivers": {"attitude": d.attitude.stats(), "position": d.position.stats(),
                          "thrusters": d.thrusters.stats()},
              "log": log_health(d)}
    base = {"t": now, "mode": mode}
    snap = {
        "state": {**base, "action": action, "t_mission": t_mission,
                  "eta_hat": o.eta_hat if o else None, "eta_dot_hat": o.eta_dot_hat if o else None,
                  "ok": bool(o.ok) if o else False},
        "reference": {**base, "r": ref[0], "r_dot": ref[1], "r_ddot": ref[2]},
        "error": {**base, "e": o.e if o else None},
        "F_hat": {**base, "F_hat": o.F_hat if o else None},
        "effort": {**base, "u": o.u if o else None, "tau_c": o.tau_c if o else None,
                   "thrust_n": o.thrust_n if o else None, "saturated": o.saturated.tolist() if o else None},
        "pwm": {**base, "pwm_us": pwm, "pwm_out_us": out_pwm},
        "health": {**base, **health},
        "timing": {**base, **d.stats.summary_every(now), "clock": d.clock.kind},
    }
    if eta_true is not None:
        snap["state"]["eta_true"] = eta_true
    return snap
