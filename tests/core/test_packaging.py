"""What ships: every package folder is listed in pyproject, and the package data is there."""

from __future__ import annotations

import tomllib
from importlib.resources import files
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _config() -> dict:  # type: ignore[type-arg]
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_listed() -> None:
    cfg = _config()["tool"]["setuptools"]
    listed = set(cfg["packages"])
    mapping = cfg["package-dir"]  # hevo.core = core, ...
    found = set()
    for pkg, folder in mapping.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            if any(part.startswith((".", "__")) for part in rel.parts):
                continue
            found.add(".".join([pkg, *rel.parts]))
    missing = sorted(found - listed)
    assert not missing, f"add to [tool.setuptools] packages in pyproject.toml: {missing}"
    stale = sorted(listed - found)
    assert not stale, f"listed in pyproject.toml but not a package folder: {stale}"


def test_no_bare_top_level_packages() -> None:
    # ARCHITECTURE: never install packages named `core` or `plugins`
    assert all(p.startswith("hevo.") for p in _config()["tool"]["setuptools"]["packages"])


def test_package_data_is_reachable() -> None:
    fake = Path(str(files("hevo.testing") / "fake_harness"))
    assert (fake / "harness.yaml").is_file() and (fake / "tests").is_dir()
    assert (Path(str(files("hevo.core"))) / "py.typed").is_file()
    shipped = Path(str(files("hevo.harnesses")))
    assert (shipped / "baseline" / "harness.yaml").is_file()


def test_builtin_entry_point_is_declared() -> None:
    eps = _config()["project"]["entry-points"]["hevo"]
    assert eps == {"builtin": "hevo.plugins.builtin"}
    assert _config()["project"]["scripts"]["hevo"] == "hevo.core.cli:main"


def test_every_plugin_extra_exists() -> None:
    """A missing package's error says ``pip install 'hevo[EXTRA]'``: that extra must exist."""
    from hevo.core.plugins import Registry

    extras = _config()["project"]["optional-dependencies"]
    named = {i.cls.extra for i in Registry(autoload=False).all() if i.cls.extra}
    assert "mjwarp" in named and "robosuite" in named
    missing = sorted(named - set(extras))
    assert not missing, f"plugins name extras pyproject.toml lacks: {missing}"


def test_conftest_is_imported_at_module_level_only() -> None:
    """Two folders have a ``conftest`` module (tests/ and tests/security/): a function-level
    ``from conftest import`` resolves to whichever one pytest imported last, so a test passes
    alone and fails in the full run. Module-level imports resolve while the test file loads."""
    import re

    root = Path(__file__).resolve().parents[1]
    late = [f"{p.relative_to(root)}:{i}" for p in root.rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1)
            if re.match(r"\s+(from conftest import|import conftest)", line)]
    assert not late, f"import conftest at module level: {late}"
