"""The libero simulator plugin against real LIBERO (rpent-libero on robosuite 1.5) episodes.

One simulator serves the module (building a LIBERO environment costs seconds); the tests that need
a fresh process (determinism, the user's home left alone) start one with HOME pointed at a
temporary folder."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hevo.core import Case, HevoError
from hevo.plugins.simulators._libero_tasks import SUITES
from hevo.plugins.simulators.libero import (
    LiberoScene,
    LiberoSimulator,
    all_libero_tasks,
    libero_task,
    object_names,
    split_task,
)
from hevo.testing.contracts import SimulatorContract
from pydantic import ValidationError

HAVE_LIBERO = importlib.util.find_spec("libero") is not None
needs_libero = pytest.mark.skipif(
    not HAVE_LIBERO, reason="LIBERO is not installed: pip install 'hevo[libero]'")

BOWL_ON_PLATE = "libero/goal/put_the_bowl_on_the_plate"
SOUP_IN_BASKET = "libero/object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def digest(scene: LiberoScene) -> str:
    return hashlib.sha256(scene.state().tobytes()).hexdigest()


def run_fresh(code: str, home: Path, timeout: float = 180) -> list[str]:
    """Run ``code`` in a new interpreter whose HOME is ``home``; its stdout lines."""
    env = {**os.environ, "HOME": str(home)}
    env.pop("MPLCONFIGDIR", None)
    env.pop("LIBERO_CONFIG_PATH", None)
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                         text=True, env=env, timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()


@pytest.fixture(scope="module")
def config_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("libero-config")


@pytest.fixture(scope="module")
def sim(config_dir: Path) -> Iterator[LiberoSimulator]:
    s = LiberoSimulator(LiberoSimulator.Config(config_dir=str(config_dir),
                                               robosuite={"tasks": ["lift"]}))
    yield s
    s.close()


# ------------------------------------------------------------------ cheap (no LIBERO import)


def test_registration_imports_nothing_heavy() -> None:
    code = ("import sys\nfrom hevo.plugins.simulators import libero as m\n"
            "c = m.LiberoSimulator.Config(robosuite={'tasks': ['lift', 'stack']})\n"
            "print(len(m.LiberoSimulator.task_names(c)))\n"
            "print([x for x in ('libero', 'torch', 'robosuite', 'mujoco', 'numpy') "
            "if x in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines() == ["132", "[]"]


def test_task_names_are_suite_and_libero_name() -> None:
    names = LiberoSimulator.task_names(LiberoSimulator.Config())
    assert len(names) == len(set(names)) == 130  # 10 + 10 + 10 + 10 + 90
    assert {n.split("/")[1] for n in names} == {"goal", "object", "spatial", "10", "90"}
    assert libero_task("goal", 8) == BOWL_ON_PLATE
    assert split_task(BOWL_ON_PLATE) == ("goal", 8)
    assert libero_task("90", 0) == "libero/90/KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet"
    for n in names:
        Case(task=n, seed=0)  # a valid hevo task name
        assert libero_task(*split_task(n)) == n
    numbers = LiberoSimulator.Config(suites=[10, 90])  # type: ignore[list-item]  # as YAML reads
    assert numbers.suites == ("10", "90")
    only = LiberoSimulator.task_names(LiberoSimulator.Config(suites=["object"]))
    assert only == all_libero_tasks(["object"]) and len(only) == 10
    mixed = LiberoSimulator.task_names(LiberoSimulator.Config(
        suites=["goal"], robosuite={"tasks": ["lift", "square", "stack"]}))
    assert mixed[-3:] == ["robosuite/lift", "robosuite/square", "robosuite/stack"]


def test_config_is_strict_and_described() -> None:
    with pytest.raises(ValidationError):
        LiberoSimulator.Config(suite=["goal"])  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        LiberoSimulator.Config(suites=["libero_goal"])  # type: ignore[list-item]
    with pytest.raises(ValidationError, match="lfit"):
        LiberoSimulator.Config(robosuite={"tasks": ["lfit"]})
    with pytest.raises(ValidationError):
        LiberoSimulator.Config(beyond_fixed="clamp")  # type: ignore[arg-type]
    for name, f in LiberoSimulator.Config.model_fields.items():
        assert f.description, f"field {name} has no description"


def test_object_names_follow_the_instructions() -> None:
    spatial = [("akita_black_bowl", "akita_black_bowl_1"), ("akita_black_bowl",
               "akita_black_bowl_2"), ("plate", "plate_1"), ("cookies", "cookies_1")]
    assert list(object_names(spatial).values()) == ["bowl1", "bowl2", "plate", "box"]
    mugs = [("porcelain_mug", "porcelain_mug_1"), ("white_yellow_mug", "white_yellow_mug_1"),
            ("red_coffee_mug", "red_coffee_mug_1"), ("alphabet_soup", "alphabet_soup_1")]
    assert list(object_names(mugs).values()) == ["white_mug", "yellow_and_white_mug", "red_mug",
                                                 "soup"]
    sauces = [("tomato_sauce", "tomato_sauce_1"), ("bbq_sauce", "bbq_sauce_1")]
    assert list(object_names(sauces).values()) == ["tomato_sauce", "bbq_sauce"]


def test_unknown_task_and_index_errors() -> None:
    with pytest.raises(HevoError, match="Did you mean 'libero/goal/put_the_bowl_on_the_plate'"):
        LiberoSimulator().open(Case(task="libero/goal/put_the_bowl_on_a_plate", seed=0))
    with pytest.raises(HevoError, match=r"0\.\.9"):
        libero_task("goal", 10)
    with pytest.raises(HevoError, match="suites"):
        libero_task("libero_goal", 0)
    with pytest.raises(HevoError, match="unknown libero task"):
        LiberoSimulator(LiberoSimulator.Config(suites=["object"])).open(
            Case(task=BOWL_ON_PLATE, seed=0))


def test_example_specs_validate() -> None:
    """examples/mixed.yaml and the paper's split (examples/paper/) are valid campaign specs."""
    from hevo.core import hookimpl
    from hevo.core.plugins import Registry
    from hevo.core.spec import load_spec

    class Extra:
        @hookimpl
        def hevo_register_simulators(self) -> list[type]:
            return [LiberoSimulator]

    reg = Registry()
    if "libero" not in reg.names("simulator"):  # until builtin.py registers it
        reg = Registry(extra=[Extra()])
    root = Path(__file__).resolve().parents[3] / "examples"
    mixed = load_spec(root / "mixed.yaml", registry=reg)
    kinds = {c.task.split("/")[0] for c in mixed.train_set().cases}
    assert kinds == {"robosuite", "libero"}
    sizes = {}
    for path in sorted((root / "paper").glob("train-*.yaml")):
        spec = load_spec(path, registry=reg)
        train, held = spec.train_set(), spec.heldout_set()
        assert held is not None and len(held.cases) == 100
        assert not set(train.tasks) & set(held.tasks), "held-out tasks must be new tasks"
        sizes[path.stem] = (len(train.cases), len(set(train.tasks)))
        assert {t.split("/")[1] for t in held.tasks} == {"object", "spatial", "goal", "90"}
    assert sizes == {"train-b5": (5, 5), "train-b10": (10, 10), "train-b20": (20, 10),
                     "train-b100": (100, 10)}
    b100 = load_spec(root / "paper" / "train-b100.yaml", registry=reg).train_set()
    suites = [t.split("/")[1] for t in b100.tasks if t.startswith("libero/")]
    assert len(suites) == 7 and set(suites) == {"object", "goal", "spatial", "90", "10"}
    assert {t for t in b100.tasks if t.startswith("robosuite/")} == {
        "robosuite/lift", "robosuite/square", "robosuite/stack"}
    for small in ("train-b5", "train-b10", "train-b20"):
        cases = load_spec(root / "paper" / f"{small}.yaml", registry=reg).train_set().cases
        assert set(cases) <= set(b100.cases), f"{small} is not a subset of B = 100"


# ------------------------------------------------------------------ against the installed LIBERO


@needs_libero
@pytest.mark.slow
def test_static_table_matches_installed_libero(tmp_path: Path) -> None:
    """The table task_names reads is LIBERO's own task map, instructions and state counts."""
    lines = run_fresh(f"""
        import json, os
        os.environ["LIBERO_CONFIG_PATH"] = {str(tmp_path / "cfg")!r}
        import torch
        import libero.libero as L
        from libero.libero.benchmark import grab_language_from_filename
        from libero.libero.benchmark.libero_suite_task_map import libero_task_map
        from hevo.plugins.simulators._libero_tasks import FOLDERS
        root = os.path.dirname(L.__file__)
        out = {{}}
        for short, folder in FOLDERS.items():
            out[short] = [[n, grab_language_from_filename(n + ".bddl"), len(torch.load(
                os.path.join(root, "init_files", folder, n + ".pruned_init"),
                weights_only=False))] for n in libero_task_map[folder]]
        print(json.dumps(out))
    """, tmp_path / "home")
    installed = json.loads(lines[-1])
    assert installed == {k: [list(t) for t in v] for k, v in SUITES.items()}


@needs_libero
@pytest.mark.slow
class TestContract(SimulatorContract):
    render_size = (48, 32)
    heavy_modules = ("libero", "torch", "robosuite", "mujoco")

    @pytest.fixture
    def simulator(self, sim: LiberoSimulator) -> LiberoSimulator:
        return sim

    @pytest.fixture
    def task(self, simulator: LiberoSimulator) -> str:
        return BOWL_ON_PLATE


@needs_libero
@pytest.mark.slow
def test_instruction_objects_and_detector(sim: LiberoSimulator) -> None:
    """The instruction is LIBERO's; check_success is false at the start and true once the bowl
    is put on the plate (privileged teleport: the test's doing, never a harness's)."""
    s = sim.open(Case(task=BOWL_ON_PLATE, seed=0))
    assert s.info.name == BOWL_ON_PLATE
    assert s.info.instruction == "put the bowl on the plate"
    # named by the instruction's nouns, the objects of interest first
    assert s.info.objects == ("bowl", "plate", "cheese", "bottle", "cabinet", "stove", "rack")
    assert s.init_index == 0
    lo, hi = s.workspace()
    for name in s.info.objects:
        p = s.object_position(name)
        assert lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1], name
    assert s.success() is False and s.held_object() is None and s.contacts() == []
    frame = s.render("agentview", 96, 72)
    assert set(frame.labels.values()) == set(s.info.objects)
    seen = {frame.labels[i] for i in np.unique(frame.segmentation) if i}
    assert {"bowl", "plate"} <= seen
    x, y, z = s.object_position("plate")
    s.set_object_position("bowl", (x, y, z + 0.03))
    for _ in range(15):
        s.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0)
    assert s.success() is True
    bx, by, _ = s.object_position("bowl")
    s.set_object_position("bowl", (bx - 0.2, by, z + 0.03))
    for _ in range(15):
        s.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0)
    assert s.success() is False


@needs_libero
@pytest.mark.slow
def test_seeds_pick_fixed_states_and_sample_beyond(sim: LiberoSimulator) -> None:
    a = digest(sim.open(Case(task=BOWL_ON_PLATE, seed=3)))
    b = digest(sim.open(Case(task=BOWL_ON_PLATE, seed=3)))
    assert a == b, "a reused environment must replay the same case bit-identically"
    assert digest(sim.open(Case(task=BOWL_ON_PLATE, seed=4))) != a
    beyond = sim.open(Case(task=BOWL_ON_PLATE, seed=57))
    assert beyond.init_index is None  # sampled from the BDDL regions, seeded with 57
    s57 = digest(beyond)
    assert digest(sim.open(Case(task=BOWL_ON_PLATE, seed=57))) == s57
    assert digest(sim.open(Case(task=BOWL_ON_PLATE, seed=58))) != s57
    assert not sim.open(Case(task=BOWL_ON_PLATE, seed=58)).success()
    wrap = LiberoSimulator(LiberoSimulator.Config(beyond_fixed="wrap",
                                                  config_dir=sim.config.config_dir))
    try:
        w = wrap.open(Case(task=BOWL_ON_PLATE, seed=53))
        assert w.init_index == 3 and digest(w) == a
    finally:
        wrap.close()
    strict = LiberoSimulator(LiberoSimulator.Config(beyond_fixed="error"))
    with pytest.raises(HevoError, match=r"seeds 0\.\.49"):
        strict.open(Case(task=BOWL_ON_PLATE, seed=50))


@needs_libero
@pytest.mark.slow
def test_fresh_process_same_start_and_home_untouched(sim: LiberoSimulator,
                                                     tmp_path: Path) -> None:
    """Same case, same start across processes; LIBERO's config goes to a private temporary
    folder that is gone after the process, and nothing is written under HOME."""
    home = tmp_path / "home"
    home.mkdir()
    lines = run_fresh("""
        import hashlib
        from hevo.core import Case
        from hevo.plugins.simulators import libero
        sim = libero.LiberoSimulator()
        s = sim.open(Case(task=TASK, seed=5))
        print(libero._SETUP["config_dir"])
        print(hashlib.sha256(s.state().tobytes()).hexdigest())
    """.replace("TASK", repr(SOUP_IN_BASKET)), home)
    config_dir, fresh = lines[-2], lines[-1]
    assert fresh == digest(sim.open(Case(task=SOUP_IN_BASKET, seed=5)))
    assert not Path(config_dir).exists(), "the private config folder must go at exit"
    assert list(home.iterdir()) == [], f"wrote into HOME: {list(home.rglob('*'))}"
    assert (Path(sim.config.config_dir or "") / "config.yaml").is_file()


@needs_libero
@pytest.mark.slow
def test_floor_scene_opens_with_the_default_base_fix(sim: LiberoSimulator) -> None:
    s = sim.open(Case(task=SOUP_IN_BASKET, seed=0))
    assert s.info.instruction == "pick up the alphabet soup and place it in the basket"
    assert s.info.objects[:2] == ("soup", "basket")
    lo, hi = s.workspace()
    assert lo[2] < 0.05 < hi[2]  # the floor is the work surface
    start = np.asarray(s.eef_pose().pos)
    for _ in range(10):
        s.apply((0.0, 0.0, -0.01), (0.0, 0.0, 0.0), -1.0)
    assert np.asarray(s.eef_pose().pos)[2] < start[2] - 0.02  # world-frame metres, like robosuite
    assert not s.success()


@needs_libero
@pytest.mark.slow
def test_robosuite_tasks_ride_along(sim: LiberoSimulator) -> None:
    s = sim.open(Case(task="robosuite/lift", seed=0))
    assert s.info.name == "robosuite/lift" and s.info.objects == ("cube",)
    assert not s.success()
    with pytest.raises(HevoError, match="unknown libero task"):
        sim.open(Case(task="robosuite/door", seed=0))
