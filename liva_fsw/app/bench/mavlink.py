"""``liva-fsw bench mavlink``: the MAVLink thruster path against the simulated ArduSub board.

Figures (real time, this machine, with the load average beside them):

* ``twin_apply``: the simulated board measured the way the real ArduSub 4.6.0-dev SITL was (issue
  12): raw overrides at 200 Hz and at 50 Hz over TCP, an independent monitor link reading
  SERVO_OUTPUT_RAW at 400 Hz asked (333 Hz given): output changes per second and send -> output
  (the monitor's first report of the value) median and p99; the stream rates given for 200 and
  400 Hz asked.  SITL measured 172 changes/s, 3.4 / 10.2 ms at 200 Hz; 4.0 / 11.6 ms at 50 Hz;
  207 and 333 Hz.
* ``tcp_loss``: the TCP board goes away for 2 s (its port refuses) while a 1 kHz control thread
  calls ``command()``: the calls' duration (median, p99, max), the loss seen by the driver (its
  stamps: last message -> loss reported), and once the board is back: board up -> reconnected ->
  SERVO_OUTPUT_RAW flowing again.  The same for a UDP board that reboots (silent 2 s).
* ``open``: ``open()`` duration and its phases, the first time (the parameter list read) and the
  next (the list cached by firmware), and the apply-rate measurement against the 400 Hz
  passthrough and a 50 Hz one.

* ``udp_latency``: ``command()`` -> the board's output changes (what the vehicle feels), median
  and p99 [ms], with the parts: command -> board receives the override, and override -> output
  (the board's next 400 Hz main-loop pass; ArduSub 4.6.0-dev SITL measured 3.4 ms median, p99
  10.2 ms for overrides at 200 Hz).
* ``command_call_us``: cost of one ``command()`` call on the control thread (median, p99).
* ``pty_rates``: achieved PWM updates/s at several baud rates on the pty (rc-override and
  set-servo), beside the rate the driver computed from the baud rate and the message size.
* ``link_loss_detect_ms``: board silenced -> the driver's link-loss callback.
"""
from __future__ import annotations

import os
import tempfile
import threading
import time

os.environ["MAVLINK20"] = "1"
import numpy as np  # noqa: E402

from liva_fsw.sim.ardusub import ArduSubBoard  # noqa: E402

from liva_fsw.drivers.mavlink import MavlinkThrusters  # noqa: E402


def _pct(a, q):
    return round(float(np.percentile(np.asarray(a) * 1e3, q)), 2) if len(a) else None


def _tmp_params():
    return os.path.join(tempfile.mkdtemp(prefix="liva-mavbench-"), "orig.json")


def udp_latency(n_steps: int = 200, control_hz: float = 1000.0) -> dict:
    board = ArduSubBoard.udp().start()
    drv = MavlinkThrusters({"url": board.url, "params_file": _tmp_params()})
    drv.open()
    t_cmd: dict[int, float] = {}
    call_s = []
    try:
        period = 1.0 / control_hz
        hold = 0.06                      # each value is held for 60 ms of control ticks
        values = [1200 + k for k in range(min(n_steps, 690))]    # every step a new, unique value
        t_next = time.monotonic()
        for v in values:
            t_end = time.monotonic() + hold
            first = True
            while time.monotonic() < t_end:
                t0 = time.monotonic()
                drv.command(np.full(6, float(v)))
                call_s.append(time.monotonic() - t0)
                if first:
                    t_cmd[v] = t0
                    first = False
                t_next += period
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    t_next = time.monotonic()
        time.sleep(0.1)
        rx = {}
        for t, _, f in list(board.override_log):
            rx.setdefault(f[0], t)
        out = {}
        for t, o in list(board.output_log):
            out.setdefault(o[0], t)
        e2e, c2rx, rx2out = [], [], []
        for v, t0 in t_cmd.items():
            if v in out and v in rx and out[v] >= t0:
                e2e.append(out[v] - t0)
                c2rx.append(rx[v] - t0)
                rx2out.append(out[v] - rx[v])
        return {
            "steps": len(e2e), "send_rate_hz": drv.send_rate_hz,
            "command_to_output_ms": {"median": _pct(e2e, 50), "p99": _pct(e2e, 99), "max": _pct(e2e, 100)},
            "command_to_board_rx_ms": {"median": _pct(c2rx, 50), "p99": _pct(c2rx, 99)},
            "override_to_output_ms": {"median": _pct(rx2out, 50), "p99": _pct(rx2out, 99), "max": _pct(rx2out, 100)},
            "command_call_us": {"median": round(float(np.median(call_s)) * 1e6, 1),
                                "p99": round(float(np.percentile(call_s, 99)) * 1e6, 1)},
        }
    finally:
        drv.close()
        board.close()


def pty_rate(profile: str, baud: int, seconds: float) -> dict:
    plain = profile == "set-servo"
    params = {f"SERVO{n}_FUNCTION": 0 for n in range(1, 9)} if plain else {}
    board = ArduSubBoard.pty(baud=baud, params=params).start()
    drv = MavlinkThrusters({"url": board.url, "baud": baud, "profile": profile, "rate_hz": 400.0,
                            "params_file": _tmp_params(), "fs_pilot_input": 0, "neutral_confirm_timeout_s": 5.0})
    drv.open()
    name, per = ("COMMAND_LONG", 6) if plain else ("RC_CHANNELS_OVERRIDE", 1)
    try:
        t_settle = time.monotonic() + 5.0          # let the start-up traffic drain through the line
        while time.monotonic() < t_settle and (board.transport.rx_pending or time.monotonic() < t_settle - 4.0):
            drv.command(np.full(6, 1600.0))
            time.sleep(0.001)
        def count():
            return board.cmd_counts.get(183, 0) if plain else board.rx_counts.get(name, 0)
        n0, s0, t0 = count(), drv.n_sent, time.monotonic()
        while time.monotonic() - t0 < seconds:
            drv.command(np.full(6, 1600.0))
            time.sleep(0.001)
        dt = time.monotonic() - t0
        got = (count() - n0) / per     # the pipeline lag cancels at both ends
        sent = drv.n_sent - s0
        return {"profile": profile, "baud": baud, "computed_hz": round(drv.send_rate_hz, 2),
                "link_carries_hz": round(drv.link_rate_hz(), 2), "driver_sent_hz": round(sent / dt, 2), "board_received_hz": round(got / dt, 2),
                "wire_bytes_per_update": drv.update_wire_bytes()}
    finally:
        drv.close()
        board.close()


def link_loss_detect(trials: int = 5) -> dict:
    board = ArduSubBoard.udp().start()
    ev = threading.Event()
    drv = MavlinkThrusters({"url": board.url, "params_file": _tmp_params()},
                           on_link_change=lambda ok: (not ok) and ev.set())
    drv.open()
    lat = []
    try:
        for _ in range(trials):
            ev.clear()
            t0 = time.monotonic()
            board.silence(True)
            while not ev.wait(0.001):
                drv.command(drv.pwm_neutral)
            lat.append(time.monotonic() - t0)
            board.silence(False)
            while not drv.resume():
                drv.command(drv.pwm_neutral)
                time.sleep(0.005)
        return {"trials": trials, "median": _pct(lat, 50), "max": _pct(lat, 100),
                "link_timeout_ms": drv.cfg["link_timeout_s"] * 1e3}
    finally:
        drv.close()
        board.close()


def _stats_ms(a):
    if not len(a):
        return None
    a = np.asarray(a) * 1e3
    return {"median": round(float(np.median(a)), 2), "p99": round(float(np.percentile(a, 99)), 2),
            "max": round(float(a.max()), 2), "n": int(a.size)}


def twin_apply(rate_hz: float, seconds: float) -> dict:
    """Override -> output of the simulated board, measured as SITL was (see the module docstring)."""
    import socket as _socket
    from liva_fsw.drivers.mavlink.link import MavLink
    from liva_fsw.drivers.mavlink.wire import mavlink
    board = ArduSubBoard.tcp(params={"SERVO1_FUNCTION": 51}).start()
    mon_link = board.add_tcp()
    mon = MavLink(mon_link.url, 115200, sysid=254, compid=190, clock=time.monotonic, link_timeout_s=1.0,
                  heartbeat_timeout_s=3.0)
    seen: list = []
    mon.subscribe("SERVO_OUTPUT_RAW", lambda m, t: seen.append((time.monotonic(), m.servo1_raw)))
    sock = _socket.create_connection(("127.0.0.1", board.transport.port))
    sock.setsockopt(_socket.IPPROTO_TCP, _socket.TCP_NODELAY, 1)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    try:
        mon.wait_board(5.0)
        mon.request_stream("SERVO_OUTPUT_RAW", 400.0)
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and len(seen) < 50:
            time.sleep(0.01)
        sent = []
        period = 1.0 / rate_hz
        t_next = time.monotonic()
        t_stop = t_next + seconds
        k = 0
        while time.monotonic() < t_stop:
            v = 1100 + (k % 800)                 # a new value every time
            msg = mavlink.MAVLink_rc_channels_override_message(1, 1, v, *[65535] * 7)
            buf = msg.pack(mav)
            mav.seq = (mav.seq + 1) % 256
            t0 = time.monotonic()
            sock.sendall(buf)
            sent.append((t0, v))
            k += 1
            t_next += period
            d = t_next - time.monotonic()
            if d > 0:
                time.sleep(d)
        time.sleep(0.2)
        log = [x for x in list(seen) if x[0] >= sent[0][0]]
        lat = []
        j = 0
        for t0, v in sent:
            while j < len(log) and log[j][0] < t0:
                j += 1
            for tt, vv in log[j:j + 40]:
                if vv == v:
                    lat.append(tt - t0)
                    break
        window = [(t, v) for t, v in log if t <= sent[-1][0] + 0.05]
        changes = sum(1 for (_, a), (_, b) in zip(window, window[1:]) if a != b)
        span = sent[-1][0] - sent[0][0]
        reports = [t for t, _ in log]
        return {"input_hz": rate_hz, "seconds": round(span, 2), "changes_per_s": round(changes / span, 1),
                "send_to_output_ms": _stats_ms(lat), "seen_fraction": round(len(lat) / len(sent), 3),
                "monitor_reports_hz": round((len(reports) - 1) / (reports[-1] - reports[0]), 1) if len(reports) > 2 else None,
                "board_late_passes": board.late_ticks, "board_passes": board.loop_ticks}
    finally:
        sock.close()
        mon.close()
        board.close()


def twin_stream_rates(seconds: float) -> dict:
    """The SERVO_OUTPUT_RAW rate the simulated board gives for 200 and 400 Hz asked (board clock)."""
    from liva_fsw.drivers.mavlink.link import MavLink
    out = {}
    with ArduSubBoard.udp() as board:
        link = MavLink(board.url, 115200, sysid=254, compid=190, clock=time.monotonic, link_timeout_s=1.0,
                       heartbeat_timeout_s=3.0)
        try:
            link.wait_board(5.0)
            for asked in (200.0, 400.0):
                stamps: list = []
                fn = lambda m, t: stamps.append(m.time_usec)  # noqa: E731
                link.subscribe("SERVO_OUTPUT_RAW", fn)
                link.set_stream("SERVO_OUTPUT_RAW", asked)
                time.sleep(0.5)
                stamps.clear()
                time.sleep(seconds)
                link.remove(fn)
                st = list(stamps)
                out[f"{asked:g}_hz_asked"] = round((len(st) - 1) / ((st[-1] - st[0]) * 1e-6), 1) if len(st) > 2 else None
        finally:
            link.close()
    return out


def tcp_loss(kind: str = "tcp", down_s: float = 2.0) -> dict:
    """A board lost for ``down_s`` (TCP: the port refuses; UDP: silent) while a 1 kHz control
    thread calls command(): the calls' cost, the loss by the driver's stamps, the way back."""
    board = (ArduSubBoard.tcp() if kind == "tcp" else ArduSubBoard.udp()).start()
    ev: list = []
    drv = MavlinkThrusters({"url": board.url, "params_file": _tmp_params()},
                           on_link_change=lambda ok: ev.append((time.monotonic(), ok)))
    drv.open()
    first_sor: list = []
    calls: list = []
    stop = threading.Event()

    def control():
        while not stop.is_set():
            t0 = time.perf_counter()
            drv.command(np.full(6, 1600.0))
            calls.append(time.perf_counter() - t0)
            time.sleep(0.001)
    try:
        th = threading.Thread(target=control, daemon=True)
        th.start()
        time.sleep(1.0)
        n0 = len(calls)
        last_rx = drv.stats()["last_rx_t"]
        t_down = time.monotonic()
        board.reboot(down_s)
        while not any(not ok for _, ok in ev) and time.monotonic() - t_down < 10:
            time.sleep(0.001)
        lost_t = drv.link_lost_t
        while board._reboot_until is not None and time.monotonic() - t_down < down_s + 10:
            time.sleep(0.001)
        t_back = board.boot_t
        drv.link.subscribe("SERVO_OUTPUT_RAW", lambda m, t: first_sor.append(t) if not first_sor else None)
        while not (ev and ev[-1][1]) and time.monotonic() - t_back < 15:
            time.sleep(0.001)
        t_restored = ev[-1][0] if ev and ev[-1][1] else None
        while not first_sor and time.monotonic() - t_back < 15:
            time.sleep(0.001)
        time.sleep(0.3)
        stop.set()
        th.join(5)
        during = calls[n0:]
        st = drv.stats()
        return {"transport": kind, "down_s": down_s, "command_call_during_loss_ms": _stats_ms(during),
                "control_calls_during_loss": len(during),
                "loss_reported_after_last_message_ms": round((lost_t - last_rx) * 1e3, 1) if lost_t else None,
                "link_timeout_ms": drv.cfg["link_timeout_s"] * 1e3,
                "board_back_to_link_restored_ms": round((t_restored - t_back) * 1e3, 1) if t_restored else None,
                "board_back_to_servo_output_raw_ms": round((first_sor[0] - t_back) * 1e3, 1) if first_sor else None,
                "reconnects": st.get("reconnects"), "link_changes": [ok for _, ok in ev]}
    finally:
        stop.set()
        drv.close()
        board.close()


def open_figures() -> dict:
    """open(): first (the parameter list read) and cached, with its phases; the apply-rate
    measurement against the 400 Hz passthrough and a 50 Hz one."""
    params_file = _tmp_params()
    out = {}
    with ArduSubBoard.tcp() as board:
        for name in ("first", "cached"):
            t0 = time.monotonic()
            drv = MavlinkThrusters({"url": board.url, "params_file": params_file, "rate_hz": 200.0})
            drv.open()
            dt = time.monotonic() - t0
            st = drv.stats()
            out[name] = {"open_s": round(dt, 3), "phases_s": st["open_phases_s"], "param_names": st["param_names"],
                         "board_rate": st["board_rate"], "send_rate_hz": round(drv.send_rate_hz, 1)}
            drv.close()
    with ArduSubBoard.tcp(apply_rate_hz=50) as board:
        drv = MavlinkThrusters({"url": board.url, "params_file": params_file, "rate_hz": 200.0})
        drv.open()
        out["board_50hz_passthrough"] = {"board_rate": drv.stats()["board_rate"],
                                         "send_rate_hz": round(drv.send_rate_hz, 1)}
        drv.close()
    return out


def bench(args) -> dict:
    quick = bool(getattr(args, "quick", False))
    try:
        load0 = round(os.getloadavg()[0], 2)
    except OSError:
        load0 = None
    res = {"load_avg_1min_start": load0}
    secs = 2.0 if quick else 5.0
    res["twin_apply"] = {"200_hz": twin_apply(200.0, secs), "50_hz": twin_apply(50.0, secs),
                         "stream_rates_hz": twin_stream_rates(1.0 if quick else 3.0),
                         "measured_sitl": {"200_hz": {"changes_per_s": 172, "median_ms": 3.4, "p99_ms": 10.2},
                                           "50_hz": {"median_ms": 4.0, "p99_ms": 11.6},
                                           "stream_rates_hz": {"200_hz_asked": 207, "400_hz_asked": 333}}}
    res["tcp_loss"] = tcp_loss("tcp")
    res["udp_loss"] = tcp_loss("udp")
    res["open"] = open_figures()
    res["udp"] = udp_latency(60 if quick else 300)
    secs = 1.0 if quick else 3.0
    bauds = (9600, 57600, 921600) if quick else (9600, 19200, 57600, 115200, 921600)
    res["pty_rates"] = [pty_rate(p, b, secs) for p in ("rc-override", "set-servo") for b in bauds]
    res["link_loss_detect_ms"] = link_loss_detect(3 if quick else 10)
    try:
        res["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    return res
