"""The framed channel between trusted and untrusted processes: data only, bounded, validated."""

from __future__ import annotations

import json
import socket
import struct
import threading

import numpy as np
import pytest
from hevo.core.ipc import Channel, PeerTimeout, ProtocolError, pair


def _pair(max_bytes: int | None = None) -> tuple[Channel, Channel]:
    a, b = socket.socketpair()
    if max_bytes is None:
        return Channel(a), Channel(b)
    return Channel(a, max_bytes), Channel(b, max_bytes)


def test_bytes_arrays_and_nesting_round_trip() -> None:
    a, b = _pair()
    cloud = np.arange(30, dtype=np.float32).reshape(10, 3)
    msg = {"op": "x", "png": b"\x89PNG\x00\x01", "cloud": cloud,
           "nested": [{"k": b"", "v": np.uint8(7)}, None, True, 1.5]}
    a.send(msg)
    got = b.recv(timeout=5)
    assert got["png"] == msg["png"]
    assert got["cloud"].dtype == np.float32 and np.array_equal(got["cloud"], cloud)
    assert got["nested"] == [{"k": b"", "v": 7}, None, True, 1.5]


def test_objects_that_are_not_data_are_refused_on_send() -> None:
    a, _ = _pair()
    with pytest.raises(TypeError):
        a.send({"op": "x", "f": lambda: 1})
    with pytest.raises(TypeError):
        a.send({"op": "x", "arr": np.array([object()], dtype=object)})
    with pytest.raises(TypeError):  # reserved keys cannot be smuggled in
        a.send({"op": "x", "v": {"__b__": 0}})


def _raw(sock: socket.socket, head: bytes, blobs: list[bytes]) -> None:
    parts = [struct.pack(">II", len(head), len(blobs)), head]
    for blob in blobs:
        parts += [struct.pack(">Q", len(blob)), blob]
    sock.sendall(b"".join(parts))


@pytest.mark.parametrize("head, blobs", [
    (b"not json", []),
    (json.dumps(["op"]).encode(), []),                                 # not an object
    (json.dumps({"op": 3}).encode(), []),                              # op not a string
    (json.dumps({"op": "x", "b": {"__b__": 5}}).encode(), [b"ab"]),    # bad attachment index
    (json.dumps({"op": "x", "a": {"__nd__": ["object", [1], 0]}}).encode(), [b"12345678"]),
    (json.dumps({"op": "x", "a": {"__nd__": ["float64", [3], 0]}}).encode(), [b"1234"]),
    (json.dumps({"op": "x", "a": {"__nd__": ["float64", [-1], 0]}}).encode(), [b""]),
])
def test_malformed_frames_are_protocol_errors(head: bytes, blobs: list[bytes]) -> None:
    a, b = socket.socketpair()
    _raw(a, head, blobs)
    with pytest.raises(ProtocolError):
        Channel(b).recv(timeout=5)


def test_oversized_frames_are_refused_without_reading_them() -> None:
    a, _b = _pair(max_bytes=1024)
    with pytest.raises(ProtocolError):
        a.send({"op": "x", "blob": b"x" * 4096})
    raw_a, raw_b = socket.socketpair()
    raw_a.sendall(struct.pack(">II", 10 ** 9, 0))  # claims a 1 GB header
    with pytest.raises(ProtocolError, match="size bound"):
        Channel(raw_b, 1024).recv(timeout=5)
    raw_e, raw_f = socket.socketpair()  # an attachment that claims a terabyte
    raw_e.sendall(struct.pack(">II", 11, 1) + b'{"op":"x"} ' + struct.pack(">Q", 10 ** 12))
    with pytest.raises(ProtocolError, match="size bound"):
        Channel(raw_f, 1024).recv(timeout=5)


def test_a_silent_or_closed_peer_ends_the_wait() -> None:
    a, b = _pair()
    with pytest.raises(PeerTimeout):
        b.recv(timeout=0.05)
    a.close()
    with pytest.raises(ProtocolError):
        b.recv(timeout=5)


def test_pair_hands_out_an_inheritable_end_only() -> None:
    mine, theirs = pair()
    assert not mine.sock.get_inheritable() and theirs.get_inheritable()
    done = threading.Event()

    def echo() -> None:
        ch = Channel(theirs)
        ch.send(ch.recv(timeout=5))
        done.set()

    threading.Thread(target=echo, daemon=True).start()
    mine.send({"op": "ping", "n": 1})
    assert mine.recv(timeout=5) == {"op": "ping", "n": 1}
    assert done.wait(5)
