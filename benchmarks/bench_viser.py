"""Benchmark of the viser interface: screenshot latency through MCP, first screenshot of a
rollout, memory per worker, idle CPU of the browser.

Real robosuite (Lift), the real interface with Debian's Chromium, the baseline harness's tools
served by :class:`hevo.core.mcp.ToolBridge` over streamable HTTP, and the MCP SDK's client on
another thread; the rollout thread pumps the calls, as in a rollout process.

    .venv/bin/python benchmarks/bench_viser.py                  # 1280x720, 50k points
    .venv/bin/python benchmarks/bench_viser.py --shots 30 --ack-frames 1

Each measured screenshot follows a scene update (the target moves, or an execute refreshes the
point cloud), so the page has to draw a new frame before the picture. The machine's load average
is printed with the numbers: the 2 cores here are shared.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import threading
import time
from pathlib import Path
from typing import Any


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(q * (len(xs) - 1)))]


def _cpu_ticks(pids: list[int]) -> int:
    total = 0
    for p in pids:
        try:
            with open(f"/proc/{p}/stat") as f:
                parts = f.read().rsplit(")", 1)[1].split()
            total += int(parts[11]) + int(parts[12])
        except OSError:
            pass
    return total


def _session(controls: Any, width: int, height: int) -> Any:
    from hevo.core import AgentSession
    from hevo.core.harness import LoadedHarness

    root = Path(__file__).resolve().parents[1] / "harnesses" / "baseline"
    h = LoadedHarness(root)
    params = {**h.manifest.params, "screenshot_width": width, "screenshot_height": height}
    box = h.module.build_tools(controls, params)
    return AgentSession(toolbox=box, system_prompt=h.prompt, instruction=controls.instruction,
                        guide=dict(h.manifest.guide), max_turns=10_000, time_limit_s=3600,
                        seed=0)


class McpClient:
    """The SDK's client in one task on its own thread; ``call`` blocks while the caller pumps
    the bridge (the rollout thread executes the tools)."""

    def __init__(self, url: str) -> None:
        import concurrent.futures

        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self._ready: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._queue: asyncio.Queue[Any] | None = None
        self._task = asyncio.run_coroutine_threadsafe(self._main(url), self.loop)
        self._ready.result(60)

    async def _main(self, url: str) -> None:
        import mcp

        self._queue = asyncio.Queue()
        async with mcp.Client(url) as client:
            self._ready.set_result(None)
            while True:
                item = await self._queue.get()
                if item is None:
                    return
                name, args, fut = item
                try:
                    fut.set_result(await client.call_tool(name, args))
                except Exception as e:
                    fut.set_exception(e)

    def call(self, bridge: Any, name: str, args: dict[str, Any]) -> tuple[Any, float]:
        import concurrent.futures

        t = time.perf_counter()
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        assert self._queue is not None
        self.loop.call_soon_threadsafe(self._queue.put_nowait, (name, args, fut))
        while not fut.done():
            bridge.pump(0.005)
        return fut.result(), time.perf_counter() - t

    def close(self) -> None:
        assert self._queue is not None
        self.loop.call_soon_threadsafe(self._queue.put_nowait, None)
        self._task.result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--shots", type=int, default=20, help="measured screenshots per method")
    ap.add_argument("--ack-frames", type=int, default=1)
    ap.add_argument("--think-s", type=float, default=0.5,
                    help="pause before each update, as a model's turn leaves one")
    ap.add_argument("--capture", default="canvas", choices=["canvas", "page", "get_render"])
    ap.add_argument("--format", default="png", choices=["png", "jpeg"])
    ap.add_argument("--idle-s", type=float, default=10.0, help="idle CPU window")
    ap.add_argument("--get-render", type=int, default=5,
                    help="screenshots measured with capture=get_render (0: skip)")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()

    from hevo.core import Case, Pose
    from hevo.core.mcp import ToolBridge
    from hevo.plugins.interfaces import _browser
    from hevo.plugins.interfaces.camera import CameraInterface
    from hevo.plugins.interfaces.viser import ViserInterface
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    load0 = os.getloadavg()
    out: dict[str, Any] = {"width": args.width, "height": args.height, "format": args.format,
                           "ack_frames": args.ack_frames, "capture": args.capture,
                           "think_s": args.think_s}
    # perception renders big enough that the cloud holds the asked number of points
    control = CameraInterface.Config(cloud_width=480, cloud_height=360)
    cfg = ViserInterface.Config(width=args.width, height=args.height, points=args.points,
                                ack_frames=args.ack_frames, image_format=args.format,
                                capture=args.capture,
                                control=control)
    t_build = time.perf_counter()
    iface = ViserInterface(cfg)  # prewarm: server and browser start now
    sim = RobosuiteSimulator(RobosuiteSimulator.Config(tasks=("lift",)))
    scene = sim.open(Case(task="lift", seed=0))
    out["sim_open_s"] = round(time.perf_counter() - t_build, 2)

    def rollout_first(seed: int) -> tuple[Any, Any, Any, Any, float]:
        sc = scene if seed == 0 else sim.open(Case(task="lift", seed=seed))
        t = time.perf_counter()
        controls = iface.open(sc)
        session = _session(controls, args.width, args.height)
        bridge = ToolBridge(session)
        url = bridge.serve_http()
        client = McpClient(url)
        res, _ = client.call(bridge, "screenshot", {})
        assert not res.is_error, res
        return controls, session, bridge, client, time.perf_counter() - t

    controls, _, bridge, client, first = rollout_first(0)
    out["first_screenshot_cold_s"] = round(first, 2)
    out["first_screenshot_cold_since_build_s"] = round(time.perf_counter() - t_build, 2)
    xyz, _ = controls.point_cloud(args.points)
    out["points"] = len(xyz)

    # screenshot after a scene update, through MCP
    lat: list[float] = []
    lat_move: list[float] = []
    lat_exec: list[float] = []
    acks: list[float] = []
    caps: list[float] = []
    sizes: list[int] = []
    br = _browser.shared()
    pids = br.pids() if br is not None else []
    hz = os.sysconf("SC_CLK_TCK")
    cpu_browser = 0
    cpu_self = 0.0
    for i in range(args.shots):
        time.sleep(args.think_s)  # the model's turn: the previous picture's frames settle
        b0, s0 = _cpu_ticks(pids), time.process_time()
        if i % 4 == 3:
            res, _ = client.call(bridge, "execute", {})  # point cloud refreshed
        else:
            res, _ = client.call(bridge, "move_target",
                                 {"dx": 0.02 * (1 if (i // 2) % 2 else -1), "dy": 0.01})
        res, dt = client.call(bridge, "screenshot", {})
        assert not res.is_error, res.content[0].text
        img = [c for c in res.content if getattr(c, "type", "") == "image"]
        assert img, "no image content"
        sizes.append(len(img[0].data) * 3 // 4)
        lat.append(dt * 1000)
        (lat_exec if i % 4 == 3 else lat_move).append(dt * 1000)
        cpu_browser += _cpu_ticks(pids) - b0
        cpu_self += time.process_time() - s0
        t = controls.timings[-1]
        acks.append(t["ack_ms"])
        caps.append(t["capture_ms"])
    out["mcp_screenshot_ms"] = {"median": round(statistics.median(lat), 1),
                                "p90": round(_pct(lat, 0.9), 1), "min": round(min(lat), 1),
                                "max": round(max(lat), 1), "n": len(lat)}
    out["mcp_screenshot_after_move_ms_median"] = round(statistics.median(lat_move), 1)
    out["mcp_screenshot_after_execute_ms_median"] = (
        round(statistics.median(lat_exec), 1) if lat_exec else None)
    out["ack_ms_median"] = round(statistics.median(acks), 1)
    out["capture_ms_median"] = round(statistics.median(caps), 1)
    out["image_kb_median"] = round(statistics.median(sizes) / 1024, 1)
    # CPU spent per update + screenshot: what the latency would be bounded by on idle cores
    out["cpu_ms_per_screenshot"] = {
        "browser": round(1000 * cpu_browser / hz / args.shots, 1),
        "worker": round(1000 * cpu_self / args.shots, 1)}

    # no update in between: the floor of the method
    idle_lat = []
    for _ in range(5):
        _, dt = client.call(bridge, "screenshot", {})
        idle_lat.append(dt * 1000)
    out["mcp_screenshot_no_update_ms_median"] = round(statistics.median(idle_lat), 1)

    # a text tool round trip through the bridge, for scale
    txt = [client.call(bridge, "get_state", {})[1] * 1000 for _ in range(10)]
    out["mcp_text_tool_ms_median"] = round(statistics.median(txt), 2)

    # memory of the worker: this process plus the browser's processes
    mem = iface.memory_bytes()
    out["memory_mb"] = {"process": round(mem["process"] / 2**20), "browser":
                        round(mem["browser"] / 2**20),
                        "total": round((mem["process"] + mem["browser"]) / 2**20)}

    # idle CPU: what the page costs between screenshots
    c0, w0 = _cpu_ticks(pids), time.perf_counter()
    time.sleep(args.idle_s)
    c1, w1 = _cpu_ticks(pids), time.perf_counter()
    out["browser_idle_cpu_pct"] = round(100 * (c1 - c0) / hz / (w1 - w0), 1)

    client.close()
    bridge.stop()
    controls.close()

    # a later rollout in the same worker: browser and page are reused
    controls, _, bridge, client, first = rollout_first(1)
    out["first_screenshot_warm_s"] = round(first, 2)
    client.close()
    bridge.stop()
    controls.close()

    if args.get_render > 0:
        gr_iface = ViserInterface(cfg.model_copy(update={"capture": "get_render",
                                                         "prewarm": False}))
        sc = sim.open(Case(task="lift", seed=2))
        gc = gr_iface.open(sc)
        gc.screenshot()
        gl = []
        for i in range(args.get_render):
            p = gc.target()
            gc.set_target(Pose((p.pos[0] + 0.02 * (-1) ** i, p.pos[1], p.pos[2]), p.quat))
            t = time.perf_counter()
            gc.screenshot()
            gl.append((time.perf_counter() - t) * 1000)
        out["get_render_screenshot_ms_median"] = round(statistics.median(gl), 1)
        gc.close()
        gr_iface.close()

    out["restarts"] = iface.restarts
    iface.close()
    sim.close()
    load1 = os.getloadavg()
    out["loadavg_1min"] = [round(load0[0], 2), round(load1[0], 2)]
    out["cpus"] = os.cpu_count()
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
