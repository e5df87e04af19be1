"""The mjwarp simulator on warp's CPU backend, small N, against robosuite itself: the same
initial states case by case, the same detector verdicts on the same states, a controller that
tracks robosuite's, and frames made from state that locate the objects.

Where mujoco-warp (or robosuite, for the comparisons) is absent the tests that need it are
skipped with the reason; registration and config tests run everywhere.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hevo.core import Case, HevoError
from hevo.plugins.simulators.mjwarp import MjwarpSimulator

HAS_MJWARP = all(importlib.util.find_spec(m) is not None for m in ("mujoco_warp", "warp"))
HAS_ROBOSUITE = importlib.util.find_spec("robosuite") is not None


def _mujoco_39() -> bool:
    try:
        import mujoco

        return bool(mujoco.__version__.startswith("3.9."))
    except ImportError:
        return False


needs_mjwarp = pytest.mark.skipif(
    not (HAS_MJWARP and _mujoco_39()),
    reason="mujoco-warp 3.9.0 with mujoco 3.9.0 is not installed here (pip install "
           "'hevo[mjwarp]'); the project venv pins mujoco 3.3.7")
needs_robosuite = pytest.mark.skipif(not HAS_ROBOSUITE, reason="robosuite is not installed")
TASKS = ("lift", "stack", "square")


def test_registration_imports_nothing_heavy() -> None:
    code = ("import sys; import hevo.plugins.simulators.mjwarp, hevo.plugins.executors.batched; "
            "heavy = [m for m in ('mujoco', 'mujoco_warp', 'warp', 'robosuite') "
            "if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_registered_with_the_builtins() -> None:
    from hevo.core.plugins import registry

    reg = registry()
    assert reg.get("simulator", "mjwarp") is MjwarpSimulator
    assert reg.get("executor", "batched").name == "batched"


def test_config_is_strict_and_bounded() -> None:
    assert MjwarpSimulator.task_names(MjwarpSimulator.Config(tasks=("lift",))) == ["lift"]
    for bad in ({"worlds": 0}, {"device": "tpu"}, {"idle": "sleep"}, {"tasks": ("can",)},
                {"tasks": ("lift", "lift")}, {"typo": 1}):
        with pytest.raises(ValueError):
            MjwarpSimulator.Config(**bad)


def test_unknown_task_suggests_the_closest() -> None:
    sim = MjwarpSimulator(MjwarpSimulator.Config(tasks=("lift",)))
    with pytest.raises(HevoError, match="Did you mean 'lift'"):
        sim.open(Case.parse("lfit:0"))


# --------------------------------------------------------------------------- with the physics


@pytest.fixture(scope="module")
def bundles(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Task bundles: the machine's cache (built once with robosuite) or a fresh folder."""
    if not (HAS_MJWARP and _mujoco_39()):
        pytest.skip("mujoco-warp 3.9.0 is not installed here")
    from hevo.plugins.simulators._mjwarp_bundle import default_dir

    d = default_dir()
    sim = MjwarpSimulator(MjwarpSimulator.Config(bundle_dir=str(d)))
    try:
        for t in TASKS:
            sim.bundle(t)
    except HevoError as e:
        pytest.skip(str(e))
    return d


@pytest.fixture(scope="module")
def sim(bundles: Path) -> Any:
    # CPU-friendly: 5 physics steps a control step, no settle steps (the physics is the same;
    # warp's CPU backend takes tens of ms a physics step of these models)
    s = MjwarpSimulator(MjwarpSimulator.Config(worlds=4, device="cpu", bundle_dir=str(bundles),
                                               control_freq=100, settle_steps=0))
    yield s
    s.close()


def _rs_env(task: str) -> Any:
    from hevo.plugins.simulators._mjwarp_bundle import _make_env

    return _make_env(task, 0)


@needs_mjwarp
@needs_robosuite
@pytest.mark.parametrize("task", TASKS)
def test_initial_states_are_robosuite_s(bundles: Path, task: str) -> None:
    import numpy as np
    from hevo.plugins.simulators._mjwarp_bundle import load_task
    from hevo.plugins.simulators._mjwarp_init import initial_qpos

    b = load_task(task, bundles)
    env = _rs_env(task)
    try:
        starts = set()
        for seed in range(8):
            env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
            env.reset()
            q = initial_qpos(b.meta, b.model, seed, 0.02)
            assert np.array_equal(q, env.sim.data.qpos), (task, seed)
            starts.add(q.tobytes())
        assert len(starts) == 8  # different seeds, different starts
    finally:
        env.close()


def _detector_cases(task: str, env: Any, b: Any) -> list[tuple[str, Any]]:
    """(name, qpos) states with known verdicts, built from robosuite's own start."""
    import numpy as np

    m = env.sim.model._model
    env.rng.bit_generator.state = np.random.default_rng(1).bit_generator.state
    env.reset()
    base = env.sim.data.qpos.copy()
    table = b.meta["table_offset"][2]

    def put(q: Any, joint: str, pos: Any) -> Any:
        q = q.copy()
        a = m.joint(joint).qposadr[0]
        q[a:a + 3] = pos
        q[a + 3:a + 7] = (1, 0, 0, 0)
        return q

    if task == "lift":
        return [("on the table", base),
                ("in the air", put(base, "cube_joint0", (0.0, 0.0, table + 0.1)))]
    if task == "stack":
        ja, jb = env.cubeA.joints[0], env.cubeB.joints[0]
        hb = float(env.cubeB.size[2])
        ha = float(env.cubeA.size[2])
        on = put(put(base, jb, (0.0, 0.0, table + hb)), ja, (0.0, 0.0, table + 2 * hb + ha - 1e-4))
        apart = put(put(base, jb, (0.0, 0.1, table + hb)), ja, (0.0, -0.1, table + 0.1))
        return [("cubes on the table", base), ("A on B", on), ("A lifted, apart", apart)]
    peg = env.sim.data.body_xpos[env.peg1_body_id].copy()
    nut = env.nuts[env.nut_id].joints[0]
    return [("nut on the table", base),
            ("nut on the peg", put(base, nut, (peg[0], peg[1], table + 0.02))),
            ("nut beside the peg", put(base, nut, (peg[0] + 0.1, peg[1], table + 0.02)))]


@needs_mjwarp
@needs_robosuite
@pytest.mark.parametrize("task", TASKS)
def test_detectors_are_robosuite_s(bundles: Path, task: str) -> None:
    import mujoco
    from hevo.plugins.simulators._mjwarp_batch import WorldBatch
    from hevo.plugins.simulators._mjwarp_bundle import load_task
    from hevo.plugins.simulators._mjwarp_detect import success

    b = load_task(task, bundles)
    env = _rs_env(task)
    cases = _detector_cases(task, env, b)
    batch = WorldBatch(b, len(cases), "cpu", 0.05)
    try:
        verdicts = []
        for w, (name, q) in enumerate(cases):
            env.sim.data.qpos[:] = q
            env.sim.data.qvel[:] = 0
            mujoco.mj_forward(env.sim.model._model, env.sim.data._data)
            want = bool(env._check_success())
            batch.acquire()
            batch.reset(w, q)
            got = bool(success(task, b.meta, batch.layout, batch.object_classes,
                               batch.obs[w:w + 1])[0])
            verdicts.append(want)
            assert got == want, (task, name)
        assert any(verdicts) and not all(verdicts)  # each task has both verdicts here
    finally:
        batch.close()
        env.close()


@needs_mjwarp
@needs_robosuite
def test_controller_tracks_robosuite(bundles: Path) -> None:
    import numpy as np
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    rs = RobosuiteSimulator(RobosuiteSimulator.Config(tasks=("lift",), cameras=("agentview",),
                                                      settle_steps=0))
    sim = MjwarpSimulator(MjwarpSimulator.Config(worlds=1, device="cpu", tasks=("lift",),
                                                 bundle_dir=str(bundles), settle_steps=0))
    try:
        a = rs.open(Case.parse("lift:2"))
        b = sim.open(Case.parse("lift:2"))
        assert np.allclose(a.eef_pose().pos, b.eef_pose().pos, atol=1e-5)  # the same start
        start = np.asarray(a.eef_pose().pos)
        cmds = [((0.01, 0.0, -0.005), (0.0, 0.0, 0.0), -1.0)] * 3 + \
               [((0.0, 0.01, 0.0), (0.0, 0.0, 0.05), 1.0)] * 3
        moved = []
        for dpos, drot, g in cmds:
            a.apply(dpos, drot, g)
            b.apply(dpos, drot, g)
            moved.append(float(np.linalg.norm(np.subtract(a.eef_pose().pos, b.eef_pose().pos))))
        travelled = float(np.linalg.norm(np.asarray(a.eef_pose().pos) - start))
        assert travelled > 0.003, travelled  # the commands moved the arm
        assert max(moved) < 1e-3, moved  # and both arms alike, to under a millimetre
        assert abs(a.gripper_opening() - b.gripper_opening()) < 0.02
        assert np.allclose(a.object_position("cube"), b.object_position("cube"), atol=1e-3)
        b.close()
    finally:
        rs.close()
        sim.close()


@needs_mjwarp
def test_scene_contract_and_freeze(sim: Any) -> None:
    import numpy as np

    a = sim.open(Case.parse("lift:0"))
    b = sim.open(Case.parse("lift:1"))
    try:
        assert a.slot != b.slot and a.info.objects == ("cube",)
        q = a.eef_pose().quat
        assert abs(np.linalg.norm(q) - 1) < 1e-5 and q[0] >= 0
        assert 0.0 <= a.gripper_opening() <= 1.0
        still = b.state()
        for _ in range(3):
            a.apply((0.0, 0.0, 0.01), (0.0, 0.0, 0.0), -1.0)
        assert np.array_equal(b.state(), still)  # b's rollout was not stepping: frozen
        assert a.steps == 3 and b.steps == 0
        assert not a.success() and a.contacts() == [] and a.held_object() is None
    finally:
        a.close()
        b.close()


@needs_mjwarp
def test_state_frames_locate_objects(sim: Any) -> None:
    import numpy as np

    sc = sim.open(Case.parse("stack:3"))
    try:
        for cam in ("agentview", "birdview"):
            f = sc.render(cam, 320, 240, depth=True)
            assert f.rgb.shape == (240, 320, 3) and f.depth is not None
            assert f.segmentation is not None and f.labels == {1: "cubeA", 2: "cubeB"}
            for label, name in f.labels.items():
                mask = f.segmentation == label
                assert mask.sum() > 10, (cam, name)
                v, u = np.nonzero(mask)
                z = f.depth[v, u].astype(float)
                k = np.linalg.inv(f.intrinsics)
                pts_cam = (k @ np.stack([u, v, np.ones_like(u)]).astype(float)) * z
                pts = (f.extrinsics[:3, :3] @ pts_cam).T + f.extrinsics[:3, 3]
                centre = np.asarray(sc.object_position(name))
                # every point is on the cube: within its half-diagonal of the centre
                assert np.max(np.linalg.norm(pts - centre, axis=1)) < 0.05, (cam, name)
    finally:
        sc.close()


@needs_mjwarp
def test_hold_keeps_an_idle_world_under_its_goal(bundles: Path) -> None:
    import numpy as np

    sim = MjwarpSimulator(MjwarpSimulator.Config(worlds=2, device="cpu", tasks=("lift",),
                                                 bundle_dir=str(bundles), control_freq=100,
                                                 settle_steps=0, idle="hold"))
    try:
        a = sim.open(Case.parse("lift:0"))
        b = sim.open(Case.parse("lift:1"))
        start = b.state()
        pose = np.asarray(b.eef_pose().pos)
        for _ in range(3):
            a.apply((0.0, 0.0, 0.01), (0.0, 0.0, 0.0), -1.0)
        assert not np.array_equal(b.state(), start)  # b's world stepped on with a's
        assert np.linalg.norm(np.asarray(b.eef_pose().pos) - pose) < 2e-3  # holding its pose
        assert b.steps == 0
        a.close()
        b.close()
    finally:
        sim.close()
