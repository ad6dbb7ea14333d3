"""The port to the autopilot: connection strings, byte transports, reopening with backoff.

Connection strings (the pymavlink forms):
    /dev/ttyTHS0,921600    serial via pyserial (DEVICE,BAUD; a colon form is refused:
                           pymavlink would read it as a network address)
    udpout:HOST:PORT       send to HOST:PORT from an ephemeral port, read the replies
    udpin:HOST:PORT        listen on HOST:PORT only; reply to every peer heard from
    tcp:HOST:PORT          TCP client

Why our own transports rather than ``mavutil.mavlink_connection``: its port
classes print to stdout, swallow write errors, sleep inside constructors and
switch the dialect module globally on the first byte received. We keep
pymavlink for what it is good at -- encoding and decoding, signing
(``codec.py``) -- and own the sockets, so an I/O error is counted, the port
reopened with backoff, and no thread ever dies.

A transport has read(timeout_s) -> bytes, write(buf) and close(); its errors raise OSError.
"""

from __future__ import annotations

import errno
import select
import socket
import threading
from typing import Callable

from ..errors import LinkError
from .status import Counters

__all__ = ["parse_url", "open_transport", "Connection"]

_BACKOFF_FIRST_S = 0.1
_BACKOFF_MAX_S = 1.0         # reopening a port costs nothing; the autopilot is back within 1 s of it


def parse_url(url: str) -> tuple[str, str, int]:
    """Split a connection string into (kind, host_or_device, port_or_baud).

    kind is 'serial', 'udpin', 'udpout' or 'tcp'. Raises LinkError naming
    the string and the accepted forms.
    """
    forms = "DEVICE,BAUD (serial), udpout:HOST:PORT, udpin:HOST:PORT or tcp:HOST:PORT"
    text = url.strip()
    for kind in ("udpin", "udpout", "tcp"):
        if text.startswith(kind + ":"):
            host, sep, port = text[len(kind) + 1:].rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise LinkError(f"link url '{url}': expected {kind}:HOST:PORT")
            return kind, host, int(port)
    if ":" in text:
        raise LinkError(f"link url '{url}' is not understood: use {forms} "
                        "(serial ports take a comma before the baud rate, not a colon)")
    device, sep, baud = text.partition(",")
    if not device:
        raise LinkError(f"link url '{url}': expected {forms}")
    if sep and (not baud.isdigit() or int(baud) <= 0):
        raise LinkError(f"link url '{url}': baud rate '{baud}' must be a positive integer")
    return "serial", device, int(baud) if sep else 115200


class _SerialTransport:
    def __init__(self, device: str, baud: int):
        import serial  # pyserial; imported here so network-only users need not have it
        self._serial_mod = serial
        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=0.5,
                                      dsrdtr=False, rtscts=False, xonxoff=False)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise OSError(errno.EIO, f"cannot open serial port {device} at {baud} baud: {exc}") from exc

    def read(self, timeout_s: float) -> bytes:
        try:
            ready, _, _ = select.select([self.port.fileno()], [], [], timeout_s)
            if not ready:
                return b""
            data = self.port.read(max(1, self.port.in_waiting))
        except self._serial_mod.SerialException as exc:
            raise OSError(errno.EIO, str(exc)) from exc
        return data

    def write(self, buf: bytes) -> None:
        try:
            self.port.write(buf)
        except (self._serial_mod.SerialException, self._serial_mod.SerialTimeoutException) as exc:
            raise OSError(errno.EIO, str(exc)) from exc

    def close(self) -> None:
        try:
            self.port.close()
        except Exception:  # closing a dead port must not raise
            pass


class _UdpTransport:
    """udpin binds exactly HOST:PORT; udpout binds nothing (ephemeral port)."""

    def __init__(self, host: str, port: int, listen: bool):
        self.listen = listen
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.peers: list[tuple[str, int]] = []
        try:
            if listen:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.sock.bind((host, port))
            else:
                self.peers = [(socket.gethostbyname(host), port)]
                # connected: the kernel delivers only the peer's datagrams, and the socket is
                # bound to the route's address, not to every interface (no open port to others)
                self.sock.connect(self.peers[0])
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)

    def read(self, timeout_s: float) -> bytes:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            return b""
        try:
            data, addr = self.sock.recvfrom(65535)
        except OSError as exc:
            # ECONNREFUSED: an ICMP port-unreachable for an earlier send; the peer is not up yet.
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return b""
            raise
        if self.listen and addr not in self.peers:
            self.peers.append(addr)
        return data

    def write(self, buf: bytes) -> None:
        for addr in self.peers:
            try:
                self.sock.sendto(buf, addr)
            except OSError as exc:
                if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.EWOULDBLOCK):
                    raise

    def close(self) -> None:
        self.sock.close()


class _TcpTransport:
    def __init__(self, host: str, port: int):
        self.sock = socket.create_connection((host, port), timeout=2.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(0.5)

    def read(self, timeout_s: float) -> bytes:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            return b""
        data = self.sock.recv(4096)
        if not data:
            raise OSError(errno.ECONNRESET, "TCP peer closed the connection")
        return data

    def write(self, buf: bytes) -> None:
        self.sock.sendall(buf)

    def close(self) -> None:
        self.sock.close()


def open_transport(url: str):
    """Open the byte transport for a connection string. Raises LinkError (bad
    string) or OSError (the port or socket could not be opened)."""
    kind, where, num = parse_url(url)
    if kind == "serial":
        return _SerialTransport(where, num)
    if kind == "tcp":
        return _TcpTransport(where, num)
    return _UdpTransport(where, num, listen=(kind == "udpin"))


class Connection:
    """The link's port: opened from its connection string, and after a read error closed and
    reopened with backoff by the receive loop. ``lock`` is held around every write, so packets
    leave in the order their sequence numbers were given."""

    def __init__(self, url: str, counters: Counters):
        self.url = url
        kind, _, _ = parse_url(url)   # refuse a bad string before anything opens
        self.kind = kind
        self.datagram = kind in ("udpin", "udpout")   # one read = one whole datagram
        self.lock = threading.Lock()
        self.transport = None          # None while closed or being reopened
        self._counters = counters

    def open(self, retry: bool) -> None:
        """Open the port. With ``retry`` a failure is only noted (the receive loop retries);
        without it, it raises LinkError naming the url."""
        try:
            self.transport = open_transport(self.url)
        except OSError as exc:
            if not retry:
                raise LinkError(f"link url '{self.url}' cannot be opened: {exc.strerror or exc}") from exc
            self._counters.note_error("open", exc)

    def close(self) -> None:
        with self.lock:
            if self.transport is not None:
                self.transport.close()
                self.transport = None

    def write(self, pack: Callable[[], bytes]) -> bytes | None:
        """Write the packet ``pack()`` makes, packed under ``lock``. Returns the bytes written,
        or None when the port is closed or the write failed (counted, never raised); what
        ``pack`` raises passes through."""
        with self.lock:
            buf = pack()
            transport = self.transport
            if transport is None:
                self._counters.count("send_errors")
                return None
            try:
                transport.write(buf)
            except OSError as exc:
                self._counters.count("send_errors")
                self._counters.note_error("write", exc)
                return None
            self._counters.count("tx")
            self._counters.count("tx_bytes", len(buf))
        return buf

    def receive_loop(self, stop: threading.Event, on_bytes: Callable[[bytes, bool], None],
                     on_reopen: Callable[[], None]) -> None:
        """Until ``stop``: hand each read to ``on_bytes(data, datagram)``; after a read error
        close the port and reopen it with backoff, calling ``on_reopen()`` before its first read."""
        backoff = _BACKOFF_FIRST_S
        while not stop.is_set():
            transport = self.transport
            if transport is None:
                if stop.wait(backoff):
                    return
                try:
                    new = open_transport(self.url)
                except (OSError, LinkError) as exc:
                    self._counters.note_error("reopen", exc)
                    backoff = min(backoff * 2, _BACKOFF_MAX_S)
                    continue
                with self.lock:
                    self.transport = new
                on_reopen()
                self._counters.count("reconnects")
                backoff = _BACKOFF_FIRST_S
                continue
            try:
                data = transport.read(0.05)
            except OSError as exc:
                self._counters.count("port_errors")
                self._counters.note_error("read", exc)
                with self.lock:
                    if self.transport is transport:
                        transport.close()
                        self.transport = None
                continue
            on_bytes(data, self.datagram)
