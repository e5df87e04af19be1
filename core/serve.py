"""``hevo serve``: the report page served locally, updating while a campaign runs.

The same page as ``hevo report --html`` (``core/html_report.py``), built from the run
directories on request instead of written to disk. The page polls ``api/version`` (a digest of
the journals' sizes and times and of the live views) once a second and, when it changes,
fetches ``api/state`` and re-renders: rollouts, rounds and decisions appear without a reload.
Rollouts and diffs load on demand as the static page's do, from routes instead of files.

Read-only: only GET and HEAD; nothing is written anywhere (thumbnails are made in memory). A
path in a URL is resolved and refused unless it is an image file inside its run directory.
Bound to 127.0.0.1 unless ``--host`` says otherwise; on loopback a request whose ``Host``
header names another host is refused (a web page elsewhere cannot read the report through
DNS rebinding). With ``hevo run --live`` the page links each running rollout's live view
(``core/live.py`` announcements in ``RUN_DIR/live/`` or a ``--live-dir``).
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections import OrderedDict
from collections.abc import Sequence
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote, urlsplit

from . import html_report as hr
from .errors import HevoError
from .events import RolloutFinished
from .runstate import RunState

_LOOPBACK = {"127.0.0.1", "localhost", "::1"}
CSP = ("default-src 'none'; script-src 'self' 'unsafe-inline'; style-src 'unsafe-inline'; "
       "img-src 'self' data:; connect-src 'self'; base-uri 'none'; form-action 'none'; "
       "frame-ancestors 'none'")


class ReportServer:
    """The state behind the routes, and the HTTP server itself (``start``/``close`` for tests,
    ``serve_forever`` for the CLI)."""

    def __init__(self, paths: Sequence[Path], host: str = "127.0.0.1", port: int = 8765,
                 live_dirs: Sequence[Path] = (), poll_ms: int = 1000) -> None:
        self.paths = [Path(p) for p in paths]
        self.live_dirs = [Path(d) for d in live_dirs]
        self.poll_ms = poll_ms
        self.runs = hr.discover_runs(self.paths)  # raises a HevoError naming the fix
        self._lock = threading.Lock()
        self._gits: dict[str, hr.GitReader] = {}
        self._cache: tuple[str, dict[str, Any],
                           list[dict[tuple[str, str], RolloutFinished]]] | None
        self._cache = None
        self._thumbs: OrderedDict[tuple[str, int], bytes] = OrderedDict()
        self._make_thumb = hr._thumbnailer()
        self.urls = hr.Urls(
            rollout="r/{run}/rollout/{label}/{slug}.js", commit="r/{run}/commit/{sha}.js",
            frame=lambda i, d, rel: f"r/{i}/file/{quote(rel)}",
            thumb=(lambda i, d, rel: f"r/{i}/thumb/{quote(rel)}") if self._make_thumb
            else (lambda i, d, rel: f"r/{i}/file/{quote(rel)}"))
        try:
            self.httpd = ThreadingHTTPServer((host, port), _handler(self))
        except OSError as e:
            raise HevoError(f"cannot listen on {host}:{port}: {e.strerror}; fix: pick another "
                            "--port (0 picks a free one)") from None
        self.httpd.daemon_threads = True
        self.host = host
        self.port = int(self.httpd.server_address[1])
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{'127.0.0.1' if h in ('0.0.0.0', '[::]') else h}:{self.port}/"

    # ------------------------------------------------------------------ state
    def version(self) -> str:
        """Changes whenever anything the page shows may have changed."""
        with self._lock:
            self.runs = hr.discover_runs(self.paths)  # a sweep's campaigns appear as they start
        h = hashlib.sha1()
        for d in self.runs:
            h.update(str(d).encode())
            for f in (d / "journal.jsonl",):
                try:
                    st = f.stat()
                    h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
                except OSError:
                    h.update(b"-")
            for ld in [*self.live_dirs, d / "live"]:
                if ld.is_dir():
                    for v in sorted(ld.glob("*.json")):
                        try:
                            h.update(f"{v.name}:{v.stat().st_mtime_ns}".encode())
                        except OSError:
                            continue
                        pid = v.stem
                        if pid.isdigit():
                            h.update(b"1" if hr._pid_alive(int(pid)) else b"0")
        return h.hexdigest()[:16]

    def state(self) -> dict[str, Any]:
        v = self.version()
        with self._lock:
            if self._cache is not None and self._cache[0] == v:
                return self._cache[1]
            model = hr.build_model(self.runs, self.urls, "serve", self._gits, self.live_dirs)
            model["version"] = v
            model["poll_ms"] = self.poll_ms
            events = [hr.rollout_events(RunState.load(d)) for d in self.runs]
            self._cache = (v, model, events)
            return model

    def _run(self, i: str) -> tuple[int, Path] | None:
        if not i.isdigit() or int(i) >= len(self.runs):
            return None
        return int(i), self.runs[int(i)]

    def rollout_js(self, i: str, label: str, slug: str) -> str | None:
        hit = self._run(i)
        if hit is None:
            return None
        idx, run_dir = hit
        self.state()
        assert self._cache is not None
        events = self._cache[2][idx] if idx < len(self._cache[2]) else {}
        ev = next((e for (lab, case), e in events.items()
                   if lab == label and hr.slug_of(str(case)) == slug), None)
        if hr.record_path(run_dir, label, slug) is None and not (
                hr._LABEL.match(label) and hr._SLUG.match(slug)):
            return None
        # no record (yet: the rollout runs) is an answer too, so the page's console stays clean
        p = hr.rollout_payload(run_dir, idx, label, slug, self.urls, ev)
        return hr.jsonp(f"rollout:{idx}:{label}:{slug}", p)

    def commit_js(self, i: str, sha: str) -> str | None:
        hit = self._run(i)
        if hit is None or not hr._SHA.match(sha):
            return None
        idx, run_dir = hit
        run = next((r for r in self.state()["runs"] if r["id"] == idx), None)
        node = next((n for n in (run or {}).get("nodes", []) if n["commit"] == sha), None)
        if run is None or node is None:
            return None  # only the campaign's own commits
        git = self._gits.get(hr._repo_key(run_dir)) or hr.GitReader(None)
        return hr.jsonp(f"commit:{idx}:{sha}", hr.commit_payload(git, sha, node["git_parent"]))

    def image(self, i: str, rel: str, thumb: bool) -> tuple[bytes, str] | None:
        hit = self._run(i)
        if hit is None or "\0" in rel:
            return None
        _, run_dir = hit
        path = hr._inside(run_dir, rel)
        if path is None or path.suffix.lower() not in hr._IMAGE_SUFFIXES:
            return None
        mime = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg",
                ".webp": "image/webp", ".gif": "image/gif"}[path.suffix.lower()]
        if not thumb or self._make_thumb is None:
            return path.read_bytes(), mime
        key = (str(path), path.stat().st_mtime_ns)
        with self._lock:
            data = self._thumbs.get(key)
            if data is not None:
                self._thumbs.move_to_end(key)
                return data, "image/jpeg"
        try:
            data = self._make_thumb(path, hr.THUMB_PX)
        except Exception:
            return path.read_bytes(), mime
        with self._lock:
            self._thumbs[key] = data
            while len(self._thumbs) > 4000:
                self._thumbs.popitem(last=False)
        return data, "image/jpeg"

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> ReportServer:
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="hevo-serve",
                                        daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.httpd.serve_forever()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        if self._thread is not None:
            self._thread.join(5)

    def allowed_host(self, host_header: str | None) -> bool:
        if self.host not in _LOOPBACK:
            return True  # the user chose to serve beyond loopback
        if not host_header:
            return False
        name = host_header.rsplit(":", 1)[0] if not host_header.endswith("]") else host_header
        return name.strip("[]").lower() in _LOOPBACK


def _handler(server: ReportServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "hevo"
        sys_version = ""

        def log_message(self, format: str, *args: Any) -> None:
            return  # quiet: the CLI prints the URL once

        def _send(self, status: int, body: bytes, ctype: str) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Referrer-Policy", "no-referrer")
            self.send_header("Content-Security-Policy", CSP)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def _not_found(self) -> None:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8")

        def do_HEAD(self) -> None:
            self.do_GET()

        def do_GET(self) -> None:
            if not server.allowed_host(self.headers.get("Host")):
                self._send(HTTPStatus.FORBIDDEN, b"unknown host\n", "text/plain; charset=utf-8")
                return
            path = urlsplit(self.path).path
            try:
                self._route(path)
            except (BrokenPipeError, ConnectionResetError):
                pass
            except HevoError as e:  # a journal this hevo cannot read: the page says why
                from .redact import redact

                self._send(HTTPStatus.INTERNAL_SERVER_ERROR, (redact(str(e)) + "\n").encode(),
                           "text/plain; charset=utf-8")

        def _route(self, path: str) -> None:
            if path in ("/", "/index.html"):
                body = hr.render_page(server.state(), "hevo serve").encode()
                self._send(HTTPStatus.OK, body, "text/html; charset=utf-8")
                return
            if path == "/api/version":
                self._send(HTTPStatus.OK, json.dumps({"version": server.version()}).encode(),
                           "application/json")
                return
            if path == "/api/state":
                self._send(HTTPStatus.OK, hr.script_json(server.state()).encode(),
                           "application/json")
                return
            parts = path.split("/")  # "", "r", i, what, ...
            if len(parts) >= 5 and parts[1] == "r":
                i, what = parts[2], parts[3]
                js: str | None = None
                if what == "rollout" and len(parts) == 6 and parts[5].endswith(".js"):
                    js = server.rollout_js(i, unquote(parts[4]), unquote(parts[5])[:-3])
                elif what == "commit" and len(parts) == 5 and parts[4].endswith(".js"):
                    js = server.commit_js(i, parts[4][:-3])
                elif what in ("file", "thumb"):
                    img = server.image(i, unquote("/".join(parts[4:])), what == "thumb")
                    if img is not None:
                        self._send(HTTPStatus.OK, img[0], img[1])
                        return
                if js is not None:
                    self._send(HTTPStatus.OK, js.encode(), "text/javascript; charset=utf-8")
                    return
            if self.command == "GET" or self.command == "HEAD":
                self._not_found()

        def _refuse(self) -> None:
            self._send(HTTPStatus.METHOD_NOT_ALLOWED, b"read-only\n", "text/plain; charset=utf-8")

        do_POST = do_PUT = do_DELETE = do_PATCH = _refuse

    return Handler


def serve(paths: Sequence[Path], host: str = "127.0.0.1", port: int = 8765,
          live_dirs: Sequence[Path] = (), on_ready: Any = None) -> None:
    """Serve until interrupted; ``on_ready(server)`` is called once it listens."""
    srv = ReportServer(paths, host, port, live_dirs)
    if on_ready is not None:
        on_ready(srv)
    try:
        srv.serve_forever()
    finally:
        srv.httpd.server_close()

