"""Name -> factory registries for envs, agents and schedules.

Modelled on Gymnasium's registry: an entry is a lazy ``"module:attr"`` string,
imported only when the name is used, so listing what exists costs no heavy
imports. Installed packages add entries through package entry points (groups
``rl_lab.envs``, ``rl_lab.agents``, ``rl_lab.schedules``); the lookup path is the
same for built-ins and plugins. The config option name (``agent=tabular_q``) is
the registry name.
"""

from __future__ import annotations

import difflib
import importlib
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable


class RegistryError(KeyError):
    """Unknown or conflicting registry name. ``str()`` is the full message."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0])


class PluginLoadError(ImportError):
    """A registered entry point failed to import; the message names the name,
    the package that registered it and the import error (one line)."""


def load_entry_point(spec: str | Callable[..., Any]) -> Any:
    """Import ``"package.module:attr"`` (or return a callable unchanged)."""
    if callable(spec):
        return spec
    module_name, _, attr = spec.partition(":")
    if not attr:
        raise ValueError(f"entry point {spec!r} must look like 'package.module:attr'")
    module = importlib.import_module(module_name)
    obj: Any = module
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


@dataclass(frozen=True)
class Entry:
    """One registered name: where its factory lives and who provided it."""

    name: str
    entry_point: str | Callable[..., Any]  # "module:attr", imported on first use
    provider: str = "rl-lab"  # distribution that registered it
    description: str = ""

    def load(self) -> Any:
        return load_entry_point(self.entry_point)


class Registry:
    """A registry of one kind of thing (``"env"``, ``"agent"``, ...).

    Entries come from :meth:`register` calls (built-ins) and, on first lookup,
    from package entry points of group ``entry_point_group``.
    """

    def __init__(self, kind: str, entry_point_group: str):
        self.kind = kind
        self.entry_point_group = entry_point_group
        self._entries: dict[str, Entry] = {}
        self._plugins_loaded = False

    def register(
        self,
        name: str,
        entry_point: str | Callable[..., Any],
        *,
        provider: str = "rl-lab",
        description: str = "",
    ) -> None:
        existing = self._entries.get(name)
        if existing is not None and existing.provider != provider:
            raise RegistryError(
                f"{self.kind} {name!r} is registered twice: by {existing.provider!r} "
                f"and by {provider!r}; uninstall one of them"
            )
        self._entries[name] = Entry(name, entry_point, provider, description)

    def _load_plugins(self) -> None:
        if self._plugins_loaded:
            return
        self._plugins_loaded = True
        for ep in metadata.entry_points(group=self.entry_point_group):
            provider = ep.dist.name if ep.dist is not None else "unknown"
            # ep.value is "module:attr"; keep it lazy, like the built-ins.
            self.register(ep.name, ep.value, provider=provider)

    def names(self) -> list[str]:
        self._load_plugins()
        return sorted(self._entries)

    def entries(self) -> list[Entry]:
        self._load_plugins()
        return [self._entries[n] for n in sorted(self._entries)]

    def __contains__(self, name: object) -> bool:
        self._load_plugins()
        return name in self._entries

    def entry(self, name: str) -> Entry:
        self._load_plugins()
        try:
            return self._entries[name]
        except KeyError:
            raise RegistryError(self.unknown_message(name)) from None

    def unknown_message(self, name: str) -> str:
        known = self.names()
        msg = f"unknown {self.kind} {name!r}; known {self.kind}s: {', '.join(known)}"
        close = difflib.get_close_matches(name, known, n=1)
        if close:
            msg += f". Did you mean {close[0]!r}?"
        return msg

    def load(self, name: str) -> Any:
        """The factory registered under ``name`` (imports it)."""
        entry = self.entry(name)
        try:
            return entry.load()
        except Exception as exc:  # a broken plugin must name itself
            raise PluginLoadError(
                f"{self.kind} {name!r} from {entry.provider!r} failed to load "
                f"({entry.entry_point}): {type(exc).__name__}: {exc}"
            ) from exc


envs = Registry("env", "rl_lab.envs")
agents = Registry("agent", "rl_lab.agents")
schedules = Registry("schedule", "rl_lab.schedules")
