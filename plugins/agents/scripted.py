"""The scripted task agent: a model-free stand-in for a tool-calling model.

It reads the harness's machine-readable operating guide (``session.guide``, the ``guide`` section
of ``harness.yaml``), turns the instruction into a pick or a pick-and-place plan, and acts only
through ``session.call(tool, args)``, reading the tools' results as a model would. Noise makes it
fallible the way a model is: its reading of object positions is off by a seeded perception error
that shrinks as the gripper gets closer to the object, and some of its moves are misjudged
("slips"). Both are drawn from ``session.seed`` (set by the control plane per case and evaluation)
and ``Config.seed``; with the noise off a rollout is reproducible.

Tools it needs (the baseline harness's): ``list_objects``, ``locate``, ``move_target``,
``rotate_target``, ``gripper``, ``execute``, ``get_state``, ``end_episode`` and optionally
``screenshot``. The guide format is documented in ``docs/agents.md``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from hevo.core import PluginConfig, TaskAgent, ToolResult
from pydantic import Field

if TYPE_CHECKING:
    from hevo.core import AgentSession

PICK_STEPS = ("open", "approach", "descend", "close", "lift")
PLACE_STEPS = ("carry", "lower", "release", "retreat")


@dataclass
class Guide:
    """The operating guide as the agent uses it. Defaults apply to keys a harness leaves out."""

    pick_steps: tuple[str, ...] = PICK_STEPS
    place_steps: tuple[str, ...] = PLACE_STEPS
    screenshot_at_start: bool = True
    locate_repeats: int = 1
    relocate_near: bool = False
    segment_m: float = 0.25
    check_target: bool = False
    approach_height_m: float = 0.05
    grasp_offset_z_m: float = 0.0
    lift_height_m: float = 0.05
    verify_grasp: bool = False
    max_attempts: int = 2
    carry_clearance_m: float = 0.04
    release_height_m: float = 0.03
    retreat_height_m: float = 0.05
    align_yaw: bool = False
    verify_before_end: bool = False
    notes: list[str] = field(default_factory=list)

    #: dotted guide key -> attribute
    KEYS: ClassVar[dict[str, str]] = {
        "procedure.pick": "pick_steps",
        "procedure.place": "place_steps",
        "observe.screenshot_at_start": "screenshot_at_start",
        "perception.locate_repeats": "locate_repeats",
        "perception.relocate_near": "relocate_near",
        "motion.segment_m": "segment_m",
        "motion.check_target": "check_target",
        "pick.approach_height_m": "approach_height_m",
        "pick.grasp_offset_z_m": "grasp_offset_z_m",
        "pick.lift_height_m": "lift_height_m",
        "pick.verify_grasp": "verify_grasp",
        "pick.max_attempts": "max_attempts",
        "place.carry_clearance_m": "carry_clearance_m",
        "place.release_height_m": "release_height_m",
        "place.retreat_height_m": "retreat_height_m",
        "place.align_yaw": "align_yaw",
        "finish.verify_before_end": "verify_before_end",
    }

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Guide:
        """Read a guide leniently: a missing or malformed key keeps its default and is noted
        (the agent says so in its first turn), as a model would ignore a garbled instruction."""
        g = cls()
        types = {f.name: f.type for f in fields(cls)}
        flat: dict[str, Any] = {}

        def walk(d: dict[str, Any], prefix: str) -> None:
            for k, v in d.items():
                if isinstance(v, dict):
                    walk(v, f"{prefix}{k}.")
                else:
                    flat[f"{prefix}{k}"] = v

        walk(raw or {}, "")
        for key, value in flat.items():
            if key == "version":
                continue
            attr = cls.KEYS.get(key)
            if attr is None:
                g.notes.append(f"guide key {key!r} means nothing to me; ignored")
                continue
            want = types[attr]
            default = getattr(g, attr)
            ok: Any = None
            if isinstance(default, tuple):
                if isinstance(value, list) and all(isinstance(s, str) for s in value):
                    ok = tuple(value)
            elif isinstance(default, bool):
                ok = value if isinstance(value, bool) else None
            elif isinstance(default, int) and not isinstance(value, bool) and \
                    isinstance(value, int):
                ok = value
            elif isinstance(default, float) and not isinstance(value, bool) and \
                    isinstance(value, int | float) and math.isfinite(value):
                ok = float(value)
            if ok is None:
                g.notes.append(f"guide.{key}={value!r} is not a {want}; using {default!r}")
            else:
                setattr(g, attr, ok)
        g.locate_repeats = max(1, min(10, g.locate_repeats))
        g.max_attempts = max(1, min(10, g.max_attempts))
        g.segment_m = max(0.02, g.segment_m)
        return g


@dataclass
class Plan:
    kind: str  # "lift", "place" or "unsupported"
    obj: str = ""
    support: str = ""
    relation: str = "on"  # "on", "in" or "over"
    mentioned: tuple[str, ...] = ()
    why: str = ""


def _base_noun(name: str) -> str:
    return re.sub(r"(?<=[a-z])[A-Z0-9]+$", "", name).lower()


def parse_instruction(text: str, objects: list[str]) -> Plan:
    """Map an instruction onto the objects perception knows: the first object named is the one
    to pick; for a pick-and-place, the last one named is where it goes."""
    low = text.lower()
    hits: list[tuple[int, str]] = []
    for name in objects:
        pos = [m.start() for m in re.finditer(rf"\b{re.escape(name.lower())}\b", low)]
        if not pos:
            base = _base_noun(name)
            same = [o for o in objects if _base_noun(o) == base]
            if len(same) == 1 or name == same[0]:
                pos = [m.start() for m in re.finditer(rf"\b{re.escape(base)}s?\b", low)]
                if len(same) > 1:  # "the red cube on the green cube": in order of naming
                    pos = pos[same.index(name):same.index(name) + 1]
            else:
                pos = [m.start() for m in re.finditer(rf"\b{re.escape(base)}s?\b", low)]
                k = same.index(name)
                pos = pos[k:k + 1]
        hits += [(p, name) for p in pos]
    hits.sort()
    order = list(dict.fromkeys(n for _, n in hits))
    if not order:
        return Plan("unsupported", why=f"the instruction names none of {', '.join(objects)}")
    place_verb = re.search(r"\b(stack|put|place|fit|insert|drop|move|set)\b", low)
    if len(order) == 1 or not place_verb:
        if re.search(r"\b(lift|pick|raise|grab|grasp)\b", low):
            return Plan("lift", obj=order[0], mentioned=tuple(order))
        return Plan("unsupported", mentioned=tuple(order),
                    why="the instruction is neither a lift nor a pick-and-place")
    support = order[-1]
    last_at = max(p for p, n in hits if n == support)
    between = low[place_verb.start():last_at]
    relation = "on"
    if re.search(r"\b(into|in|inside)\b", between):
        relation = "in"
    elif re.search(r"\bover\b", between):
        relation = "over"
    return Plan("place", obj=order[0], support=support, relation=relation,
                mentioned=tuple(order))


@dataclass
class Estimate:
    center: np.ndarray
    extent: np.ndarray
    heading_deg: float
    span: tuple[float, float]
    top_z: float | None = None
    bottom_z: float | None = None

    @property
    def top(self) -> float:
        if self.top_z is not None:
            return self.top_z
        return float(self.center[2] + self.extent[2] / 2)

    @property
    def bottom(self) -> float:
        if self.bottom_z is not None:
            return self.bottom_z
        return float(self.center[2] - self.extent[2] / 2)

    @property
    def elongated(self) -> bool:
        a, b = sorted(self.extent[:2])
        return bool(b > 1.8 * max(a, 1e-6))


class _Over(Exception):
    """The episode ended (turn or time limit, or a tool said so)."""


class ScriptedAgent(TaskAgent):
    """Follows the harness's guide with seeded perception noise and slips."""

    name: ClassVar[str] = "scripted"

    class Config(PluginConfig):
        perception_noise_m: float = Field(
            0.015, ge=0.0, le=0.1,
            description="Standard deviation (metres) of the error in the agent's reading of a "
                        "located position along x and y (z gets half), when the gripper is at "
                        "least noise_ref_distance_m from the object. 0 turns it off.")
        near_noise_fraction: float = Field(
            0.4, ge=0.0, le=1.0,
            description="Fraction of the perception error left when the gripper is next to the "
                        "object; in between, the error shrinks linearly with distance.")
        noise_ref_distance_m: float = Field(
            0.25, gt=0.0, le=2.0,
            description="Distance (metres) from the object beyond which the full perception "
                        "error applies.")
        slip_prob: float = Field(
            0.06, ge=0.0, le=1.0,
            description="Probability that a move_target call is misjudged (a slip). 0 turns "
                        "slips off.")
        slip_size_m: float = Field(
            0.03, ge=0.0, le=0.3,
            description="Size (metres) of a slip's error, in a random direction.")
        seed: int = Field(
            0, ge=0, le=2**31 - 1,
            description="Mixed with the session seed (set per case and evaluation by the control "
                        "plane) to seed the noise.")
        max_move_calls: int = Field(
            40, ge=1, le=1000,
            description="move_target calls the agent makes toward one waypoint before it gives "
                        "up on it.")

    config: Config

    @property
    def deterministic(self) -> bool:
        return self.config.perception_noise_m == 0.0 and self.config.slip_prob == 0.0

    def run(self, session: AgentSession) -> None:
        ep = _Episode(session, self.config)
        try:
            ep.play()
        except _Over:
            return


class _Episode:
    """One rollout of the scripted agent."""

    def __init__(self, session: AgentSession, cfg: ScriptedAgent.Config) -> None:
        self.s = session
        self.cfg = cfg
        self.g = Guide.from_dict(session.guide)
        self.rng = np.random.default_rng([int(session.seed), int(cfg.seed)])
        self.arm: np.ndarray | None = None  # where the real gripper is (last report)
        self.target: np.ndarray | None = None  # where the agent believes the target is
        self.target_seen: np.ndarray | None = None  # where the last result said it is
        self.yaw: float | None = None
        self.holding: str | None = None
        self.seg_limit = self.g.segment_m
        self.grasp: dict[str, Any] = {}
        self.attempts = 0  # grasp attempts so far (the guide's max_attempts bounds them)
        self.by_handle = False
        self.survey: dict[str, Estimate] = {}  # first estimates of the objects not picked

    # ------------------------------------------------------------------ plumbing

    def think(self, text: str) -> None:
        self.s.record_turn(text)

    def call(self, name: str, **args: Any) -> ToolResult:
        if self.s.done:
            raise _Over
        res = self.s.call(name, args)
        if res.done:
            raise _Over
        d = res.data or {}
        if "target" in d:
            self.target_seen = np.asarray(d["target"], float)
        if "yaw_deg" in d and name in ("rotate_target", "get_state", "move_target"):
            self.yaw = float(d["yaw_deg"])
        pose = d.get("pose")
        if isinstance(pose, dict) and "pos" in pose:
            self.arm = np.asarray(pose["pos"], float)
        if "robot" in d:
            self.arm = np.asarray(d["robot"], float)
        if "holding" in d:
            self.holding = d["holding"]
        return res

    def sync(self) -> None:
        """Read the true state (arm, target, yaw, holding) from get_state."""
        d = self.call("get_state").data
        self.target = np.asarray(d["target"], float)
        self.yaw = float(d.get("yaw_deg", 0.0))

    # ------------------------------------------------------------------ perception

    def locate(self, obj: str) -> Estimate | None:
        """The guide's number of locate calls, averaged, each read with the agent's error."""
        centers, ext, head, span = [], None, 0.0, (0.0, 0.0)
        tops: list[float] = []
        bottoms: list[float] = []
        for _ in range(self.g.locate_repeats):
            res = self.call("locate", object=obj)
            if res.is_error:
                continue
            d = res.data
            c = np.asarray(d["center"], float)
            dist = float(np.linalg.norm(c - self.arm)) if self.arm is not None else 1.0
            frac = min(1.0, dist / self.cfg.noise_ref_distance_m)
            std = self.cfg.perception_noise_m * max(self.cfg.near_noise_fraction, frac)
            if std > 0:
                c = c + self.rng.normal(0.0, std, 3) * np.array([1.0, 1.0, 0.5])
            centers.append(c)
            shift = float(c[2] - d["center"][2])  # the misreading moves the whole object
            if "top_z" in d:
                tops.append(float(d["top_z"]) + shift)
            if "bottom_z" in d:
                bottoms.append(float(d["bottom_z"]) + shift)
            ext = np.asarray(d["extent"], float)
            head = float(d.get("heading_deg", 0.0))
            sp = d.get("axis_span_m", [0.0, 0.0])
            span = (float(sp[0]), float(sp[1]))
        if not centers or ext is None:
            return None
        return Estimate(np.mean(centers, axis=0), ext, head, span,
                        float(np.mean(tops)) if tops else None,
                        float(np.mean(bottoms)) if bottoms else None)

    # ------------------------------------------------------------------ motion

    def stage(self, goal: np.ndarray) -> np.ndarray:
        """Move the target to ``goal`` with move_target calls (clipped per call by the harness).
        A slip sends a misjudged move that the agent does not notice unless the guide tells it to
        check the target before executing. Returns the goal, moved inside the workspace where the
        harness said it clipped."""
        goal = goal.copy()
        if self.target is None:
            self.sync()
        assert self.target is not None
        for _ in range(self.cfg.max_move_calls):
            delta = goal - self.target
            if float(np.linalg.norm(delta)) < 1e-4:
                break
            err = np.zeros(3)
            if self.cfg.slip_prob > 0 and self.rng.random() < self.cfg.slip_prob:
                v = self.rng.normal(size=3)
                err = v / (np.linalg.norm(v) + 1e-12) * self.cfg.slip_size_m
            sent = delta + err
            res = self.call("move_target", dx=round(float(sent[0]), 4),
                            dy=round(float(sent[1]), 4), dz=round(float(sent[2]), 4))
            if res.is_error:
                self.sync()
                continue
            d = res.data
            moved = float(d.get("moved_m", 0.0))
            seen = np.asarray(d["target"], float)
            norm = float(np.linalg.norm(sent))
            edge = [i for i, a in enumerate("xyz") if a in d.get("workspace_axes", [])]
            if edge:
                # the target cannot go there: settle for the edge of the workspace on those axes
                goal[edge] = seen[edge]
                self.target = seen
                continue
            # the agent believes it moved as intended: a slip goes unnoticed
            scale = min(1.0, moved / norm) if norm > 0 else 1.0
            self.target = seen - err * scale
        if self.g.check_target:
            for _ in range(3):
                d = self.call("get_state").data
                actual = np.asarray(d["target"], float)
                off = goal - actual
                if float(np.linalg.norm(off)) <= 0.005:
                    self.target = actual
                    break
                self.think(f"the target is {np.linalg.norm(off) * 100:.1f} cm off the plan; "
                           "correcting it before executing")
                self.target = actual
                res = self.call("move_target", dx=round(float(off[0]), 4),
                                dy=round(float(off[1]), 4), dz=round(float(off[2]), 4))
                if not res.is_error:
                    self.target = np.asarray(res.data["target"], float)
        return goal

    def turn_to(self, yaw: float) -> None:
        if self.yaw is None:
            self.sync()
        assert self.yaw is not None
        for _ in range(12):
            diff = (yaw - self.yaw + 180.0) % 360.0 - 180.0
            if abs(diff) < 0.5:
                break
            res = self.call("rotate_target", yaw_deg=round(diff, 2))
            if res.is_error:
                break
            self.yaw = float(res.data.get("yaw_deg", self.yaw + diff))

    def execute(self) -> dict[str, Any]:
        res = self.call("execute")
        if res.is_error:
            if "no executions left" in res.text:
                self.think("no executions left; ending the episode")
                self.end("out of executions")
            m = re.search(r"more than ([0-9.]+) m", res.text)
            if m:
                self.seg_limit = max(0.02, 0.9 * float(m.group(1)))
                return {"refused": True}
            return {"error": res.text}
        if res.data.get("blocked"):
            self.think("the arm was blocked on the way")
        return res.data

    def goto(self, point: np.ndarray, yaw: float | None = None, why: str = "") -> dict[str, Any]:
        """Stage and execute ``point`` as waypoints no longer than the guide's segment."""
        if why:
            self.think(f"{why}: waypoint ({point[0]:.3f}, {point[1]:.3f}, {point[2]:.3f})")
        if self.arm is None:
            self.sync()
        if self.target_seen is not None:
            # planning a new waypoint, it reads the target off the last result: a slip spoils
            # the waypoint it happened in, not the rest of the episode
            self.target = self.target_seen.copy()
        if yaw is not None:
            self.turn_to(yaw)
        out: dict[str, Any] = {}
        for _ in range(20):
            assert self.arm is not None
            gap = point - self.arm
            dist = float(np.linalg.norm(gap))
            limit = min(self.g.segment_m, self.seg_limit)
            step_to = point if dist <= limit else self.arm + gap * (limit / dist)
            got = self.stage(step_to)
            if dist <= limit:
                point = got
            elif np.any(got != step_to):
                point = point.copy()
                pinned = got != step_to
                point[pinned] = got[pinned]
            out = self.execute()
            if out.get("refused"):
                continue
            if "error" in out:
                break
            if dist <= limit:
                break
        return out

    def gripper(self, action: str) -> dict[str, Any]:
        res = self.call("gripper", action=action)
        return res.data if not res.is_error else {}

    def end(self, summary: str) -> None:
        self.call("end_episode", summary=summary)
        raise _Over

    # ------------------------------------------------------------------ the task

    def play(self) -> None:
        notes = "; ".join(self.g.notes)
        self.think(f"Instruction: {self.s.instruction!r}. Following the harness's operating "
                   f"guide" + (f" (notes: {notes})" if notes else "") + ".")
        if self.g.screenshot_at_start and "screenshot" in self.s.toolbox:
            self.call("screenshot")
        objects = list(self.call("list_objects").data.get("objects", []))
        plan = parse_instruction(self.s.instruction, objects)
        self.by_handle = bool(re.search(r"\bhandle\b", self.s.instruction.lower()))
        if plan.kind == "unsupported":
            self.think(f"I cannot turn this instruction into a pick or a place: {plan.why}")
            self.end("not a pick or place task")
        self.sync()
        if plan.kind == "lift":
            self.think(f"Plan: pick up {plan.obj} and hold it up.")
            while True:
                ok = self.pick(plan.obj)
                if not self.g.verify_before_end or self.attempts >= self.g.max_attempts:
                    break
                self.sync()
                if self.holding == plan.obj:
                    break
                self.think(f"check before ending: {plan.obj} is not in the gripper; picking again")
                self.recover()
            self.end(f"lifted {plan.obj}" if ok else f"tried to lift {plan.obj}")
        self.think(f"Plan: pick up {plan.obj}, then put it {plan.relation} {plan.support}.")
        for o in plan.mentioned:  # a first look at the other objects, before the arm is in the way
            if o != plan.obj:
                est = self.locate(o)
                if est is not None:
                    self.survey[o] = est
        while True:
            if not self.pick(plan.obj) and self.g.verify_grasp:
                self.think(f"no grasp on {plan.obj} after {self.attempts} attempts; giving up")
                self.end("could not grasp")
            self.place(plan)
            if not self.g.verify_before_end or self.attempts >= self.g.max_attempts:
                break
            if self.placed(plan):
                break
            self.think("check before ending: the placement is not right; trying again")
            self.recover()
        self.end(f"placed {plan.obj} {plan.relation} {plan.support}")

    def recover(self) -> None:
        """Open the gripper and back off upward before another attempt."""
        self.gripper("open")
        assert self.arm is not None
        self.goto(self.arm + np.array([0.0, 0.0, max(self.g.approach_height_m, 0.03)]), None,
                  "back off")

    def grasp_yaw(self, est: Estimate) -> float | None:
        """Fingers close along the gripper's heading: across an elongated object's long axis,
        or across a handle."""
        if not (est.elongated or self.by_handle):
            return None
        assert self.yaw is not None
        want = est.heading_deg + 90.0
        diff = (want - self.yaw + 90.0) % 180.0 - 90.0  # symmetric gripper: 180 deg ambiguity
        return self.yaw + diff

    def grasp_point(self, obj: str, est: Estimate) -> np.ndarray:
        p = est.center.copy()
        if self.by_handle:
            # a handle: the far end of the long axis (the nut's handle is about 5 cm long)
            h = math.radians(est.heading_deg)
            along = max(est.span[1] - 0.025, 0.0)
            p[:2] = p[:2] + along * np.array([math.cos(h), math.sin(h)])
        return p

    def pick(self, obj: str) -> bool:
        """The guide's pick procedure; True when the object ends up held (as far as the agent
        can tell from the tools' results). With ``verify_grasp`` it retries up to the guide's
        attempt limit."""
        while True:
            self.attempts += 1
            est = self.locate(obj)
            if est is None:
                self.think(f"cannot see {obj}")
                return False
            grasp = self.grasp_point(obj, est)
            yaw = self.grasp_yaw(est)
            grasp_z = float(est.center[2] + self.g.grasp_offset_z_m)
            above = np.array([grasp[0], grasp[1], est.top + self.g.approach_height_m])
            self.think(f"{obj} at ({est.center[0]:.3f}, {est.center[1]:.3f}, {est.center[2]:.3f})"
                       f", size ({est.extent[0]:.3f}, {est.extent[1]:.3f}, {est.extent[2]:.3f});"
                       f" grasp at z {grasp_z:.3f} (attempt {self.attempts})")
            for step in self.g.pick_steps:
                if step == "open":
                    self.gripper("open")
                elif step == "approach":
                    self.goto(above, yaw, f"approach above {obj}")
                    if self.g.relocate_near:
                        near = self.locate(obj)
                        if near is not None:
                            grasp = self.grasp_point(obj, near)
                            grasp_z = float(near.center[2] + self.g.grasp_offset_z_m)
                            est = near
                            self.think(f"up close, {obj} is at ({near.center[0]:.3f}, "
                                       f"{near.center[1]:.3f}, {near.center[2]:.3f})")
                            self.goto(np.array([grasp[0], grasp[1], above[2]]), None,
                                      "correct the approach")
                elif step == "descend":
                    self.goto(np.array([grasp[0], grasp[1], grasp_z]), yaw,
                              f"descend to the grasp height of {obj}")
                elif step == "close":
                    self.gripper("close")
                elif step == "lift":
                    assert self.arm is not None
                    up = self.arm + np.array([0.0, 0.0, self.g.lift_height_m])
                    self.goto(up, None, f"lift {obj}")
                else:
                    self.think(f"the guide's pick step {step!r} means nothing to me; skipped")
            self.grasp = {"obj": obj, "est": est, "z": grasp_z, "xy": grasp[:2].copy()}
            held = self.holding == obj
            if not self.g.verify_grasp:
                return held
            if held:
                self.think(f"holding {obj}")
                return True
            if self.attempts >= self.g.max_attempts:
                return False
            self.think(f"the gripper is not holding {obj}; opening and trying again")
            self.recover()

    def place(self, plan: Plan) -> None:
        sup = self.locate(plan.support)
        if sup is None:
            sup = self.survey.get(plan.support)
            if sup is None:
                self.think(f"cannot see {plan.support}")
                return
            self.think(f"cannot see {plan.support} now; using where I saw it first")
        others = [o for o in plan.mentioned if o not in (plan.obj, plan.support)]
        tops = [sup.top] + [self.survey[o].top for o in others if o in self.survey]
        est: Estimate = self.grasp.get("est") or sup
        below = float(self.grasp.get("z", est.center[2])) - est.bottom  # gripper above obj bottom
        offset = np.asarray(self.grasp.get("xy", est.center[:2])) - est.center[:2]
        if self.by_handle:
            # held by the handle: the ring's centre, not the points' centroid, goes over the peg
            h = math.radians(est.heading_deg)
            ring = est.span[0] + 0.044
            offset = offset - ring * np.array([math.cos(h), math.sin(h)])
        level = sup.bottom + 0.005 if plan.relation == "in" else sup.top
        for step in self.g.place_steps:
            assert self.arm is not None
            if step == "carry":
                z = max(tops) + self.g.carry_clearance_m + below
                self.goto(np.array([self.arm[0], self.arm[1], max(z, self.arm[2])]), None,
                          "rise to carry height")
                yaw = None
                if self.g.align_yaw and self.yaw is not None:
                    sup_head = sup.heading_deg if sup.elongated else 0.0
                    d = (sup_head - est.heading_deg + 45.0) % 90.0 - 45.0
                    yaw = self.yaw + d
                    c, s_ = math.cos(math.radians(d)), math.sin(math.radians(d))
                    offset = np.array([[c, -s_], [s_, c]]) @ offset
                xy = sup.center[:2] + offset
                self.goto(np.array([xy[0], xy[1], max(z, self.arm[2])]), yaw,
                          f"carry over {plan.support}")
            elif step == "lower":
                z = level + self.g.release_height_m + below
                self.goto(np.array([self.arm[0], self.arm[1], z]), None,
                          f"lower {plan.obj} {plan.relation} {plan.support}")
            elif step == "release":
                self.gripper("open")
            elif step == "retreat":
                up = self.arm + np.array([0.0, 0.0, self.g.retreat_height_m])
                self.goto(up, None, "retreat")
            else:
                self.think(f"the guide's place step {step!r} means nothing to me; skipped")

    def placed(self, plan: Plan) -> bool:
        obj, sup = self.locate(plan.obj), self.locate(plan.support)
        if obj is None or sup is None:
            return False
        d = float(np.linalg.norm(obj.center[:2] - sup.center[:2]))
        tol = max(0.02, float(min(sup.extent[:2])) / 2)
        if plan.relation == "on":
            ok = d < tol and abs(obj.bottom - sup.top) < 0.02
        else:
            ok = d < max(tol, 0.03) and obj.bottom < sup.top
        self.think(f"check: {plan.obj} is {d * 100:.1f} cm from {plan.support}'s centre; "
                   f"{'done' if ok else 'not done'}")
        return ok and self.holding != plan.obj
