"""The robocasa simulator adapter: cheap checks everywhere, real RoboCasa episodes where RoboCasa
and its kitchen assets are installed (they are not on hevo's CI; see docs/simulators/robocasa.md)."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from collections.abc import Iterator

import pytest
from hevo.core import Case, HevoError
from hevo.plugins.simulators.robocasa import PAPER_TASKS, RobocasaSimulator, robocasa_available
from pydantic import ValidationError

WHY_NOT = robocasa_available()
needs_robocasa = pytest.mark.skipif(
    WHY_NOT is not None,
    reason=f"{WHY_NOT}: install robosuite (master) and RoboCasa from source and download its "
           "kitchen assets (docs/simulators/robocasa.md)")


def test_registration_imports_nothing_heavy() -> None:
    code = ("import sys\nfrom hevo.plugins.simulators import robocasa as m\n"
            "print(len(m.RobocasaSimulator.task_names(m.RobocasaSimulator.Config())))\n"
            "print([x for x in ('robocasa', 'robosuite', 'mujoco', 'numpy') if x in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines() == ["10", "[]"]


def test_task_names_and_config() -> None:
    names = RobocasaSimulator.task_names(RobocasaSimulator.Config())
    assert names == [f"robocasa/{t}" for t in PAPER_TASKS] and len(names) == 10
    for n in names:
        Case(task=n, seed=0)
    more = RobocasaSimulator.Config(tasks=["OpenDrawer", "PickPlaceCounterToMicrowave"])
    assert RobocasaSimulator.task_names(more)[-1] == "robocasa/PickPlaceCounterToMicrowave"
    with pytest.raises(ValidationError):
        RobocasaSimulator.Config(task=["OpenDrawer"])  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        RobocasaSimulator.Config(tasks=["Open Drawer"])
    for name, f in RobocasaSimulator.Config.model_fields.items():
        assert f.description, f"field {name} has no description"
    with pytest.raises(HevoError, match="Did you mean 'robocasa/OpenDrawer'"):
        RobocasaSimulator().open(Case(task="robocasa/OpenDrawr", seed=0))


@pytest.mark.skipif(WHY_NOT is None, reason="RoboCasa is installed here")
def test_missing_robocasa_says_how_to_install() -> None:
    with pytest.raises(HevoError) as e:
        RobocasaSimulator().open(Case(task="robocasa/OpenDrawer", seed=0))
    msg = str(e.value)
    assert "cannot run here" in msg and WHY_NOT in msg
    assert "download_kitchen_assets" in msg and "master" in msg


# ------------------------------------------------------------------ real RoboCasa


@pytest.fixture(scope="module")
def sim() -> Iterator[RobocasaSimulator]:
    s = RobocasaSimulator(RobocasaSimulator.Config(tasks=["PickPlaceCounterToCabinet"]))
    yield s
    s.close()


@needs_robocasa
@pytest.mark.slow
def test_case_fixes_the_kitchen(sim: RobocasaSimulator) -> None:
    task = "robocasa/PickPlaceCounterToCabinet"

    def digest(seed: int) -> str:
        s = sim.open(Case(task=task, seed=seed))
        return hashlib.sha256(s._d.qpos.tobytes()).hexdigest()

    assert digest(1) == digest(1)
    assert digest(1) != digest(2)


@needs_robocasa
@pytest.mark.slow
def test_instruction_objects_and_detector(sim: RobocasaSimulator) -> None:
    s = sim.open(Case(task="robocasa/PickPlaceCounterToCabinet", seed=0))
    assert s.info.name == "robocasa/PickPlaceCounterToCabinet"
    assert s.info.instruction.startswith("Pick the ")
    assert "obj" in s.info.objects and "cab" in s.info.objects
    assert s.success() is False
    frame = s.render(s.cameras()[0], 64, 48)
    assert frame.rgb.shape == (48, 64, 3)
    for _ in range(3):
        s.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0)
    assert s.success() is False
