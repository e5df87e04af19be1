"""The scripted task agent: instruction parsing, the guide, noise, and whole episodes on the
baseline harness, in the harness's toy world (fast) and on robosuite physics (slow)."""

from __future__ import annotations

import importlib.util
import shutil
import sys
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
import yaml
from hevo.core import AgentSession, Case, RolloutJob, TaskAgent
from hevo.core.harness import LoadedHarness
from hevo.plugins.agents.scripted import Guide, ScriptedAgent, parse_instruction
from hevo.testing import TaskAgentContract, check_plugin
from pydantic import ValidationError

BASELINE = Path(str(files("hevo.harnesses") / "baseline"))
QUIET = {"perception_noise_m": 0.0, "slip_prob": 0.0}


def _toyworld() -> Any:
    name = "hevo_baseline_toyworld"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, BASELINE / "tests" / "toyworld.py")
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


TOY = _toyworld()
STACK = {"cubeA": ((0.0, 0.1, 0.82), (0.02, 0.02, 0.02)),
         "cubeB": ((0.05, -0.1, 0.825), (0.025, 0.025, 0.025))}


def harness_variant(tmp_path: Path, **changes: Any) -> Path:
    """A copy of the shipped baseline with dotted keys of harness.yaml set."""
    dst = tmp_path / "harness"
    shutil.copytree(BASELINE, dst, ignore=shutil.ignore_patterns("__pycache__"))
    raw = yaml.safe_load((dst / "harness.yaml").read_text())
    for key, value in changes.items():
        cur = raw
        *parents, last = key.split("__")
        for p in parents:
            cur = cur[p]
        cur[last] = value
    (dst / "harness.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    return dst


def episode(agent: TaskAgent, controls: Any, harness_dir: Path = BASELINE, seed: int = 0,
            max_turns: int | None = None) -> AgentSession:
    h = LoadedHarness(harness_dir)
    session = AgentSession(toolbox=h.build_tools(controls), system_prompt=h.prompt,
                           instruction=controls.instruction, guide=dict(h.manifest.guide),
                           max_turns=max_turns or h.manifest.limits.max_turns, time_limit_s=60,
                           seed=seed)
    controls.listener = lambda kind, data: session._add(kind="feedback", name=kind, data=data)
    agent.run(session)
    return session


def calls(session: AgentSession) -> list[tuple[str | None, Any]]:
    return [(e.name, e.arguments) for e in session.timeline if e.kind == "tool_call"]


# --------------------------------------------------------------------------- plugin and config


def test_plugin_conforms() -> None:
    check_plugin(ScriptedAgent)
    assert ScriptedAgent.name == "scripted"
    with pytest.raises(ValidationError):
        ScriptedAgent.Config(perception_noise=0.1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        ScriptedAgent.Config(slip_prob=1.5)


def test_deterministic_iff_noise_is_off() -> None:
    assert not ScriptedAgent().deterministic
    assert ScriptedAgent(ScriptedAgent.Config(**QUIET)).deterministic
    assert not ScriptedAgent(ScriptedAgent.Config(perception_noise_m=0.0)).deterministic
    assert not ScriptedAgent(ScriptedAgent.Config(slip_prob=0.0)).deterministic


class TestContract(TaskAgentContract):
    """hevo's agent conformance tests, on the fake world with the baseline harness."""

    @pytest.fixture
    def agent(self) -> TaskAgent:
        return ScriptedAgent()

    @pytest.fixture
    def harness_dir(self, tmp_path: Path) -> Path:
        return harness_variant(tmp_path)


# --------------------------------------------------------------------------- instructions


@pytest.mark.parametrize(("text", "objects", "kind", "obj", "support", "relation"), [
    ("Lift the red cube off the table.", ["cube"], "lift", "cube", "", "on"),
    ("Stack the red cube (cubeA) on top of the green cube (cubeB).", ["cubeA", "cubeB"],
     "place", "cubeA", "cubeB", "on"),
    ("Stack the red cube on the green cube", ["cubeA", "cubeB"], "place", "cubeA", "cubeB",
     "on"),
    ("Pick up the brown square nut by its handle and fit it over the square peg, so that the "
     "peg goes through the nut's hole.", ["nut", "peg"], "place", "nut", "peg", "over"),
    ("Pick up the red can from the light wooden bin and put it into the dark bin's compartment "
     "that holds the grey can-shaped marker (the goal).", ["can", "bin", "goal"], "place", "can",
     "goal", "in"),
    ("Put the can in the bin", ["can", "bin"], "place", "can", "bin", "in"),
    ("Put the nut on the peg", ["nut", "peg"], "place", "nut", "peg", "on"),
])
def test_parse_instruction(text: str, objects: list[str], kind: str, obj: str, support: str,
                           relation: str) -> None:
    plan = parse_instruction(text, objects)
    assert (plan.kind, plan.obj, plan.support) == (kind, obj, support)
    if kind == "place":
        assert plan.relation == relation


def test_unsupported_instruction() -> None:
    assert parse_instruction("Open the door: turn its handle.", ["door", "handle"]).kind == \
        "unsupported"
    assert parse_instruction("Wave hello", ["cube"]).kind == "unsupported"


# --------------------------------------------------------------------------- the guide


def test_guide_reads_the_baseline_without_notes() -> None:
    manifest = yaml.safe_load((BASELINE / "harness.yaml").read_text())
    g = Guide.from_dict(manifest["guide"])
    assert g.notes == []
    assert g.approach_height_m == manifest["guide"]["pick"]["approach_height_m"]
    assert g.pick_steps == tuple(manifest["guide"]["procedure"]["pick"])


def test_guide_is_lenient() -> None:
    g = Guide.from_dict({"pick": {"lift_height_m": "high", "verify_grasp": True},
                         "bogus": {"x": 1}})
    assert g.lift_height_m == Guide().lift_height_m and g.verify_grasp is True
    assert any("lift_height_m" in n for n in g.notes) and any("bogus" in n for n in g.notes)
    assert Guide.from_dict({}).notes == []


# --------------------------------------------------------------------------- toy-world episodes


def test_lifts_in_the_toy_world_without_noise() -> None:
    toy = TOY.ToyControls()
    s = episode(ScriptedAgent(ScriptedAgent.Config(**QUIET)), toy)
    assert s.exit_reason is not None and s.exit_reason.value == "done"
    assert toy.lifted("cube") and toy.held == "cube"
    assert s.turns >= 3  # it records its reasoning
    kinds = {e.kind for e in s.timeline}
    assert kinds <= {"turn", "tool_call", "feedback", "note"}


def test_stacks_in_the_toy_world_without_noise() -> None:
    toy = TOY.ToyControls(STACK, "Stack the red cube (cubeA) on top of the green cube (cubeB).")
    s = episode(ScriptedAgent(ScriptedAgent.Config(**QUIET)), toy)
    assert toy.stacked("cubeA", "cubeB"), [e.text for e in s.timeline if e.kind == "turn"]


def test_sabotaged_grasp_height_fails(tmp_path: Path) -> None:
    bad = harness_variant(tmp_path, guide__pick__grasp_offset_z_m=0.08)
    toy = TOY.ToyControls()
    episode(ScriptedAgent(ScriptedAgent.Config(**QUIET)), toy, bad)
    assert not toy.lifted("cube")


def test_follows_the_guide_numbers(tmp_path: Path) -> None:
    """The approach waypoint is the guide's gap above the object's top."""
    for gap in (0.05, 0.12):
        h = harness_variant(tmp_path / str(gap), guide__pick__approach_height_m=gap)
        toy = TOY.ToyControls()
        top = toy.boxes["cube"].top
        s = episode(ScriptedAgent(ScriptedAgent.Config(**QUIET)), toy, h)
        first = next(e for e in s.timeline if e.kind == "tool_call" and e.name == "execute")
        assert first.data is not None
        assert first.data["pose"]["pos"][2] == pytest.approx(top + gap, abs=0.006)


def test_verify_grasp_retries(tmp_path: Path) -> None:
    """With a grasp too high to hold, verify_grasp makes it try max_attempts times."""
    h = harness_variant(tmp_path, guide__pick__grasp_offset_z_m=0.05,
                        guide__pick__verify_grasp=True, guide__pick__max_attempts=3)
    s = episode(ScriptedAgent(ScriptedAgent.Config(**QUIET)), TOY.ToyControls(), h)
    closes = [a for n, a in calls(s) if n == "gripper" and a == {"action": "close"}]
    assert len(closes) == 3


def test_acts_only_through_the_session() -> None:
    """Every effect on the world is a tool call: no tool calls, no motion."""

    class NoTools(AgentSession):
        def call(self, name: str, arguments: dict[str, Any] | None = None) -> Any:
            from hevo.core import ToolResult

            self.tool_calls += 1
            return ToolResult(text="episode is over", is_error=True, done=True)

    toy = TOY.ToyControls()
    before = toy.eef.copy()
    h = LoadedHarness(BASELINE)
    s = NoTools(toolbox=h.build_tools(toy), system_prompt="", instruction=toy.instruction,
                guide=dict(h.manifest.guide), max_turns=50, time_limit_s=10, seed=0)
    ScriptedAgent().run(s)
    assert s.tool_calls == 1 and (toy.eef == before).all() and toy.executes == 0


def test_noise_is_seeded_by_the_session() -> None:
    agent = ScriptedAgent(ScriptedAgent.Config(perception_noise_m=0.01, slip_prob=0.2))
    a = calls(episode(agent, TOY.ToyControls(), seed=3))
    b = calls(episode(agent, TOY.ToyControls(), seed=3))
    c = calls(episode(agent, TOY.ToyControls(), seed=4))
    assert a == b and a != c
    other = ScriptedAgent(ScriptedAgent.Config(perception_noise_m=0.01, slip_prob=0.2, seed=9))
    assert calls(episode(other, TOY.ToyControls(), seed=3)) != a


def test_noise_off_is_reproducible() -> None:
    agent = ScriptedAgent(ScriptedAgent.Config(**QUIET))
    assert calls(episode(agent, TOY.ToyControls(), seed=1)) == \
        calls(episode(agent, TOY.ToyControls(), seed=2))


def test_check_target_catches_slips(tmp_path: Path) -> None:
    """With many moves misjudged, checking the target before executing lifts more often."""
    slippy = ScriptedAgent(ScriptedAgent.Config(perception_noise_m=0.0, slip_prob=0.3,
                                                slip_size_m=0.04))
    h = harness_variant(tmp_path, guide__motion__check_target=True)
    careless = careful = 0
    for seed in range(6):
        toy = TOY.ToyControls()
        episode(slippy, toy, seed=seed)
        careless += toy.lifted("cube")
        toy = TOY.ToyControls()
        episode(slippy, toy, h, seed=seed)
        careful += toy.lifted("cube")
    assert careful > careless
    assert careful >= 4


def test_turn_limit_ends_the_episode() -> None:
    s = episode(ScriptedAgent(ScriptedAgent.Config(**QUIET)), TOY.ToyControls(), max_turns=5)
    assert s.exit_reason is not None and s.exit_reason.value == "turn_limit"
    assert s.tool_calls == 5


# --------------------------------------------------------------------------- robosuite physics


def _rollouts(tmp_path: Path, harness_dir: Path, cases: list[Case], agent: dict[str, Any]
              ) -> list[Any]:
    pytest.importorskip("robosuite")
    from hevo.core.rollout import run_rollout

    out = []
    for c in cases:
        job = RolloutJob(
            case=c, harness_commit="test", harness_dir=str(harness_dir), run_dir=str(tmp_path),
            record_path=str(tmp_path / "rollouts" / f"{c.slug}.json"),
            components={"simulator": {"type": "robosuite"}, "interface": {"type": "camera"},
                        "agent": {"type": "scripted", **agent}},
            time_limit_s=120, max_turns=200, seed=c.seed, max_frames=2)
        out.append(run_rollout(job).rollout)
    return out


@pytest.fixture
def real_plugins(monkeypatch: pytest.MonkeyPatch) -> None:
    """The installed builtins (robosuite, camera, scripted), not hevo.testing's fakes."""
    from hevo.core.plugins import reset_registry

    monkeypatch.delenv("HEVO_PLUGINS", raising=False)
    reset_registry()


@pytest.mark.slow
def test_lifts_on_robosuite_with_the_baseline(tmp_path: Path, real_plugins: None) -> None:
    cases = [Case(task="lift", seed=s) for s in range(4)]
    good = _rollouts(tmp_path / "good", BASELINE, cases, {})
    assert all(r.exit_reason.value == "done" for r in good), [r.error for r in good]
    assert sum(r.success for r in good) >= 1
    bad_dir = harness_variant(tmp_path, guide__pick__grasp_offset_z_m=0.08)
    bad = _rollouts(tmp_path / "bad", bad_dir, cases[:2], {})  # two suffice for "never"
    assert sum(r.success for r in bad) == 0


@pytest.mark.slow
def test_reproducible_on_robosuite_without_noise(tmp_path: Path, real_plugins: None) -> None:
    case = [Case(task="lift", seed=1)]
    a = _rollouts(tmp_path / "a", BASELINE, case, QUIET)[0]
    b = _rollouts(tmp_path / "b", BASELINE, case, QUIET)[0]
    strip = [(e.kind, e.name, e.arguments, e.text) for e in a.timeline if e.kind != "note"]
    assert strip == [(e.kind, e.name, e.arguments, e.text) for e in b.timeline
                     if e.kind != "note"]
    assert a.success == b.success
