"""The daemon's recorder from its config: the MCAP log sink (``[log]``), the live server
(``[live]``), the scene (the position driver's pool map and camera when it has them, the shipped
pool map otherwise), the camera tap, and the recovery of cut-short logs left in the log directory."""
from __future__ import annotations

import json
import time
from pathlib import Path

from liva_fsw.app.log.reader import recover_dir
from liva_fsw.app.log.recorder import LiveSink, McapSink, Recorder, SceneSetup, SinkRates


def log_rates(lc) -> SinkRates:
    return SinkRates(control=True, state_hz=lc.state_rate_hz, tf_hz=lc.tf_rate_hz, path_hz=10.0,
                     image_hz=lc.image_rate_hz, image_scale=lc.image_scale, jpeg_quality=lc.jpeg_quality)


def live_rates(lv) -> SinkRates:
    return SinkRates(control=True, state_hz=lv.state_rate_hz, tf_hz=lv.tf_rate_hz, path_hz=10.0,
                     image_hz=lv.image_rate_hz, image_scale=lv.image_scale, jpeg_quality=lv.jpeg_quality,
                     resend_static_s=0.0)


def scene_setup(position_driver) -> SceneSetup:
    pm = getattr(position_driver, "pool_map", None)
    if pm is None:
        from liva_fsw.drivers.pool_map import load_map
        pm = load_map(None)
    return SceneSetup(pool_map=pm, camera=getattr(position_driver, "camera", None))


def tap_camera(position_driver, recorder: Recorder) -> bool:
    """Have the camera pose mapper hand each frame and its result to the recorder (on the camera's
    worker thread; the recorder keeps one frame per image period and does the work on its own)."""
    orig = getattr(position_driver, "process", None)
    if orig is None or not callable(orig):
        return False

    def process(frame, _orig=orig, _rec=recorder):
        res = _orig(frame)
        _rec.camera_view(frame, res)
        return res

    position_driver.process = process
    return True


def recorder_for(d) -> Recorder | None:
    """The recorder of daemon ``d`` (a :class:`~liva_fsw.app.daemon.loop.Daemon`), or None when
    neither a log nor the live view is wanted.  ``recorder.startup_notes``: (message, level)."""
    cfg = d.cfg
    notes: list[tuple[str, str]] = []
    sinks = []
    if cfg.log.enabled:
        if d.log_path is None:
            d.log_path = Path(cfg.log.dir) / time.strftime(f"{cfg.vehicle_id}-%Y%m%d-%H%M%S.mcap")
        if cfg.log.recover_on_start:
            for r in recover_dir(Path(d.log_path).parent):
                if r.dst:
                    notes.append((f"recovered the cut-short flight log {r.src} ({r.messages} messages; "
                                  f"it stopped at: {r.error or 'the end of its last chunk'})", "warning"))
                else:
                    notes.append((f"could not recover the flight log {r.src}: {r.error}", "warning"))
        bm = d.backend.metadata()
        meta = {"vehicle_id": cfg.vehicle_id, "controller": cfg.controller, "control_rate_hz": cfg.control_rate_hz,
                "esc_rate_hz": cfg.esc_rate_hz, "config_file": cfg.file, "clock": d.clock.kind,
                "K_T": json.dumps(d.vehicle.allocator.K_T.tolist()), "scenario": bm.get("scenario", ""),
                "seed": bm.get("seed", ""), "gains": json.dumps(d.gains.as_dict()),
                "thrusters": json.dumps(list(d.vehicle.thruster_names))}
        lc = cfg.log
        sinks.append(McapSink(d.log_path, log_rates(lc), flush_interval_s=lc.flush_interval_s, fsync=lc.fsync,
                              rotate_mb=lc.rotate_mb, rotate_s=lc.rotate_s, keep_mb=lc.keep_mb, metadata=meta))
    if cfg.live.enabled:
        try:
            sinks.append(LiveSink(live_rates(cfg.live), host=cfg.live.host, port=cfg.live.port,
                                  name=f"liva-fsw {cfg.vehicle_id}"))
        except Exception as exc:    # noqa: BLE001 - the live view is not flight-critical: say so, fly on
            notes.append((f"live view not served on {cfg.live.host}:{cfg.live.port}: {exc}", "warning"))
    if not sinks:
        rec = None
    else:
        rec = Recorder(sinks, scene_setup(d.position), control_rate_hz=cfg.control_rate_hz,
                       block_when_full=d.clock.kind == "fast", flush_interval_s=cfg.log.flush_interval_s,
                       on_health=d._log_health)
        tap_camera(d.position, rec)
    d._recorder_notes = notes
    return rec
