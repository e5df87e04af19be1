"""The ``hevo`` console script, run as installed (subprocess): help, plugins, schema, status,
init, try. Its start-up time is measured in benchmarks/bench_cli.py, not asserted here."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from conftest import FAKE_HARNESS, FakeCampaign
from hevo.core.harness import git

Cli = Callable[..., Any]


def test_help(hevo_cli: Cli) -> None:
    res = hevo_cli("--help")
    assert res.returncode == 0
    for cmd in ("run", "validate", "status", "plugins", "schema", "init", "report"):
        assert cmd in res.stdout
    assert hevo_cli().returncode == 0  # no command: the help, not an error
    assert hevo_cli("--version").stdout.startswith("hevo ")


def test_help_imports_nothing_heavy() -> None:
    import subprocess
    import sys

    # (importing hevo.core.cli runs hevo.core's __init__, which imports pydantic and pluggy)
    code = ("import sys\nfrom hevo.core.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('numpy', 'rich', 'yaml', 'mujoco', 'robosuite') "
            "if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.stdout.strip().splitlines()[-1] == "[]"


def test_unknown_command_is_a_usage_error(hevo_cli: Cli) -> None:
    res = hevo_cli("frobnicate")
    assert res.returncode == 2 and "invalid choice" in res.stderr


def test_plugins(hevo_cli: Cli) -> None:
    res = hevo_cli("plugins")
    assert res.returncode == 0, res.stderr
    rows = [line for line in res.stdout.splitlines() if "│" in line]
    names = {cells[1] for cells in ([c.strip() for c in r.split("│")[1:-1]] for r in rows)
             if len(cells) >= 2}
    assert {"champion_challenger", "paired_test", "unconditional", "local", "fake",
            "fake_agent", "fake_opt"} <= names
    assert "task agent" in res.stdout and "(HEVO_PLUGINS)" in res.stdout


def test_plugins_piped_prints_whole_names(hevo_cli: Cli) -> None:
    """Read by another program (stdout a pipe), no cell is cut, even with a narrow COLUMNS."""
    res = hevo_cli("plugins", env={"COLUMNS": "40"})
    assert res.returncode == 0, res.stderr
    assert "…" not in res.stdout
    for name in ("champion_challenger", "unconditional", "hevo.plugins.builtin", "(HEVO_PLUGINS)"):
        assert name in res.stdout


def test_plugins_json(hevo_cli: Cli) -> None:
    res = hevo_cli("plugins", "--json", env={"COLUMNS": "40"})
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)
    by = {(r["kind"], r["name"]): r for r in rows}
    assert {("selector", "champion_challenger"), ("agent", "fake_agent"),
            ("executor", "local")} <= set(by)
    assert all(set(r) >= {"kind", "name", "distribution", "version", "source", "class",
                          "description", "requires", "extra"} for r in rows)
    cc = by["selector", "champion_challenger"]
    assert cc["distribution"] == "hevo" and cc["source"] == "hevo.plugins.builtin"
    assert cc["description"].startswith("Promote iff") and "\n" not in cc["description"]
    assert by["agent", "openai"]["requires"] == ["openai"]
    assert by["agent", "openai"]["extra"] == "openai" and cc["extra"] is None


def test_schema(hevo_cli: Cli) -> None:
    res = hevo_cli("schema")
    assert res.returncode == 0, res.stderr
    schema = json.loads(res.stdout)
    props = schema["properties"]
    for section in ("simulator", "interface", "agent", "optimizer", "selector", "executor"):
        assert "oneOf" in props[section], section
    variants = {v["properties"]["type"]["const"]: v for v in props["selector"]["oneOf"]}
    assert set(variants) >= {"champion_challenger", "paired_test", "unconditional"}
    paired = variants["paired_test"]
    assert paired["additionalProperties"] is False and paired["required"][0] == "type"
    assert paired["properties"]["alpha"]["exclusiveMaximum"] == 1
    assert paired["properties"]["alpha"]["description"]
    agents = {v["properties"]["type"]["const"] for v in props["agent"]["oneOf"]}
    assert "fake_agent" in agents
    assert {"name", "rounds", "train", "results_dir"} <= set(schema["required"])


def test_schema_validates_a_real_spec(hevo_cli: Cli,
                                      fake_campaign: Callable[..., FakeCampaign]) -> None:
    import jsonschema  # a test dependency: this test must run, never skip
    import yaml

    schema = json.loads(hevo_cli("schema").stdout)
    c = fake_campaign()
    jsonschema.validate(yaml.safe_load(c.spec_path.read_text()), schema)
    bad = yaml.safe_load(c.spec_path.read_text())
    bad["selector"] = {"type": "paired_test", "alhpa": 0.1}
    with __import__("pytest").raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_status(hevo_cli: Cli, fake_campaign: Callable[..., FakeCampaign]) -> None:
    c = fake_campaign(rounds=2)
    result = c.run()
    res = hevo_cli("status", c.run_dir, "--json")
    assert res.returncode == 0, res.stderr
    st = json.loads(res.stdout)
    assert st["name"] == "fake-demo" and st["selector"] == "champion_challenger"
    assert st["b"] == 4 and st["rounds_planned"] == 2 and st["finished"] is True
    assert st["baseline"] == result.baseline and st["champion"] == result.champion
    assert st["baseline_successes"] == 0
    assert [(r["round"], r["promoted"]) for r in st["rounds"]] == [(1, True), (2, False)]
    assert st["rollouts_run"] == 4 + 2 * 4 + 2 and st["rollouts_retried"] == 0
    assert st["heldout"] == [{"node": "final champion", "commit": result.champion,
                              "successes": 2, "n": 2, "n_run": 2, "ci95": [0.3424, 1.0]}]
    text = hevo_cli("status", c.run_dir)
    assert text.returncode == 0 and "finished" in text.stdout and "promoted" in text.stdout


def test_status_of_a_folder_that_is_not_a_run(hevo_cli: Cli, tmp_path: Path) -> None:
    res = hevo_cli("status", tmp_path, "--json")
    assert res.returncode == 2 and "is not a run directory (no journal.jsonl)" in res.stderr
    assert "Traceback" not in res.stderr


def test_init(hevo_cli: Cli, tmp_path: Path) -> None:
    dest = tmp_path / "h"
    res = hevo_cli("init", dest)
    assert res.returncode == 0, res.stderr
    assert "initialised harness repository" in res.stdout
    assert (dest / "harness.yaml").is_file() and (dest / "tools.py").is_file()
    assert git(dest, "rev-list", "--count", "HEAD") == "1"
    assert git(dest, "status", "--porcelain") == ""
    assert git(dest, "branch", "--show-current") == "main"
    again = hevo_cli("init", dest)
    assert again.returncode == 2 and "exists and is not empty" in again.stderr
    nope = hevo_cli("init", tmp_path / "x", "--from", "no_such_harness")
    assert nope.returncode == 2 and "no shipped harness 'no_such_harness'" in nope.stderr
    assert "available: baseline" in nope.stderr


def test_init_from_a_harness_folder(hevo_cli: Cli, tmp_path: Path) -> None:
    res = hevo_cli("init", tmp_path / "f", "--from", FAKE_HARNESS)
    assert res.returncode == 0, res.stderr
    assert "grasp_offset" in (tmp_path / "f" / "harness.yaml").read_text()


def _without(tmp: Path, *modules: str) -> dict[str, str]:
    """An environment in which ``modules`` cannot be imported, as on a machine installed without
    their extra (a ``sitecustomize`` that blocks them, the way Python does for a missing one)."""
    site = tmp / "site-without"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in modules))
    return {"PYTHONPATH": str(site)}


def test_validate_and_run_name_the_missing_extra(hevo_cli: Cli, tmp_path: Path) -> None:
    """Installed without the robosuite extra, the quickstart is not 'ok': validate and run both
    stop before any rollout with the module and the install command, and nothing is written."""
    root = Path(__file__).resolve().parents[2]
    env = _without(tmp_path, "robosuite")
    spec = root / "examples" / "quickstart.yaml"
    res = hevo_cli("validate", spec, env=env)
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "simulator 'robosuite' needs the Python module 'robosuite', which is not installed" \
        in res.stderr
    assert "pip install 'hevo[robosuite]'" in res.stderr and "ok" not in res.stdout
    out = tmp_path / "run"
    res = hevo_cli("run", spec, "--set", f"results_dir={out}",
                   "--set", f"harness.repo={tmp_path / 'harness'}", env=env)
    assert res.returncode == 2 and "pip install 'hevo[robosuite]'" in res.stderr, res.stderr
    assert not (out / "rollouts").exists()
    # the same spec with the module importable validates, without the import's own chatter
    ok = hevo_cli("validate", spec)
    assert ok.returncode == 0 and "ok:" in ok.stdout, ok.stderr
    assert "robosuite WARNING" not in ok.stdout + ok.stderr


def test_validate_names_the_openai_extra(hevo_cli: Cli, tmp_path: Path,
                                        fake_campaign: Callable[..., FakeCampaign]) -> None:
    c = fake_campaign(agent={"type": "openai", "model": "m", "api_key_env": None})
    res = hevo_cli("validate", c.spec_path, env=_without(tmp_path, "openai"))
    assert res.returncode == 2, res.stdout
    assert "task agent 'openai' needs the Python module 'openai', which is not installed" \
        in res.stderr and "pip install 'hevo[openai]'" in res.stderr
    assert hevo_cli("validate", c.spec_path).returncode == 0


def test_try_with_relative_paths(hevo_cli: Cli, tmp_path: Path,
                                 fake_campaign: Callable[..., FakeCampaign]) -> None:
    """``--out`` and a ``--harness`` folder relative to the working directory, which is neither
    the spec's folder nor the harness repository's."""
    import shutil

    c = fake_campaign(tmp_path / "campaign")
    cwd = tmp_path / "elsewhere"
    shutil.copytree(FAKE_HARNESS, cwd / "my-harness",
                    ignore=shutil.ignore_patterns("__pycache__"))
    res = hevo_cli("try", c.spec_path, "--case", "lift:3", "--out", "out", cwd=cwd)
    assert res.returncode == 0, res.stderr
    assert "lift:3:" in res.stdout and "Traceback" not in res.stderr
    record = json.loads((cwd / "out" / "rollouts" / "try" / "lift__3.json").read_text())
    assert record["case"] == {"task": "lift", "seed": 3} and record["error"] is None
    assert [p.name for p in (cwd / "out" / "trees").iterdir()] == [record["tree"]]
    res = hevo_cli("try", Path("..") / "campaign" / "spec.yaml", "--case", "lift:3",
                   "--out", "out2", "--harness", "my-harness", cwd=cwd)
    assert res.returncode == 0, res.stderr
    assert (cwd / "out2" / "rollouts" / "try" / "lift__3.json").is_file()
    assert c.git("status", "--porcelain") == ""  # the campaign's repository is untouched


def test_a_plugin_module_that_breaks_on_import_is_named(
        hevo_cli: Cli, tmp_path: Path, fake_campaign: Callable[..., FakeCampaign]) -> None:
    """A module that is there but fails to import (a broken build, a wrong mujoco) is told apart
    from a missing one, with the error it raised."""
    site = tmp_path / "site"
    (site / "ray").mkdir(parents=True)
    (site / "ray" / "__init__.py").write_text("raise RuntimeError('built for another CPU')\n")
    c = fake_campaign(executor={"type": "ray"})
    res = hevo_cli("validate", c.spec_path, env={"PYTHONPATH": str(site)})
    assert res.returncode == 2, res.stdout
    assert "executor 'ray' needs the Python module 'ray', which fails to import " \
           "(RuntimeError: built for another CPU)" in res.stderr
    assert "pip install 'hevo[ray]'" in res.stderr
