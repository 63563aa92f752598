"""VectorNav VN-100 AHRS over a serial port: the ``vn100`` attitude driver.

The serial port, the configuration transactions at start-up, the reader thread and the
reconnection after a lost device.  The protocol itself (framing, checksums, the parser, binary
layouts, command builders, replies, samples) is :mod:`liva_fsw.drivers.vn100_protocol`; the
documents cited (UM001, UM004) are listed there.
"""
from __future__ import annotations

import struct
import threading
import time
from collections import deque
from typing import Any

from liva_fsw.core.ports import AttitudeSample, AttitudeSource, Clock, DriverError
from liva_fsw.drivers.vn100_protocol import (
    ADOF_RATES, ADOR, ATTITUDE_HEADERS, BAUD_RATES, BINARY_YPR_RATE_ACCEL, FRAME_BYTES, IMU_RATE_HZ,
    REG_ADOF, REG_ADOR, REG_BAUD, REG_BINARY, REG_COMM, SERIAL_CHECKSUM, BinaryFrame, Reply, VnParser,
    cmd_read, cmd_write, reply_of, sample_from_frame,
)

# --------------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------------

class Vn100(AttitudeSource):
    """VN-100 AHRS on a serial port (registered as attitude driver ``vn100``).

    Options (``[drivers.attitude.options]`` of the daemon config, with ``name = "vn100"``):

    ``port``            serial device, e.g. ``/dev/ttyUSB0`` (required)
    ``baud``            the sensor's current baud rate (default 115200, the factory default)
    ``target_baud``     switch the sensor and the port to this rate at start-up (optional)
    ``output``          ``"ymr"`` (default), ``"qmr"`` or ``"binary"`` (group 1: TimeStartup,
                        Ypr, AngularRate, Accel)
    ``rate_hz``         output rate (ASCII: one of 1..200 Hz of register 7; binary: 800/divisor;
                        default 50).  Refused when the line cannot carry it (10 bits per byte).
    ``checksum``        ``"crc16"`` (default) or ``"8bit"``: the checksum of the sensor's ASCII
                        messages, set in register 30 (the 8-bit XOR misses ~4 % of double
                        digit errors, see tests/test_imu_fuzz.py; the CRC misses none of them)
    ``async_mode``      binary output AsyncMode: serial port 1, 2 or 3 = both (default 3)
    ``configure``       false: only listen, send nothing (a sensor configured beforehand)
    ``reply_timeout_s`` per command (default 0.5), ``retries`` per command (default 2)
    ``stale_after_s``   silence threshold for ``stats()["silent"]`` (default 0.1)
    ``autobaud``        if the sensor does not answer at ``baud`` (or ``target_baud``), try every
                        rate (default false)
    ``reconnect_s``     after a lost device, reopen and redo the handshake this often (0.5)

    Start-up (``open()``): async output off, baud change (read back at the new rate), checksum
    type, then output rate and type; each write's reply is checked against what was written.  A
    ``$VNERR`` reply or silence raises :class:`DriverError` naming the port, the command and the
    reply.  Then a reader thread parses the stream and keeps the newest sample.
    """

    def __init__(self, options: dict | None = None, *, clock: Clock = time.monotonic):
        super().__init__(options, clock=clock)
        s = self.option_section()
        self.port = s.string("port")                        # the serial device path (required)
        self.baud = s.choice("baud", 115200, choices=BAUD_RATES)
        self.initial_baud = self.baud
        self.autobaud = s.boolean("autobaud", False)
        self.reconnect_s = s.number("reconnect_s", 0.5, lo=0.01, hi=60.0)
        self.reconnects = 0
        self.target_baud = s.choice("target_baud", None, choices=BAUD_RATES)
        self.output = s.string("output", "ymr", choices=("ymr", "qmr", "binary"))
        self.checksum = s.string("checksum", "crc16", choices=tuple(SERIAL_CHECKSUM))
        self.async_mode = s.choice("async_mode", 3, choices=(1, 2, 3))
        self.configure = s.boolean("configure", True)
        rate = s.raw("rate_hz", 50)
        if self.output == "binary":
            if isinstance(rate, bool) or not isinstance(rate, (int, float)) or rate <= 0 or IMU_RATE_HZ % rate \
                    or rate > IMU_RATE_HZ:
                s.fail("rate_hz", rate, f"a binary output rate that divides {IMU_RATE_HZ} Hz (vn100 on {self.port})")
        elif rate not in ADOF_RATES:
            s.fail("rate_hz", rate, f"an ASCII output rate, one of {', '.join(map(str, ADOF_RATES))} Hz "
                                    f"(vn100 on {self.port})")
        self.rate_hz = rate
        line = self.target_baud or self.baud
        need = rate * FRAME_BYTES[self.output] * 10        # 8N1: 10 bits per byte
        if need > line and self.configure:
            fit = [b for b in BAUD_RATES if b >= need]
            s.fail("rate_hz", rate, f"vn100 on {self.port}: {self.output} at {rate} Hz needs {need:.0f} bit/s, more "
                                    f"than {line} baud carries; set target_baud >= {fit[0] if fit else '?'} "
                                    f"or lower rate_hz")
        self.reply_timeout_s = s.number("reply_timeout_s", 0.5, lo=0.01, hi=10.0)
        self.retries = s.integer("retries", 2, lo=0, hi=20)
        self.stale_after_s = s.number("stale_after_s", 0.1, lo=0.001, hi=10.0)
        self.binary_config = BINARY_YPR_RATE_ACCEL
        headers: list[bytes] = []      # ASCII output: no binary packet is expected, reject all
        if self.output == "binary":
            g, w = self.binary_config
            headers = [bytes([g]) + struct.pack("<%dH" % len(w), *w)]
        self.parser = VnParser(binary_headers=headers)
        self._ser = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._data_lock = threading.Lock()
        self._latest: AttitudeSample | None = None
        self._count = 0
        self._rx_times: deque[float] = deque(maxlen=4096)
        self.frames_other = 0       # checked frames that are not attitude samples
        self.malformed = 0          # checked attitude frames with bad contents
        self.device_errors: list[str] = []
        self.link_errors = 0
        self.last_link_error: str | None = None
        self.config_log: list[str] = []
        # optional hook called in the reader thread with every accepted sample, right after
        # latest() holds it (flight log, benchmark); it must be quick and must not raise
        self.on_sample = None

    # -- life cycle ----------------------------------------------------------------------
    def _open(self) -> None:
        self._connect()
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name=f"vn100:{self.port}", daemon=True)
        self._thread.start()

    def _connect(self) -> None:
        """Open the port and run the handshake (also used to reconnect after a lost device)."""
        import serial
        self.baud = self.initial_baud
        try:
            self._ser = serial.Serial(self.port, self.baud, timeout=0.02)
        except (serial.SerialException, OSError) as exc:
            raise DriverError(f"vn100: cannot open {self.port} at {self.baud} baud: {exc}") from None
        try:
            if self.configure:
                self._configure()
        except BaseException:
            self._ser.close()
            self._ser = None
            raise

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._ser is not None:
            try:
                self._ser.close()
            finally:
                self._ser = None

    # -- configuration handshake ---------------------------------------------------------
    def _transact(self, cmd: bytes, *, expect_op: str, reg: int, check=None, attempts=None) -> Reply:
        """Send ``cmd`` and wait for its reply; DriverError on $VNERR, mismatch or silence."""
        what = cmd.decode("ascii").strip()
        attempts = self.retries + 1 if attempts is None else attempts
        for _ in range(attempts):
            self._ser.reset_input_buffer()
            self._ser.write(cmd)
            self._ser.flush()
            deadline = time.monotonic() + self.reply_timeout_s
            while time.monotonic() < deadline:
                if self._stop.is_set() and threading.current_thread() is self._thread:
                    raise DriverError(f"vn100 on {self.port}: closed during the handshake")
                data = self._ser.read(max(1, self._ser.in_waiting))
                if not data:
                    continue
                for fr in self.parser.feed(data):
                    rep = reply_of(fr)
                    if rep is None:
                        continue
                    if rep.op == "ERR":
                        self.device_errors.append(rep.describe())
                        raise DriverError(f"vn100 on {self.port}: {what} refused: {rep.describe()}")
                    if rep.op == expect_op and rep.reg == reg:
                        if check is not None and not check(rep):
                            raise DriverError(f"vn100 on {self.port}: {what}: unexpected reply {rep.describe()}")
                        self.config_log.append(f"{what} -> {rep.describe()}")
                        return rep
        raise DriverError(f"vn100 on {self.port}: no reply to {what} within {self.reply_timeout_s:g} s "
                          f"x {attempts} (at {self._ser.baudrate} baud; is the sensor connected, powered "
                          f"and set to this baud rate?)")

    def _write_reg(self, reg: int, *values, attempts=None) -> Reply:
        want = [str(v) for v in values]

        def same(rep: Reply) -> bool:
            got = list(rep.values[:len(want)])
            if len(got) != len(want):
                return False
            for g, w in zip(got, want):
                try:
                    if int(g, 16 if reg in REG_BINARY else 10) != int(w, 16 if reg in REG_BINARY else 10):
                        return False
                except ValueError:
                    if g.strip().upper() != w.strip().upper():
                        return False
            return True

        return self._transact(cmd_write(reg, *values, checksum=self.checksum), expect_op="WRG",
                              reg=reg, check=same, attempts=attempts)

    def _read_reg(self, reg: int, attempts=None) -> Reply:
        return self._transact(cmd_read(reg, self.checksum), expect_op="RRG", reg=reg, attempts=attempts)

    def _configure(self) -> None:
        # 1. find the sensor and quiet its ASCII output (not required -- the parser separates
        #    replies from data -- but it shortens the handshake).  A sensor that was switched to
        #    target_baud by an earlier run and not power-cycled answers at target_baud, so that
        #    rate is tried next (then every rate with ``autobaud``).
        rates = [self.baud]
        if self.target_baud is not None:
            rates.append(self.target_baud)
        if self.autobaud:
            rates += [b for b in reversed(BAUD_RATES) if b not in rates]
        for k, rate in enumerate(rates):
            if rate != self._ser.baudrate:
                self._ser.baudrate = rate
            try:
                self._write_reg(REG_ADOR, ADOR["off"], attempts=None if k == 0 else 1)
                self.baud = rate
                break
            except DriverError as exc:
                if "no reply" not in str(exc) or k == len(rates) - 1:
                    if len(rates) > 1 and "no reply" in str(exc):
                        raise DriverError(f"{exc} (tried {', '.join(map(str, rates))} baud)") from None
                    raise
        # 2. baud rate.  UM004 §5.6 says both "the response for this command will be sent after
        #    the baud rate is changed" and "will send the response prior to changing the baud
        #    rate"; so the reply is looked for at the old rate, and the new rate is *confirmed*
        #    by reading register 5 back at the new rate.
        if self.target_baud is not None and self.target_baud != self.baud:
            cmd = cmd_write(REG_BAUD, self.target_baud, checksum=self.checksum)
            try:
                self._transact(cmd, expect_op="WRG", reg=REG_BAUD, attempts=1)
            except DriverError as exc:
                if "refused" in str(exc):
                    raise
            self._ser.baudrate = self.target_baud
            time.sleep(0.02)
            rep = self._read_reg(REG_BAUD)
            if not rep.values or rep.values[0].strip() != str(self.target_baud):
                raise DriverError(f"vn100 on {self.port}: baud rate read back {rep.describe()}, "
                                  f"expected {self.target_baud}")
            self.baud = self.target_baud
        # 3. checksum type of the sensor's output (register 30 field SerialChecksum).
        rep = self._read_reg(REG_COMM)
        vals = list(rep.values)
        if len(vals) != 7:
            raise DriverError(f"vn100 on {self.port}: register 30 reply {rep.describe()}: expected 7 fields")
        want = str(SERIAL_CHECKSUM[self.checksum])
        if vals[4].strip() != want:
            vals[4] = want
            self._write_reg(REG_COMM, *vals)
        # 4. output.  Binary outputs that someone else left on (all three in ASCII mode,
        #    registers 76 and 77 in binary mode) are switched off by a read-modify-write of
        #    AsyncMode; a firmware without binary output answers $VNERR,08, which is fine here.
        for reg in (REG_BINARY if self.output != "binary" else REG_BINARY[1:]):
            try:
                rep = self._read_reg(reg, attempts=1)
            except DriverError as exc:
                if "$VNERR" not in str(exc):
                    raise
                if self.device_errors:          # expected on such firmware: not a device error
                    self.device_errors.pop()
                break
            if rep.values and rep.values[0].strip() not in ("0", ""):
                self._write_reg(reg, 0, *[v.strip() for v in rep.values[1:]])
        if self.output == "binary":
            g, w = self.binary_config
            div = IMU_RATE_HZ // int(self.rate_hz)
            self._write_reg(REG_BINARY[0], self.async_mode, div, f"{g:02X}", *[f"{x:04X}" for x in w])
        else:
            self._write_reg(REG_ADOF, int(self.rate_hz))
            self._write_reg(REG_ADOR, ADOR[self.output])

    # -- reader thread -------------------------------------------------------------------
    def _reader(self) -> None:
        while not self._stop.is_set():
            ser = self._ser
            try:
                data = ser.read(1)
                if data and ser.in_waiting:
                    data += ser.read(ser.in_waiting)
            except Exception as exc:        # the device went away (USB unplugged, pty closed)
                self.link_errors += 1
                self.last_link_error = f"{type(exc).__name__}: {exc}"
                self._reconnect()
                continue
            if not data:
                continue
            t = self.clock()               # stamped at reception, then out of the loop's way
            self._stand_aside()
            self._handle(self.parser.feed(data), t)

    def _reconnect(self) -> None:
        """Reopen the port and redo the handshake every ``reconnect_s`` until it works (a
        power-cycled sensor is back at its saved settings).  Samples stop meanwhile, which
        ``stats()["silent"]`` reports."""
        try:
            self._ser.close()
        except Exception:
            pass
        while not self._stop.wait(self.reconnect_s):
            try:
                self._connect()
            except Exception as exc:
                self.last_link_error = f"reconnect: {exc}"
                continue
            self.reconnects += 1
            return

    def _handle(self, frames: list, t: float) -> None:
        for fr in frames:
            s = sample_from_frame(fr, t)
            if s is None:
                rep = reply_of(fr)
                if rep is not None:
                    if rep.op == "ERR":
                        self.device_errors.append(rep.describe())
                    self.frames_other += 1
                elif isinstance(fr, BinaryFrame) or fr.header in ATTITUDE_HEADERS:
                    self.malformed += 1     # checked, but not a usable attitude sample
                else:
                    self.frames_other += 1
                continue
            with self._data_lock:
                self._latest = s
                self._count += 1
                self._rx_times.append(t)
                count = self._count
            hook = self.on_sample
            if hook is not None:
                try:
                    hook(s, count)
                except Exception as exc:        # a broken hook must not stop the reader
                    self.last_link_error = f"on_sample hook: {type(exc).__name__}: {exc}"

    # -- contract ------------------------------------------------------------------------
    def latest(self) -> AttitudeSample | None:
        with self._data_lock:
            return self._latest

    def latest_with_count(self) -> tuple[AttitudeSample | None, int]:
        """The newest sample and how many samples have been accepted so far (for benchmarks)."""
        with self._data_lock:
            return self._latest, self._count

    def stats(self) -> dict[str, Any]:
        now = self.clock()
        with self._data_lock:
            latest, count = self._latest, self._count
            recent = [x for x in self._rx_times if now - x <= 1.0]
        if len(recent) >= 2 and recent[-1] > recent[0]:
            fps = (len(recent) - 1) / (recent[-1] - recent[0]) if now - recent[-1] < 1.0 else 0.0
        else:
            fps = 0.0
        age = None if latest is None else now - latest.t
        st = {"port": self.port, "baud": self.baud, "output": self.output,
              "samples": count, "frames_per_s": fps, "age_s": age,
              "silent": age is None or age > self.stale_after_s,
              "malformed": self.malformed, "frames_other": self.frames_other,
              "device_errors": len(self.device_errors), "link_errors": self.link_errors,
              "reconnects": self.reconnects,
              "last_link_error": self.last_link_error}
        st.update(self.parser.counters())
        return st


__all__ = ["Vn100"]
