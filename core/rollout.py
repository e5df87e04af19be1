"""One rollout, in the process that owns it: build the world, load the harness, run the agent,
ask the detector. The verdict comes from the simulator, never from the agent."""

from __future__ import annotations

import json
import os
import time
import traceback
from pathlib import Path
from typing import Any

from .contracts import Controls, Interface, RolloutJob, Simulator, TaskAgent
from .harness import LoadedHarness
from .models import ExitReason, Rollout, TimelineEvent
from .session import AgentSession


class RolloutWorld:
    """Plugins of one worker process, built once and reused across its rollouts (a simulator
    keeps its envs warm, a browser interface keeps its browser)."""

    def __init__(self) -> None:
        self._cache: dict[str, Any] = {}

    def get(self, kind: str, section: dict[str, Any]) -> Any:
        key = kind + json.dumps(section, sort_keys=True, default=str)
        obj = self._cache.get(key)
        if obj is None:
            from .plugins import registry

            obj = registry().build(kind, section)
            self._cache[key] = obj
        return obj

    def close(self) -> None:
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


def run_rollout(job: RolloutJob, world_: RolloutWorld | None = None) -> Rollout:
    """Run one rollout and write its record (atomically) to ``job.record_path``.

    Errors of the agent become ``agent_crash``; errors building the world or loading the harness
    become ``infra_error`` (the executor may retry those)."""
    w = world_ or world()
    t0 = time.monotonic()
    run_dir = Path(job.run_dir)
    record = Path(job.record_path)
    frames_dir = record.with_suffix("")  # rollouts/<label>/<case>/
    agent_name = job.components["agent"]["type"]
    scene = None
    controls: Controls | None = None
    session: AgentSession | None = None
    try:
        sim: Simulator = w.get("simulator", job.components["simulator"])
        iface: Interface = w.get("interface", job.components["interface"])
        agent: TaskAgent = w.get("agent", job.components["agent"])
        harness = LoadedHarness(Path(job.harness_dir))
        scene = sim.open(job.case)
        from .live import set_context

        set_context(case=job.case.key, label=job.label)
        controls = iface.open(scene)
        toolbox = harness.build_tools(controls)
        session = AgentSession(
            toolbox=toolbox,
            system_prompt=harness.prompt,
            instruction=scene.info.instruction,
            guide=dict(harness.manifest.guide),
            max_turns=min(job.max_turns, harness.manifest.limits.max_turns),
            time_limit_s=job.time_limit_s,
            seed=job.seed,
            case=job.case,
        )
        sess = session

        def on_feedback(kind: str, data: dict[str, Any]) -> None:
            sess._add(kind="feedback", name=kind, data=data)

        controls.listener = on_feedback
    except Exception as e:
        out = Rollout(case=job.case, harness_commit=job.harness_commit, agent=agent_name,
                      success=False, exit_reason=ExitReason.infra_error,
                      error=f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=8)}",
                      wall_s=time.monotonic() - t0)
        _close(controls, scene)
        write_record(record, out)
        return out

    error: str | None = None
    try:
        agent.run(session)
        if not session.done:
            session.end(ExitReason.agent_stopped, "the agent returned without ending the episode")
    except Exception as e:
        error = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=8)}"
        session.record_error(f"agent crashed: {type(e).__name__}: {e}")
        session.end(ExitReason.agent_crash)
    try:
        success = bool(scene.success())
    except Exception as e:
        success = False
        error = (error or "") + f"detector failed: {type(e).__name__}: {e}"

    frames = _store_frames(session, controls, frames_dir, run_dir, job)
    timeline = _attach_frames(session.timeline, frames)
    out = Rollout(
        case=job.case, harness_commit=job.harness_commit, agent=agent_name, success=success,
        exit_reason=session.exit_reason or ExitReason.agent_stopped, timeline=tuple(timeline),
        wall_s=round(time.monotonic() - t0, 3), turns=session.turns or session.tool_calls,
        tool_calls=session.tool_calls, usage=session.usage, error=error,
        frames=tuple(p for _, p in frames), instruction=session.instruction,
    )
    _close(controls, scene)
    write_record(record, out)
    return out


def _close(controls: Controls | None, scene: Any) -> None:
    for obj in (controls, scene):
        if obj is not None:
            try:
                obj.close()
            except Exception:
                pass


def _store_frames(session: AgentSession, controls: Controls, frames_dir: Path, run_dir: Path,
                  job: RolloutJob) -> list[tuple[int, str]]:
    """Keep the agent's observations (evenly spaced, first and last included) as evidence."""
    limit = job.max_frames
    images = list(session.images)
    if not images:
        images = [(-1, data, "png") for _, data in controls.frames()]
    if limit <= 0 or not images:
        return []
    if len(images) > limit:
        step = (len(images) - 1) / (limit - 1) if limit > 1 else 0
        idx = sorted({round(i * step) for i in range(limit)}) if limit > 1 else [len(images) - 1]
        images = [images[i] for i in idx]
    frames_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for k, (event, data, fmt) in enumerate(images):
        p = frames_dir / f"frame_{k:03d}.{'jpg' if fmt in ('jpg', 'jpeg') else 'png'}"
        p.write_bytes(data)
        out.append((event, os.path.relpath(p, run_dir)))
    return out


def _attach_frames(timeline: list[TimelineEvent], frames: list[tuple[int, str]]
                   ) -> list[TimelineEvent]:
    by_event: dict[int, list[str]] = {}
    for ev, path in frames:
        by_event.setdefault(ev, []).append(path)
    return [e.model_copy(update={"images": tuple(by_event[i])}) if i in by_event else e
            for i, e in enumerate(timeline)]


def write_record(path: Path, rollout: Rollout) -> None:
    from .journal import atomic_write

    atomic_write(path, rollout.model_dump_json(indent=1))


def read_record(path: Path) -> Rollout | None:
    try:
        return Rollout.model_validate_json(path.read_text())
    except (OSError, ValueError):
        return None
