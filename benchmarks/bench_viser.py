"""Benchmark of the viser interface, the new path against the old in the same run: screenshot
latency through MCP after a target move and after an execute, and memory per concurrent rollout
with 8 rollouts on one host.

Real robosuite (Lift), the real interface with Debian's Chromium, the baseline harness's tools
served by :class:`hevo.core.mcp.ToolBridge` over streamable HTTP, and the MCP SDK's client on
another thread; the rollout thread pumps the calls, as in a rollout process.

    .venv/bin/python benchmarks/bench_viser.py --json /tmp/viser.json          # latency
    .venv/bin/python benchmarks/bench_viser.py --memory-rollouts 8 --shots 0   # memory, 8 rollouts
    .venv/bin/python benchmarks/bench_viser.py --shots 0 --baseline-rev '' --stages 12  # where it goes

**Old path**: the interface as it was at ``--baseline-rev`` (its ``plugins/interfaces`` files,
read from git into a scratch package and imported beside the new one: a Chromium of its own,
viser's render loop, every depth camera's points). Both run in this process, each on its own
robosuite environment, their calls interleaved so that the machine's load (2 shared cores) falls
on both alike; compare the ratios, and read the load average printed with them.

Each measured screenshot follows a scene update, as a model's turn leaves it: a pause
(``--think-s``), the update (a target move, or an ``execute`` that refreshes the point cloud),
then at once the screenshot. ``..._after_execute_think`` puts the pause between the execute and
the screenshot instead (a model reads the execute's result before it asks for a picture).

Memory (``--memory-rollouts N``): N worker processes, each a robosuite environment and the
interface with a rollout open (pictures taken), all at once on this host; each process's PSS
(``/proc/PID/smaps_rollup``: private pages plus its share of shared ones) plus the browser's
(the host's service: its Playwright and Chromium, all N pages), divided by N. Each worker is
measured resting (``--rest-s`` after its last call, as between a model's calls); its PSS right
after the last call is reported beside it (``worker_pss_mb_right_after_a_call_median``).
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OLD_FILES = ("__init__.py", "_browser.py", "_browser_host.py", "_geometry.py", "_viser_scene.py",
             "camera.py", "viser.py")


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(q * (len(xs) - 1)))]


def _med(xs: list[float]) -> float | None:
    return round(statistics.median(xs), 1) if xs else None


def _pss(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _kind(pid: int) -> str:
    """What a process of the browser service is: Chromium's ``--type=`` (renderer, gpu-process,
    utility...), ``chromium`` for its browser process, else ``node`` or ``python`` (the
    service's Playwright driver and the service itself)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            # Chromium rewrites its children's command lines into one space-separated string
            argv = f.read().decode(errors="replace").replace("\0", " ").split()
    except OSError:
        return "gone"
    for a in argv:
        if a.startswith("--type="):
            return a.removeprefix("--type=")
    exe = argv[0].rsplit("/", 1)[-1]
    return "chromium" if "chrom" in exe else ("node" if "node" in exe else exe or "?")


_OLD: dict[str, Path] = {}


def old_interface_module(rev: str) -> Any:
    """``hevo.plugins.interfaces`` as it was at ``rev``, importable as ``hevo_old_viser`` (its
    folder is put on ``sys.path``; :data:`_OLD` remembers it for worker processes)."""
    if rev not in _OLD:
        pkg = Path(tempfile.mkdtemp(prefix="hevo-old-viser-")) / "hevo_old_viser"
        pkg.mkdir()
        for name in OLD_FILES:
            got = subprocess.run(["git", "-C", str(ROOT), "show",
                                  f"{rev}:plugins/interfaces/{name}"], capture_output=True)
            if got.returncode == 0:  # a file the revision lacks is not needed by it
                (pkg / name).write_bytes(got.stdout)
        _OLD[rev] = pkg.parent
        sys.path.insert(0, str(pkg.parent))
    return importlib.import_module("hevo_old_viser.viser")


def _session(controls: Any, width: int, height: int) -> Any:
    from hevo.core import AgentSession
    from hevo.core.harness import LoadedHarness

    h = LoadedHarness(ROOT / "harnesses" / "baseline")
    params = {**h.manifest.params, "screenshot_width": width, "screenshot_height": height}
    box = h.module.build_tools(controls, params)
    return AgentSession(toolbox=box, system_prompt=h.prompt, instruction=controls.instruction,
                        guide=dict(h.manifest.guide), max_turns=10_000, time_limit_s=3600,
                        seed=0)


class McpClient:
    """The SDK's client in one task on its own thread; ``call`` blocks while the caller pumps
    the bridge (the rollout thread executes the tools)."""

    def __init__(self, url: str, token: str) -> None:
        import concurrent.futures

        self.token = token
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self._ready: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._queue: asyncio.Queue[Any] | None = None
        self._task = asyncio.run_coroutine_threadsafe(self._main(url), self.loop)
        self._ready.result(120)

    async def _main(self, url: str) -> None:
        import mcp
        from mcp.client.streamable_http import create_mcp_http_client, streamable_http_client

        self._queue = asyncio.Queue()
        http = create_mcp_http_client(headers={"Authorization": f"Bearer {self.token}"})
        async with mcp.Client(streamable_http_client(url, http_client=http)) as client:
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


class Arm:
    """One interface (old or new) with a rollout open on its own robosuite environment, its
    baseline tools served over MCP."""

    def __init__(self, name: str, iface: Any, sim: Any, case: Any, width: int, height: int
                 ) -> None:
        from hevo.core.mcp import ToolBridge

        self.name = name
        self.iface = iface
        self.sim = sim
        t = time.perf_counter()
        self.controls = iface.open(sim.open(case))
        self.bridge = ToolBridge(_session(self.controls, width, height))
        self.client = McpClient(self.bridge.serve_http(), self.bridge.token)
        self.call("screenshot", {})
        self.first_s = time.perf_counter() - t
        self.move: list[float] = []
        self.execute: list[float] = []
        self.execute_think: list[float] = []
        self.execute_calls: list[float] = []  # the execute calls themselves
        self.sizes: list[int] = []
        self.sign = 1.0

    def call(self, name: str, args: dict[str, Any]) -> tuple[Any, float]:
        res, dt = self.client.call(self.bridge, name, args)
        if res.is_error:
            raise RuntimeError(f"{self.name} {name}: {res.content[0].text}")
        return res, dt * 1000

    def shot(self, into: list[float]) -> None:
        res, ms = self.call("screenshot", {})
        img = [c for c in res.content if getattr(c, "type", "") == "image"]
        assert img, "no image content"
        self.sizes.append(len(img[0].data) * 3 // 4)
        into.append(ms)

    def step(self, kind: str, think_s: float) -> None:
        if kind == "move":
            time.sleep(think_s)
            self.sign = -self.sign
            self.call("move_target", {"dx": 0.02 * self.sign, "dy": 0.01})
            self.shot(self.move)
        elif kind == "execute":
            time.sleep(think_s)
            self.call("move_target", {"dx": 0.02 * self.sign, "dz": -0.01})
            self.execute_calls.append(self.call("execute", {})[1])
            self.shot(self.execute)
        else:  # execute, the model's turn, then the picture
            self.call("move_target", {"dx": -0.02 * self.sign, "dz": 0.01})
            self.execute_calls.append(self.call("execute", {})[1])
            time.sleep(think_s)
            self.shot(self.execute_think)

    def close(self) -> None:
        self.client.close()
        self.bridge.stop()
        self.controls.close()
        self.iface.close()
        self.sim.close()

    def summary(self) -> dict[str, Any]:
        return {"mcp_screenshot_after_move_ms_median": _med(self.move),
                "mcp_screenshot_after_move_ms_p90": round(_pct(self.move, 0.9), 1)
                if self.move else None,
                "mcp_screenshot_after_execute_ms_median": _med(self.execute),
                "mcp_screenshot_after_execute_think_ms_median": _med(self.execute_think),
                # the execute call itself: the new path renders the cloud's frames in it
                "mcp_execute_ms_median": _med(self.execute_calls),
                "first_screenshot_s": round(self.first_s, 2),
                "image_kb_median": round(statistics.median(self.sizes) / 1024, 1)
                if self.sizes else None, "n_move": len(self.move),
                "n_execute": len(self.execute)}


def latency(args: argparse.Namespace, out: dict[str, Any]) -> None:
    from hevo.core import Case
    from hevo.plugins.interfaces.camera import CameraInterface
    from hevo.plugins.interfaces.viser import ViserInterface
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    def sim() -> Any:
        return RobosuiteSimulator(RobosuiteSimulator.Config(tasks=("lift",)))

    case = Case(task="lift", seed=0)
    arms: list[Arm] = []
    new_cfg = ViserInterface.Config(width=args.width, height=args.height, points=args.points,
                                    image_format=args.format)
    arms.append(Arm("new", ViserInterface(new_cfg), sim(), case, args.width, args.height))
    if args.baseline_rev:
        old = old_interface_module(args.baseline_rev)
        # as the old benchmark ran it (by default): perception renders big enough for the
        # asked points
        cw, ch = (int(v) for v in args.baseline_cloud.split("x"))
        control = old.CameraInterface.Config(cloud_width=cw, cloud_height=ch)
        old_cfg = old.ViserInterface.Config(width=args.width, height=args.height,
                                            points=args.points, image_format=args.format,
                                            control=control)
        arms.append(Arm("old", old.ViserInterface(old_cfg), sim(), case, args.width,
                        args.height))
        if (cw, ch) != (new_cfg.control.cloud_width, new_cfg.control.cloud_height):
            # and the new one with the old perception size too, so that the two differ in the
            # interface alone
            cfg2 = new_cfg.model_copy(update={"control": CameraInterface.Config(
                cloud_width=cw, cloud_height=ch)})
            arms.append(Arm(f"new_{cw}", ViserInterface(cfg2), sim(), case, args.width,
                            args.height))
    plan = ["move", "move", "execute", "move", "move", "execute_think"]
    for i in range(args.shots):
        kind = plan[i % len(plan)]
        for arm in (arms if i % 2 == 0 else arms[::-1]):  # neither always goes first
            arm.step(kind, args.think_s)
    for arm in arms:
        out[arm.name] = arm.summary()
        if arm.name == "new":
            out["new"]["page_stats"] = arm.iface.agent_page().evaluate(
                "() => Object.assign({}, window.__hevo.stats)")
            out["new"]["prefetch_errors"] = arm.controls.prefetch_errors[-3:]
    if "old" in out:
        for k in ("mcp_screenshot_after_move_ms_median", "mcp_screenshot_after_execute_ms_median",
                  "mcp_screenshot_after_execute_think_ms_median"):
            a, b = out["new"][k], out["old"][k]
            if a and b:
                out[f"ratio_new_over_old_{k.removeprefix('mcp_screenshot_').removesuffix('_ms_median')}"] \
                    = round(a / b, 3)
    for k in ("mcp_screenshot_after_move_ms_median", "mcp_screenshot_after_execute_ms_median",
              "mcp_screenshot_after_execute_think_ms_median"):
        out[k] = out["new"][k]
    for arm in arms:
        arm.close()


WORKER = r"""
import json, os, sys, time
sys.path[:0] = json.loads(os.environ["HEVO_BENCH_PATH"])
from hevo.core import Case, Pose
from hevo.plugins.simulators.robosuite import RobosuiteSimulator
cfg = json.loads(sys.argv[1])
def pss():
    with open("/proc/self/smaps_rollup") as f:
        for line in f:
            if line.startswith("Pss:"):
                return int(line.split()[1]) * 1024
sim = RobosuiteSimulator(RobosuiteSimulator.Config(tasks=("lift",)))
scene = sim.open(Case(task="lift", seed=int(cfg["seed"])))
before = pss()
if cfg["old_rev"]:
    import importlib
    viser = importlib.import_module("hevo_old_viser.viser")
    iface = viser.ViserInterface(viser.ViserInterface.Config(prewarm=False))
else:
    from hevo.plugins.interfaces.viser import ViserInterface
    iface = ViserInterface(ViserInterface.Config(prewarm=False))
c = iface.open(scene)
c.screenshot()
p = c.robot_pose()
c.set_target(Pose((p.pos[0] + 0.03, p.pos[1], p.pos[2] - 0.03), p.quat))
c.screenshot()
c.execute(max_steps=30)
c.screenshot("front")
busy = pss()
time.sleep(float(cfg["rest_s"]))  # a model's turn: the worker rests between calls
br = iface._browser
print(json.dumps({"pid": os.getpid(), "pss_sim": before, "pss_busy": busy,
                  "browser_pids": br.pids() if br is not None else []}), flush=True)
sys.stdin.readline()
c.close()
iface.close()
"""


def memory(args: argparse.Namespace, out: dict[str, Any], old: bool) -> None:
    n = args.memory_old_rollouts if old else args.memory_rollouts
    if n <= 0:
        return
    env = dict(os.environ)
    extra = []
    if old:
        old_interface_module(args.baseline_rev)
        extra = [str(_OLD[args.baseline_rev])]
    env["HEVO_BENCH_PATH"] = json.dumps(extra)
    procs = [subprocess.Popen([sys.executable, "-c", WORKER,
                               json.dumps({"seed": i, "rest_s": args.rest_s,
                                           "old_rev": args.baseline_rev if old else ""})],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
             for i in range(n)]
    try:
        infos = []
        for p in procs:
            assert p.stdout is not None
            line = p.stdout.readline()
            if not line:
                raise RuntimeError(f"a memory worker ended (exit code {p.wait()})")
            infos.append(json.loads(line))
        # everything is open at once now: measure it all together
        workers = [_pss(i["pid"]) for i in infos]
        sims = [i["pss_sim"] for i in infos]
        busy = [i["pss_busy"] for i in infos]  # each alone, right after its last call
        if old:  # each worker's own Playwright driver and Chromium, below it
            from hevo.plugins.interfaces._browser_host import descendants

            browser = sum(_pss(q) for i in infos for q in descendants(i["pid"]))
        else:  # the host's service, shared by all
            browser_pids = sorted({q for i in infos for q in i["browser_pids"]})
            browser = sum(_pss(q) for q in browser_pids)
            kinds: dict[str, int] = {}
            for q in browser_pids:
                kind = _kind(q)
                kinds[kind] = kinds.get(kind, 0) + _pss(q)
        total = sum(workers) + browser
        key = "old" if old else "new"
        out.setdefault(key, {})["memory"] = {
            "rollouts": n, "worker_pss_mb_median": round(statistics.median(workers) / 2**20),
            "worker_pss_mb_before_interface_median": round(statistics.median(sims) / 2**20),
            "worker_pss_mb_right_after_a_call_median": round(statistics.median(busy) / 2**20),
            "rest_s": args.rest_s,
            "browser_pss_mb_total": round(browser / 2**20),
            "browser_pss_mb_per_rollout": round(browser / n / 2**20),
            "memory_mb_per_rollout": round(total / n / 2**20)}
        if not old:
            out[key]["memory"]["browser_pss_mb_by_process"] = {
                k: round(v / 2**20) for k, v in sorted(kinds.items())}
            out["memory_mb_per_rollout"] = round(total / n / 2**20)
    finally:
        for p in procs:
            if p.poll() is None and p.stdin is not None:
                try:
                    p.stdin.write("\n")
                    p.stdin.flush()
                except OSError:
                    pass
        for p in procs:
            try:
                p.wait(120)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


#: One composed frame (what a picture after a target move draws), timed stage by stage in the
#: page: the draw calls, SwiftShader finishing them, the read into a 2D canvas over white, the
#: PNG and JPEG encodings (what the capture does, ``_WAIT_AND_DRAW``).
_STAGES_FRAME = """(opts) => {
  const H = window.__hevo, gl = window.__viserMutable.canvas, c = gl.getContext('webgl2');
  const fin = () => c.readPixels(0, 0, 1, 1, c.RGBA, c.UNSIGNED_BYTE, new Uint8Array(4));
  fin();
  const t0 = performance.now(); H.draw(opts); const t1 = performance.now();
  fin(); const t2 = performance.now();
  const out = document.createElement('canvas'); out.width = gl.width; out.height = gl.height;
  const ctx = out.getContext('2d'); ctx.fillStyle = '#ffffff';
  ctx.fillRect(0, 0, out.width, out.height); ctx.drawImage(gl, 0, 0);
  ctx.getImageData(0, 0, 1, 1); const t3 = performance.now();
  const png = out.toDataURL('image/png'); const t4 = performance.now();
  const jpg = out.toDataURL('image/jpeg', opts.quality); const t5 = performance.now();
  return { draw_calls_ms: t1 - t0, gpu_finish_ms: t2 - t1, to_2d_canvas_ms: t3 - t2,
           png_encode_ms: t4 - t3, jpeg_encode_ms: t5 - t4, png_base64_chars: png.length,
           jpeg_base64_chars: jpg.length };
}"""
#: The primitives a frame is made of, alone: a clear, the cached layer's blit back (colour and
#: depth, colour, depth), a read of the whole frame, and a draw of the whole scene, of one
#: node's subtree or of nothing (``only``), each finished before the clock stops.
_STAGES_PRIMITIVE = """([what, only]) => {
  const H = window.__hevo, m = window.__viserMutable, r = H.renderer, gl = r.getContext();
  const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
  const fin = () => gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));
  const saved = [];
  if (what === 'render' && only !== '*') {
    const node = m.nodeRefFromName[only];
    for (const [n, o] of Object.entries(m.nodeRefFromName)) {
      if (!o || n === '') continue;
      let keep = false;
      for (let p = o; p && !keep; p = p.parent) keep = p === node;
      for (let p = node; p && !keep; p = p.parent) keep = p === o;
      if (!keep) { saved.push([o, o.visible]); o.visible = false; }
    }
  }
  fin();
  const t0 = performance.now();
  if (what === 'clear') {
    gl.bindFramebuffer(gl.FRAMEBUFFER, null); gl.clearColor(1, 1, 1, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT | gl.STENCIL_BUFFER_BIT);
  } else if (what.startsWith('blit')) {
    const bits = what === 'blit_colour' ? gl.COLOR_BUFFER_BIT : what === 'blit_depth'
      ? gl.DEPTH_BUFFER_BIT : gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT;
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, H.fbo.fb); gl.bindFramebuffer(gl.DRAW_FRAMEBUFFER, null);
    gl.blitFramebuffer(0, 0, w, h, 0, 0, w, h, bits, gl.NEAREST);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  } else if (what === 'read') {
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(w * h * 4));
  } else if (what === 'render') {
    H.orig(m.scene, m.camera);
  }
  fin();
  const ms = performance.now() - t0;
  for (const [o, v] of saved) o.visible = v;
  return ms;
}"""


def stages(args: argparse.Namespace, out: dict[str, Any]) -> None:
    """Where a picture after a target move spends its time, stage by stage, and what each
    primitive it is made of costs alone (``--stages N``: N samples of each, medians; the new
    path, one robosuite Lift rollout). The canvas is redrawn afterwards (the next picture)."""
    from hevo.core import Case
    from hevo.plugins.interfaces.viser import STATIC_NODES, ViserInterface
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    cfg = ViserInterface.Config(width=args.width, height=args.height, points=args.points,
                                image_format=args.format)
    arm = Arm("stages", ViserInterface(cfg), RobosuiteSimulator(RobosuiteSimulator.Config(
        tasks=("lift",))), Case(task="lift", seed=0), args.width, args.height)
    try:
        for _ in range(3):
            arm.step("move", 0.2)
        arm.controls.timings.clear()
        arm.move.clear()
        for _ in range(args.stages):
            arm.step("move", args.think_s)
        res: dict[str, Any] = {"mcp_screenshot_after_move_ms_median": _med(arm.move)}
        for k in ("total_ms", "seen_ms", "frame_ms", "capture_ms", "ack_ms"):
            res[f"capture_{k}_median"] = _med([t[k] for t in arm.controls.timings if k in t])
        page = arm.iface.agent_page()
        stage = arm.iface._stage
        opts = {"layered": True, "staticVersion": stage.static_version,
                "staticNames": list(STATIC_NODES), "width": args.width, "height": args.height,
                "quality": cfg.jpeg_quality / 100}
        frames = []
        for i in range(args.stages):
            arm.call("move_target", {"dx": 0.01 * (-1) ** i})
            arm.controls._sync()
            frames.append(page.evaluate(_STAGES_FRAME, opts))
        frame = {k: _med([f[k] for f in frames]) for k in frames[0]}
        res["frame"] = frame
        prim: dict[str, Any] = {}
        for what, only in (("clear", ""), ("blit_colour_depth", ""), ("blit_colour", ""),
                           ("blit_depth", ""), ("read", ""), ("render", "*"),
                           *(("render", n) for n in ("/cloud", "/grid", "/target", "/robot"))):
            name = what if what != "render" else f"render_{only.strip('/') or 'all'}"
            name = "render_scene" if only == "*" else name
            prim[f"{name}_ms"] = _med([page.evaluate(_STAGES_PRIMITIVE, [what, only])
                                       for _ in range(args.stages)])
        res["primitives"] = prim
        # the way back: a string the size of the PNG's base64 against an empty answer
        n = int(frame["png_base64_chars"] or 0)
        for name, js in (("return_png_sized_string_ms", f"() => 'x'.repeat({n})"),
                         ("return_tiny_ms", "() => 1")):
            ts = []
            for _ in range(args.stages):
                t = time.perf_counter()
                page.evaluate(js)
                ts.append((time.perf_counter() - t) * 1000)
            res[name] = _med(ts)
        out["stages"] = res
    finally:
        arm.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--format", default="png", choices=["png", "jpeg"])
    ap.add_argument("--shots", type=int, default=24,
                    help="measured screenshots per path (moves, executes, executes + pause)")
    ap.add_argument("--think-s", type=float, default=0.5,
                    help="pause a model's turn leaves (see the module's docstring)")
    ap.add_argument("--baseline-rev", default="15bf8bd^",
                    help="git revision of the old path ('' to skip it)")
    ap.add_argument("--baseline-cloud", default="480x360",
                    help="the old path's perception renders, WxH (the old benchmark's size; "
                         "give the new default, 320x240, to compare like with like)")
    ap.add_argument("--memory-rollouts", type=int, default=0,
                    help="measure memory with this many concurrent rollouts (new path)")
    ap.add_argument("--memory-old-rollouts", type=int, default=0,
                    help="... and with this many on the old path (a Chromium each)")
    ap.add_argument("--rest-s", type=float, default=2.0,
                    help="memory: each worker rests this long after its last call (a model's "
                         "turn) before it is measured")
    ap.add_argument("--stages", type=int, default=0,
                    help="time a picture after a move stage by stage, and its primitives alone, "
                         "this many samples each")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()

    load0 = os.getloadavg()
    out: dict[str, Any] = {"width": args.width, "height": args.height, "format": args.format,
                           "points": args.points, "think_s": args.think_s,
                           "baseline_rev": args.baseline_rev}
    if args.shots > 0:
        latency(args, out)
    if args.stages > 0:
        stages(args, out)
    memory(args, out, old=False)
    if args.baseline_rev:
        memory(args, out, old=True)
    load1 = os.getloadavg()
    out["loadavg_1min"] = [round(load0[0], 2), round(load1[0], 2)]
    out["cpus"] = os.cpu_count()
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
