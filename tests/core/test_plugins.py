"""The plugin registry: builtins, HEVO_PLUGINS, entry points and their switches, the errors a
plugin author meets, observer hooks, and a real third-party package installed with pip."""

from __future__ import annotations

import ast
import importlib.util
import inspect
import itertools
import json
import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import FakeCampaign
from hevo.core import PluginError, Simulator, hookimpl
from hevo.core import hookspecs as hookspecs_module
from hevo.core.plugins import Registry, registry, reset_registry
from hevo.plugins.selectors import ChampionChallenger

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "plugin-package"
_n = itertools.count()


def selectors_plugin(*classes: type) -> Any:
    class P:
        @hookimpl
        def hevo_register_selectors(self) -> list[type]:
            return list(classes)

    return P()


def named(name: str, base: type = ChampionChallenger) -> type:
    return type(f"Sel_{name}", (base,), {"name": name})


# --------------------------------------------------------------------------- registration


def test_builtins_are_registered_like_any_plugin() -> None:
    reg = Registry(autoload=False)
    assert {"champion_challenger", "paired_test", "unconditional"} <= set(reg.names("selector"))
    assert "local" in reg.names("executor")
    info = {i.name: i for i in reg.all()}["champion_challenger"]
    assert info.source == "hevo.plugins.builtin" and info.distribution == "hevo"
    assert reg.get("selector", "paired_test").__name__ == "PairedTest"


def test_hevo_plugins_registers_modules() -> None:
    reg = Registry(autoload=False)  # HEVO_PLUGINS=hevo.testing.plugin is set for every test
    assert "fake" in reg.names("simulator") and "fake_agent" in reg.names("agent")
    info = {i.name: i for i in reg.all()}["fake_opt"]
    assert info.source == "hevo.testing.plugin" and info.distribution == "(HEVO_PLUGINS)"


def test_hevo_plugins_import_failure_names_the_module(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HEVO_PLUGINS", "hevo.testing.plugin, no_such_module_hevo")
    with pytest.raises(PluginError, match="HEVO_PLUGINS names 'no_such_module_hevo', which "
                                          "failed to import: ModuleNotFoundError"):
        Registry(autoload=False)


def test_build_uses_the_plugins_config() -> None:
    sel = Registry(autoload=False).build("selector", {"type": "paired_test", "alpha": 0.2})
    assert sel.config.alpha == 0.2  # type: ignore[attr-defined]


def test_process_wide_registry_is_cached_and_resettable() -> None:
    assert registry() is registry()
    first = registry()
    reset_registry()
    assert registry() is not first


# --------------------------------------------------------------------------- errors


def test_duplicate_names_fail_naming_both_sources() -> None:
    a, b = selectors_plugin(named("dup")), selectors_plugin(named("dup"))
    a.__name__, b.__name__ = "plugin_a", "plugin_b"
    with pytest.raises(PluginError) as e:
        Registry(autoload=False, extra=[a, b])
    msg = str(e.value)
    assert "duplicate selector name 'dup'" in msg
    assert "registered by plugin_a ((in-process))" in msg and "by plugin_b" in msg
    assert "HEVO_DISABLE_PLUGINS" in msg


def test_a_plugin_cannot_shadow_a_builtin() -> None:
    p = selectors_plugin(named("champion_challenger"))
    p.__name__ = "shadow"
    with pytest.raises(PluginError, match=r"duplicate selector name 'champion_challenger': "
                                          r"registered by hevo.plugins.builtin \(hevo\) and by "
                                          r"shadow"):
        Registry(autoload=False, extra=[p])


def test_unknown_name_lists_available_and_suggests() -> None:
    reg = Registry(autoload=False)
    with pytest.raises(PluginError) as e:
        reg.get("selector", "champion-challenger")
    assert str(e.value) == ("unknown selector 'champion-challenger'. Did you mean "
                            "'champion_challenger'? Available: "
                            + ", ".join(reg.names("selector")))
    with pytest.raises(PluginError) as e:
        reg.get("agent", "robot")
    assert str(e.value).startswith("unknown task agent 'robot'. Available: ")
    assert "fake_agent" in str(e.value)


def test_hook_returning_a_non_plugin_fails_clearly() -> None:
    class NotASelector:
        name = "nope"

    with pytest.raises(PluginError, match=r"hevo_register_selectors returned <class .*"
                                          r"NotASelector'>, which is not a subclass of "
                                          r"hevo\.core\.Selector"):
        Registry(autoload=False, extra=[selectors_plugin(NotASelector)])
    # a plugin of another kind, returned by the wrong hook
    from hevo.testing.fakes import FakeSimulator

    assert issubclass(FakeSimulator, Simulator)
    with pytest.raises(PluginError, match=r"not a subclass of hevo\.core\.Selector"):
        Registry(autoload=False, extra=[selectors_plugin(FakeSimulator)])


def test_plugin_without_a_name_fails() -> None:
    with pytest.raises(PluginError, match="has no `name`"):
        Registry(autoload=False, extra=[selectors_plugin(named(""))])


def test_hook_that_raises_names_the_plugin() -> None:
    class Broken:
        __name__ = "broken_plugin"

        @hookimpl
        def hevo_register_selectors(self) -> list[type]:
            raise RuntimeError("missing dependency")

    with pytest.raises(PluginError, match=r"broken_plugin \(\(in-process\)\): "
                                          r"hevo_register_selectors failed: RuntimeError: "
                                          r"missing dependency"):
        Registry(autoload=False, extra=[Broken()])


def test_misspelt_hook_fails_with_a_suggestion() -> None:
    class Typo:
        @hookimpl
        def hevo_register_selector(self) -> list[type]:
            return []

    with pytest.raises(PluginError, match=r"hevo_register_selector is not a hevo hook\. Did you "
                                          r"mean 'hevo_register_selectors'\?"):
        Registry(autoload=False, extra=[Typo()])

    class Future:  # a hook of a newer hevo, marked optional: fine
        @hookimpl(optionalhook=True)
        def hevo_something_new(self) -> None:
            pass

    Registry(autoload=False, extra=[Future()])


def test_hookimpl_with_an_unknown_argument_fails() -> None:
    class Wrong:
        @hookimpl
        def hevo_round_finished(self, run_dir: str, rnd: Any) -> None:
            pass

    with pytest.raises(PluginError, match=r"Argument\(s\) \{'rnd'\} are declared in the hookimpl"):
        Registry(autoload=False, extra=[Wrong()])


# --------------------------------------------------------------------------- entry points


def make_dist(site: Path, body: str, ep_name: str | None = None) -> tuple[str, str, str]:
    """A distribution on ``site`` (a folder put on sys.path) with one `hevo` entry point.
    Returns (entry point name, distribution name, module name)."""
    n = next(_n)
    mod = f"hevo_testdist_{os.getpid()}_{n}"
    dist = f"hevo-testdist-{n}"
    ep = ep_name or f"testdist{n}"
    (site / f"{mod}.py").write_text(textwrap.dedent(body))
    info = site / f"{dist.replace('-', '_')}-0.3.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.3\n")
    (info / "entry_points.txt").write_text(f"[hevo]\n{ep} = {mod}\n")
    return ep, dist, mod


PLUGIN_BODY = """
from hevo.core import hookimpl
from hevo.plugins.selectors import ChampionChallenger

class Mine(ChampionChallenger):
    name = "{name}"

@hookimpl
def hevo_register_selectors():
    return [Mine]
"""


@pytest.fixture
def site(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "site"
    d.mkdir()
    monkeypatch.syspath_prepend(str(d))
    monkeypatch.delenv("HEVO_DISABLE_PLUGIN_AUTOLOAD")
    return d


def test_entry_points_are_loaded(site: Path) -> None:
    ep, dist, mod = make_dist(site, PLUGIN_BODY.format(name="mine"))
    info = {i.name: i for i in Registry().all()}["mine"]
    assert info.distribution == dist and info.version == "0.3"
    assert info.source == f"{ep} = {mod}"


def test_disable_plugins_blocks_an_entry_point(site: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    ep, dist, _ = make_dist(site, PLUGIN_BODY.format(name="blocked"))
    assert "blocked" in Registry().names("selector")
    for value in (ep, dist, f" {ep} ,"):
        monkeypatch.setenv("HEVO_DISABLE_PLUGINS", value)
        assert "blocked" not in Registry().names("selector")
    monkeypatch.setenv("HEVO_DISABLE_PLUGINS", f"other, {ep}")  # a typo is an error, not ignored
    with pytest.raises(PluginError, match="names 'other'"):
        Registry()


def test_disable_autoload(site: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    make_dist(site, PLUGIN_BODY.format(name="auto"))
    assert "auto" in Registry().names("selector")
    monkeypatch.setenv("HEVO_DISABLE_PLUGIN_AUTOLOAD", "1")
    assert "auto" not in Registry().names("selector")
    assert "auto" not in Registry(autoload=False).names("selector")
    # builtins and HEVO_PLUGINS still load
    assert "champion_challenger" in Registry().names("selector")
    assert "fake" in Registry().names("simulator")


def test_failing_entry_point_import_names_the_plugin(site: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    ep, dist, mod = make_dist(site, "import no_such_dependency_hevo\n")
    with pytest.raises(PluginError) as e:
        Registry()
    msg = str(e.value)
    assert f"plugin {ep!r} from distribution {dist!r} failed to import ({mod})" in msg
    assert "ModuleNotFoundError" in msg and f"HEVO_DISABLE_PLUGINS={ep}" in msg
    monkeypatch.setenv("HEVO_DISABLE_PLUGINS", ep)  # the fix the message gives works
    Registry()


def test_cli_reports_a_broken_plugin_without_traceback(site: Path,
                                                        hevo_cli: Callable[..., Any]) -> None:
    ep, _, _ = make_dist(site, "raise RuntimeError('half-installed')\n")
    res = hevo_cli("plugins", env={"PYTHONPATH": str(site)})
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert f"plugin {ep!r}" in res.stderr and "half-installed" in res.stderr


# --------------------------------------------------------------------------- observer hooks


class Observer:
    def __init__(self) -> None:
        self.calls: list[tuple[str, dict[str, Any]]] = []

    @hookimpl
    def hevo_rollout_finished(self, run_dir: str, label: str, rollout: Any) -> None:
        self.calls.append(("rollout", {"label": label, "case": rollout.case.key}))

    @hookimpl
    def hevo_evaluation_finished(self, run_dir: str, label: str, evaluation: Any) -> None:
        self.calls.append(("evaluation", {"label": label, "n": evaluation.n}))

    @hookimpl
    def hevo_round_finished(self, run_dir: str, round: Any) -> None:
        self.calls.append(("round", {"index": round.index}))

    @hookimpl
    def hevo_campaign_finished(self, run_dir: str, champion: str) -> None:
        self.calls.append(("campaign", {"champion": champion, "run_dir": run_dir}))


def test_observer_hooks_see_the_campaign(fake_campaign: Callable[..., FakeCampaign]) -> None:
    from hevo.core.campaign import Campaign

    c = fake_campaign(rounds=2)
    obs = Observer()
    result = Campaign(c.load(), reg=Registry(autoload=False, extra=[obs])).run()
    kinds = [k for k, _ in obs.calls]
    assert kinds.count("rollout") == len(c.events("rollout")) == 4 + 2 * 4 + 2
    assert kinds.count("evaluation") == 4
    assert [d["index"] for k, d in obs.calls if k == "round"] == [1, 2]
    assert obs.calls[-1] == ("campaign", {"champion": result.champion,
                                          "run_dir": str(c.run_dir)})


def test_every_hook_is_documented_and_tested() -> None:
    """datasette's meta-test: a hook nobody documents or tests does not exist for plugin
    authors."""
    hooks = [n for n in dir(hookspecs_module) if n.startswith("hevo_")]
    assert len(hooks) >= 10
    docs = (ROOT / "docs" / "plugins.md").read_text()
    reg = Registry(autoload=False)  # builtins + the fakes implement every registration hook
    kind_of = {"hevo_register_simulators": "simulator", "hevo_register_interfaces": "interface",
               "hevo_register_agents": "agent", "hevo_register_optimizers": "optimizer",
               "hevo_register_selectors": "selector", "hevo_register_executors": "executor"}
    for name in hooks:
        fn = getattr(hookspecs_module, name)
        assert (fn.__doc__ or "").strip(), f"hookspec {name} has no docstring"
        body = ast.parse(textwrap.dedent(inspect.getsource(fn))).body[0]
        # a hookspec's body is its docstring (and, for mypy, `raise NotImplementedError`)
        assert isinstance(body, ast.FunctionDef) and len(body.body) <= 2, name
        assert all(isinstance(st, ast.Expr | ast.Raise) for st in body.body), name
        assert f"`{name}" in docs, f"docs/plugins.md does not document {name}"
        if name in kind_of:
            assert reg.names(kind_of[name]), f"no test registers a plugin through {name}"
        else:
            assert hasattr(Observer, name), f"test_observer_hooks_see_the_campaign lacks {name}"


# --------------------------------------------------------------------------- a real package


def _pip_install(src: Path, target: Path) -> None:
    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-compile",
           "--disable-pip-version-check", "--target", str(target), str(src)]
    # build offline with what is installed where setuptools can build a wheel: 70.1+ itself
    # (setuptools.command.bdist_wheel), older ones with the wheel package; else pip fetches
    # setuptools for the build from the package index (~30 s on CI)
    if importlib.util.find_spec("setuptools") and (
            importlib.util.find_spec("setuptools.command.bdist_wheel")
            or importlib.util.find_spec("wheel")):
        cmd.insert(4, "--no-build-isolation")
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if res.returncode != 0:
        if "No matching distribution" in res.stderr or "Could not find a version" in res.stderr:
            pytest.skip(f"cannot build the example package here: {res.stderr[-300:]}")
        raise AssertionError(f"pip install failed:\n{res.stdout}\n{res.stderr}")


@pytest.mark.slow
def test_third_party_package(tmp_path: Path, fake_campaign: Callable[..., FakeCampaign],
                             hevo_cli: Callable[..., Any]) -> None:
    """examples/plugin-package, installed by pip, is found through its entry point, listed by
    `hevo plugins`, validated in a spec, run in a campaign, and passes hevo's contract tests."""
    src = tmp_path / "src"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns(
        "build", "*.egg-info", "__pycache__"))  # pip builds in the tree: keep the repo clean
    target = tmp_path / "site"
    _pip_install(src, target)
    assert (target / "hevo_coin_selector" / "__init__.py").is_file()
    env = {"PYTHONPATH": str(target), "HEVO_DISABLE_PLUGIN_AUTOLOAD": ""}

    res = hevo_cli("plugins", env=env)
    assert res.returncode == 0, res.stderr
    row = next(line for line in res.stdout.splitlines() if " coin " in line)
    assert "selector" in row and "hevo-coin-selector" in row and "0.1.0" in row

    c = fake_campaign(rounds=2, heldout=None, selector={"type": "coin", "p": 1.0})
    res = hevo_cli("validate", c.spec_path, env=env)
    assert res.returncode == 0, res.stderr
    assert "selector=coin" in res.stdout

    res = hevo_cli("run", c.spec_path, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    status = json.loads(hevo_cli("status", c.run_dir, "--json", env=env).stdout)
    assert status["selector"] == "coin" and status["finished"]
    assert [r["promoted"] for r in status["rounds"]] == [True, True]  # p = 1
    assert all("coin" in r["reason"] for r in status["rounds"])

    # the plugin's config is as strict as a builtin's, with the same help
    c.rewrite(selector={"type": "coin", "pp": 1.0})
    res = hevo_cli("validate", c.spec_path, env=env)
    assert res.returncode == 2
    assert "selector.pp: Extra inputs are not permitted; fix: remove it. Did you mean 'p'?" \
        in res.stderr
    # and blocking it works as documented
    c.rewrite(selector={"type": "coin", "p": 1.0})
    res = hevo_cli("validate", c.spec_path, env={**env, "HEVO_DISABLE_PLUGINS": "coin"})
    assert res.returncode == 2 and "unknown selector 'coin'" in res.stderr

    # its own tests, which subclass hevo.testing.SelectorContract, pass against this hevo
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          str(src / "tests")], capture_output=True, text=True, cwd=src,
                         env={**os.environ, **env}, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert " passed" in res.stdout


def test_disable_plugins_takes_plugin_names_and_refuses_unknown_ones(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HEVO_DISABLE_PLUGINS", "selector:paired_test,unconditional")
    reg = Registry()
    assert "paired_test" not in reg.names("selector")
    assert "unconditional" not in reg.names("selector")
    assert "champion_challenger" in reg.names("selector")
    monkeypatch.setenv("HEVO_DISABLE_PLUGINS", "champion-challenger")
    with pytest.raises(PluginError, match="Did you mean 'selector:champion_challenger'"):
        Registry()
