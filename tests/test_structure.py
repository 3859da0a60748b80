"""The package's shape: no import cycles (imports inside functions count), no function over 80 lines."""

from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("structure", REPO / "tools" / "structure.py")
structure = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(structure)


def test_rl_lab_has_no_import_cycle():
    mods = structure.modules(REPO / "rl_lab")
    assert "rl_lab.runner" in mods and "rl_lab.agents.dqn" in mods
    assert structure.cycles(structure.import_graph(mods)) == []


def test_no_function_in_rl_lab_is_longer_than_80_lines():
    longest = structure.function_lengths(structure.modules(REPO / "rl_lab"))[:3]
    assert longest[0][0] <= 80, longest


def test_a_cycle_through_a_function_local_import_is_found(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..c import g\n    return g\n")
    (pkg / "c.py").write_text("from . import a\ndef g():\n    return 1\n")
    (pkg / "d.py").write_text("import pkg.a\n")  # imports into the cycle, not part of it
    graph = structure.import_graph(structure.modules(pkg))
    assert structure.cycles(graph) == [["pkg.a", "pkg.c", "pkg.sub.b"]]
    lengths = dict((where, n) for n, where in structure.function_lengths(structure.modules(pkg)))
    assert lengths == {"pkg.sub.b:f": 3, "pkg.c:g": 2}


def test_the_layers_point_one_way():
    """The loop calls callbacks and tracking, never the reverse: no callback imports the runner,
    tracking imports no callback and no runner, and the kit imports no algorithm."""
    mods = structure.modules(REPO / "rl_lab")
    graph = structure.import_graph(mods)
    callbacks = [m for m in mods if m.startswith("rl_lab.callbacks.")]
    assert "rl_lab.callbacks.evaluation" in callbacks
    for m in callbacks:
        assert "rl_lab.runner" not in graph[m], m
    assert not {n for n in graph["rl_lab.tracking"] if n.startswith(("rl_lab.callbacks", "rl_lab.runner"))}
    for m in (m for m in mods if m.startswith("rl_lab.kit.")):
        algorithms = {f"rl_lab.agents.{a}" for a in ("sac", "td3", "dqn", "ppo", "a2c", "reinforce")}
        assert not {n for n in graph[m] if n in algorithms | {"rl_lab.runner"}}, m
