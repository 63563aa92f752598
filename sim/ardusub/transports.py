"""How the simulated board meets its companions: UDP on 127.0.0.1, TCP (a server, like ArduSub
SITL's SERIAL0 on port 5760), or a pty standing in for its serial port (a
:class:`~liva_fsw.sim.uart.SimUart` with the line rate modelled).  Each transport is one of the
board's MAVLink links (channels); a board may have several.

A transport gives the board's run loop ``filenos()`` to wait on, ``read(now)`` (bytes for the
MAVLink parser), ``write(data, now) -> bool``, ``pending_rx_deadline()`` (when paced input will
next be released, None when nothing waits), ``stream_ok(now)`` (room for a stream message now),
``connected`` (a peer is there to send to), ``new_peer`` (a new peer spoke or connected),
``url`` (what to give the driver), ``down()``/``up()`` (the board process gone and back: a TCP
server stops listening and drops its client) and ``close()``.
"""
from __future__ import annotations

import errno
import socket
import struct

from liva_fsw.sim.uart import SimUart


class Transport:
    """What the board's run loop needs from a transport (see the module docstring)."""

    url: str
    new_peer = False
    kind = "?"

    def fileno(self) -> int:
        raise NotImplementedError

    def filenos(self) -> list[int]:
        return [self.fileno()]

    @property
    def connected(self) -> bool:
        return True

    def flush(self, now: float) -> None:
        pass

    def down(self) -> None:
        """The board process is gone (a reboot, a kill): stop serving until :meth:`up`."""

    def up(self) -> None:
        """The board process is back."""

    def read(self, now: float) -> bytes:
        raise NotImplementedError

    def write(self, data: bytes, now: float) -> bool:
        raise NotImplementedError

    def pending_rx_deadline(self) -> float | None:
        return None

    def stream_ok(self, now: float) -> bool:
        """Room to send a stream message now (a busy line makes it wait for its next slot)."""
        return True

    def close(self) -> None:
        pass


class UdpTransport(Transport):
    """UDP on 127.0.0.1; answers whoever spoke last (like ArduPilot's udpin)."""

    kind = "udp"

    def __init__(self, port: int = 0, peer_port: int | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.peer = None
        self.new_peer = False
        self.url = f"udpout:127.0.0.1:{self.port}"
        if peer_port is not None:        # like SITL sending to a GCS on 127.0.0.1:14550
            self.peer = ("127.0.0.1", int(peer_port))
            self.url = f"udpin:127.0.0.1:{int(peer_port)}"

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self, now: float) -> bytes:
        out = b""
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return out
            if addr[0] != "127.0.0.1":
                continue
            if addr != self.peer:
                self.new_peer = True     # the board answers a new peer with a HEARTBEAT right away
            self.peer = addr
            out += data

    @property
    def connected(self) -> bool:
        return self.peer is not None

    def write(self, data: bytes, now: float) -> bool:
        if self.peer is None:
            return False
        try:
            self.sock.sendto(data, self.peer)
            return True
        except OSError:
            return False

    def close(self) -> None:
        self.sock.close()


class TcpTransport(Transport):
    """A TCP server on 127.0.0.1, like ArduSub SITL's SERIAL0 (``tcp:0``, port 5760): it serves
    one client at a time (another one waits in the listen backlog until the first has gone),
    a client that disconnects is replaced by the next one, and the streams a GCS asked for
    belong to the link, not to the connection (a reconnecting client gets them again).  A
    board that goes :meth:`down` (reboot, kill) closes the connection and the listening
    socket, so a client's reconnect attempts are refused until it is :meth:`up` again.  What
    the kernel does not take at once waits in a 16 KiB buffer (SITL's UART write buffer);
    a frame that does not fit is not sent."""

    kind = "tcp"
    TX_BUFFER_BYTES = 16384

    def __init__(self, port: int = 0, host: str = "127.0.0.1"):
        self.host = host
        self.listener: socket.socket | None = None
        self.port = int(port)
        self._listen()
        self.url = f"tcp:{host}:{self.port}"
        self.client: socket.socket | None = None
        self.peer = None
        self.new_peer = False
        self._tx = bytearray()
        self.accepts = 0                 # connections served
        self.disconnects = 0             # clients that went away (EOF, reset) or were dropped
        self.refused_while_down = 0

    def _listen(self) -> None:
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind((self.host, self.port))
        ls.listen(1)
        ls.setblocking(False)
        self.port = ls.getsockname()[1]
        self.listener = ls

    def fileno(self) -> int:
        return self.filenos()[0]

    def filenos(self) -> list[int]:
        if self.client is not None:
            return [self.client.fileno()]
        return [self.listener.fileno()] if self.listener is not None else []

    @property
    def connected(self) -> bool:
        return self.client is not None

    def _accept(self) -> None:
        if self.client is not None or self.listener is None:
            return
        try:
            c, addr = self.listener.accept()
        except (BlockingIOError, InterruptedError, OSError):
            return
        c.setblocking(False)
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client, self.peer = c, addr
        self.accepts += 1
        self.new_peer = True
        self._tx.clear()

    def _close_client(self, reset: bool = False) -> None:
        c, self.client, self.peer = self.client, None, None
        self._tx.clear()
        if c is None:
            return
        self.disconnects += 1
        try:
            if reset:                    # RST, as a vanished process or a network drop does
                c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            c.close()
        except OSError:
            pass

    def read(self, now: float) -> bytes:
        if self.client is None:
            self._accept()
            if self.client is None:
                return b""
        out = bytearray()
        while self.client is not None:
            try:
                data = self.client.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._close_client()
                break
            if not data:                 # the client closed: serve the next one
                self._close_client()
                break
            out += data
        return bytes(out)

    def flush(self, now: float) -> None:
        if self.client is None or not self._tx:
            return
        try:
            n = self.client.send(bytes(self._tx))
            del self._tx[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._close_client()

    def write(self, data: bytes, now: float) -> bool:
        if self.client is None:
            return False
        if self._tx:
            self.flush(now)
        if self._tx:
            if len(self._tx) + len(data) > self.TX_BUFFER_BYTES:
                return False
            self._tx += data
            return True
        try:
            n = self.client.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            if exc.errno not in (errno.EPIPE, errno.ECONNRESET):
                raise
            self._close_client()
            return False
        if n < len(data):
            self._tx += data[n:]
        return True

    def stream_ok(self, now: float) -> bool:
        return len(self._tx) < self.TX_BUFFER_BYTES // 2

    def drop(self) -> None:
        """A network drop: the client's connection is reset; the server keeps listening."""
        self._close_client(reset=True)

    def down(self) -> None:
        self._close_client(reset=True)
        if self.listener is not None:
            self.listener.close()
            self.listener = None

    def up(self) -> None:
        if self.listener is None:
            self._listen()

    def close(self) -> None:
        self._close_client()
        if self.listener is not None:
            self.listener.close()
            self.listener = None


class PtyTransport(Transport):
    """A pty standing in for the board's serial port, with the UART's byte rate modelled both
    ways: bytes are consumed and produced no faster than ``baud / 10`` bytes/s (8N1), and a
    frame that does not fit the UART's transmit buffer is not sent (ArduPilot checks the free
    space first), so a driver that sends more than the line carries sees its data back up."""

    kind = "pty"
    TX_BUFFER_BYTES = 1024

    def __init__(self, baud: int):
        self.uart = SimUart(int(baud), tx_buffer_bytes=self.TX_BUFFER_BYTES)
        self.baud = self.uart.baud
        self.device = self.uart.port
        self.url = self.device
        self.bytes_per_s = self.uart.bytes_per_s

    @property
    def tx_dropped(self) -> int:
        return self.uart.tx_refused

    @property
    def rx_pending(self) -> int:
        """Bytes from the driver that the modelled line has not delivered yet."""
        return self.uart.rx_pending

    def fileno(self) -> int:
        return self.uart.fileno()

    def read(self, now: float) -> bytes:
        # Pull what the kernel has, but release it to the parser no faster than the line rate.
        return self.uart.read_paced(now)

    def pending_rx_deadline(self):
        return self.uart.rx_deadline()

    def tx_space(self, now: float) -> int:
        """Free bytes in the UART transmit buffer (ArduPilot checks this before sending)."""
        return self.uart.tx_space(now)

    def stream_ok(self, now: float) -> bool:
        # like ArduPilot: a stream message waits for its next slot when the UART is busy
        return self.tx_space(now) >= self.TX_BUFFER_BYTES // 2

    def write(self, data: bytes, now: float) -> bool:
        return self.uart.write(data, now) > 0

    def close(self) -> None:
        self.uart.close()
