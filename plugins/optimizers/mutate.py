"""The ``mutate`` optimizer: a model-free search over bounded harness changes.

Each round it reads the evidence manifest, picks one failure mechanism (the most frequent
specific failure signature, seeded tie-breaking, sometimes a less frequent one), maps it to a
catalogue of bounded changes (a number in ``harness.yaml``'s ``guide``, ``params`` or ``limits``;
a rule switched on or off with its line in the prompt), samples one (direction and magnitude are
drawn, so some proposals are regressions), applies it to ``harness.yaml`` and to the prompt's
tagged line, and makes exactly one commit. Changes the rejected log names are not repeated.

Commit subject: ``mutate: <key> <old> -> <new> [change: <key>=<new>]``; the change id in brackets
is what the rejected log is matched on. See ``docs/optimizers.md`` for the catalogue.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import yaml
from hevo.core import (
    GateError,
    HarnessError,
    Optimizer,
    PluginConfig,
    Proposal,
    ProposalRequest,
    git,
    is_protected,
)
from pydantic import Field

MANIFEST = "harness.yaml"
CHANGE_RE = re.compile(r"\[change: ([^\]=\s]+)=([^\]\s]+)\]")
SUBJECT_RE = re.compile(r"^mutate: (\S+) (\S+) -> \S+ \[change: ")
SUBJECT_NEW_RE = re.compile(r"^mutate: (\S+) (\S+) -> (\S+) \[change: ")
MARKER_FMT = "[{key}]"
BOLD_BEFORE = re.compile(r"\*\*([^*]+)\*\*[^\[\]*]*$")
NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


# --------------------------------------------------------------------------- the catalogue


@dataclass(frozen=True)
class Knob:
    """One bounded thing the optimizer may change."""

    key: str  # "guide.pick.grasp_offset_z_m", "params.max_translation_m", "limits.max_turns"
    kind: str  # "float", "int", "bool" or "choice"
    lo: float = 0.0
    hi: float = 0.0
    steps: tuple[float, ...] = ()
    choices: tuple[str, ...] = ()
    rule: str = ""  # for a bool: the prompt's rule line (without the marker)


KNOBS: dict[str, Knob] = {k.key: k for k in (
    Knob("guide.pick.grasp_offset_z_m", "float", -0.04, 0.03, (0.0025, 0.005, 0.01)),
    Knob("guide.pick.approach_height_m", "float", 0.01, 0.2, (0.01, 0.02, 0.04)),
    Knob("guide.pick.lift_height_m", "float", 0.02, 0.3, (0.02, 0.05)),
    Knob("guide.pick.max_attempts", "int", 1, 5, (1,)),
    Knob("guide.perception.locate_repeats", "int", 1, 5, (1, 2)),
    Knob("guide.motion.segment_m", "float", 0.05, 0.6, (0.05, 0.1)),
    Knob("guide.place.carry_clearance_m", "float", 0.01, 0.15, (0.01, 0.02)),
    Knob("guide.place.release_height_m", "float", 0.0, 0.1, (0.005, 0.01, 0.02)),
    Knob("guide.place.retreat_height_m", "float", 0.02, 0.2, (0.02, 0.05)),
    Knob("params.max_translation_m", "float", 0.02, 0.3, (0.02, 0.05)),
    Knob("params.max_segment_m", "float", 0.1, 0.8, (0.05, 0.1)),
    Knob("params.max_executes", "int", 10, 80, (5, 10)),
    Knob("params.execute_max_steps", "int", 50, 600, (25, 50, 100)),
    Knob("params.execute_tolerance_m", "float", 0.002, 0.02, (0.0025, 0.005)),
    Knob("params.gripper_settle_steps", "int", 0, 40, (2, 4, 8)),
    Knob("params.locate_trim_pct", "float", 0.0, 10.0, (1.0, 2.0, 5.0)),
    Knob("limits.max_turns", "int", 20, 300, (10, 20)),
    Knob("params.locate_center", "choice", choices=("mean", "bbox")),
    Knob("params.screenshot_after_execute", "bool",
         rule="- `execute` attaches a fresh screenshot to its result: look at it before the "
              "next move."),
    Knob("guide.observe.screenshot_at_start", "bool",
         rule="- **Look first.** Take a screenshot before the first move to see the scene and "
              "the target gripper."),
    Knob("guide.pick.verify_grasp", "bool",
         rule="- **Verify the grasp.** After the lift, read `holding` in the result. If it is "
              "not the object, open the gripper, back off upward, locate the object again and "
              "grasp again, up to the attempt limit."),
    Knob("guide.perception.relocate_near", "bool",
         rule="- **Locate again up close.** At the approach waypoint, call `locate` again and "
              "correct the waypoint before descending: objects may have settled, and estimates "
              "are better with the gripper near the object."),
    Knob("guide.motion.check_target", "bool",
         rule="- **Check the target before executing.** Before each `execute`, compare the "
              "target in the last result with the waypoint you planned and correct it if it is "
              "off by more than 5 mm."),
    Knob("guide.place.align_yaw", "bool",
         rule="- **Align the heading.** Before lowering a held object onto its support, turn the "
              "target gripper so the object's heading matches the support's (modulo 90 deg)."),
    Knob("guide.finish.verify_before_end", "bool",
         rule="- **Verify before ending.** Before `end_episode`, check the outcome: for a lift, "
              "that the gripper still holds the object; for a placement, locate both objects "
              "and check the object is on or in its support. If not, pick and place again, "
              "within the attempt limit."),
)}


@dataclass(frozen=True)
class Remedy:
    """A knob and the direction the mechanism suggests: +1/-1 for numbers, the value otherwise."""

    key: str
    toward: Any
    cause: str
    effect: str
    weight: float = 1.0


def _r(key: str, toward: Any, cause: str, effect: str, weight: float = 1.0) -> Remedy:
    return Remedy(key, toward, cause, effect, weight)


#: failure mechanism (a signature, or signature:detail) -> remedies to sample from
MECHANISMS: dict[str, tuple[Remedy, ...]] = {
    "never_grasped": (
        _r("guide.pick.grasp_offset_z_m", -1, "the fingers close too high on the object (the "
           "located centre sits above the true middle)", "grasps lower, so more closes hold the "
           "object", 2.0),
        _r("params.locate_center", "bbox", "locate's mean of the visible points is biased up and "
           "toward the cameras", "the centre estimate moves to the middle of the object", 1.5),
        _r("guide.perception.relocate_near", True, "the estimate is taken from far away, before "
           "objects settle", "a second, closer estimate corrects the grasp point", 1.5),
        _r("guide.pick.verify_grasp", True, "a missed grasp is never noticed", "missed grasps are "
           "retried instead of ending the episode", 1.5),
        _r("params.execute_tolerance_m", -1, "executions stop short of the grasp height",
           "the fingers get closer to the planned grasp height"),
        _r("guide.perception.locate_repeats", +1, "one noisy reading decides the grasp point",
           "averaging readings reduces the grasp point's error"),
        _r("guide.motion.check_target", True, "a misjudged move sends the gripper to the wrong "
           "place unnoticed", "slips are corrected before executing"),
        _r("params.locate_trim_pct", +1, "stray points inflate the object's extent",
           "tops and sizes are read without outliers", 0.7),
    ),
    "closed_on_nothing": (
        _r("guide.pick.grasp_offset_z_m", -1, "the fingers close above the object",
           "grasps lower, so the fingers close on the object", 2.0),
        _r("guide.pick.verify_grasp", True, "a grasp that closed on nothing is not retried",
           "an empty close is followed by another attempt", 1.5),
        _r("params.locate_center", "bbox", "the centre estimate is biased toward the cameras",
           "the fingers close around the object's middle"),
        _r("guide.perception.relocate_near", True, "the grasp point comes from a far estimate",
           "a closer estimate places the fingers around the object"),
        _r("params.gripper_settle_steps", +1, "the gripper is still closing when the arm moves",
           "the fingers finish closing before the lift", 0.7),
    ),
    "dropped_while_holding": (
        _r("params.gripper_settle_steps", +1, "the arm lifts before the fingers have closed",
           "a firmer grasp before moving", 2.0),
        _r("guide.pick.grasp_offset_z_m", -1, "the object is held near its top edge",
           "a deeper grasp holds the object better", 1.5),
        _r("guide.pick.verify_grasp", True, "a lost object is not noticed",
           "a dropped object is picked again"),
        _r("guide.finish.verify_before_end", True, "the episode ends without checking the outcome",
           "a failed pick or place is redone before ending"),
    ),
    "released_not_placed": (
        _r("guide.place.release_height_m", -1, "the object is released too high over its "
           "support and falls off", "a lower release lands the object in place", 2.0),
        _r("params.locate_center", "bbox", "the support's centre estimate is biased",
           "the object is released over the support's middle"),
        _r("guide.perception.locate_repeats", +1, "one noisy reading of the support decides the "
           "place point", "a better place point"),
        _r("guide.finish.verify_before_end", True, "a failed placement is not noticed",
           "a failed placement is redone"),
        _r("guide.place.align_yaw", True, "the held object is misaligned with its support",
           "the object is turned to the support's heading before release", 0.7),
        _r("guide.place.carry_clearance_m", +1, "the carried object brushes the support",
           "the object is carried higher over the support", 0.7),
    ),
    "target_not_reached": (
        _r("params.execute_max_steps", +1, "executions run out of controller steps",
           "long waypoints are reached"),
        _r("guide.motion.segment_m", -1, "waypoints are long", "shorter waypoints are reached"),
        _r("guide.pick.approach_height_m", +1, "the arm runs into objects on its way down",
           "a higher approach clears the objects"),
    ),
    "blocked": (
        _r("guide.pick.approach_height_m", +1, "the gripper runs into the object on its way to "
           "the approach waypoint", "the approach clears the object", 1.5),
        _r("guide.place.carry_clearance_m", +1, "the carried object runs into the support",
           "the carry clears the support"),
        _r("params.locate_trim_pct", +1, "stray points make objects look larger or taller",
           "waypoints are planned from clean extents"),
        _r("guide.motion.check_target", True, "a misjudged move drives the arm into something",
           "slips are corrected before executing"),
    ),
    "target_clipped": (
        _r("guide.place.carry_clearance_m", -1, "the carry height is above the workspace",
           "the carry stays inside the workspace"),
        _r("params.locate_trim_pct", +1, "stray points put an object's top far too high",
           "heights are planned from clean extents"),
    ),
    "turn_limit": (
        _r("params.max_translation_m", +1, "each move covers little ground, so the episode runs "
           "out of tool calls", "fewer calls per waypoint", 1.5),
        _r("limits.max_turns", +1, "the episode runs out of tool calls", "more calls to finish",
           1.5),
        _r("guide.perception.locate_repeats", -1, "repeated locate calls use up the turns",
           "fewer calls spent on perception"),
        _r("guide.observe.screenshot_at_start", False, "screenshots cost turns",
           "one call saved per episode", 0.5),
        _r("guide.motion.segment_m", +1, "many short waypoints", "fewer executions"),
    ),
    "time_limit": (
        _r("params.screenshot_after_execute", False, "rendering a screenshot per execution is "
           "slow", "faster executions"),
        _r("params.execute_max_steps", -1, "executions run long", "shorter executions"),
    ),
    "tool_errors:segment": (
        _r("guide.motion.segment_m", -1, "staged waypoints exceed execute's segment limit",
           "waypoints within the limit are not refused", 1.5),
        _r("params.max_segment_m", +1, "execute refuses long segments", "fewer refusals"),
    ),
    "tool_errors:executes": (
        _r("params.max_executes", +1, "the episode runs out of executions",
           "enough executions to finish"),
    ),
    "tool_errors:visibility": (
        _r("params.locate_trim_pct", +1, "perception struggles with partly hidden objects",
           "estimates from the points that are seen"),
    ),
    "premature_end": (
        _r("guide.finish.verify_before_end", True, "the agent ends the episode without checking",
           "a failed attempt is redone before ending", 1.5),
        _r("guide.pick.verify_grasp", True, "a failed grasp goes unnoticed until the end",
           "failed grasps are retried"),
        _r("guide.pick.lift_height_m", +1, "the lift is too small for the detector",
           "the object ends clearly above the table", 0.5),
    ),
}

#: signatures that say little about the cause; used only when nothing specific is left
GENERIC = ("premature_end", "tool_errors", "agent_stopped", "agent_crash", "infra_error")


# --------------------------------------------------------------------------- file edits


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(round(v, 4))
    return str(v)


def _parse_value(text: str) -> Any:
    """A value as :func:`_fmt_value` wrote it in a commit subject."""
    v = yaml.safe_load(text)
    return v if isinstance(v, bool | int | float) else text


def _get(d: dict[str, Any], path: list[str]) -> Any:
    cur: Any = d
    for p in path:
        if not isinstance(cur, dict) or p not in cur:
            raise KeyError(".".join(path))
        cur = cur[p]
    return cur


def _set(d: dict[str, Any], path: list[str], value: Any) -> None:
    cur = d
    for p in path[:-1]:
        nxt = cur.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            cur[p] = nxt
        cur = nxt
    cur[path[-1]] = value


def set_yaml_scalar(text: str, path: list[str], value: Any) -> str:
    """Set one scalar in a block-style YAML document, keeping its comments and layout; falls
    back to a plain dump where the line edit cannot be made safely."""
    want = yaml.safe_load(text) or {}
    _set(want, path, value)
    lines = text.splitlines(keepends=True)
    start, end, parent_indent = 0, len(lines), -1
    found: int | None = None
    for depth, key in enumerate(path):
        found = None
        child: int | None = None
        i = start
        while i < end:
            line = lines[i]
            body = line.lstrip(" ")
            if not body.strip() or body.startswith("#"):
                i += 1
                continue
            ind = len(line) - len(body)
            if ind <= parent_indent:
                break
            if child is None:
                child = ind
            if ind == child and re.match(rf"{re.escape(key)}\s*:", body):
                found = i
                break
            i += 1
        if found is None or child is None:
            break
        if depth < len(path) - 1:
            parent_indent = child
            start = found + 1
            j = start
            while j < len(lines):
                b = lines[j].lstrip(" ")
                if b.strip() and not b.startswith("#") and len(lines[j]) - len(b) <= child:
                    break
                j += 1
            end = j
    if found is not None:
        line = lines[found].rstrip("\n")
        m = re.match(r"^(\s*[^:#]+:[ \t]*)([^#]*?)([ \t]*#.*)?$", line)
        if m and m.group(2).strip() and not m.group(2).strip().startswith(("{", "[", "|", ">")):
            head, old, comment = m.group(1), m.group(2), m.group(3) or ""
            new_val = _fmt_value(value)
            if comment:
                col = len(head) + len(old) + (len(comment) - len(comment.lstrip()))
                pad = max(1, col - len(head) - len(new_val))
                comment = " " * pad + comment.lstrip()
            lines[found] = head + new_val + comment + "\n"
            out = "".join(lines)
            if yaml.safe_load(out) == want:
                return out
    return yaml.safe_dump(want, sort_keys=False)


def set_prompt_value(text: str, key: str, value: Any) -> str | None:
    """Update the **value** tagged ``[key]`` in the prompt; None when the prompt does not state
    it."""
    marker = MARKER_FMT.format(key=key)
    at = text.find(marker)
    if at < 0:
        return None
    m = BOLD_BEFORE.search(text[:at])
    if not m:
        return None
    shown = m.group(1)
    if isinstance(value, int | float) and not isinstance(value, bool):
        new_shown = NUMBER.sub(_fmt_value(value), shown, count=1)
    else:
        new_shown = str(value)
    out = text[: m.start(1)] + new_shown + text[m.end(1):]
    rest = out[at + len(new_shown) - len(shown) + len(marker):]
    if marker in rest:  # stated twice: update every occurrence
        nxt = set_prompt_value(rest, key, value)
        if nxt is not None:
            out = out[: len(out) - len(rest)] + nxt
    return out


def _item_span(lines: list[str], i: int) -> tuple[int, int]:
    """The list item (or paragraph) containing line ``i``: lines [a, b)."""
    a = i
    while a > 0 and not lines[a].lstrip().startswith("- ") and lines[a - 1].strip():
        a -= 1
    b = i + 1
    while b < len(lines) and lines[b].strip() and not lines[b].lstrip().startswith(("- ", "#")):
        b += 1
    return a, b


def _wrap(text: str, width: int = 98) -> list[str]:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if cur and len(cur) + 1 + len(w) > width:
            lines.append(cur)
            cur = "  " + w
        else:
            cur = f"{cur} {w}" if cur else w
    if cur:
        lines.append(cur)
    return lines


def set_prompt_rule(text: str, key: str, on: bool, rule: str) -> str:
    """Add the rule tagged ``[key]`` under ``## Rules`` (on), or remove its list item (off)."""
    marker = MARKER_FMT.format(key=key)
    lines = text.splitlines()
    if not on:
        while True:
            hit = next((i for i, ln in enumerate(lines) if marker in ln), None)
            if hit is None:
                break
            a, b = _item_span(lines, hit)
            del lines[a:b]
        return "\n".join(lines).rstrip("\n") + "\n"
    if marker in text:
        return text
    new = _wrap(f"{rule} {marker}")
    head = next((i for i, ln in enumerate(lines) if ln.strip().lower() == "## rules"), None)
    if head is None:
        lines += ["", "## Rules", "", *new]
    else:
        j = head + 1
        while j < len(lines) and not lines[j].startswith("#"):
            j += 1
        k = j
        while k > head + 1 and not lines[k - 1].strip():
            k -= 1
        lines[k:k] = new
    return "\n".join(lines).rstrip("\n") + "\n"


# --------------------------------------------------------------------------- the optimizer


@dataclass
class Change:
    key: str
    old: Any
    new: Any
    remedy: Remedy
    expected: bool  # the draw went the way the mechanism suggests
    step: float | None = None

    @property
    def change_id(self) -> str:
        return f"{self.key}={_fmt_value(self.new)}"


def _git(wt: Path, *args: str, check: bool = True) -> str:
    try:
        return git(wt, *args, check=check)
    except HarnessError as e:
        raise GateError(f"mutate: {e}") from e


class MutateOptimizer(Optimizer):
    """Evidence-driven random search over a catalogue of bounded harness changes."""

    name: ClassVar[str] = "mutate"

    class Config(PluginConfig):
        seed_offset: int = Field(
            0, ge=0, le=2**31 - 1,
            description="Added to the request's seed: a different search from the same "
                        "campaign seed.")
        expected_direction_prob: float = Field(
            0.75, ge=0.0, le=1.0,
            description="Probability that a numeric change goes the way the failure mechanism "
                        "suggests (otherwise the opposite way).")
        explore_prob: float = Field(
            0.2, ge=0.0, le=1.0,
            description="Probability of working on a less frequent failure mechanism than the "
                        "most frequent one.")
        step_scale: float = Field(
            1.0, gt=0.0, le=4.0,
            description="Multiplies every numeric step size of the catalogue (the maximum step "
                        "of a knob is its largest catalogue step times this).")
        harm_scale: float = Field(
            1.0, gt=0.0, le=8.0,
            description="Multiplies the step of a numeric change drawn against the suggested "
                        "direction (on top of `step_scale`): how large a harmful edit can be.")
        repairs: bool = Field(
            True,
            description="Whether a change may move a knob back the way it came: undo part of "
                        "a change an ancestor of the champion made (false: what it broke stays "
                        "broken unless another knob makes up for it; an exact revert of a "
                        "promoted change is never proposed either way).")
        max_candidates: int = Field(
            200, ge=1, le=10000,
            description="Candidate changes tried before giving up (each is checked against the "
                        "rejected log and the protected paths).")

    config: Config
    _explored: str | None = None  # the mechanism the last proposal explored, if any
    _history: dict[str, list[Any]] = {}  # per proposal: replaced in propose, never mutated

    # ---- evidence

    def mechanisms(self, manifest: dict[str, Any]) -> list[tuple[str, int]]:
        """Failure mechanisms of the evidence with their counts, specific ones first."""
        counts: dict[str, int] = {k: int(v) for k, v in
                                  (manifest.get("signature_counts") or {}).items()}
        if "tool_errors" in counts:
            detail: dict[str, int] = {}
            for case in manifest.get("cases", []):
                seen = set()
                for e in case.get("timeline", []):
                    if e.get("kind") != "tool_call" or not e.get("is_error"):
                        continue
                    t = str(e.get("text", ""))
                    if "refused" in t and "from the arm" in t:
                        seen.add("tool_errors:segment")
                    elif "no executions left" in t:
                        seen.add("tool_errors:executes")
                    elif "not visible" in t:
                        seen.add("tool_errors:visibility")
                for s in seen:
                    detail[s] = detail.get(s, 0) + 1
            counts.update(detail)
        specific = sorted(((k, v) for k, v in counts.items() if k not in GENERIC and v > 0),
                          key=lambda kv: -kv[1])
        generic = sorted(((k, v) for k, v in counts.items() if k in GENERIC and v > 0),
                         key=lambda kv: -kv[1])
        return specific + generic

    # ---- proposing

    def propose(self, request: ProposalRequest) -> Proposal:
        wt = request.worktree
        self._explored = None
        rng = np.random.default_rng([int(request.seed), int(request.round),
                                     int(request.attempt), int(self.config.seed_offset)])
        avoid = self._rejected_ids(request) | self._reverts(request)
        self._history = {} if self.config.repairs else self._history_of(request)
        head = _git(wt, "rev-parse", "HEAD")
        if request.repair:
            failed = CHANGE_RE.search(_git(wt, "log", "-1", "--format=%B", head, check=False))
            if failed and head != request.champion:
                avoid.add(f"{failed.group(1)}={failed.group(2)}")
        if head != request.champion or _git(wt, "status", "--porcelain"):
            _git(wt, "reset", "-q", "--hard", request.champion)

        manifest_path = request.evidence_dir / "manifest.json"
        evidence: dict[str, Any] = {}
        if manifest_path.is_file():
            evidence = json.loads(manifest_path.read_text())
        harness_raw = yaml.safe_load((wt / MANIFEST).read_text()) or {}
        prompt_file = str(harness_raw.get("prompt") or "prompt.md")

        mechs = self.mechanisms(evidence)
        counts = dict(mechs)
        order = self._mechanism_order(mechs, rng)
        tried = 0
        for mech in order:
            remedies = list(MECHANISMS.get(mech, ()))
            if not remedies:
                continue
            w = np.array([r.weight for r in remedies], float)
            idx = rng.choice(len(remedies), size=len(remedies), replace=False, p=w / w.sum())
            for i in idx:
                for _ in range(3):  # a few draws of direction and size per remedy
                    tried += 1
                    if tried > self.config.max_candidates:
                        break
                    change = self._draw(remedies[int(i)], harness_raw, rng)
                    if change is None:
                        break
                    if change.change_id in avoid or self._undoes(change):
                        continue
                    edits = self._edits(change, wt, prompt_file)
                    if self._blocked(change, request, edits):
                        avoid.add(change.change_id)
                        break
                    return self._commit(request, change, mech, counts.get(mech, 0), evidence,
                                        prompt_file, edits)
        # nothing the evidence points at is left: any knob, as exploration
        keys = [k for k in KNOBS if k in _known_keys(harness_raw)]
        for k in rng.permutation(keys):
            knob = KNOBS[str(k)]
            toward: Any = bool(rng.random() < 0.5) if knob.kind == "bool" else (
                str(rng.choice(knob.choices)) if knob.kind == "choice" else
                int(rng.choice([-1, 1])))
            rem = Remedy(knob.key, toward, "no failure mechanism points anywhere new",
                         "unknown: an exploratory change")
            change = self._draw(rem, harness_raw, rng)
            if change is None or change.change_id in avoid or self._undoes(change):
                continue
            edits = self._edits(change, wt, prompt_file)
            if self._blocked(change, request, edits):
                continue
            return self._commit(request, change, "exploration", 0, evidence, prompt_file, edits)
        raise GateError("mutate: every change the catalogue allows here was rejected before or "
                        "touches a protected path; nothing left to propose")

    def _mechanism_order(self, mechs: list[tuple[str, int]], rng: np.random.Generator
                         ) -> list[str]:
        if not mechs:
            return []
        top = mechs[0][1]
        best = [k for k, v in mechs if v == top and k not in GENERIC] or [mechs[0][0]]
        first = str(rng.choice(best))
        rest = [k for k, _ in mechs if k != first]
        self._explored = None
        if rest and rng.random() < self.config.explore_prob:
            counts = np.array([v for k, v in mechs if k != first], float)
            first = str(rng.choice(rest, p=counts / counts.sum()))
            rest = [k for k, _ in mechs if k != first]
            self._explored = first
        return [first, *rest]

    def _rejected_ids(self, request: ProposalRequest) -> set[str]:
        ids: set[str] = set()
        for entry in request.rejected:
            for m in CHANGE_RE.finditer(entry.summary or ""):
                ids.add(f"{m.group(1)}={m.group(2)}")
            if entry.commit:
                msg = _git(request.worktree, "log", "-1", "--format=%B", entry.commit,
                           check=False)
                for m in CHANGE_RE.finditer(msg):
                    ids.add(f"{m.group(1)}={m.group(2)}")
        return ids

    def _history_of(self, request: ProposalRequest) -> dict[str, list[Any]]:
        """Per knob, the values it had along the champion's ancestry (oldest first), from the
        subjects of the promoted changes."""
        out: dict[str, list[Any]] = {}
        log = _git(request.worktree, "log", "--reverse", "--format=%s", request.champion,
                   check=False)
        for line in log.splitlines():
            m = SUBJECT_NEW_RE.match(line)
            if m:
                out.setdefault(m.group(1), []).extend([_parse_value(m.group(2)),
                                                       _parse_value(m.group(3))])
        return out

    def _undoes(self, change: Change) -> bool:
        """True when ``change`` moves its knob back toward a value it had before (a repair),
        with ``repairs: false``."""
        past = self._history.get(change.key)
        if not past:
            return False
        if change.step is None:
            return any(_fmt_value(v) == _fmt_value(change.new) for v in past[:-1])
        try:
            last_move = float(past[-1]) - float(past[-2])
        except (TypeError, ValueError):
            return False
        return last_move * (float(change.new) - float(change.old)) < 0

    def _reverts(self, request: ProposalRequest) -> set[str]:
        """Change ids that would undo a change the champion was promoted with."""
        out: set[str] = set()
        log = _git(request.worktree, "log", "--format=%s", request.champion, check=False)
        for line in log.splitlines():
            m = SUBJECT_RE.match(line)
            if m:
                out.add(f"{m.group(1)}={m.group(2)}")
        return out

    def _draw(self, rem: Remedy, raw: dict[str, Any], rng: np.random.Generator
              ) -> Change | None:
        knob = KNOBS.get(rem.key)
        if knob is None:
            return None
        path = knob.key.split(".")
        try:
            old = _get(raw, path)
        except KeyError:
            if knob.key == "limits.max_turns":
                old = 80  # the manifest's default
            elif knob.kind == "bool" and knob.key.startswith("guide."):
                old = False
            else:
                return None
        if knob.kind == "bool":
            new: Any = bool(rem.toward)
            return None if bool(old) == new else Change(knob.key, old, new, rem, True)
        if knob.kind == "choice":
            new = str(rem.toward)
            return None if str(old) == new or new not in knob.choices else \
                Change(knob.key, old, new, rem, True)
        if isinstance(old, bool) or not isinstance(old, int | float):
            return None
        expected = bool(rng.random() < self.config.expected_direction_prob)
        sign = int(rem.toward) if expected else -int(rem.toward)
        step = float(rng.choice(knob.steps)) * self.config.step_scale
        if not expected:
            step *= self.config.harm_scale
        if knob.kind == "int":
            step = float(max(1, round(step)))
            new = int(min(knob.hi, max(knob.lo, int(old) + sign * int(step))))
        else:
            new = round(min(knob.hi, max(knob.lo, float(old) + sign * step)), 4)
        if abs(float(new) - float(old)) < 1e-9:
            return None
        return Change(knob.key, old, new, rem, expected, sign * step)

    def _edits(self, change: Change, wt: Path, prompt_file: str) -> dict[str, str]:
        """The new text of every file the change touches (only files that change)."""
        knob = KNOBS[change.key]
        out: dict[str, str] = {}
        mtext = (wt / MANIFEST).read_text()
        new_m = set_yaml_scalar(mtext, change.key.split("."), change.new)
        if new_m != mtext:
            out[MANIFEST] = new_m
        ppath = wt / prompt_file
        if ppath.is_file():
            text = ppath.read_text()
            if knob.kind == "bool":
                new_p = set_prompt_rule(text, change.key, bool(change.new), knob.rule)
            else:
                new_p = set_prompt_value(text, change.key, change.new) or text
            if new_p != text:
                out[prompt_file] = new_p
        return out

    def _blocked(self, change: Change, request: ProposalRequest, edits: dict[str, str]
                 ) -> str | None:
        if not edits:
            return "the change edits nothing"
        for f in edits:
            pat = is_protected(f, request.protected_paths, key=change.key)
            if pat:
                return f"{f} is protected by {pat!r}"
        return None

    # ---- the commit

    def _commit(self, request: ProposalRequest, change: Change, mech: str, mech_count: int,
                evidence: dict[str, Any], prompt_file: str, edits: dict[str, str]) -> Proposal:
        wt = request.worktree
        knob = KNOBS[change.key]
        for f, text in edits.items():
            (wt / f).write_text(text)
        touched = list(edits)
        if prompt_file in edits:
            verb = ("added" if change.new else "removed") if knob.kind == "bool" else "updated"
            what = "the rule" if knob.kind == "bool" else "the value"
            prompt_note = f"{prompt_file}: {verb} {what} tagged [{change.key}]"
        else:
            prompt_note = f"{prompt_file}: does not state it, unchanged"

        top_count = max([v for k, v in self.mechanisms(evidence) if k not in GENERIC] or [0])
        n = int(evidence.get("n", 0))
        succ = int(evidence.get("successes", 0))
        counts = evidence.get("signature_counts") or {}
        failures = n - succ
        cases = [c["case"] for c in evidence.get("cases", [])
                 if mech.split(":")[0] in c.get("signatures", [])]
        sig_text = ", ".join(f"{k} x{v}" for k, v in counts.items()) or "none"
        how = ""
        if change.step is not None:
            def num(v: float) -> str:
                return str(max(1, round(v))) if knob.kind == "int" else _fmt_value(v)

            sizes = ", ".join(num(s * self.config.step_scale) for s in knob.steps)
            how = (f"; direction drawn with p={self.config.expected_direction_prob:g} of going "
                   f"the suggested way ({'it did' if change.expected else 'it did not'}), step "
                   f"{num(abs(change.step))} of {{{sizes}}}")
        subject = (f"mutate: {change.key} {_fmt_value(change.old)} -> {_fmt_value(change.new)} "
                   f"[change: {change.change_id}]")
        direction = ""
        if change.step is not None and not change.expected:
            direction = (" This draw goes against the suggested direction, so it may well "
                         "regress.")
        body = [
            f"Evidence: {succ}/{n} successes on {evidence.get('case_set', '?')}; failure "
            f"signatures: {sig_text}.",
            (f"Mechanism: none left to address ({failures} failed cases); an exploratory "
             "change." if mech == "exploration" else
             f"Mechanism: {mech} ({mech_count} of {failures} failed cases"
             + (f": {', '.join(cases[:8])}{', ...' if len(cases) > 8 else ''}" if cases else "")
             + ")" + (f"; a less frequent mechanism, explored with p="
                      f"{self.config.explore_prob:g}" if mech == self._explored else
                      "; the more frequent ones had no change left to try"
                      if mech_count < top_count else "")
             + "."),
            f"Suspected cause: {change.remedy.cause}.",
            f"Change: {change.key} {_fmt_value(change.old)} -> {_fmt_value(change.new)} in "
            f"{MANIFEST}; {prompt_note}.",
            f"Expected effect: {change.remedy.effect}.{direction}",
            f"Search: round {request.round}, attempt {request.attempt}, seed {request.seed}"
            f"{how}." + (f" Repairing after: {' | '.join(request.repair)[:300]}"
                         if request.repair else ""),
        ]
        message = subject + "\n\n" + "\n".join(body) + "\n"
        _git(wt, "add", "--", *touched)
        _git(wt, "-c", "user.name=hevo-mutate", "-c", "user.email=mutate@hevo.local",
             "commit", "-q", "--no-verify", "-m", message)
        return Proposal(message=message, detail={
            "change_id": change.change_id, "key": change.key, "old": change.old,
            "new": change.new, "mechanism": mech, "expected_direction": change.expected,
            "files": touched,
        })


def _known_keys(raw: dict[str, Any]) -> set[str]:
    out: set[str] = set()

    def walk(d: dict[str, Any], prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                out.add(f"{prefix}{k}")

    walk(raw, "")
    out.add("limits.max_turns")
    return out
