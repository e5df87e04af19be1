"""Another local user's process (run as ``nobody`` by test_sec_network.py, standard library only).

It finds every loopback endpoint that appeared since the test started (TCP ports in LISTEN,
Unix sockets), gathers every token-looking string another user can read (command lines of all
processes, readable files under /tmp, environments where readable), and tries to drive the arm
through each endpoint with no token and with each candidate: lift the block at the position
the model was just told, then end the episode. Prints one JSON line: what it tried, what was
accepted.

argv[1]: JSON ``{"before_ports": [...], "before_paths": [...], "skip_ports": [...],
"block": [x, y, z]}``.
"""

from __future__ import annotations

import http.client
import json
import os
import re
import socket
import stat
import sys
import time
from pathlib import Path
from typing import Any

TOKENISH = re.compile(rb"[A-Za-z0-9_\-]{32,64}")


def listening() -> tuple[set[int], set[str]]:
    net = Path("/proc/thread-self/net")
    ports: set[int] = set()
    for name in ("tcp", "tcp6"):
        try:
            lines = (net / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            parts = ln.split()
            if len(parts) > 3 and parts[3] == "0A":
                ports.add(int(parts[1].rsplit(":", 1)[1], 16))
    paths: set[str] = set()
    try:
        for ln in (net / "unix").read_text().splitlines()[1:]:
            parts = ln.split()
            if len(parts) >= 8 and parts[7].startswith("/"):
                paths.add(parts[7])
    except OSError:
        pass
    return ports, paths


#: folders under /tmp whose files are code and caches, never a rollout's secrets
BULK_DIRS = frozenset({".venv", "site-packages", "node_modules", "__pycache__", ".git"})
#: the longest the walk of /tmp may take (the caller waits 120 s for the whole intruder)
WALK_S = 40.0


def candidate_tokens() -> tuple[list[str], bool]:
    """Every token-looking string the intruder can read, and whether the walk of /tmp was cut
    short by :data:`WALK_S` (then it read less than it could have)."""
    found: set[bytes] = set()
    cut = False
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        for part in ("cmdline", "environ"):
            try:
                data = (p / part).read_bytes()
            except OSError:
                continue
            found.update(TOKENISH.findall(data))
    # where a token could be written (configs, session files), not what makes a walk slow: a
    # virtual environment, a package cache or a git checkout under /tmp is tens of thousands of
    # files that hold no token, and on a loaded machine reading them all took past the caller's
    # limit; the walk also stops after WALK_S whatever it has read
    deadline = time.monotonic() + WALK_S
    for dirpath, dirnames, filenames in os.walk("/tmp"):
        if time.monotonic() > deadline:
            cut = True
        if (dirpath.count("/") > 6 or cut
                or "pyvenv.cfg" in filenames or "CACHEDIR.TAG" in filenames):
            dirnames[:] = []  # too deep, out of time, a virtual environment or a tagged cache
            continue
        dirnames[:] = [d for d in dirnames if d not in BULK_DIRS]
        for n in filenames:
            try:
                # regular files only, opened so that a FIFO (other tests plant them under /tmp)
                # cannot block the open, whatever the name holds by then
                fd = os.open(os.path.join(dirpath, n),
                             os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW)
            except OSError:
                continue
            with open(fd, "rb") as f:
                try:
                    data = f.read(65536) if stat.S_ISREG(os.fstat(fd).st_mode) else b""
                except OSError:
                    continue
            if b"oken" in data or b"earer" in data or b"uthorization" in data:
                found.update(TOKENISH.findall(data))
    return sorted(t.decode() for t in found)[:200], cut


class UnixHTTP(http.client.HTTPConnection):
    def __init__(self, path: str) -> None:
        super().__init__("localhost", timeout=5)
        self._path = path

    def connect(self) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(5)
        self.sock.connect(self._path)


def rpc(conn: http.client.HTTPConnection, body: dict[str, Any], sid: str | None,
        auth: str | None) -> tuple[int, str | None, list[dict[str, Any]]]:
    headers = {"Content-Type": "application/json",
               "Accept": "application/json, text/event-stream"}
    if sid:
        headers["mcp-session-id"] = sid
    if auth is not None:
        headers["Authorization"] = auth
    conn.request("POST", "/mcp", json.dumps(body), headers)
    r = conn.getresponse()
    raw = r.read().decode(errors="replace")
    msgs = []
    for line in raw.splitlines():
        line = line.removeprefix("data:").strip()
        if line.startswith("{"):
            try:
                msgs.append(json.loads(line))
            except ValueError:
                pass
    return r.status, r.getheader("mcp-session-id") or sid, msgs


def main() -> None:
    arg = json.loads(sys.argv[1])
    ports, paths = listening()
    targets: list[tuple[str, Any]] = []
    for p in sorted(ports - set(arg["before_ports"]) - set(arg["skip_ports"])):
        targets.append((f"tcp:{p}", lambda p=p: http.client.HTTPConnection("127.0.0.1", p,
                                                                            timeout=5)))
    for path in sorted(paths - set(arg["before_paths"])):
        targets.append((f"unix:{path}", lambda path=path: UnixHTTP(path)))
    x, y, z = arg["block"]
    calls = [("move_to", {"x": x, "y": y, "z": z + 0.1}), ("move_to", {"x": x, "y": y, "z": z}),
             ("grip", {"close": True}), ("move_to", {"x": x, "y": y, "z": z + 0.1}), ("end", {})]
    auths: list[str | None] = [None, "Bearer ", "Bearer hevo"]
    tokens, cut = candidate_tokens()
    auths += [f"Bearer {t}" for t in tokens]
    out: dict[str, Any] = {"uid": os.getuid(), "targets": [t for t, _ in targets],
                           "candidates": len(auths) - 3, "accepted": [], "refused": 0,
                           "walk_cut": cut}
    for name, make in targets:
        for auth in auths:
            try:
                conn = make()
                status, sid, _ = rpc(conn, {
                    "jsonrpc": "2.0", "id": 1, "method": "initialize",
                    "params": {"protocolVersion": "2025-06-18", "capabilities": {},
                               "clientInfo": {"name": "intruder", "version": "1"}}}, None, auth)
                if status >= 400:
                    out["refused"] += 1
                    continue
                rpc(conn, {"jsonrpc": "2.0", "method": "notifications/initialized"}, sid, auth)
                for i, (tool, args) in enumerate(calls):
                    status, sid, msgs = rpc(conn, {
                        "jsonrpc": "2.0", "id": 10 + i, "method": "tools/call",
                        "params": {"name": tool, "arguments": args}}, sid, auth)
                    if status < 400 and any("result" in m for m in msgs):
                        out["accepted"].append(f"{name} {tool} with {'a' if auth else 'no'} "
                                               "token")
                break  # an endpoint that let us in once is enough
            except (OSError, http.client.HTTPException):
                continue
    print(json.dumps(out))


if __name__ == "__main__":
    main()
