"""The campaign spec: one YAML file, validated whole before anything runs."""

from __future__ import annotations

import copy
import hashlib
import json
import re
from pathlib import Path
from types import UnionType
from typing import Any, Literal, Union, get_args, get_origin

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from .errors import SpecError, suggest, unknown_name
from .models import Case, CaseSet, StrictConfig

KIND_OF_SECTION = {
    "simulator": "simulator",
    "interface": "interface",
    "agent": "agent",
    "optimizer": "optimizer",
    "selector": "selector",
    "executor": "executor",
}


class _Strict(StrictConfig):
    model_config = ConfigDict(extra="forbid", strict=True)


class PluginSection(BaseModel):
    """``{type: name, ...config}``; the config is checked against the plugin's own ``Config``."""

    model_config = ConfigDict(extra="allow")
    type: str = Field(description="Plugin name (see `hevo plugins`).")


class HarnessSection(_Strict):
    repo: Path = Field(description="Path of the harness git repository (relative to the spec).")
    ref: str = Field("main", description="Base ref: the baseline harness H0.")
    init_from: str | None = Field(
        None, description="If the repository does not exist yet, create it from this shipped "
        "harness (e.g. 'baseline'), as `hevo init` would.")


class SeedRange(_Strict):
    start: int = Field(0, ge=0, description="First seed.")
    count: int = Field(ge=1, le=100000, description="Number of consecutive seeds.")


class CasesSection(_Strict):
    """Either ``tasks`` x ``seeds``, or an explicit ``cases`` list of ``TASK:SEED``."""

    tasks: list[str] | None = Field(None, description="Task names of the simulator.")
    seeds: list[int] | SeedRange | None = Field(None, description="Seeds: a list or {start, count}.")
    cases: list[str] | None = Field(None, description="Explicit cases, 'TASK:SEED'.")

    @model_validator(mode="after")
    def _one_form(self) -> CasesSection:
        grid = self.tasks is not None or self.seeds is not None
        if grid and self.cases is not None:
            raise ValueError("give either tasks and seeds, or cases, not both")
        if not grid and self.cases is None:
            raise ValueError("give tasks and seeds (e.g. tasks: [lift], seeds: {count: 5}) or cases")
        if grid and (not self.tasks or self.seeds is None):
            raise ValueError("tasks and seeds go together: give both, each non-empty")
        if isinstance(self.seeds, list) and any(s < 0 for s in self.seeds):
            raise ValueError("seeds must be >= 0")
        return self

    def to_caseset(self, name: str) -> CaseSet:
        if self.cases is not None:
            cases = tuple(Case.parse(c) for c in self.cases)
        else:
            assert self.tasks is not None and self.seeds is not None
            seeds = (list(range(self.seeds.start, self.seeds.start + self.seeds.count))
                     if isinstance(self.seeds, SeedRange) else list(self.seeds))
            cases = tuple(Case(task=t, seed=s) for t in self.tasks for s in seeds)
        return CaseSet(name=name, cases=cases)


class RolloutSection(_Strict):
    time_limit_s: float = Field(1800, gt=0, le=86400, description="Wall-clock limit per rollout.")
    max_turns: int = Field(200, ge=1, le=10000, description="Hard cap on tool calls per rollout.")
    max_frames: int = Field(12, ge=0, le=1000, description="Frames kept per rollout as evidence.")
    retries: int = Field(2, ge=0, le=10, description="Retries of a rollout whose worker crashed.")


class GateSection(_Strict):
    repair_tries: int = Field(2, ge=0, le=10, description="Times a failed challenger goes back "
                              "to the optimizer for repair before it is rejected.")
    test_timeout_s: float = Field(300, gt=0, le=7200, description="Limit on the harness's tests.")
    load_timeout_s: float = Field(120, gt=0, le=3600, description="Limit on loading the "
                                  "harness and building its tools in the gate's sandbox.")
    run_tests: bool = Field(True, description="Run the harness's own tests in the gate.")
    tests_editable: bool = Field(
        False, description="Let a challenger add, change or delete files in the harness's "
        "tests folder (the manifest's `tests`). By default that folder is protected like a "
        "`protected_paths` entry: the tests judge the commit, so the commit may not rewrite "
        "them.")
    allow_root_files: list[str] = Field(
        default_factory=list, description="Files at the harness root that change how pytest "
        "collects (conftest.py, pytest.ini, tox.ini, setup.cfg, pyproject.toml) which a "
        "challenger may add or change; by default the gate rejects them.")
    max_file_kb: int = Field(1024, ge=1, le=1_048_576, description="Largest file a challenger's "
                             "tree may hold, KiB.")
    max_tree_mb: int = Field(64, ge=1, le=65_536, description="Largest total size of a "
                             "challenger's tree, MiB.")


class SandboxSection(_Strict):
    """Where untrusted code (the harness, the task agent, the optimizer CLIs) runs."""

    mode: Literal["bwrap", "off"] = Field(
        "bwrap", description="`bwrap`: every piece of untrusted code runs in a bubblewrap sandbox "
        "(Debian package `bubblewrap`); `off`: no sandbox, only for code you trust (hevo refuses "
        "to run without one unless this says off).")
    memory_mb: int = Field(4096, ge=64, le=1_048_576, description="Private writable memory "
                           "(RLIMIT_DATA) of a sandboxed process, MiB.")
    cpu_s: int = Field(3600, ge=1, le=604_800, description="CPU-seconds limit of a sandboxed "
                       "process.")
    file_mb: int = Field(256, ge=1, le=1_048_576, description="Largest file a sandboxed process "
                         "may write, MiB.")
    nproc: int = Field(256, ge=8, le=65_536, description="Processes and threads a sandboxed "
                       "step may run at once.")
    output_kb: int = Field(1024, ge=1, le=1_048_576, description="Console output kept from a "
                           "sandboxed process, KiB (the rest is cut, and the cut recorded).")

    @field_validator("mode", mode="before")
    @classmethod
    def _bare_off(cls, v: Any) -> Any:
        # YAML 1.1 reads a bare `off` as false: `sandbox: {mode: off}` (and `--set
        # sandbox.mode=off`) mean "off", as written
        return "off" if v is False else v


class ModelPrice(_Strict):
    """USD per million tokens for one model."""

    input_per_mtok: float = Field(ge=0, description="Input (prompt) tokens.")
    cached_input_per_mtok: float | None = Field(None, ge=0, description="Cached input tokens "
                                                "(default: the input price).")
    output_per_mtok: float = Field(ge=0, description="Output tokens (reasoning included).")

    def cost(self, usage: Any) -> float:
        cached = int(usage.cached_input_tokens)
        cached_price = (self.cached_input_per_mtok if self.cached_input_per_mtok is not None
                        else self.input_per_mtok)
        return float((usage.input_tokens - cached) * self.input_per_mtok + cached * cached_price
                     + usage.output_tokens * self.output_per_mtok) / 1e6


class CacheSection(_Strict):
    enabled: bool = Field(True, description="Reuse a rollout already run with the same harness "
                          "tree, agent, simulator and interface settings and case, when the task "
                          "agent is deterministic (never otherwise).")
    dir: Path | None = Field(None, description="Cache folder (relative to the spec); share it "
                             "between campaigns to reuse their rollouts. Default: "
                             "results_dir/cache.")


class CampaignSpec(_Strict):
    name: str = Field(description="Campaign name: names the branch, refs and results.")
    seed: int = Field(0, ge=0, description="Seed of the optimizer and agent noise.")
    harness: HarnessSection
    simulator: PluginSection
    interface: PluginSection
    agent: PluginSection
    optimizer: PluginSection
    selector: PluginSection
    executor: PluginSection = PluginSection(type="local")
    train: CasesSection
    heldout: CasesSection | None = None
    rounds: int = Field(ge=0, le=1000, description="Rounds T.")
    nodes: int = Field(1, ge=1, le=50, description="Held-out nodes: the final champion plus "
                       "nodes-1 other challengers spread over the rounds.")
    heldout_baseline: bool = Field(True, description="Also evaluate the baseline harness on the "
                                   "held-out cases (the reference the paper reports).")
    rollout: RolloutSection = RolloutSection()
    gate: GateSection = GateSection()
    early_stop: bool = Field(True, description="Stop a challenger's evaluation once the "
                             "selector's decision to keep the champion can no longer change.")
    extra_cases: int = Field(0, ge=0, le=100_000, description="Most cases one decision may add "
                             "to the training sample when the selector asks for more (the "
                             "`sequential` selector does while its test is open): new seeds of "
                             "the training tasks, the same for champion and challenger, never "
                             "held-out ones. 0: a decision sees the training sample only.")
    cache: CacheSection = CacheSection()
    sandbox: SandboxSection = SandboxSection()
    protected_paths: list[str] = Field(default_factory=list, description="Globs the optimizer "
                                       "may not touch, relative to the harness repository.")
    results_dir: Path = Field(description="Where the run lives (relative to the spec).")
    budget_usd: float | None = Field(None, ge=0, description="Stop between rollouts before "
                                     "spending more than this (task + optimizer agents).")
    prices: dict[str, ModelPrice] = Field(default_factory=dict, description="Price table: "
                                          "model name -> USD per million tokens.")

    def cost(self, usage: Any, section: str) -> float:
        """Cost of ``usage`` by the model of plugin ``section`` (0 when it has no price)."""
        model = (getattr(self, section).model_extra or {}).get("model")
        price = self.prices.get(str(model)) if model is not None else None
        if price is not None:  # the user's table wins over an agent's own estimate
            return float(price.cost(usage))
        return float(usage.cost_usd)

    @field_validator("name")
    @classmethod
    def _slug(cls, v: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}", v):
            raise ValueError("use 1-64 letters, digits, '_', '-' or '.', starting with a letter "
                             "or digit (it names a git branch)")
        return v

    # resolved views
    def train_set(self) -> CaseSet:
        return self.train.to_caseset("train")

    def heldout_set(self) -> CaseSet | None:
        return self.heldout.to_caseset("heldout") if self.heldout else None

    def plugin_sections(self) -> dict[str, dict[str, Any]]:
        """``{kind: section}`` for the six plugin kinds, in the order a campaign uses them."""
        return {k: self.section(k) for k in ("simulator", "interface", "agent", "optimizer",
                                             "selector", "executor")}

    #: the plugin configs :func:`load_spec` validated, by section (see :meth:`plugin_config`)
    _configs: dict[str, Any] = PrivateAttr(default_factory=dict)

    def section(self, kind: str) -> dict[str, Any]:
        sec: PluginSection = getattr(self, kind)
        return {"type": sec.type, **(sec.model_extra or {})}

    def plugin_config(self, kind: str) -> Any | None:
        """The typed config of section ``kind`` as :func:`load_spec` validated it (None for a
        spec not made by it, or a section changed since)."""
        found = self._configs.get(kind)
        return found[1] if found is not None and found[0] == self.section(kind) else None


#: strict types: what a value must be (YAML ``true`` is no number, ``'90'`` is no float)
_WRONG_TYPE = {
    "int_type": "expected a whole number",
    "float_type": "expected a number",
    "bool_type": "expected true or false",
    "string_type": "expected a string",
}

_FIX = {
    "missing": "add it",
    "extra_forbidden": "remove it (or check its spelling)",
    "int_parsing": "use a whole number",
    "int_type": "use a whole number",
    "float_type": "use a number (unquoted)",
    "bool_type": "use true or false (unquoted)",
    "float_parsing": "use a number",
    "bool_parsing": "use true or false",
    "greater_than_equal": "raise it",
    "greater_than": "raise it",
    "less_than_equal": "lower it",
    "less_than": "lower it",
    "string_type": "use a string",
    "list_type": "use a list",
}


def _loc(prefix: str, loc: tuple[Any, ...]) -> str:
    parts = [prefix] if prefix else []
    for p in loc:
        if isinstance(p, int):
            parts[-1:] = [f"{parts[-1]}[{p}]"] if parts else [f"[{p}]"]
        elif p in ("list[int]", "SeedRange", "function-after[_one_form(), CasesSection]"):
            continue
        else:
            parts.append(str(p))
    return ".".join(parts) or "(top level)"


def pydantic_problems(e: ValidationError, prefix: str = "", model: type[BaseModel] | None = None
                      ) -> list[str]:
    out: list[str] = []
    seen: set[str] = set()
    for err in e.errors():
        where = _loc(prefix, err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        fix = _FIX.get(err["type"], "")
        if err["type"] == "extra_forbidden" and model is not None:
            allowed = sorted(model.model_fields)
            key = str(err["loc"][-1])
            fix = f"remove it. {suggest(key, allowed)}Allowed here: {', '.join(allowed)}"
        elif err["type"] == "model_type" and err.get("ctx", {}).get("class_name") == \
                "PluginSection":
            value = err.get("input")
            msg = f"a plugin section is a mapping with a type, not {value!r}"
            fix = (f"write `{where}: {{type: {value}}}`" if isinstance(value, str)
                   else f"write `{where}: {{type: NAME}}` (see `hevo plugins`)")
        elif err["type"] in _WRONG_TYPE:
            msg = f"{_WRONG_TYPE[err['type']]}, not {err.get('input')!r}"
        line = f"{where}: {msg}" + (f"; fix: {fix}" if fix else "")
        if line not in seen:
            seen.add(line)
            out.append(line)
    return out


def _nested_model(model: type[BaseModel], loc: tuple[Any, ...]) -> type[BaseModel] | None:
    cur: Any = model
    for p in loc[:-1]:
        f = cur.model_fields.get(p) if isinstance(p, str) and hasattr(cur, "model_fields") else None
        if f is None:
            continue
        ann = f.annotation
        for cand in getattr(ann, "__args__", (ann,)):
            if isinstance(cand, type) and issubclass(cand, BaseModel):
                cur = cand
                break
    return cur if isinstance(cur, type) and issubclass(cur, BaseModel) else None


#: characters a value may show in a readable identity suffix (anything else: a hash is added)
_OV_PLAIN = re.compile(r"[A-Za-z0-9_.]+")
#: overrides that name the campaign's identity themselves: never part of the suffix
_OV_IDENTITY = ("name", "results_dir")


def apply_overrides(raw: dict[str, Any], sets: list[str]) -> tuple[dict[str, Any], str]:
    """Apply ``--set KEY.PATH=VALUE`` overrides to a raw spec; return it and its identity suffix.

    Called by :func:`load_spec` (``hevo run``/``validate --set``) and by the sweep. Each value is
    parsed as YAML (``5``, ``0.35``, ``true``, ``unconditional``, ``[lift, stack]``,
    ``{type: mutate}``); a mapping replaces the whole section. Key paths are checked against the
    spec's sections (an unknown key is an error naming the closest one); inside a plugin section
    any key is accepted here and checked against the plugin's own ``Config`` by the validation
    that follows. The pseudo-key ``B=N`` keeps the first N training cases, seed-major (seed 0 of
    every task, then seed 1, ...; an explicit ``cases`` list in its own order).

    The overrides change the campaign's identity: unless they set ``name`` or ``results_dir``
    themselves, both get the suffix ``--<override>--<override>...`` (``B20``, ``key.path-value``;
    a value that is not plain letters, digits, ``_`` and ``.`` shows by its key alone and the
    suffix ends in a hash of all overrides; a name over 64 characters becomes ``<name>--<hash>``,
    as does a results_dir suffix over 120), so two variants never share a run directory or
    harness refs.

    Raises:
        SpecError: one line per problem, naming the field.
    """
    out = copy.deepcopy(raw)
    values: dict[str, Any] = {}
    problems: list[str] = []
    for item in sets:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            problems.append(f"--set {item!r}: not KEY.PATH=VALUE; fix: e.g. --set rounds=10 or "
                            "--set selector.type=unconditional")
            continue
        if key in values:
            problems.append(f"{key}: set twice; fix: give each key once")
            continue
        try:
            values[key] = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError as e:
            problems.append(f"{key}: {text!r} is not a YAML value ({str(e).splitlines()[0]}); "
                            "fix: quote it, e.g. --set 'name=\"my run\"'")
    for key in sorted(values):
        if key == "B":
            continue
        err = _ov_check_path(key.split("."))
        if err is None:
            err = _ov_put(out, key.split("."), values[key])
        if err:
            problems.append(err)
    if "B" in values and not problems:
        err, train = _ov_first_cases(out.get("train"), values["B"])
        if err:
            problems.append(err)
        else:
            out["train"] = train
    if problems:
        raise SpecError(problems)

    named = {k: v for k, v in values.items() if k not in _OV_IDENTITY}
    parts: list[str] = []
    lossy = False
    for key in sorted(named, key=lambda k: (k != "B", k)):
        v = named[key]
        text = v if isinstance(v, str) and yaml.safe_load(v) == v else json.dumps(
            v, sort_keys=True, separators=(",", ":"), default=str)
        if key == "B":
            parts.append(f"B{text}")
        elif _OV_PLAIN.fullmatch(text):
            parts.append(f"{key}-{text}")
        else:
            parts.append(key)
            lossy = True
    canon = json.dumps(named, sort_keys=True, separators=(",", ":"), default=str)
    digest = hashlib.sha256(canon.encode()).hexdigest()
    suffix = "--".join(parts + ([digest[:8]] if lossy else []))
    if not suffix:
        return out, ""
    if "name" not in values and isinstance(out.get("name"), str):
        name = f"{out['name']}--{suffix}"
        if len(name) > 64:
            name = f"{out['name'][:52]}--{digest[:10]}"
        out["name"] = name
    if "results_dir" not in values and isinstance(out.get("results_dir"), str | Path):
        rd = Path(out["results_dir"])
        tail = suffix if len(suffix) <= 120 else digest[:10]
        out["results_dir"] = str(rd.with_name(f"{rd.name}--{tail}"))
    return out, suffix


def _ov_check_path(parts: list[str]) -> str | None:
    """None if ``parts`` names a settable place in a spec, else the problem (closest key)."""
    ann: Any = CampaignSpec
    for i, p in enumerate(parts):
        where = ".".join(parts[: i + 1])
        members = get_args(ann) if get_origin(ann) in (Union, UnionType) else (ann,)
        models = [a for a in members if isinstance(a, type) and not get_args(a)
                  and issubclass(a, BaseModel)]
        dicts = [a for a in members if a is dict or get_origin(a) is dict]
        field = next((m.model_fields[p] for m in models if p in m.model_fields), None)
        if field is not None:
            ann = field.annotation
            continue
        if any(m.model_config.get("extra") == "allow" for m in models):
            return None  # a plugin section: its plugin's Config checks the key
        if dicts:
            ann = get_args(dicts[0])[1] if get_args(dicts[0]) else Any
            continue
        if models:
            allowed = sorted({k for m in models for k in m.model_fields})
            extra = " (or B, the number of training cases)" if i == 0 else ""
            return (f"{where}: no such key; fix: {suggest(p, allowed)}Allowed here: "
                    f"{', '.join(allowed)}{extra}")
        parent = ".".join(parts[:i]) or "(top level)"
        return f"{where}: {parent} is a value, not a section; fix: set it whole, {parent}=..."
    return None


def _ov_put(raw: dict[str, Any], parts: list[str], value: Any) -> str | None:
    cur = raw
    for i, p in enumerate(parts[:-1]):
        nxt = cur.get(p)
        if nxt is None:
            nxt = cur[p] = {}
        if not isinstance(nxt, dict):
            where = ".".join(parts[: i + 1])
            return (f"{'.'.join(parts)}: {where} is {json.dumps(nxt, default=str)} in the spec, "
                    f"not a mapping; fix: set it whole, --set '{where}={{...}}'")
        cur = nxt
    cur[parts[-1]] = value
    return None


def _ov_first_cases(train: Any, n: Any) -> tuple[str | None, dict[str, Any]]:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        return f"B: expected a whole number >= 1, not {n!r}; fix: e.g. --set B=20", {}
    try:
        cs = CasesSection.model_validate(train)
    except ValidationError as e:
        return (f"B: the spec's train section is not valid ({e.errors()[0]['msg']}); fix: "
                "repair train: first"), {}
    cases = list(cs.to_caseset("train").cases)
    if cs.cases is None:  # tasks x seeds: seed-major, so any B spreads over the tasks
        nseeds = len(cases) // max(1, len(cs.tasks or []))
        cases = [cases[t * nseeds + s] for s in range(nseeds) for t in range(len(cs.tasks or []))]
    if n > len(cases):
        return (f"B: {n} is more than the spec's {len(cases)} training cases; fix: lower it, or "
                "give more train.seeds"), {}
    return None, {"cases": [c.key for c in cases[:n]]}


def load_spec(path: Path, registry: Any | None = None,
              overrides: list[str] | None = None) -> CampaignSpec:
    """Read, validate and resolve a campaign spec. Raises :class:`SpecError` listing every problem.

    ``overrides`` (``KEY.PATH=VALUE``, as ``hevo run --set``) are applied by
    :func:`apply_overrides` before validation, and rename the campaign and its results_dir.
    """
    from .plugins import KIND_LABEL
    from .plugins import registry as default_registry

    reg = registry or default_registry()
    src = str(path)
    if not path.is_file():
        raise SpecError([f"{path}: no such file; fix: check the path"], None)
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise SpecError([f"(file): not valid YAML: {e}"], src) from e
    if not isinstance(raw, dict):
        raise SpecError(["(top level): a spec is a mapping of keys (name:, harness:, ...)"], src)
    if overrides:
        src = f"{path} with " + " ".join(f"--set {o}" for o in overrides)
        try:
            raw, _ = apply_overrides(raw, list(overrides))
        except SpecError as e:
            raise SpecError(e.problems, src) from None

    problems: list[str] = []
    try:
        spec = CampaignSpec.model_validate(raw)
    except ValidationError as e:
        for err in e.errors():
            model = _nested_model(CampaignSpec, err["loc"]) if err["type"] == "extra_forbidden" \
                else None
            single = ValidationError.from_exception_data(e.title, [err])  # type: ignore[list-item]
            problems += pydantic_problems(single, model=model or CampaignSpec)
        raise SpecError(problems, src) from None

    # resolve paths against the spec's folder
    base = path.resolve().parent
    spec = spec.model_copy(update={
        "results_dir": (base / spec.results_dir).resolve(),
        "harness": spec.harness.model_copy(update={"repo": (base / spec.harness.repo).resolve()}),
        "cache": spec.cache.model_copy(update={
            "dir": (base / spec.cache.dir).resolve() if spec.cache.dir else None}),
    })

    # plugin sections: type and config
    configs: dict[str, Any] = {}
    for section, kind in KIND_OF_SECTION.items():
        sec = spec.section(section)
        name = sec.pop("type")
        label = KIND_LABEL.get(kind, kind)
        try:
            cls = reg.get(kind, name)
        except Exception:
            problems.append(f"{section}.type: {unknown_name(label, name, reg.names(kind))}")
            continue
        try:
            configs[section] = cls.Config(**sec)
        except ValidationError as e:
            problems += pydantic_problems(e, prefix=section, model=cls.Config)

    # cases
    sets: dict[str, CaseSet] = {}
    for which in ("train", "heldout"):
        cs = getattr(spec, which)
        if cs is None:
            continue
        try:
            sets[which] = cs.to_caseset(which)
        except (ValueError, ValidationError) as e:
            msg = e.errors()[0]["msg"] if isinstance(e, ValidationError) else str(e)
            problems.append(f"{which}: {msg.removeprefix('Value error, ')}; fix: list each case "
                            "once, as TASK:SEED")
    if "simulator" in configs:
        from .contracts import Simulator

        simcls = reg.get("simulator", spec.simulator.type)
        try:
            assert issubclass(simcls, Simulator)
            tasks = set(simcls.task_names(configs["simulator"]))  # type: ignore[union-attr]
        except Exception as e:
            problems.append(f"simulator: cannot list its tasks: {e}")
            tasks = set()
        for which, cs in sets.items():
            for t in cs.tasks:
                if tasks and t not in tasks:
                    problems.append(f"{which}: {unknown_name('task', t, tasks)}")
    if "train" in sets and "heldout" in sets:
        both = [c.key for c in sets["train"].cases if c.key in {h.key for h in sets["heldout"].cases}]
        if both:
            problems.append(f"heldout: shares {len(both)} case(s) with train ({', '.join(both[:5])}"
                            f"{', ...' if len(both) > 5 else ''}); fix: held-out cases must be "
                            "disjoint from training cases (other tasks or other seeds)")
    if spec.nodes > 1 and spec.heldout is None:
        problems.append("nodes: held-out nodes need a heldout case set; fix: add heldout: or "
                        "set nodes: 1")

    # harness repository
    repo = spec.harness.repo
    if not repo.exists() and spec.harness.init_from is None:
        problems.append(f"harness.repo: {repo} does not exist; fix: run `hevo init {repo}` or set "
                        "harness.init_from: baseline")
    elif repo.exists() and not (repo / ".git").exists():
        problems.append(f"harness.repo: {repo} is not a git repository; fix: `git init` it or "
                        "point to one")
    elif repo.exists():
        from .harness import git

        if not git(repo, "rev-parse", "--verify", "--quiet", f"{spec.harness.ref}^{{commit}}",
                   check=False):
            problems.append(f"harness.ref: {spec.harness.ref!r} is not a commit in {repo}; fix: "
                            "name an existing branch, tag or commit")
        else:
            problems += _check_manifest_at(repo, spec.harness.ref)
    if spec.results_dir.is_relative_to(repo):
        problems.append("results_dir: inside the harness repository; fix: keep results outside "
                        "it, the optimizer must not see them")
    for p in spec.protected_paths:
        if p.startswith("/") or ".." in Path(p).parts:
            problems.append(f"protected_paths: {p!r} must be relative to the harness repository")

    if problems:
        raise SpecError(problems, src)
    # kept with the section they were made from, so that a changed section is validated anew
    spec._configs = {k: (spec.section(k), v) for k, v in configs.items()}
    return spec


def _check_manifest_at(repo: Path, ref: str) -> list[str]:
    """The base harness's manifest must be valid before any rollout runs: read from the commit's
    exported tree (as every rollout reads it), never from the user's checkout."""
    import tempfile

    from .errors import HarnessError
    from .harness import export_tree, git, load_manifest

    sha = git(repo, "rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}", check=False)
    if not sha:
        return [f"harness.ref: {ref!r} is not a commit of {repo}; fix: name a branch, tag or "
                "commit of the harness repository"]
    with tempfile.TemporaryDirectory(prefix="hevo-manifest-") as tmp:
        try:
            exported = export_tree(repo, sha.strip(), Path(tmp))
            load_manifest(exported.path)
        except HarnessError as e:
            msg = str(e).replace(tmp, f"{repo}@{ref}")
            return [f"harness.ref: the harness at {ref!r} is not valid: {msg}; fix: repair "
                    "harness.yaml in the repository and commit"]
    return []


def dump_resolved(spec: CampaignSpec) -> dict[str, Any]:
    """The canonical form stored in the run directory and compared on resume."""
    return spec.model_dump(mode="json")
