"""The plugin registry: a typed facade over pluggy so the rest of hevo never calls raw hooks.

Builtins (``hevo.plugins.builtin``) are registered exactly like third-party plugins, which arrive
through the ``hevo`` entry-point group. ``HEVO_DISABLE_PLUGINS=a,b`` blocks named entry points,
distributions or plugins (``name`` or ``kind:name``; a name that blocks nothing is an error);
``HEVO_DISABLE_PLUGIN_AUTOLOAD=1`` loads builtins only;
``HEVO_PLUGINS=module,module`` registers plugin modules that are not packaged (worker processes
inherit it, so a local plugin works in rollouts too).
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Literal, overload

import pluggy

from . import hookspecs
from .contracts import (
    PLUGIN_KINDS,
    Executor,
    Interface,
    Optimizer,
    Plugin,
    Selector,
    Simulator,
    TaskAgent,
)
from .errors import PluginError, suggest, unknown_name

GROUP = "hevo"
_HOOK_OF_KIND = {
    "simulator": "hevo_register_simulators",
    "interface": "hevo_register_interfaces",
    "agent": "hevo_register_agents",
    "optimizer": "hevo_register_optimizers",
    "selector": "hevo_register_selectors",
    "executor": "hevo_register_executors",
}
KIND_LABEL = {"agent": "task agent"}


@dataclass(frozen=True)
class PluginInfo:
    kind: str
    name: str
    cls: type[Plugin]
    source: str  # entry point or module that registered it
    distribution: str
    version: str


def _blocked() -> set[str]:
    return {b.strip() for b in os.environ.get("HEVO_DISABLE_PLUGINS", "").split(",") if b.strip()}


class Registry:
    def __init__(self, autoload: bool | None = None, extra: list[Any] | None = None) -> None:
        self.pm = pluggy.PluginManager(GROUP)
        self.pm.add_hookspecs(hookspecs)
        self._sources: dict[int, tuple[str, str, str]] = {}
        self._blocked_used: set[str] = set()
        from hevo.plugins import builtin

        self._register(builtin, "hevo.plugins.builtin", "hevo", _version("hevo"))
        if autoload is None:
            autoload = os.environ.get("HEVO_DISABLE_PLUGIN_AUTOLOAD", "") in ("", "0")
        if autoload:
            self._load_entry_points()
        for modname in [m.strip() for m in os.environ.get("HEVO_PLUGINS", "").split(",")
                        if m.strip()]:
            try:
                mod = importlib.import_module(modname)
            except Exception as e:
                raise PluginError(f"HEVO_PLUGINS names {modname!r}, which failed to import: "
                                  f"{type(e).__name__}: {e}") from e
            self._register(mod, modname, "(HEVO_PLUGINS)", "")
        for obj in extra or []:
            self._register(obj, getattr(obj, "__name__", repr(obj)), "(in-process)", "")
        self._by_kind = self._collect()
        self._block_plugins(_blocked())

    def _register(self, obj: Any, source: str, dist: str, version: str) -> None:
        try:
            self.pm.register(obj, name=source)
            # a hookimpl with a misspelt name would otherwise be ignored without a word
            # (@hookimpl(optionalhook=True) marks one for a hook a newer hevo may have)
            for name in self.pm.hook.__dict__:
                hook = getattr(self.pm.hook, name)
                if hook.spec is None and any(i.plugin is obj and not i.optionalhook
                                             for i in hook.get_hookimpls()):
                    known = sorted(n for n in dir(hookspecs) if n.startswith("hevo_"))
                    raise PluginError(f"{source} ({dist}): {name} is not a hevo hook. "
                                      f"{suggest(name, known)}Hooks: {', '.join(known)}")
        except pluggy.PluginValidationError as e:
            raise PluginError(f"{source} ({dist}): {e}") from e
        self._sources[id(obj)] = (source, dist, version)

    def _load_entry_points(self) -> None:
        blocked = _blocked()
        for ep in entry_points(group=GROUP):
            dist = ep.dist.name if ep.dist else "?"
            hit = blocked & {ep.name, dist, ep.value}
            if hit:
                self._blocked_used |= hit
                continue
            if ep.value == "hevo.plugins.builtin":
                continue
            try:
                obj = ep.load()
            except Exception as e:
                raise PluginError(
                    f"plugin {ep.name!r} from distribution {dist!r} failed to import "
                    f"({ep.value}): {type(e).__name__}: {e}. Fix the package, or block it with "
                    f"HEVO_DISABLE_PLUGINS={ep.name}"
                ) from e
            version = ep.dist.version if ep.dist else ""
            self._register(obj, f"{ep.name} = {ep.value}", dist, version)

    def _collect(self) -> dict[str, dict[str, PluginInfo]]:
        out: dict[str, dict[str, PluginInfo]] = {k: {} for k in _HOOK_OF_KIND}
        for kind, hookname in _HOOK_OF_KIND.items():
            base = PLUGIN_KINDS[kind]
            hook = getattr(self.pm.hook, hookname)
            for impl in hook.get_hookimpls():
                source, dist, version = self._sources.get(
                    id(impl.plugin), (impl.plugin_name, "?", ""))
                try:
                    classes = impl.function() or []
                except Exception as e:
                    raise PluginError(f"{source} ({dist}): {hookname} failed: "
                                      f"{type(e).__name__}: {e}") from e
                for cls in classes:
                    if not (isinstance(cls, type) and issubclass(cls, base)):
                        raise PluginError(f"{source}: {hookname} returned {cls!r}, which is not a "
                                          f"subclass of hevo.core.{base.__name__}")
                    if not cls.name:
                        raise PluginError(f"{source}: {cls.__qualname__} has no `name`")
                    prev = out[kind].get(cls.name)
                    if prev is not None:
                        raise PluginError(
                            f"duplicate {KIND_LABEL.get(kind, kind)} name {cls.name!r}: "
                            f"registered by {prev.source} ({prev.distribution}) and by {source} "
                            f"({dist}). Rename one, or block one with HEVO_DISABLE_PLUGINS")
                    out[kind][cls.name] = PluginInfo(kind, cls.name, cls, source, dist, version)
        return out

    def _block_plugins(self, blocked: set[str]) -> None:
        """``HEVO_DISABLE_PLUGINS`` also takes plugin names (``name`` or ``kind:name``); a name
        that blocks nothing is an error, never a silent no-op."""
        for name in sorted(blocked - self._blocked_used):
            kind, _, pname = name.rpartition(":")
            hits = [(k, pname) for k in self._by_kind if (not kind or k == kind)
                    and pname in self._by_kind[k]]
            if not hits:
                eps = sorted({ep.name for ep in entry_points(group=GROUP)}
                             | {f"{k}:{n}" for k in self._by_kind for n in self._by_kind[k]})
                raise PluginError(f"HEVO_DISABLE_PLUGINS names {name!r}, which is no installed "
                                  "plugin entry point, distribution or plugin. "
                                  f"{suggest(name, eps)}Available: {', '.join(eps)}")
            for k, n in hits:
                del self._by_kind[k][n]

    def names(self, kind: str) -> list[str]:
        return sorted(self._by_kind[kind])

    def get(self, kind: str, name: str) -> type[Plugin]:
        info = self._by_kind[kind].get(name)
        if info is None:
            raise PluginError(unknown_name(KIND_LABEL.get(kind, kind), name, self._by_kind[kind]))
        return info.cls

    def all(self) -> list[PluginInfo]:
        return [i for k in _HOOK_OF_KIND for i in sorted(self._by_kind[k].values(),
                                                          key=lambda x: x.name)]

    def check_requirements(self, kind: str, name: str) -> None:
        """Import every module the plugin ``name`` of ``kind`` declares in ``requires``; raise a
        :class:`PluginError` naming the module, the error and the install command when one
        fails (a missing extra is a spec that cannot run, not a rollout that failed)."""
        import importlib
        import logging
        import warnings

        cls = self.get(kind, name)
        for module in cls.requires:
            # what a library logs or warns while it is imported (robosuite lists the optional
            # packages it lacks) is not the user's business here; a failure raises
            was = logging.root.manager.disable
            logging.disable(logging.WARNING)
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    importlib.import_module(module)
            except Exception as e:  # an ImportError, or a module that breaks on import
                why = ("is not installed" if isinstance(e, ModuleNotFoundError)
                       and e.name is not None and module.startswith(e.name)
                       else f"fails to import ({type(e).__name__}: {str(e)[:300]})")
                fix = cls.install_hint or (f"pip install 'hevo[{cls.extra}]'" if cls.extra
                                           else f"install the Python package that provides "
                                                f"{module!r}")
                raise PluginError(f"{KIND_LABEL.get(kind, kind)} {name!r} needs the Python "
                                  f"module {module!r}, which {why}. Fix: {fix}") from e
            finally:
                logging.disable(was)

    def check_spec_requirements(self, sections: dict[str, dict[str, Any]]) -> None:
        """:meth:`check_requirements` for each ``{kind: {"type": name, ...}}`` section."""
        for kind, section in sections.items():
            self.check_requirements(kind, str(section["type"]))

    @overload
    def build(self, kind: Literal["simulator"], section: dict[str, Any]) -> Simulator: ...
    @overload
    def build(self, kind: Literal["interface"], section: dict[str, Any]) -> Interface: ...
    @overload
    def build(self, kind: Literal["agent"], section: dict[str, Any]) -> TaskAgent: ...
    @overload
    def build(self, kind: Literal["optimizer"], section: dict[str, Any]) -> Optimizer: ...
    @overload
    def build(self, kind: Literal["selector"], section: dict[str, Any]) -> Selector: ...
    @overload
    def build(self, kind: Literal["executor"], section: dict[str, Any]) -> Executor: ...
    @overload
    def build(self, kind: str, section: dict[str, Any]) -> Plugin: ...

    def build(self, kind: str, section: dict[str, Any]) -> Plugin:
        """Instantiate a plugin from a spec section ``{"type": name, **config}``, typed by its
        kind (``build("selector", ...)`` is a :class:`~hevo.core.Selector`)."""
        section = dict(section)
        cls = self.get(kind, section.pop("type"))
        obj = cls(cls.Config(**section))
        base = PLUGIN_KINDS[kind]
        if not isinstance(obj, base):  # registration checked the class; this keeps mypy honest
            raise PluginError(f"{cls.__qualname__} is not a {base.__name__}")
        return obj

    # observer hooks, always called with keywords
    def notify(self, hook: str, **kwargs: Any) -> None:
        getattr(self.pm.hook, hook)(**kwargs)


def _version(dist: str) -> str:
    try:
        from importlib.metadata import version

        return version(dist)
    except Exception:
        return "0+unknown"


_default: Registry | None = None


def registry() -> Registry:
    """The process-wide registry (built on first use)."""
    global _default
    if _default is None:
        _default = Registry()
    return _default


def reset_registry() -> None:
    global _default
    _default = None


def import_string(path: str) -> Any:
    mod, _, attr = path.partition(":")
    obj = importlib.import_module(mod)
    return getattr(obj, attr) if attr else obj
