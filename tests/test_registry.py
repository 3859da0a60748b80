"""Registries: lazy entry points, helpful unknown-name errors, entry-point plugins."""

from __future__ import annotations

import sys
import textwrap

import pytest

from rl_lab import registry
from rl_lab.registry import Registry, RegistryError


def test_builtin_names():
    assert {"cartpole", "dpoac"} <= set(registry.envs.names())
    assert {"tabular_q", "random", "lqr"} <= set(registry.agents.names())
    assert {"linear", "constant"} <= set(registry.schedules.names())


def test_unknown_name_lists_known_and_closest():
    with pytest.raises(RegistryError) as info:
        registry.agents.entry("tabluar_q")
    msg = str(info.value)
    assert "unknown agent 'tabluar_q'" in msg
    assert "known agents: " in msg and "tabular_q" in msg and "lqr" in msg
    assert msg.endswith("Did you mean 'tabular_q'?")


def test_unknown_name_without_close_match_has_no_suggestion():
    with pytest.raises(RegistryError) as info:
        registry.envs.entry("zzzzzz")
    assert "Did you mean" not in str(info.value)


def test_entry_points_are_lazy(tmp_path, monkeypatch):
    (tmp_path / "lazy_mod_for_test.py").write_text("VALUE = 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = Registry("thing", "rl_lab.test_no_such_group")
    reg.register("x", "lazy_mod_for_test:VALUE")
    assert "lazy_mod_for_test" not in sys.modules  # registering imports nothing
    assert reg.load("x") == 42
    assert "lazy_mod_for_test" in sys.modules


def test_same_name_from_two_providers_is_an_error():
    reg = Registry("agent", "rl_lab.test_no_such_group")
    reg.register("dup", "math:pi", provider="pkg-a")
    with pytest.raises(RegistryError, match="registered twice: by 'pkg-a' and by 'pkg-b'"):
        reg.register("dup", "math:tau", provider="pkg-b")


def test_broken_entry_point_names_itself():
    reg = Registry("agent", "rl_lab.test_no_such_group")
    reg.register("broken", "no_such_module_xyz:Agent", provider="pkg-broken")
    with pytest.raises(ImportError, match=r"agent 'broken' from 'pkg-broken' failed to load .*no_such_module_xyz"):
        reg.load("broken")


def test_installed_distribution_adds_entries(tmp_path, monkeypatch):
    """A real dist-info on sys.path, found by importlib.metadata, not a mock."""
    dist = tmp_path / "rl_lab_fake_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: rl-lab-fake-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        textwrap.dedent(
            """
            [rl_lab.test_plugins]
            fancy = fake_plugin_mod:FancyAgent
            """
        )
    )
    (tmp_path / "fake_plugin_mod.py").write_text("class FancyAgent:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = Registry("agent", "rl_lab.test_plugins")
    reg.register("builtin", "math:pi")
    assert reg.names() == ["builtin", "fancy"]
    assert reg.entry("fancy").provider == "rl-lab-fake-plugin"
    assert reg.load("fancy").__name__ == "FancyAgent"
