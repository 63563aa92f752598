"""The byte pipe to the board: serial, UDP and TCP, none of which ever blocks the caller.

pymavlink's ``mavutil`` connections are not used for I/O: their TCP write path reconnects on
the calling thread and sleeps between tries (``write -> handle_disconnect -> reconnect ->
do_connect: time.sleep(reconnect_delay)``), two threads can reconnect the same socket at once
(``[Errno 106] Transport endpoint is already connected``), and they print to stdout.  Here:

* :meth:`Transport.write` may be called from any thread (the control thread, the service
  thread) and never blocks: the socket or port is non-blocking; what the kernel does not take
  now waits in a bounded buffer and goes out first (a stream never carries half a frame); a
  frame that does not fit that buffer, or any write while the link is down, is refused whole
  (``False``) and counted.
* Connecting and reconnecting happen only on the owner's I/O thread, in :meth:`poll`: one
  thread, one attempt at a time, a non-blocking ``connect`` awaited with ``select`` for at most
  ``connect_timeout_s``, retried with a short back-off (a restarting SITL listens again within
  milliseconds; a bench board coming back over USB re-enumerates in about a second).
* Nothing is printed; what happened is in :attr:`events` (for the link to log), the counters
  and :attr:`last_error`.

URLs (the ones ``mavutil.mavlink_connection`` takes): ``tcp:HOST:PORT`` (connect, reconnect),
``tcpin:HOST:PORT`` (listen, one peer at a time), ``udpout:HOST:PORT`` (send to it),
``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (listen, answer the last sender), ``udpbcast:HOST:PORT``
and a serial device path (``/dev/ttyACM0``; the baud rate is given separately).
"""
from __future__ import annotations

import errno
import os
import select
import socket
import threading
import time
from collections import deque

STREAM_BUFFER_BYTES = 8192        # bytes a TCP/serial link may hold back before it refuses frames
RETRY_S = (0.0, 0.05, 0.1, 0.2, 0.5)   # back-off between (re)connect attempts (then the last one)


def _split_host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"{url!r}: expected HOST:PORT")
    return host or "0.0.0.0", int(port)


class Transport:
    """A non-blocking byte pipe (see the module docstring).  ``poll``, ``read`` and ``flush``
    belong to the I/O thread; ``write`` to anyone."""

    kind = "?"
    stream = True                       # bytes (TCP, serial) or datagrams (UDP)

    def __init__(self, url: str):
        self.url = url
        self._lock = threading.Lock()
        self._pending = bytearray()     # stream links: bytes the kernel has not taken yet
        self.events: deque = deque(maxlen=64)   # ("up" | "down", monotonic time, detail)
        self.up = False
        self.last_error: str | None = None
        self.connects = 0
        self.disconnects = 0
        self.attempts = 0
        self.tx_refused = 0             # frames refused whole (down, or the buffer is full)
        self.tx_bytes = 0
        self.rx_bytes = 0

    # -- the I/O thread ----------------------------------------------------------------------
    def poll(self) -> None:
        """(Re)connect when due.  Never called by the control path."""

    def fileno(self) -> int | None:
        """What to wait on for reading (None while not connected)."""
        raise NotImplementedError

    def read(self) -> bytes:
        raise NotImplementedError

    def wants_write(self) -> bool:
        return bool(self._pending)

    def flush(self) -> None:
        """Push held-back bytes (stream links)."""
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        while self._pending:
            try:
                n = self._raw_write(bytes(self._pending))
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._lost_locked(f"write: {exc}")
                return
            if n <= 0:
                return
            self.tx_bytes += n
            del self._pending[:n]

    # -- any thread ------------------------------------------------------------------------
    def write(self, buf: bytes) -> bool:
        """Hand one frame to the link now; False (refused whole, counted) when the link is down
        or a stream link already holds back more than it may.  Never blocks."""
        with self._lock:
            if not self.up:
                self.tx_refused += 1
                return False
            if self.stream:
                if self._pending:
                    self._flush_locked()
                    if not self.up:
                        self.tx_refused += 1
                        return False
                if self._pending:
                    if len(self._pending) + len(buf) > STREAM_BUFFER_BYTES:
                        self.tx_refused += 1
                        return False
                    self._pending += buf
                    return True
                try:
                    n = self._raw_write(buf)
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError as exc:
                    self._lost_locked(f"write: {exc}")
                    self.tx_refused += 1
                    return False
                self.tx_bytes += max(n, 0)
                if n < len(buf):
                    self._pending += buf[max(n, 0):]
                return True
            try:
                n = self._raw_write(buf)
            except (BlockingIOError, InterruptedError):
                self.tx_refused += 1
                return False
            except OSError as exc:          # UDP: ICMP port unreachable (no board yet), no route
                self.last_error = f"write: {exc}"
                self.tx_refused += 1
                return False
            self.tx_bytes += n
            return True

    def _raw_write(self, buf: bytes) -> int:
        raise NotImplementedError

    # -- state -----------------------------------------------------------------------------
    def _went_up(self, detail: str) -> None:
        self.up = True
        self.connects += 1
        self.last_error = None
        self.events.append(("up", time.monotonic(), detail))

    def _lost_locked(self, why: str) -> None:
        """The connection is gone (EOF, reset, a vanished device): drop it and what it held."""
        if not self.up:
            return
        self.up = False
        self.disconnects += 1
        self.last_error = why
        self._pending.clear()
        self._drop_handle()
        self.events.append(("down", time.monotonic(), why))

    def _lost(self, why: str) -> None:
        with self._lock:
            self._lost_locked(why)

    def _drop_handle(self) -> None:
        pass

    def describe(self) -> str:
        return self.url

    def close(self) -> None:
        with self._lock:
            self.up = False
            self._pending.clear()
            self._drop_handle()


class _Reconnecting(Transport):
    """A link that may have to be (re)established: attempts on the I/O thread with back-off."""

    def __init__(self, url: str, connect_timeout_s: float = 1.0):
        super().__init__(url)
        self.connect_timeout_s = float(connect_timeout_s)
        self._next_try = 0.0
        self._fails = 0
        self._closed = False

    def poll(self) -> None:
        if self.up or self._closed or time.monotonic() < self._next_try:
            return
        self.attempts += 1
        err = self._try_connect()           # may wait up to connect_timeout_s (this thread only)
        if err is None:
            self._fails = 0
            return
        self.last_error = err
        self._next_try = time.monotonic() + RETRY_S[min(self._fails, len(RETRY_S) - 1)]
        self._fails += 1

    def _try_connect(self) -> str | None:
        raise NotImplementedError

    def close(self) -> None:
        self._closed = True
        super().close()


class TcpClient(_Reconnecting):
    """``tcp:HOST:PORT``: a TCP client that reconnects (ArduSub SITL serves SERIAL0 on 5760)."""

    kind = "tcp"

    def __init__(self, url: str, connect_timeout_s: float = 1.0):
        super().__init__(url, connect_timeout_s)
        self.addr = _split_host_port(url[4:], url)
        self.sock: socket.socket | None = None

    def _try_connect(self) -> str | None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        try:
            rc = s.connect_ex(self.addr)
            if rc not in (0, errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK):
                s.close()
                return f"connect {self.addr[0]}:{self.addr[1]}: {os.strerror(rc)}"
            if rc != 0:
                _, w, _ = select.select([], [s], [], self.connect_timeout_s)
                if not w:
                    s.close()
                    return f"connect {self.addr[0]}:{self.addr[1]}: no answer within {self.connect_timeout_s:g} s"
                rc = s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if rc != 0:
                    s.close()
                    return f"connect {self.addr[0]}:{self.addr[1]}: {os.strerror(rc)}"
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError as exc:
            s.close()
            return f"connect {self.addr[0]}:{self.addr[1]}: {exc}"
        with self._lock:
            if self._closed:
                s.close()
                return "closed"
            self.sock = s
            self._went_up(f"connected to {self.addr[0]}:{self.addr[1]}")
        return None

    def fileno(self):
        s = self.sock
        return s.fileno() if (s is not None and self.up) else None

    def read(self) -> bytes:
        s = self.sock
        if s is None or not self.up:
            return b""
        try:
            data = s.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            self._lost(f"read: {exc}")
            return b""
        if not data:
            self._lost("connection closed by the board (EOF)")
            return b""
        self.rx_bytes += len(data)
        return data

    def _raw_write(self, buf: bytes) -> int:
        s = self.sock
        if s is None:
            raise OSError(errno.ENOTCONN, "not connected")
        return s.send(buf)

    def _drop_handle(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
            self.sock = None


class TcpServer(Transport):
    """``tcpin:HOST:PORT``: listen, serve one peer at a time (the next once it has gone)."""

    kind = "tcpin"

    def __init__(self, url: str):
        super().__init__(url)
        host, port = _split_host_port(url[6:], url)
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind((host, port))
        self.listener.listen(1)
        self.listener.setblocking(False)
        self.sock: socket.socket | None = None

    def poll(self) -> None:
        if self.up:
            return
        try:
            s, addr = self.listener.accept()
        except (BlockingIOError, InterruptedError, OSError):
            return
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self.sock = s
            self._went_up(f"peer {addr[0]}:{addr[1]} connected")

    def fileno(self):
        if self.up and self.sock is not None:
            return self.sock.fileno()
        return self.listener.fileno()       # readable = a peer is waiting: poll() accepts it

    read = TcpClient.read
    _raw_write = TcpClient._raw_write
    _drop_handle = TcpClient._drop_handle

    def close(self) -> None:
        super().close()
        try:
            self.listener.close()
        except OSError:
            pass


class Udp(Transport):
    """``udpout:``/``udpbcast:`` (send to HOST:PORT) or ``udpin:``/``udp:`` (listen on
    HOST:PORT, answer whoever spoke last).  A datagram per frame; always "up" (UDP has no
    connection: the link's health is judged by what arrives)."""

    kind = "udp"
    stream = False

    def __init__(self, url: str):
        super().__init__(url)
        scheme, _, rest = url.partition(":")
        host, port = _split_host_port(rest, url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        if scheme in ("udpin", "udp"):
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
        else:
            if scheme == "udpbcast":
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            self.sock.bind(("0.0.0.0", 0))
            self.peer = (host, port)
        self.fixed_peer = self.peer is not None
        self._went_up(f"bound to {self.sock.getsockname()[0]}:{self.sock.getsockname()[1]}")

    def fileno(self):
        return self.sock.fileno()

    def read(self) -> bytes:
        out = bytearray()
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:          # ECONNREFUSED from an earlier send (no board yet)
                self.last_error = f"read: {exc}"
                break
            if not self.fixed_peer:
                self.peer = addr
            out += data
        self.rx_bytes += len(out)
        return bytes(out)

    def write(self, buf: bytes) -> bool:
        if self.peer is None:               # udpin before the board has spoken
            self.tx_refused += 1
            return False
        return super().write(buf)

    def _raw_write(self, buf: bytes) -> int:
        return self.sock.sendto(buf, self.peer)

    def close(self) -> None:
        super().close()
        try:
            self.sock.close()
        except OSError:
            pass


class Serial(_Reconnecting):
    """A serial device (pyserial, non-blocking both ways); reopened when it vanishes and comes
    back (a USB autopilot rebooting)."""

    kind = "serial"

    def __init__(self, url: str, baud: int):
        super().__init__(url, connect_timeout_s=0.0)
        self.baud = int(baud)
        self.ser = None
        err = self._try_connect()           # a wrong path is a configuration error: say so now
        if err is not None:
            raise OSError(err)

    def _try_connect(self) -> str | None:
        import serial
        try:
            ser = serial.Serial(self.url, self.baud, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            return f"open {self.url}: {exc}"
        os.set_blocking(ser.fileno(), False)     # reads and writes never wait (pyserial's own may)
        with self._lock:
            if self._closed:
                ser.close()
                return "closed"
            self.ser = ser
            self._went_up(f"opened {self.url} at {self.baud} baud")
        return None

    def fileno(self):
        ser = self.ser
        return ser.fileno() if (ser is not None and self.up) else None

    def read(self) -> bytes:
        ser = self.ser
        if ser is None or not self.up:
            return b""
        try:
            data = os.read(ser.fileno(), 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:              # EIO: the USB device went away
            self._lost(f"read: {exc}")
            return b""
        if not data:
            self._lost("device closed")
            return b""
        self.rx_bytes += len(data)
        return data

    def _raw_write(self, buf: bytes) -> int:
        ser = self.ser
        if ser is None:
            raise OSError(errno.ENODEV, "not open")
        return os.write(ser.fileno(), buf)

    def _drop_handle(self) -> None:
        if self.ser is not None:
            try:
                self.ser.close()
            except Exception:
                pass
            self.ser = None


def open_transport(url: str, baud: int, *, connect_timeout_s: float = 1.0) -> Transport:
    """The transport for ``url`` (see the module docstring); ValueError for a malformed URL,
    OSError for a serial device that cannot be opened."""
    if url.startswith("tcp:"):
        return TcpClient(url, connect_timeout_s)
    if url.startswith("tcpin:"):
        return TcpServer(url)
    if url.startswith(("udpin:", "udpout:", "udpbcast:", "udp:")):
        return Udp(url)
    return Serial(url, baud)
