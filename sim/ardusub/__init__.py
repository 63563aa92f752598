"""A simulated ArduSub autopilot board that speaks real MAVLink 2 over TCP, UDP or a pty (serial).

It is the peer of :mod:`liva_fsw.drivers.mavlink` in CI and on a laptop, and follows what
ArduSub 4.6.0-dev SITL (frame vectored) really did when the driver was held against it
(issue 12, with an independent monitor link reading SERVO_OUTPUT_RAW at 333 Hz), not an
idealised board.  Each behaviour below says which option changes it.

Links and transports.  A board has one or more MAVLink links (ArduPilot's channels), each on
its own transport: ``ArduSubBoard.tcp(port)`` serves TCP like SITL's SERIAL0 (one client at a
time, a client that reconnects gets the link's streams again, a reboot closes the connection
and refuses new ones until the board is back); ``ArduSubBoard.udp(port)`` listens on 127.0.0.1
and answers whoever spoke last; ``ArduSubBoard.pty(baud)`` models the UART
(:class:`liva_fsw.sim.uart.SimUart`: bytes no faster than ``baud / 10`` per second each way).
``board.add_tcp()`` / ``add_udp()`` add a link (SITL's SERIAL1..., the UDP out to 14550), e.g. for
a monitor.  Broadcast messages are routed to the other links (a companion's HEARTBEAT reaches a
second GCS); STATUSTEXT and the PARAM_VALUE after a PARAM_SET go to every link.

The main loop runs at ``loop_rate_hz`` (400 Hz, ArduSub's SCHED_LOOP_RATE); a pass can run late
(``late_tick_prob``, ``late_tick_max_s``: SITL's scheduler jitter).  Each pass reads what arrived,
applies RC overrides to the outputs (``apply_rate_hz`` None: every pass, as ArduSub 4.6 does --
172 output changes/s for overrides at 200 Hz, send -> output median 3.4 ms, p99 10.2 ms
measured; ``apply_rate_hz=50`` models older firmware's 50 Hz passthrough) and sends what is due.

* ``RC_CHANNELS_OVERRIDE`` is accepted only from the system id in ``SYSID_MYGCS`` (255 by default),
  addressed to this board (or to system 0); each accepted one counts as a GCS heartbeat and as
  pilot input; from another system id the outputs stay at 0.  Field semantics: channels 1-8,
  65535 = leave unchanged, 0 = release; channels 9-16, 0 or 65535 = leave unchanged, 65534 =
  release; 17-18 are ignored.  Channels 9-18 exist only in MAVLink 2.
* Outputs whose ``SERVOn_FUNCTION`` is ``RCINk`` (51..66) pass RC channel k through, ignoring
  arming.  ``RC_OVERRIDE_TIME`` only acts when new RC input arrives: with no RC receiver
  (``rc_receiver=None``) outputs hold their last value indefinitely when overrides stop, and an
  RCIN output that never had input reads 0 (no pulse) indefinitely.  Motor and mount outputs sit
  at their trim.  At boot SERVO_OUTPUT_RAW reads [1500 x6, 0, 1500, 0, 1500, 0 ...].
* Failsafes (``failsafes.py``): the pilot-input failsafe is compiled out of SITL, so it is off
  by default; ``pilot_input_failsafe=True`` models a real board (after ``FS_PILOT_TIMEOUT``
  without pilot input, "Lost manual control" and 1500 us on RC channels 1-6).  The GCS failsafe
  warns "MYGCS: 255, heartbeat lost" every 30 s once its GCS is lost and acts only when armed;
  its timeout is the compiled-in 2.5 s (``fs_gcs_timeout_param=True``: a build with the
  FS_GCS_TIMEOUT parameter).
* ``MAV_CMD_DO_SET_SERVO`` is refused (result 4) on outputs in use (Motor...) with one
  "ServoRelayEvent: Channel N is already in use" STATUSTEXT per refusal, to every link.
* ``MAV_CMD_SET_MESSAGE_INTERVAL``: whole milliseconds, capped at 0.8 of the loop rate (400 Hz
  asked -> 333 Hz), 3.5 % above the asked rate below the cap (200 -> 207 Hz measured;
  ``stream_rate_excess``); RC_CHANNELS is accepted, an id the board has no stream for is denied
  with "No ap_message for mavlink id (N)".  A reboot forgets the streams.
* Parameters (``params.py``): ArduSub 4.6's defaults, 1363 in the list, PARAM_VALUE of a read by
  name with index 65535, integers truncated; they persist across a reboot.  The list is sent
  at one parameter per main-loop pass (about 3.4 s) or what the line carries.
* ``MAV_CMD_REQUEST_MESSAGE`` (AUTOPILOT_VERSION: 4.6.0-dev; a stream message),
  ``MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES``, arming, reboot.
* Unrequested: the boot banner (STATUSTEXT burst), and on a new link a PARAM_VALUE, TIMESYNC,
  GPS_GLOBAL_ORIGIN and HOME_POSITION (``boot_messages``).  ArduSub sends its 1 Hz HEARTBEAT and
  nothing at once to a new peer (``answer_new_peer=True``: a HEARTBEAT right away, a test
  convenience).

Telemetry: ``HEARTBEAT`` (1 Hz, base_mode 81 disarmed, MANUAL), ``SERVO_OUTPUT_RAW``,
``RC_CHANNELS``, ``SYS_STATUS`` (12.6 V, battery_remaining 100, no current with the thrusters at
neutral), ``BATTERY_STATUS`` (battery current from a thruster current model: a callable
``current_model(pwm_us[16]) -> A`` or a ``(pwm_us, current_a)`` table applied to the thruster
outputs), ``ATTITUDE``, ``ATTITUDE_QUATERNION``, ``SCALED_PRESSURE`` (internal barometer) and
``SCALED_PRESSURE2`` (the external depth sensor, like a Bar30; ``depth_sensor=False`` reports
what SITL without one did, press_abs -57617 hPa), from a callable ``vehicle_state(t)`` that
returns a dict with ``euler`` [rad], ``rates`` [rad/s] and ``depth_m`` [m].  ``on_output(t,
pwm_us[16])`` is called at every output pass so a simulated vehicle feels the thrust when the
board outputs it.

Faults on demand: ``silence(True)`` (neither sends nor hears: a pulled cable), ``drop_rate``
(fraction of messages lost each way), ``reboot(downtime_s)`` (gone, then back: a TCP server
refuses connections meanwhile), ``drop_connections()`` (TCP connections reset, the board stays
up), ``inject(bytes)`` (line noise).

The package: ``board`` (:class:`ArduSubBoard`: main loop, links, dispatch, streams, faults),
``transports`` (UDP, TCP, pty), ``params`` (defaults, the float32 store, the list), ``servos``
(RC override, DO_SET_SERVO, passthrough), ``failsafes`` (GCS, pilot input).
``python -m liva_fsw.sim.ardusub`` runs a board for your own tools.
"""
from __future__ import annotations

from liva_fsw.sim.ardusub.board import ArduSubBoard, BoardLink, main
from liva_fsw.sim.ardusub.failsafes import Failsafes
from liva_fsw.sim.ardusub.params import ParamTable, default_params
from liva_fsw.sim.ardusub.servos import ServoChannels
from liva_fsw.sim.ardusub.transports import PtyTransport, TcpTransport, Transport, UdpTransport

__all__ = ["ArduSubBoard", "BoardLink", "main", "default_params", "ParamTable", "ServoChannels", "Failsafes",
           "Transport", "UdpTransport", "TcpTransport", "PtyTransport"]
