"""Conformance tests that plugin authors subclass, and :func:`check_plugin`.

Subclass a contract class in your own test module, name it ``Test...`` so pytest collects it, and
give it the plugin under test as a fixture. Every test of the contract then runs on your plugin::

    import pytest
    from hevo.testing import SelectorContract
    from hevo_coin_selector import CoinSelector

    class TestCoinSelector(SelectorContract):
        @pytest.fixture
        def selector(self):
            return CoinSelector(CoinSelector.Config(p=0.5))

:func:`check_plugin` is the static part (name, ``Config`` strictness, descriptions, abstract
methods), usable on its own in a plugin's CI, like Gymnasium's ``check_env``.

The contracts need pytest (they are test classes) and numpy; nothing else. hevo runs them on its
builtin selectors and on the fakes of :mod:`hevo.testing.fakes`.
"""

from __future__ import annotations

import json
import math
import random
import re
import struct
import subprocess
import sys
import threading
import zlib
from collections.abc import Sequence
from functools import lru_cache
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hevo.core import (
    AgentSession,
    Case,
    Controls,
    Decision,
    Evaluation,
    ExitReason,
    Feedback,
    Frame,
    HevoError,
    Image,
    Interface,
    Plugin,
    PluginConfig,
    Pose,
    Rollout,
    Scene,
    Selector,
    Simulator,
    TaskAgent,
)
from hevo.core.contracts import PLUGIN_KINDS
from pydantic import BaseModel, ValidationError

__all__ = [
    "InterfaceContract",
    "PluginCheckError",
    "SelectorContract",
    "SimulatorContract",
    "TaskAgentContract",
    "check_plugin",
    "decode_image_size",
    "make_evaluation",
]

_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")


class PluginCheckError(HevoError, AssertionError):
    """A plugin class does not conform; the message lists every problem found."""


# --------------------------------------------------------------------------- check_plugin


def check_plugin(cls: type, config: dict[str, Any] | None = None) -> None:
    """Check a plugin class the way hevo's registry and spec validator will use it.

    Checks: it subclasses exactly one of hevo's plugin bases (Simulator, Interface, TaskAgent,
    Optimizer, Selector, Executor) and implements all its abstract methods; ``name`` is set, in
    ``snake_case`` (it is the spec's ``type``); ``Config`` subclasses
    :class:`~hevo.core.PluginConfig`, forbids unknown keys (also in nested models), gives every
    field a ``description`` and produces a JSON Schema (``hevo schema``); and the plugin can be
    built as ``cls(cls.Config(**config))`` (``config`` defaults to ``{}``, skipped when the Config
    has required fields and no ``config`` is given).

    Raises:
        PluginCheckError: listing every problem, each with a fix.
    """
    problems: list[str] = []
    label = getattr(cls, "__qualname__", repr(cls))
    if not (isinstance(cls, type) and issubclass(cls, Plugin)):
        raise PluginCheckError(f"{label}: not a subclass of a hevo plugin base "
                               f"({', '.join(b.__name__ for b in PLUGIN_KINDS.values())})")
    bases = [k for k, b in PLUGIN_KINDS.items() if issubclass(cls, b)]
    if len(bases) != 1:
        problems.append(f"subclasses {len(bases)} plugin bases ({', '.join(bases) or 'none'}); "
                        "fix: subclass exactly one of hevo.core.Simulator, Interface, TaskAgent, "
                        "Optimizer, Selector, Executor")
    elif cls.kind != bases[0]:
        problems.append(f"kind is {cls.kind!r} but the class is a {bases[0]}; fix: do not "
                        "override `kind`")
    missing = _abstract_methods(cls)
    if missing:
        problems.append(f"abstract method(s) not implemented: {', '.join(missing)}")
    name = getattr(cls, "name", "")
    if not isinstance(name, str) or not name:
        problems.append("no `name`; fix: set the class attribute `name = \"my_plugin\"` (the "
                        "spec's `type`)")
    elif not _NAME_RE.match(name):
        problems.append(f"name {name!r} is not snake_case; fix: use lower-case letters, digits "
                        "and '_' (e.g. 'champion_challenger'), it is what a spec writes as type")
    cfg = getattr(cls, "Config", None)
    if not (isinstance(cfg, type) and issubclass(cfg, PluginConfig)):
        problems.append("`Config` does not subclass hevo.core.PluginConfig; fix: "
                        "`class Config(PluginConfig): ...` inside the plugin class")
    else:
        problems += _config_problems(cfg, "Config")
        try:
            json.dumps(cfg.model_json_schema())
        except Exception as e:
            problems.append(f"Config has no JSON Schema ({type(e).__name__}: {e}); fix: use "
                            "JSON-compatible field types")
        required = [n for n, f in cfg.model_fields.items() if f.is_required()]
        if (config is not None or not required) and not missing:
            try:
                built = cls(cfg(**(config or {})))
            except Exception as e:
                problems.append(f"cls(cls.Config(**{config or {}})) failed: "
                                f"{type(e).__name__}: {e}")
            else:
                if not isinstance(getattr(built, "config", None), cfg):
                    problems.append("the instance's `.config` is not its Config; fix: call "
                                    "super().__init__(config) in __init__")
    if problems:
        raise PluginCheckError(f"plugin {label} ({getattr(cls, 'kind', '?')} "
                               f"{name!r}) does not conform:\n"
                               + "\n".join(f"  - {p}" for p in problems))


def _abstract_methods(cls: type) -> list[str]:
    # computed from the class itself, not only __abstractmethods__, so it also holds for a base
    # that is not an abc.ABC
    names = {n for base in cls.__mro__ for n, v in vars(base).items()
             if getattr(v, "__isabstractmethod__", False)}
    return sorted(n for n in names if getattr(getattr(cls, n, None), "__isabstractmethod__",
                                              False))


def _config_problems(model: type[BaseModel], where: str, seen: set[type] | None = None
                     ) -> list[str]:
    seen = seen if seen is not None else set()
    if model in seen:
        return []
    seen.add(model)
    out: list[str] = []
    if model.model_config.get("extra") != "forbid":
        out.append(f"{where} accepts unknown keys; fix: model_config = "
                   "ConfigDict(extra='forbid') (PluginConfig already has it)")
    for fname, f in model.model_fields.items():
        if not (f.description or "").strip():
            out.append(f"{where}.{fname} has no description; fix: "
                       f"{fname}: ... = Field(..., description=\"what it does\")")
        for sub in _models_in(f.annotation):
            out += _config_problems(sub, f"{where}.{fname}", seen)
    return out


def _models_in(ann: Any) -> list[type[BaseModel]]:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return [ann]
    out: list[type[BaseModel]] = []
    for a in getattr(ann, "__args__", ()) or ():
        out += _models_in(a)
    return out


# --------------------------------------------------------------------------- helpers


def make_evaluation(outcomes: Sequence[bool], *, commit: str = "0" * 40,
                    cases: Sequence[Case] | None = None, case_set: str = "train") -> Evaluation:
    """An :class:`~hevo.core.Evaluation` with one rollout per outcome, for selector tests.

    ``cases`` defaults to ``t:0, t:1, ...``; give the same ``cases`` to a champion and a
    challenger to compare them case by case.
    """
    cs = list(cases) if cases is not None else [Case(task="t", seed=i)
                                                 for i in range(len(outcomes))]
    if len(cs) != len(outcomes):
        raise ValueError(f"{len(outcomes)} outcomes for {len(cs)} cases")
    return Evaluation(harness_commit=commit, case_set=case_set, rollouts=tuple(
        _rollout(c, bool(ok), commit) for c, ok in zip(cs, outcomes, strict=True)))


@lru_cache(maxsize=4096)
def _rollout(case: Case, ok: bool, commit: str) -> Rollout:
    return Rollout(case=case, harness_commit=commit, agent="contract", success=ok,
                   exit_reason=ExitReason.done)


def decode_image_size(data: bytes) -> tuple[str, int, int]:
    """Decode PNG or JPEG bytes far enough to be sure they are a picture: (format, width, height).

    PNG is decoded fully with the standard library (chunk CRCs, the image data's length); JPEG
    is decoded with Pillow when it is installed, else its markers are checked.

    Raises:
        ValueError: the bytes are not a decodable PNG or JPEG.
    """
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return ("png", *_png_size(data))
    if data.startswith(b"\xff\xd8"):
        try:
            from PIL import Image as PILImage
        except ImportError:
            return ("jpeg", *_jpeg_size(data))
        import io

        with PILImage.open(io.BytesIO(data)) as im:
            im.load()
            return ("jpeg", im.width, im.height)
    raise ValueError(f"not PNG or JPEG (starts with {data[:8]!r})")


def _png_size(data: bytes) -> tuple[int, int]:
    pos, idat, ihdr = 8, b"", None
    while pos < len(data):
        if pos + 8 > len(data):
            raise ValueError("PNG: truncated chunk header")
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        tag = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        if len(body) != length or pos + 12 + length > len(data):
            raise ValueError(f"PNG: truncated {tag!r} chunk")
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        if zlib.crc32(tag + body) & 0xFFFFFFFF != crc:
            raise ValueError(f"PNG: bad CRC in {tag!r} chunk")
        if tag == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat += body
        elif tag == b"IEND":
            break
        pos += 12 + length
    if ihdr is None or not idat:
        raise ValueError("PNG: no IHDR or no IDAT")
    w, h, depth, color, _, _, interlace = ihdr
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(color)
    if channels is None:
        raise ValueError(f"PNG: bad colour type {color}")
    raw = zlib.decompress(idat)
    if interlace == 0:
        row = 1 + math.ceil(w * channels * depth / 8)
        if len(raw) != h * row:
            raise ValueError(f"PNG: {len(raw)} bytes of image data for {w}x{h}")
    return w, h


def _jpeg_size(data: bytes) -> tuple[int, int]:
    if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise ValueError("JPEG: no end-of-image marker")
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise ValueError("JPEG: bad marker")
        marker = data[pos + 1]
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[pos + 5:pos + 9])
            return w, h
        pos += 2 + length
    raise ValueError("JPEG: no frame header")


def _finite(v: Sequence[float]) -> bool:
    return all(math.isfinite(float(x)) for x in v)


# --------------------------------------------------------------------------- selector


class SelectorContract:
    """Conformance tests for a :class:`~hevo.core.Selector`.

    Subclass it (``class TestMySelector(SelectorContract)``) and define a ``selector`` fixture
    returning a configured instance. Class attributes tune the random checks. A selector
    written for the first contract (``decide(champion, challenger)`` without ``context``) runs
    the checks that apply to it; the loop never stops such a selector early.
    """

    #: evaluation sizes (B) the random checks draw from; settled() is checked exhaustively
    #: against every completion of the remaining cases, so keep them small
    sizes: Sequence[int] = (1, 2, 3, 5, 7)
    #: random champion/challenger pairs per check
    trials: int = 150
    #: seed of the random checks (they are deterministic)
    seed: int = 20240611

    @pytest.fixture
    def selector(self) -> Selector:
        raise NotImplementedError("define a `selector` fixture returning the selector to test")

    # -- helpers
    def _pairs(self) -> list[tuple[list[bool], list[bool]]]:
        rng = random.Random(self.seed)
        out = [([], []), ([True], [True]), ([False], [True]), ([True], [False])]
        for _ in range(self.trials):
            b = rng.choice(list(self.sizes))
            p, q = rng.random(), rng.random()
            out.append(([rng.random() < p for _ in range(b)],
                        [rng.random() < q for _ in range(b)]))
        return [x for x in out if x[0]]

    @staticmethod
    def _decide(selector: Selector, champion: Evaluation, challenger: Evaluation) -> Decision:
        from hevo.core.selection import call_decide

        return call_decide(selector, champion, challenger, None)

    def test_check_plugin(self, selector: Selector) -> None:
        check_plugin(type(selector))
        assert isinstance(selector, Selector)

    def test_decide_returns_decision_with_reason(self, selector: Selector) -> None:
        for champ, chall in self._pairs()[:40]:
            d = self._decide(selector, make_evaluation(champ, commit="a" * 40),
                             make_evaluation(chall, commit="b" * 40))
            assert isinstance(d, Decision), f"decide returned {type(d).__name__}, not Decision"
            assert isinstance(d.promote, bool)
            assert d.reason.strip(), "a Decision needs a reason: the journal and status show it"
            assert all(isinstance(v, float | int) for v in d.statistic.values())
            assert d.request == 0, ("decide asked for more cases without a context that "
                                    "allows them")
            json.dumps(d.model_dump(mode="json"))

    def test_requires_the_same_cases(self, selector: Selector) -> None:
        champ = make_evaluation([True, False, True], commit="a" * 40)
        other = [Case(task="t", seed=s) for s in (0, 1, 9)]
        with pytest.raises(ValueError):
            self._decide(selector, champ, make_evaluation([True, True, True], commit="b" * 40,
                                                          cases=other))
        with pytest.raises(ValueError):
            self._decide(selector, champ, make_evaluation([True, True], commit="b" * 40))

    def test_arrival_order_does_not_matter(self, selector: Selector) -> None:
        """Rollouts finish in any order: with the same plan, the verdict is the same."""
        for champ, chall in self._pairs()[:40]:
            cases = [Case(task="t", seed=i) for i in range(len(champ))]
            a = make_evaluation(champ, commit="a" * 40, cases=cases)
            b = make_evaluation(chall, commit="b" * 40, cases=cases)
            rev = Evaluation(harness_commit=b.harness_commit, case_set=b.case_set,
                             rollouts=b.rollouts[::-1], planned=tuple(cases))
            assert self._decide(selector, a, b).promote == self._decide(selector, a, rev).promote

    def test_deterministic(self, selector: Selector) -> None:
        twin = type(selector)(selector.config)
        for champ, chall in self._pairs()[:40]:
            a, b = make_evaluation(champ, commit="a" * 40), make_evaluation(chall, commit="b" * 40)
            first = self._decide(selector, a, b)
            assert self._decide(selector, a, b) == first, "decide gave two answers on the same input"
            assert self._decide(twin, a, b) == first, ("a second instance with the same config "
                                                       "disagrees")

    def test_order_is_a_permutation(self, selector: Selector) -> None:
        from hevo.core.selection import is_legacy

        if is_legacy(selector):
            pytest.skip("a selector of the first contract keeps the cases' order")
        for champ, _ in self._pairs()[:20]:
            cases = [Case(task=f"t{i % 2}", seed=i) for i in range(len(champ))]
            a = make_evaluation(champ, commit="a" * 40, cases=cases)
            got = selector.order(a, cases, None)
            assert sorted(c.key for c in got) == sorted(c.key for c in cases)
            assert selector.order(a, cases, None) == got, "order() must be deterministic"
        blk = selector.block(None)
        assert blk is None or (isinstance(blk, int) and blk >= 1)

    def test_context_with_no_extra_cases_changes_nothing(self, selector: Selector) -> None:
        """A context that allows no extra cases gives the verdict decide gives without one."""
        from hevo.core import SelectorContext
        from hevo.core.selection import call_decide, is_legacy

        if is_legacy(selector):
            pytest.skip("a selector of the first contract takes no context")
        for champ, chall in self._pairs()[:40]:
            a, b = make_evaluation(champ, commit="a" * 40), make_evaluation(chall, commit="b" * 40)
            ctx = SelectorContext(round=1, rounds=3, base_cases=len(champ))
            with_ctx = call_decide(selector, a, b, ctx)
            assert with_ctx.request == 0
            assert with_ctx.promote == self._decide(selector, a, b).promote

    def test_requests_stay_within_the_bound(self, selector: Selector) -> None:
        """With extra cases allowed, a request is at most what is left, and is no verdict."""
        from hevo.core import SelectorContext
        from hevo.core.selection import call_decide, is_legacy

        if is_legacy(selector):
            pytest.skip("a selector of the first contract cannot ask for cases")
        for champ, chall in self._pairs()[:40]:
            a, b = make_evaluation(champ, commit="a" * 40), make_evaluation(chall, commit="b" * 40)
            ctx = SelectorContext(round=1, rounds=3, base_cases=len(champ), extra_cases_max=5)
            d = call_decide(selector, a, b, ctx)
            assert 0 <= d.request <= ctx.extra_cases_left
            assert not (d.request and d.promote), "a request for more cases is not a promotion"

    def test_infrastructure_errors_are_not_outcomes(self, selector: Selector) -> None:
        """An evaluation with a rollout that ended in infra_error is not decided."""
        from hevo.core import Undecidable
        from hevo.core.selection import is_legacy

        if is_legacy(selector):
            pytest.skip("a selector of the first contract predates infra-error handling; the "
                        "loop refuses to call it on such evaluations")
        cases = [Case(task="t", seed=i) for i in range(3)]
        champ = make_evaluation([True, False, True], commit="a" * 40, cases=cases)
        broken = Rollout(case=cases[1], harness_commit="b" * 40, agent="contract", success=False,
                         exit_reason=ExitReason.infra_error, error="worker died")
        chall = Evaluation(harness_commit="b" * 40, case_set="train", planned=tuple(cases),
                           rollouts=(_rollout(cases[0], True, "b" * 40), broken,
                                     _rollout(cases[2], True, "b" * 40)))
        with pytest.raises(Undecidable):
            self._decide(selector, champ, chall)

    def test_settled_never_contradicts_decide(self, selector: Selector) -> None:
        """When settled() says the verdict is known, decide() on what ran gives it, and every
        completion of the remaining cases gets that verdict from decide() too."""
        from hevo.core.selection import call_settled

        rng = random.Random(self.seed + 1)
        for champ, chall in self._pairs():
            b = len(champ)
            cases = [Case(task="t", seed=i) for i in range(b)]
            champion = make_evaluation(champ, commit="a" * 40, cases=cases)
            order = list(range(b))
            rng.shuffle(order)  # rollouts finish in any order
            for k in range(b + 1):
                done = order[:k]
                partial = Evaluation(
                    harness_commit="b" * 40, case_set="train", planned=tuple(cases),
                    rollouts=tuple(_rollout(cases[i], chall[i], "b" * 40) for i in done))
                if not call_settled(selector, champion, partial, None):
                    continue
                verdict = self._decide(selector, champion, partial).promote
                left = order[k:]
                verdicts = set()
                for bits in range(2 ** len(left)):
                    full = list(chall)
                    for j, i in enumerate(left):
                        full[i] = bool(bits >> j & 1)
                    verdicts.add(self._decide(
                        selector, champion,
                        make_evaluation(full, commit="b" * 40, cases=cases)).promote)
                assert verdicts == {verdict}, (
                    f"settled() was True after {k}/{b} challenger rollouts (champion {champ}, "
                    f"challenger so far {[chall[i] for i in done]}), decide() on what ran said "
                    f"{verdict}, but completions of the remaining cases get {verdicts}")


# --------------------------------------------------------------------------- simulator


class SimulatorContract:
    """Conformance tests for a :class:`~hevo.core.Simulator` and the Scenes it opens.

    Define a ``simulator`` fixture returning a configured instance. Override the ``task``
    fixture to test a task other than the first of ``task_names``.
    """

    #: seeds tried; at least two of them must give different initial states
    seeds: Sequence[int] = (0, 1, 2, 3)
    #: (width, height) of the renders the checks ask for
    render_size: tuple[int, int] = (64, 48)
    #: modules that must not be imported by importing the plugin's module and calling
    #: ``task_names`` (house rule: registration and validation are cheap), e.g. ("mujoco",)
    heavy_modules: Sequence[str] = ()

    @pytest.fixture
    def simulator(self) -> Simulator:
        raise NotImplementedError("define a `simulator` fixture returning the simulator to test")

    @pytest.fixture
    def task(self, simulator: Simulator) -> str:
        return type(simulator).task_names(simulator.config)[0]

    def _open(self, simulator: Simulator, task: str, seed: int) -> Scene:
        scene = simulator.open(Case(task=task, seed=seed))
        assert isinstance(scene, Scene), f"open() returned {type(scene).__name__}, not a Scene"
        return scene

    def _state(self, scene: Scene) -> tuple[tuple[float, ...], bytes]:
        w, h = self.render_size
        cam = scene.cameras()[0]
        return tuple(scene.eef_pose().pos), scene.render(cam, w, h, depth=False).rgb.tobytes()

    def test_check_plugin(self, simulator: Simulator) -> None:
        check_plugin(type(simulator))

    def test_config_is_strict(self, simulator: Simulator) -> None:
        with pytest.raises(ValidationError):
            type(simulator).Config.model_validate({"no_such_option_hevo": 1})

    def test_task_names(self, simulator: Simulator) -> None:
        names = type(simulator).task_names(simulator.config)
        assert isinstance(names, list) and names, "task_names must return a non-empty list"
        assert len(set(names)) == len(names), "task_names lists a task twice"
        for t in names:
            Case(task=t, seed=0)  # a valid task name

    def test_task_names_is_cheap(self, simulator: Simulator) -> None:
        cls = type(simulator)
        if not self.heavy_modules:
            pytest.skip("set heavy_modules to the modules task_names must not import")
        code = (
            "import importlib, json, sys\n"
            f"mod = importlib.import_module({cls.__module__!r})\n"
            f"cls = getattr(mod, {cls.__qualname__!r})\n"
            f"cls.task_names(cls.Config.model_validate_json({simulator.config.model_dump_json()!r}))\n"
            f"print(json.dumps([m for m in {list(self.heavy_modules)!r} if m in sys.modules]))\n"
        )
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 0, proc.stderr
        loaded = json.loads(proc.stdout.strip().splitlines()[-1])
        assert not loaded, (f"importing {cls.__module__} and calling task_names imported "
                            f"{loaded}; fix: import them inside the methods that need them")

    def test_same_seed_same_start(self, simulator: Simulator, task: str) -> None:
        a = self._open(simulator, task, self.seeds[0])
        sa = self._state(a)
        a.close()
        b = self._open(simulator, task, self.seeds[0])
        sb = self._state(b)
        b.close()
        assert sa[0] == pytest.approx(sb[0], abs=1e-9), "same case, different gripper pose"
        assert sa[1] == sb[1], "same case, different first render"

    def test_seeds_differ(self, simulator: Simulator, task: str) -> None:
        states = []
        for s in self.seeds:
            scene = self._open(simulator, task, s)
            states.append(self._state(scene))
            scene.close()
        assert len({st[1] for st in states}) > 1 or len({st[0] for st in states}) > 1, (
            f"seeds {list(self.seeds)} all give the same initial state; a case's seed must "
            "fix its initial placement")

    def test_scene(self, simulator: Simulator, task: str) -> None:
        scene = self._open(simulator, task, self.seeds[0])
        try:
            assert scene.info.name == task
            assert isinstance(scene.info.instruction, str) and scene.info.instruction.strip()
            cams = scene.cameras()
            assert cams and all(isinstance(c, str) for c in cams)
            w, h = self.render_size
            for cam in cams:
                f = scene.render(cam, w, h, depth=True)
                assert isinstance(f, Frame)
                assert f.rgb.shape == (h, w, 3) and f.rgb.dtype == np.uint8
                if f.depth is not None:
                    assert f.depth.shape == (h, w)
                if f.segmentation is not None:
                    assert f.segmentation.shape == (h, w)
                assert np.asarray(f.intrinsics).shape == (3, 3)
                assert np.asarray(f.extrinsics).shape == (4, 4)
            pose = scene.eef_pose()
            assert isinstance(pose, Pose) and _finite(pose.pos) and _finite(pose.quat)
            assert 0.0 <= scene.gripper_opening() <= 1.0
            lo, hi = scene.workspace()
            assert all(a < b for a, b in zip(lo, hi, strict=True))
            assert isinstance(scene.contacts(), list)
            held = scene.held_object()
            assert held is None or isinstance(held, str)
        finally:
            scene.close()

    def test_success_returns_bool(self, simulator: Simulator, task: str) -> None:
        scene = self._open(simulator, task, self.seeds[0])
        try:
            v = scene.success()
            assert isinstance(v, bool | np.bool_), f"success() returned {type(v).__name__}"
            for _ in range(3):
                scene.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0)
            assert isinstance(scene.success(), bool | np.bool_)
            assert _finite(scene.eef_pose().pos)
        finally:
            scene.close()


# --------------------------------------------------------------------------- interface


class InterfaceContract:
    """Conformance tests for an :class:`~hevo.core.Interface` and its :class:`Controls`.

    Define ``interface`` and ``simulator`` fixtures (the interface is opened on a scene of the
    simulator's first task, seed 0; override the ``scene`` fixture to choose another).
    """

    #: (width, height) asked of screenshots
    screenshot_size: tuple[int, int] = (64, 48)

    @pytest.fixture
    def interface(self) -> Interface:
        raise NotImplementedError("define an `interface` fixture returning the interface to test")

    @pytest.fixture
    def simulator(self) -> Simulator:
        raise NotImplementedError("define a `simulator` fixture: the interface needs a scene")

    @pytest.fixture
    def scene(self, simulator: Simulator) -> Any:
        task = type(simulator).task_names(simulator.config)[0]
        scene = simulator.open(Case(task=task, seed=0))
        yield scene
        scene.close()

    @pytest.fixture
    def controls(self, interface: Interface, scene: Scene) -> Any:
        c = interface.open(scene)
        yield c
        c.close()

    @pytest.fixture
    def events(self, controls: Controls) -> list[tuple[str, dict[str, Any]]]:
        got: list[tuple[str, dict[str, Any]]] = []
        controls.listener = lambda kind, data: got.append((kind, data))
        return got

    def test_check_plugin(self, interface: Interface) -> None:
        check_plugin(type(interface))

    def test_open_returns_controls(self, controls: Controls) -> None:
        assert isinstance(controls, Controls)
        assert isinstance(controls.instruction, str) and controls.instruction.strip()

    def test_screenshot_is_a_picture(self, controls: Controls) -> None:
        views = controls.views()
        assert views and all(isinstance(v, str) for v in views)
        w, h = self.screenshot_size
        for view in [None, *views]:
            im = controls.screenshot(view, w, h)
            assert isinstance(im, Image) and isinstance(im.data, bytes)
            fmt, dw, dh = decode_image_size(im.data)
            assert im.format.lower() in ({"png"} if fmt == "png" else {"jpeg", "jpg"}), (
                f"Image.format is {im.format!r} but the bytes are {fmt}")
            assert (dw, dh) == (w, h), f"asked for {w}x{h}, got {dw}x{dh}"

    def _inside(self, scene: Scene, controls: Controls) -> Pose:
        lo, hi = scene.workspace()
        here = controls.robot_pose()
        pos = tuple(min(max(p + 0.02 * (1 if i == 2 else 0), a + 0.01), b - 0.01)
                    for i, (p, a, b) in enumerate(zip(here.pos, lo, hi, strict=True)))
        return Pose(pos, here.quat)  # type: ignore[arg-type]

    def test_set_target_roundtrip(self, controls: Controls, scene: Scene,
                                  events: list[tuple[str, dict[str, Any]]]) -> None:
        want = self._inside(scene, controls)
        got = controls.set_target(want)
        assert isinstance(got, Pose)
        assert got.pos == pytest.approx(want.pos, abs=1e-6)
        assert controls.target().pos == pytest.approx(got.pos, abs=1e-9)
        targets = [d for k, d in events if k == "target"]
        assert targets, "set_target must report('target', {'pose': ..., 'clipped': ...})"
        assert targets[-1]["clipped"] is False and "pose" in targets[-1]

    def test_set_target_clips_to_workspace(self, controls: Controls, scene: Scene,
                                           events: list[tuple[str, dict[str, Any]]]) -> None:
        lo, hi = scene.workspace()
        far = Pose(tuple(b + 1.0 for b in hi))  # type: ignore[arg-type]
        got = controls.set_target(far)
        assert all(a - 1e-6 <= v <= b + 1e-6 for v, a, b in zip(got.pos, lo, hi, strict=True)), (
            f"set_target({far.pos}) returned {got.pos}, outside the workspace {lo}..{hi}")
        assert controls.target().pos == pytest.approx(got.pos, abs=1e-9)
        targets = [d for k, d in events if k == "target"]
        assert targets and targets[-1]["clipped"] is True, "a clipped target must be reported " \
            "with clipped=True (the evidence's target_clipped signature reads it)"

    def test_set_gripper_reports(self, controls: Controls,
                                 events: list[tuple[str, dict[str, Any]]]) -> None:
        controls.set_gripper(True)
        controls.set_gripper(False)
        grips = [d for k, d in events if k == "gripper"]
        assert [g.get("close") for g in grips[-2:]] == [True, False]

    def test_execute_returns_feedback_and_reports(
            self, controls: Controls, scene: Scene,
            events: list[tuple[str, dict[str, Any]]]) -> None:
        start = controls.robot_pose()
        want = self._inside(scene, controls)
        controls.set_target(want)
        dist0 = math.dist(start.pos, want.pos)
        fb = controls.execute()
        assert isinstance(fb, Feedback)
        assert isinstance(fb.reached, bool) and fb.steps >= 0
        assert 0.0 <= fb.gripper_opening <= 1.0 and _finite(fb.pose.pos)
        assert fb.holding is None or isinstance(fb.holding, str)
        executes = [d for k, d in events if k == "execute"]
        assert executes, "execute must report('execute', feedback.to_dict())"
        assert set(executes[-1]) >= set(fb.to_dict())
        assert fb.reached or fb.residual_m < dist0, "execute did not move toward the target"
        assert controls.robot_pose().pos == pytest.approx(fb.pose.pos, abs=1e-3)

    def test_objects_and_points(self, controls: Controls) -> None:
        objs = controls.objects()
        assert objs and all(isinstance(o, str) for o in objs)
        for o in objs:
            pts = np.asarray(controls.object_points(o))
            assert pts.ndim == 2 and pts.shape[1] == 3 and np.isfinite(pts).all()
        with pytest.raises(ValueError):
            controls.object_points("no_such_object_hevo")

    def test_point_cloud(self, controls: Controls) -> None:
        xyz, rgb = controls.point_cloud(max_points=500)
        xyz, rgb = np.asarray(xyz), np.asarray(rgb)
        assert xyz.ndim == 2 and xyz.shape[1] == 3 and len(xyz) <= 500
        assert rgb.shape == xyz.shape and rgb.dtype == np.uint8

    def test_frames(self, controls: Controls) -> None:
        controls.screenshot()
        for name, data in controls.frames():
            assert isinstance(name, str)
            decode_image_size(data)


# --------------------------------------------------------------------------- task agent


class _CountingSession(AgentSession):
    calls_after_done = 0

    def call(self, name: str, arguments: dict[str, Any] | None = None) -> Any:
        if self.done:
            self.calls_after_done += 1
        return super().call(name, arguments)


class TaskAgentContract:
    """Conformance tests for a :class:`~hevo.core.TaskAgent`, run on a world and a harness.

    Define an ``agent`` fixture. By default the agent runs on hevo's fakes (``fake`` simulator
    and interface) with the fake harness (``locate``, ``move_to``, ``grip``, ``end``); override
    ``simulator``, ``interface`` and ``harness_dir`` to run it where it belongs.
    """

    #: a hang guard, not a speed check: an agent that never returns fails here
    episode_timeout_s: float = 120.0
    #: tool calls after the episode ended that are tolerated before it counts as ignoring done
    max_calls_after_done: int = 2

    @pytest.fixture
    def agent(self) -> TaskAgent:
        raise NotImplementedError("define an `agent` fixture returning the task agent to test")

    @pytest.fixture
    def simulator(self) -> Simulator:
        from .fakes import FakeSimulator

        return FakeSimulator()

    @pytest.fixture
    def interface(self) -> Interface:
        from .fakes import FakeInterface

        return FakeInterface()

    @pytest.fixture
    def harness_dir(self, tmp_path: Path) -> Path:
        import shutil

        dst = tmp_path / "harness"
        shutil.copytree(Path(str(files("hevo.testing") / "fake_harness")), dst,
                        ignore=shutil.ignore_patterns("__pycache__"))
        return dst

    def _session(self, simulator: Simulator, interface: Interface, harness_dir: Path,
                 max_turns: int | None = None) -> tuple[_CountingSession, Scene, Controls]:
        from hevo.core.harness import LoadedHarness

        harness = LoadedHarness(harness_dir)
        task = type(simulator).task_names(simulator.config)[0]
        case = Case(task=task, seed=0)
        scene = simulator.open(case)
        controls = interface.open(scene)
        session = _CountingSession(
            toolbox=harness.build_tools(controls), system_prompt=harness.prompt,
            instruction=scene.info.instruction, guide=dict(harness.manifest.guide),
            max_turns=max_turns or harness.manifest.limits.max_turns,
            time_limit_s=self.episode_timeout_s, seed=0, case=case)

        def listen(kind: str, data: dict[str, Any]) -> None:  # as the rollout runner does
            session._add(kind="feedback", name=kind, data=data)

        controls.listener = listen
        return session, scene, controls

    def _run(self, agent: TaskAgent, session: AgentSession) -> None:
        err: list[BaseException] = []

        def target() -> None:
            try:
                agent.run(session)
            except BaseException as e:  # re-raised in the test's thread
                err.append(e)

        th = threading.Thread(target=target, daemon=True)
        th.start()
        th.join(self.episode_timeout_s)
        assert not th.is_alive(), f"the agent did not return within {self.episode_timeout_s} s"
        if err:
            raise err[0]

    def test_check_plugin(self, agent: TaskAgent) -> None:
        check_plugin(type(agent))
        assert isinstance(agent.deterministic, bool)

    def test_runs_an_episode(self, agent: TaskAgent, simulator: Simulator,
                             interface: Interface, harness_dir: Path) -> None:
        session, scene, controls = self._session(simulator, interface, harness_dir)
        try:
            self._run(agent, session)
            assert session.tool_calls > 0, "the agent made no tool call"
            unknown = [e for e in session.timeline if e.kind == "tool_call" and e.is_error
                       and e.text.startswith("unknown tool")]
            assert not unknown, f"the agent called tools the harness lacks: {unknown[0].name}"
            assert session.calls_after_done <= self.max_calls_after_done
            assert isinstance(scene.success(), bool | np.bool_)
        finally:
            controls.close()
            scene.close()

    def test_stops_when_the_episode_is_over(self, agent: TaskAgent, simulator: Simulator,
                                            interface: Interface, harness_dir: Path) -> None:
        session, scene, controls = self._session(simulator, interface, harness_dir, max_turns=1)
        try:
            self._run(agent, session)
            assert session.exit_reason == ExitReason.turn_limit
            assert session.calls_after_done <= self.max_calls_after_done, (
                f"{session.calls_after_done} tool calls after the episode ended; an agent must "
                "stop when a result says done or session.done is true")
        finally:
            controls.close()
            scene.close()
