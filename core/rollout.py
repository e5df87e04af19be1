"""One rollout, in the scene worker that owns it: build the world, start the harness's process
and the agent's process, broker their calls, ask the detector. The verdict comes from the
simulator, never from the agent or the harness.

Three processes per rollout (see ``docs/security.md``)::

    scene worker (this module, trusted)   Scene, detector, Interface, real Controls, AgentSession
      |-- channel --> harness host        build_tools(ControlsProxy) and the tools; sandboxed
      `-- channel --> agent host          TaskAgent.run(SessionProxy); sandboxed

Both untrusted processes are forked per rollout by a zygote (``core/zygote.py``) that each
worker starts once per role, so the isolation costs a fork, not an interpreter start-up. The
worker writes nothing under the run directory: it returns a :class:`RolloutOutcome` and the
driver stores it.
"""

from __future__ import annotations

import hashlib
import json
import socket
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from .contracts import (
    Controls,
    FrameBlob,
    Image,
    Interface,
    RolloutJob,
    RolloutOutcome,
    Simulator,
    TaskAgent,
)
from .harness_host import (
    CONTROLS_METHODS,
    IMAGE_FORMATS,
    feedback_to_wire,
    pose_from_wire,
    pose_to_wire,
)
from .ipc import Channel, PeerTimeout, ProtocolError
from .models import ExitReason, Rollout, Usage
from .session import AgentSession
from .tools import ToolResult

#: output bounds on what the harness returns per tool call (the cut is recorded)
MAX_TEXT_CHARS = 64_000
MAX_DATA_CHARS = 256_000
MAX_IMAGES = 16
MAX_IMAGE_BYTES = 16 * 1024 * 1024
#: how long past the rollout's time limit a silent peer is waited for before it is killed
GRACE_S = 5.0
#: how long a harness may take to build its tools (imports included)
OPEN_TIMEOUT_S = 120.0


class RolloutWorld:
    """Plugins and zygotes of one worker process, built once and reused across its rollouts (a
    simulator keeps its envs warm, a browser interface keeps its browser)."""

    def __init__(self) -> None:
        self._cache: dict[str, Any] = {}
        self._zygotes: dict[str, Any] = {}

    def get(self, kind: str, section: dict[str, Any]) -> Any:
        key = kind + json.dumps(section, sort_keys=True, default=str)
        obj = self._cache.get(key)
        if obj is None:
            from .plugins import registry

            obj = registry().build(kind, section)
            self._cache[key] = obj
        return obj

    def zygote(self, role: str, key: str, start: Any) -> Any:
        """The zygote for ``role`` under settings ``key``; ``start()`` makes one."""
        z = self._zygotes.get(role + key)
        if z is None or not z.alive():
            if z is not None:
                z.close()
            z = start()
            self._zygotes[role + key] = z
        return z

    def close(self) -> None:
        for z in self._zygotes.values():
            try:
                z.close()
            except Exception:
                pass
        self._zygotes.clear()
        for obj in self._cache.values():
            try:
                obj.close()
            except Exception:
                pass
        self._cache.clear()


_WORLD: RolloutWorld | None = None


def world() -> RolloutWorld:
    global _WORLD
    if _WORLD is None:
        _WORLD = RolloutWorld()
    return _WORLD


# --------------------------------------------------------------------------- zygotes
class Zygote:
    """The worker's handle on one zygote process (see ``core/zygote.py``)."""

    def __init__(self, role: str, policy: Any, trees_root: str | None,
                 preload: tuple[str, ...] = ()) -> None:
        from . import sandbox

        self.role = role
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        parent.set_inheritable(False)
        child.set_inheritable(True)
        isolate = policy.mode != "off"
        argv = [sys.executable, "-m", "hevo.core.zygote", "--ctl-fd", str(child.fileno()),
                "--role", role, "--trees", "/trees" if isolate else (trees_root or "/")]
        if isolate:
            argv.append("--isolate")
        if preload:
            argv += ["--preload", ",".join(preload)]
        self.proc = sandbox.Sandboxed(argv, policy, pass_fds=(child.fileno(),), capture=False)
        child.close()
        self._sock = parent
        self.ctl = Channel(parent)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def _request(self, msg: dict[str, Any], fd: int | None = None) -> None:
        socket.send_fds(self._sock, [b"F"], [fd] if fd is not None else [])
        self.ctl.send(msg)

    def spawn(self, tree: str | None = None) -> tuple[Channel, int]:
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._request({"op": "spawn", "tree": tree}, theirs.fileno())
        finally:
            theirs.close()
        # a zygote answers once it has imported what its role needs: seconds, minutes on a
        # machine under heavy load; this is start-up, not the rollout's time
        reply = self.ctl.recv(timeout=600)
        if reply.get("op") != "spawned" or not isinstance(reply.get("pid"), int):
            mine.close()
            raise ProtocolError(f"the {self.role} zygote refused: {reply.get('error', reply)}")
        return Channel(mine), int(reply["pid"])

    def kill(self, pid: int) -> None:
        try:
            self._request({"op": "kill", "pid": pid})
        except ProtocolError:
            pass

    def close(self) -> None:
        try:
            self._request({"op": "exit"})
        except (ProtocolError, OSError):
            pass
        self.proc.kill()
        self.ctl.close()


def _trees_root(job: RolloutJob) -> str:
    return str(Path(job.harness_dir).resolve().parent)


def _harness_zygote(w: RolloutWorld, job: RolloutJob) -> Zygote:
    from . import sandbox

    root = _trees_root(job)
    key = json.dumps([job.sandbox, root], sort_keys=True, default=str)

    def start() -> Zygote:
        binds = (((root, "/trees"), (root, "/harness")) if job.sandbox.get("mode") != "off"
                 else ((root, root),))  # off: the host path itself
        policy = sandbox.policy_from_spec(job.sandbox, ro_binds=binds, network="none",
                                          env=sandbox.base_env(), nested=True, wall_s=None)
        return Zygote("harness", policy, root)

    z: Zygote = w.zygote("harness", key, start)
    return z


MODULES_INSIDE = "/hevo-modules"


def _module_binds(cls: type, off: bool) -> tuple[tuple[tuple[str, str], ...], str | None]:
    """What the agent's process needs to import ``cls`` when its module lives outside the
    interpreter's own folders (a local plugin, a Ray ``py_modules`` copy): only that module or
    its top package, read-only, on the PYTHONPATH; never the folder around it (which could be
    a project holding results)."""
    from . import sandbox

    mod = sys.modules.get(cls.__module__)
    file = getattr(mod, "__file__", None)
    if not file:
        return (), None
    path = Path(file).resolve()
    if any(path.is_relative_to(h) for h, _ in sandbox.python_binds()):
        return (), None
    parts = cls.__module__.split(".")
    if len(parts) == 1 and path.name != "__init__.py":
        src, name = path, path.name
    else:
        # the top package's folder: a.b.c in /x/a/b/c.py, or a.b in /x/a/b/__init__.py -> /x/a
        src = path.parents[len(parts) - (1 if path.name == "__init__.py" else 2)]
        name = parts[0]
    if off:
        return ((str(src), str(src)),), str(src.parent)
    return ((str(src), f"{MODULES_INSIDE}/{name}"),), MODULES_INSIDE


def _agent_zygote(w: RolloutWorld, job: RolloutJob, agent: TaskAgent) -> Zygote:
    from . import sandbox

    off = job.sandbox.get("mode") == "off"
    mod_binds, pythonpath = _module_binds(type(agent), off)
    extra = dict(agent.sandbox_env())
    if pythonpath:
        extra["PYTHONPATH"] = pythonpath
    env = sandbox.base_env(extra)
    paths = list(agent.sandbox_paths())
    network = agent.network
    key = hashlib.sha256(json.dumps([job.sandbox, sorted(env), paths, network],
                                    sort_keys=True, default=str).encode()).hexdigest()

    def start() -> Zygote:
        ro = (*mod_binds, *((p, p) for p, writable in paths if not writable))
        rw = tuple((p, p) for p, writable in paths if writable)
        policy = sandbox.policy_from_spec(job.sandbox, ro_binds=ro, rw_binds=rw,
                                          network=network, env=env, nested=True, wall_s=None)
        return Zygote("agent", policy, None, preload=(type(agent).__module__,))

    z: Zygote = w.zygote("agent", key, start)
    return z


# --------------------------------------------------------------------------- the harness side
class HarnessGone(Exception):
    """The harness's process crashed, broke the protocol or overran its time."""


class HarnessBuildFailed(HarnessGone):
    """The harness's ``build_tools`` raised, or its tools module did not import."""


class HarnessClient:
    """The scene worker's end of the harness host: open it, call tools, serve its Controls
    requests meanwhile, validate everything it returns."""

    def __init__(self, channel: Channel, controls: Controls) -> None:
        self.channel = channel
        self.controls = controls
        self.truncated: dict[str, int] = {}
        self.controls_calls = 0

    def _cut(self, what: str, n: int) -> None:
        self.truncated[what] = self.truncated.get(what, 0) + n

    def _serve_until(self, want: tuple[str, ...], deadline: float) -> dict[str, Any]:
        while True:
            left = deadline - time.monotonic()
            try:
                msg = self.channel.recv(timeout=max(0.01, left))
            except PeerTimeout:
                raise HarnessGone("timeout") from None
            except ProtocolError as e:
                raise HarnessGone(str(e)) from None
            op = msg.get("op")
            if op in want:
                return msg
            if op != "controls":
                raise HarnessGone(f"protocol: unexpected {op!r}")
            self.channel.send(self._controls(msg))

    def _controls(self, msg: dict[str, Any]) -> dict[str, Any]:
        method, args = msg.get("method"), msg.get("args")
        if method not in CONTROLS_METHODS or not isinstance(args, dict):
            return {"op": "controls_result",
                    "error": {"type": "ValueError", "message": f"no Controls method {method!r}"}}
        self.controls_calls += 1
        try:
            return {"op": "controls_result", "value": _controls_call(self.controls, method, args)}
        except Exception as e:  # the harness asked for something the interface refuses
            return {"op": "controls_result",
                    "error": {"type": type(e).__name__, "message": str(e)[:2000]}}

    def open(self, instruction: str, deadline: float,
             params: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        """Build the tools (with ``params`` instead of the manifest's, for a harness's own
        tests: ``serve_tests``); their validated specs."""
        msg: dict[str, Any] = {"op": "open", "instruction": instruction}
        if params is not None:
            msg["params"] = params
        try:
            self.channel.send(msg)
        except (ProtocolError, TypeError, ValueError) as e:
            raise HarnessGone(str(e)) from None
        msg = self._serve_until(("tools", "open_failed"), deadline)
        if msg["op"] == "open_failed":
            raise HarnessBuildFailed(f"build_tools failed: {str(msg.get('error'))[:4000]}")
        specs = msg.get("tools")
        if not isinstance(specs, list) or len(specs) > 256:
            raise HarnessGone("protocol: bad tool list")
        out = []
        for t in specs:
            if (not isinstance(t, dict) or not isinstance(t.get("name"), str)
                    or not isinstance(t.get("description"), str)
                    or not isinstance(t.get("input_schema"), dict)
                    or not 0 < len(t["name"]) <= 64):
                raise HarnessGone("protocol: bad tool spec")
            out.append({"name": t["name"], "description": t["description"][:MAX_TEXT_CHARS],
                        "input_schema": t["input_schema"]})
        return out

    def call(self, name: str, arguments: dict[str, Any], deadline: float) -> ToolResult:
        try:
            self.channel.send({"op": "call", "name": name, "arguments": arguments})
        except (ProtocolError, TypeError) as e:
            raise HarnessGone(str(e)) from None
        msg = self._serve_until(("result",), deadline)
        return self._result(msg)

    def _result(self, msg: dict[str, Any]) -> ToolResult:
        text, images, data = msg.get("text"), msg.get("images"), msg.get("data")
        if (not isinstance(text, str) or not isinstance(images, list)
                or not isinstance(data, dict)):
            raise HarnessGone("protocol: bad tool result")
        if len(text) > MAX_TEXT_CHARS:
            self._cut("text_chars", len(text) - MAX_TEXT_CHARS)
            text = text[:MAX_TEXT_CHARS] + " [cut by hevo]"
        ims = []
        for i, im in enumerate(images):
            if i >= MAX_IMAGES:
                self._cut("images", len(images) - MAX_IMAGES)
                break
            if (not isinstance(im, dict) or not isinstance(im.get("data"), bytes)
                    or im.get("format") not in IMAGE_FORMATS
                    or not isinstance(im.get("label", ""), str)):
                raise HarnessGone("protocol: bad image in a tool result")
            if len(im["data"]) > MAX_IMAGE_BYTES:
                self._cut("image_bytes", len(im["data"]))
                continue
            ims.append(Image(data=im["data"], format=im["format"], label=im.get("label", "")))
        size = len(json.dumps(data, default=str))
        if size > MAX_DATA_CHARS:
            self._cut("data_chars", size)
            data = {"cut_by_hevo": size}
        return ToolResult(text=text, images=ims, data=data, done=msg.get("done") is True,
                          is_error=msg.get("is_error") is True)

    def close(self) -> None:
        try:
            self.channel.send({"op": "close"})
        except ProtocolError:
            pass
        self.channel.close()


def _controls_call(c: Controls, method: str, a: dict[str, Any]) -> Any:
    def opt_int(v: Any, lo: int, hi: int) -> int | None:
        if v is None:
            return None
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            raise ValueError(f"expected a whole number in [{lo}, {hi}]")
        return v

    if method == "views":
        return [str(v) for v in c.views()]
    if method == "screenshot":
        view = a.get("view")
        if view is not None and not isinstance(view, str):
            raise TypeError("view is a string")
        fmt = a.get("format")
        if fmt is not None and fmt not in ("png", "jpeg", "jpg"):
            raise ValueError("format is png or jpeg")
        w, h = opt_int(a.get("width"), 16, 4096), opt_int(a.get("height"), 16, 4096)
        # an interface written before `format` existed is still called without it
        im = c.screenshot(view, w, h) if fmt is None else c.screenshot(view, w, h, format=fmt)
        return {"data": bytes(im.data), "format": im.format, "label": im.label}
    if method == "target":
        return pose_to_wire(c.target())
    if method == "set_target":
        return pose_to_wire(c.set_target(pose_from_wire(a.get("pose"))))
    if method == "set_gripper":
        if not isinstance(a.get("close"), bool):
            raise TypeError("close is true or false")
        c.set_gripper(a["close"])
        return None
    if method == "execute":
        wps = a.get("waypoints")
        if wps is not None and (not isinstance(wps, list) or len(wps) > 256):
            raise ValueError("waypoints: a list of at most 256 poses")
        tol = a.get("tolerance_m", 0.005)
        if not isinstance(tol, int | float) or not 0 < float(tol) <= 1:
            raise ValueError("tolerance_m must be in (0, 1]")
        fb = c.execute(None if wps is None else [pose_from_wire(p) for p in wps],
                       max_steps=opt_int(a.get("max_steps", 200), 1, 100_000) or 200,
                       tolerance_m=float(tol))
        return feedback_to_wire(fb)
    if method == "robot_pose":
        return pose_to_wire(c.robot_pose())
    if method == "objects":
        return [str(v) for v in c.objects()]
    if method == "point_cloud":
        xyz, rgb = c.point_cloud(opt_int(a.get("max_points", 20000), 1, 1_000_000) or 20000)
        return {"xyz": np.asarray(xyz), "rgb": np.asarray(rgb)}
    if method == "object_points":
        if not isinstance(a.get("name"), str):
            raise TypeError("name is a string")
        return np.asarray(c.object_points(a["name"]))
    raise ValueError(f"no Controls method {method!r}")


class RemoteTool:
    """A harness tool as the :class:`AgentSession` sees it: calling it asks the harness host."""

    def __init__(self, spec: dict[str, Any], owner: RemoteToolbox) -> None:
        self.name = spec["name"]
        self.description = spec["description"]
        self.input_schema = spec["input_schema"]
        self._owner = owner

    def spec(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description,
                "input_schema": self.input_schema}

    def call(self, arguments: dict[str, Any] | None) -> ToolResult:
        return self._owner.call(self.name, dict(arguments or {}))


class RemoteToolbox:
    """The harness's tools, served by its own process."""

    def __init__(self, specs: list[dict[str, Any]], client: HarnessClient,
                 deadline: Any, on_gone: Any) -> None:
        self._tools = {s["name"]: RemoteTool(s, self) for s in specs}
        self._client = client
        self._deadline = deadline
        self._on_gone = on_gone
        self.gone: str | None = None

    def __iter__(self) -> Any:
        return iter(self._tools.values())

    def __len__(self) -> int:
        return len(self._tools)

    def __contains__(self, name: object) -> bool:
        return name in self._tools

    def get(self, name: str) -> RemoteTool | None:
        return self._tools.get(name)

    def names(self) -> list[str]:
        return list(self._tools)

    def call(self, name: str, arguments: dict[str, Any]) -> ToolResult:
        if self.gone is None:
            try:
                return self._client.call(name, arguments, self._deadline())
            except HarnessGone as e:
                self.gone = str(e)
                self._on_gone(self.gone)
        return ToolResult(text=f"the harness's process has ended ({self.gone}); the episode is "
                          "over", is_error=True, done=True)


# --------------------------------------------------------------------------- the agent side
def _agent_section(agent: TaskAgent) -> dict[str, Any]:
    cls = type(agent)
    return {"type": agent.name, "__class__": f"{cls.__module__}:{cls.__qualname__}",
            "config": agent.config.model_dump(mode="json")}


def _serve_agent(channel: Channel, session: AgentSession, agent: TaskAgent) -> str | None:
    """Broker the agent host's requests until the agent finishes; returns a crash text."""
    elapsed = session.elapsed()
    channel.send({"op": "start", "agent": _agent_section(agent),
                  "system_prompt": session.system_prompt, "instruction": session.instruction,
                  "guide": session.guide, "max_turns": session.max_turns,
                  "time_limit_s": session.time_limit_s, "seed": session.seed,
                  "case": session.case.model_dump(mode="json") if session.case else None,
                  "tools": session.tool_specs(), "elapsed": elapsed})
    while True:
        wait = session.time_left() + GRACE_S
        try:
            msg = channel.recv(timeout=max(0.01, wait))
        except PeerTimeout:
            session.end(ExitReason.time_limit, "rollout time limit reached; the agent was "
                        "stopped")
            return None
        except ProtocolError as e:
            return f"the agent's process ended: {e}"
        op = msg.get("op")
        try:
            if op == "call":
                name, args = msg.get("name"), msg.get("arguments")
                if not isinstance(name, str) or not isinstance(args, dict):
                    return "protocol: bad tool call from the agent"
                res = session.call(name, args)
                channel.send({"op": "result", "text": res.text,
                              "images": [{"data": i.data, "format": i.format, "label": i.label}
                                         for i in res.images],
                              "data": res.data, "done": res.done, "is_error": res.is_error,
                              "exit_reason": str(session.exit_reason) if session.done else None})
            elif op == "turn":
                u = msg.get("usage")
                session.record_turn(str(msg.get("text", ""))[:MAX_TEXT_CHARS],
                                    Usage.model_validate(u) if u else None)
            elif op == "message":
                session.record_message(str(msg.get("text", ""))[:MAX_TEXT_CHARS])
            elif op == "error":
                session.record_error(str(msg.get("text", ""))[:MAX_TEXT_CHARS])
            elif op == "note":
                data = msg.get("data")
                session.note(str(msg.get("text", ""))[:MAX_TEXT_CHARS],
                             data if isinstance(data, dict) else None)
            elif op == "usage":
                session.usage = Usage.model_validate(msg.get("usage") or {})
            elif op == "turns":
                session.turns = max(0, min(int(msg.get("turns", 0)), 1_000_000))
            elif op == "end":
                # an agent may stop early; it cannot claim the episode was completed
                reason = msg.get("reason")
                allowed = {ExitReason.time_limit, ExitReason.turn_limit,
                           ExitReason.agent_stopped}
                why = ExitReason(reason) if reason in allowed else ExitReason.agent_stopped
                session.end(why, str(msg.get("note", ""))[:MAX_TEXT_CHARS])
            elif op == "finished":
                return None
            elif op == "crashed":
                return (f"{str(msg.get('error'))[:4000]}\n"
                        f"{str(msg.get('traceback', ''))[:8000]}")
            else:
                return f"protocol: unexpected {op!r} from the agent"
        except (ValueError, TypeError) as e:
            return f"protocol: bad {op!r} from the agent: {e}"


# --------------------------------------------------------------------------- one rollout
def _failed(job: RolloutJob, agent_name: str, reason: ExitReason, error: str,
            t0: float) -> RolloutOutcome:
    return RolloutOutcome(rollout=Rollout(
        case=job.case, harness_commit=job.harness_commit, agent=agent_name, success=False,
        exit_reason=reason, error=error, wall_s=round(time.monotonic() - t0, 3),
        campaign=job.campaign, label=job.label, tree=job.tree))


def run_rollout(job: RolloutJob, world_: RolloutWorld | None = None,
                on_started: Any = None) -> RolloutOutcome:
    """Run one rollout and return what happened (the driver stores it).

    ``on_started()`` is called once the world is built and the harness has opened, right before
    the agent starts: an executor starts the rollout's clock there, so a worker's start-up
    (simulator, zygotes) never counts against the rollout's time limit.

    Errors building the world or starting the untrusted processes become ``infra_error`` (the
    executor may retry those); a harness that fails to build its tools, crashes, or breaks the
    protocol ends the rollout with ``harness_error``; an agent that crashes, ``agent_crash``.
    """
    from .harness import load_manifest
    from .live import set_context

    w = world_ or world()
    t0 = time.monotonic()
    agent_name = job.components["agent"]["type"]
    scene = None
    controls: Controls | None = None
    hz: Zygote | None = None
    az: Zygote | None = None
    hpid = apid = None
    hchan: Channel | None = None
    achan: Channel | None = None
    client: HarnessClient | None = None
    try:
        sim: Simulator = w.get("simulator", job.components["simulator"])
        iface: Interface = w.get("interface", job.components["interface"])
        agent: TaskAgent = w.get("agent", job.components["agent"])
        root = Path(job.harness_dir)
        manifest = load_manifest(root)  # data only: the worker never imports harness code
        prompt = (root / manifest.prompt).read_text(errors="replace")[:200_000]
        hz = _harness_zygote(w, job)
        az = _agent_zygote(w, job, agent)
        hchan, hpid = hz.spawn(tree=root.name)
        scene = sim.open(job.case)
        set_context(case=job.case.key, label=job.label)
        controls = iface.open(scene)
    except Exception as e:
        _close_all(hz, hpid, hchan, az, apid, achan, controls, scene)
        return _failed(job, agent_name, ExitReason.infra_error,
                       f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=8)}", t0)

    session = AgentSession(
        toolbox=None,  # type: ignore[arg-type]  # set below, once the harness has opened
        system_prompt=prompt, instruction=scene.info.instruction, guide=dict(manifest.guide),
        max_turns=min(job.max_turns, manifest.limits.max_turns),
        time_limit_s=job.time_limit_s, seed=job.seed, case=job.case)
    sess = session

    def on_feedback(kind: str, data: dict[str, Any]) -> None:
        sess._add(kind="feedback", name=kind, data=data)

    controls.listener = on_feedback
    error: str | None = None
    client = HarnessClient(hchan, controls)

    def deadline() -> float:
        return time.monotonic() + max(0.0, session.time_left()) + GRACE_S

    def gone(why: str) -> None:
        reason = ExitReason.time_limit if why == "timeout" else ExitReason.harness_error
        session.record_error(f"the harness's process ended: {why}")
        session.end(reason)

    try:
        specs = client.open(scene.info.instruction,
                            time.monotonic() + min(OPEN_TIMEOUT_S, max(1.0, session.time_left())))
        session.toolbox = RemoteToolbox(specs, client, deadline, gone)  # type: ignore[assignment]
    except HarnessGone as e:
        error = f"the harness did not start: {e}"
        session.record_error(error)
        session.end(ExitReason.harness_error)
    if on_started is not None:
        on_started()
    if not session.done:
        try:
            achan, apid = az.spawn()
            crash = _serve_agent(achan, session, agent)
        except ProtocolError as e:
            crash = f"the agent's process did not start: {e}"
        if crash is not None and not session.done:
            error = crash
            session.record_error(f"agent crashed: {crash.splitlines()[0] if crash else ''}")
            session.end(ExitReason.agent_crash)
        elif crash is not None:
            error = crash
        if not session.done:
            session.end(ExitReason.agent_stopped, "the agent returned without ending the episode")
    _close_all(hz, hpid, hchan, az, apid, achan, None, None)
    try:
        success = bool(scene.success())
    except Exception as e:
        success = False
        error = (error or "") + f"detector failed: {type(e).__name__}: {e}"

    frames = _pick_frames(session, controls, job.max_frames)
    truncated = dict(client.truncated) if client is not None else {}
    for k, n in session.truncated.items():
        truncated[k] = truncated.get(k, 0) + n
    out = Rollout(
        case=job.case, harness_commit=job.harness_commit, agent=agent_name, success=success,
        exit_reason=session.exit_reason or ExitReason.agent_stopped,
        timeline=tuple(session.timeline), wall_s=round(time.monotonic() - t0, 3),
        turns=session.turns or session.tool_calls, tool_calls=session.tool_calls,
        usage=session.usage, error=error, instruction=session.instruction,
        campaign=job.campaign, label=job.label, tree=job.tree, truncated=truncated)
    _close_all(None, None, None, None, None, None, controls, scene)
    return RolloutOutcome(rollout=out, frames=frames)


def _close_all(hz: Zygote | None, hpid: int | None, hchan: Channel | None, az: Zygote | None,
               apid: int | None, achan: Channel | None, controls: Any, scene: Any) -> None:
    for ch in (hchan, achan):
        if ch is not None:
            ch.close()
    for z, pid in ((hz, hpid), (az, apid)):
        if z is not None and pid is not None:
            z.kill(pid)
    for obj in (controls, scene):
        if obj is not None:
            try:
                obj.close()
            except Exception:
                pass


def _pick_frames(session: AgentSession, controls: Controls, limit: int) -> tuple[FrameBlob, ...]:
    """The agent's observations (evenly spaced, first and last included) as evidence."""
    images = list(session.images)
    if not images:
        try:
            images = [(-1, data, "png") for _, data in controls.frames()]
        except Exception:
            images = []
    if limit <= 0 or not images:
        return ()
    if len(images) > limit:
        step = (len(images) - 1) / (limit - 1) if limit > 1 else 0
        idx = sorted({round(i * step) for i in range(limit)}) if limit > 1 else [len(images) - 1]
        images = [images[i] for i in idx]
    return tuple(FrameBlob(event=ev, data=data, format="jpg" if fmt in ("jpg", "jpeg") else "png")
                 for ev, data, fmt in images)
