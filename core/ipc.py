"""Framed messages between a trusted process and an untrusted one, over a Unix socket.

The harness host and the agent host (untrusted) talk to the scene worker (trusted) through a
:class:`Channel` on a socketpair. A frame is a JSON header plus raw binary attachments; bytes and
numpy arrays travel as attachments and are rebuilt explicitly. Nothing is ever unpickled, so a
hostile peer can send only data, and every frame is bounded in size: a peer that breaks the
protocol gets a :class:`ProtocolError`, never code execution or unbounded memory.

What a frame carries is also made fit for everything hevo writes from it (records, the journal,
reports): every string (keys too) is valid Unicode (a lone surrogate, which JSON can escape but
UTF-8 cannot hold, becomes U+FFFD), ``NaN`` and the infinities become ``null``, and a value
nested deeper than :data:`MAX_DEPTH` is a :class:`ProtocolError` (a JSON reader refuses what is
too deep, so a record holding it could be written but never read back).
"""

from __future__ import annotations

import json
import socket
import struct
import time
from typing import Any

import numpy as np

from .redact import valid_text

#: the largest frame either side accepts (a 1280x720 PNG is ~1 MB; a 20k-point cloud ~0.5 MB)
MAX_FRAME_BYTES = 64 * 1024 * 1024
MAX_ATTACHMENTS = 256
#: the deepest nesting of a message's values (a record adds a few levels; readers stop near 200)
MAX_DEPTH = 64
_DTYPES = frozenset({"uint8", "int8", "int16", "uint16", "int32", "uint32", "int64", "float32",
                     "float64", "bool"})
_HEAD = struct.Struct(">II")  # header length, attachment count
_LEN = struct.Struct(">Q")


class ProtocolError(Exception):
    """The peer sent something that is not a valid frame, or went away."""


class PeerTimeout(ProtocolError):
    """No frame arrived before the deadline."""


def _encode(obj: Any, blobs: list[bytes]) -> Any:
    if isinstance(obj, bytes | bytearray | memoryview):
        blobs.append(bytes(obj))
        return {"__b__": len(blobs) - 1}
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in _DTYPES:
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        blobs.append(np.ascontiguousarray(obj).tobytes())
        return {"__nd__": [obj.dtype.name, list(obj.shape), len(blobs) - 1]}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        if "__b__" in obj or "__nd__" in obj:
            raise TypeError("reserved key in a message")
        return {str(k): _encode(v, blobs) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_encode(v, blobs) for v in obj]
    if obj is None or isinstance(obj, str | int | float | bool):
        return obj
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _no_constant(_name: str) -> None:
    return None  # NaN, Infinity, -Infinity: no JSON value, and no number a record can hold


def _decode(obj: Any, blobs: list[bytes], depth: int = 0) -> Any:
    if depth > MAX_DEPTH:
        raise ProtocolError(f"a value nested deeper than {MAX_DEPTH} levels")
    if isinstance(obj, str):
        return valid_text(obj)
    if isinstance(obj, dict):
        if "__b__" in obj:
            i = obj["__b__"]
            if len(obj) != 1 or not isinstance(i, int) or not 0 <= i < len(blobs):
                raise ProtocolError("bad bytes reference")
            return blobs[i]
        if "__nd__" in obj:
            spec = obj["__nd__"]
            if (len(obj) != 1 or not isinstance(spec, list) or len(spec) != 3
                    or spec[0] not in _DTYPES or not isinstance(spec[1], list)
                    or not all(isinstance(d, int) and d >= 0 for d in spec[1])
                    or not isinstance(spec[2], int) or not 0 <= spec[2] < len(blobs)):
                raise ProtocolError("bad array reference")
            dtype = np.dtype(spec[0])
            data = blobs[spec[2]]
            count = int(np.prod(spec[1])) if spec[1] else 1
            if count * dtype.itemsize != len(data):
                raise ProtocolError("array size does not match its shape")
            return np.frombuffer(data, dtype=dtype).reshape(spec[1]).copy()
        return {valid_text(k): _decode(v, blobs, depth + 1) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v, blobs, depth + 1) for v in obj]
    return obj


class Channel:
    """One end of a framed, bounded message channel on a connected stream socket."""

    def __init__(self, sock: socket.socket, max_bytes: int = MAX_FRAME_BYTES) -> None:
        self.sock = sock
        self.max_bytes = max_bytes
        self.sent = 0
        self.received = 0

    @classmethod
    def from_fd(cls, fd: int) -> Channel:
        return cls(socket.socket(fileno=fd))

    def send(self, msg: dict[str, Any]) -> None:
        blobs: list[bytes] = []
        head = json.dumps(_encode(msg, blobs), separators=(",", ":")).encode()
        size = len(head) + sum(len(b) for b in blobs)
        if size > self.max_bytes or len(blobs) > MAX_ATTACHMENTS:
            raise ProtocolError(f"message of {size} bytes over the {self.max_bytes}-byte bound")
        parts = [_HEAD.pack(len(head), len(blobs)), head]
        for b in blobs:
            parts += [_LEN.pack(len(b)), b]
        try:
            self.sock.sendall(b"".join(parts))
        except OSError as e:
            raise ProtocolError(f"peer went away: {e}") from e
        self.sent += 1

    def _read(self, n: int, deadline: float | None) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise PeerTimeout("no answer before the deadline")
                self.sock.settimeout(left)
            else:
                self.sock.settimeout(None)
            try:
                chunk = self.sock.recv(min(n - len(buf), 1 << 20))
            except TimeoutError:
                raise PeerTimeout("no answer before the deadline") from None
            except OSError as e:
                raise ProtocolError(f"peer went away: {e}") from e
            if not chunk:
                raise ProtocolError("peer closed the channel")
            buf += chunk
        return bytes(buf)

    def recv(self, timeout: float | None = None) -> dict[str, Any]:
        """The next message. Raises :class:`PeerTimeout` after ``timeout`` seconds without one,
        :class:`ProtocolError` on a malformed or oversized frame or a closed peer."""
        deadline = None if timeout is None else time.monotonic() + timeout
        hlen, count = _HEAD.unpack(self._read(_HEAD.size, deadline))
        if hlen > self.max_bytes or count > MAX_ATTACHMENTS:
            raise ProtocolError("frame over the size bound")
        total = hlen
        try:
            head = json.loads(self._read(hlen, deadline), parse_constant=_no_constant)
        except ValueError as e:
            raise ProtocolError(f"frame header is not JSON: {e}") from None
        except RecursionError:
            raise ProtocolError(f"a value nested deeper than {MAX_DEPTH} levels") from None
        blobs = []
        for _ in range(count):
            (blen,) = _LEN.unpack(self._read(_LEN.size, deadline))
            total += blen
            if total > self.max_bytes:
                raise ProtocolError("frame over the size bound")
            blobs.append(self._read(blen, deadline))
        msg = _decode(head, blobs)
        if not isinstance(msg, dict) or not isinstance(msg.get("op"), str):
            raise ProtocolError("a message is an object with a string 'op'")
        self.received += 1
        return msg

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


def pair() -> tuple[Channel, socket.socket]:
    """A connected pair: the trusted side's :class:`Channel` and the socket to hand (as an
    inherited fd) to the child process."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    a.set_inheritable(False)
    b.set_inheritable(True)
    return Channel(a), b
