"""The documentation's reference pages, generated from the code at build time so that they cannot drift.

    python tools/reference.py config|presets|cli|extras|logged      # print one reference as Markdown

``mkdocs build`` loads this file as a hook (``hooks:`` in ``mkdocs.yml``): a page holding the line
``<!-- reference: config -->`` (or ``presets``, ``cli``, ``extras``) gets that line replaced by the generated Markdown, and
a link to a repository file outside ``docs/`` (which works on GitHub) shows as its text (:func:`source_links`).

- **config**: every config group of ``rl_lab/config.py`` as Hydra's ConfigStore holds it after
  ``register_configs()`` (``schema/<group>/<option>``), plus the root schemas' own keys (``objective``,
  ``evaluate.*``): one table per option, a row per dataclass field with its type, default, range and
  comment. The range is what ``config.field(default, ge=..., choices=...)`` stored in the field's
  metadata (the text of ``validate``'s error messages); the comment is the field's trailing ``#``
  comment and the ``#`` lines just above it, read from the source with ``ast`` and ``tokenize`` (an
  inherited field takes its comment from the nearest class that has one). A value that the option's
  YAML (``conf/<group>/<option>.yaml``) sets replaces the schema's default, and the cell says so.
- **presets**: ``conf/experiment/*.yaml``, each with its first comment lines, its env and agent.
- **cli**: ``[project.scripts]`` of ``pyproject.toml``, each with its module docstring's first line and
  the example commands the docstring shows.
- **extras**: ``[project.optional-dependencies]`` of ``pyproject.toml``, each with its packages and the
  comment above it.
- **logged**: every metric and tag an experiment logs to MLflow, from :mod:`rl_lab.logged` (which
  ``tests/test_logged.py`` holds to what real experiments write).

An algorithm page (``docs/algorithms/``) holds ``<!-- preset: NAME -->`` and ``<!-- results: NAME -->`` lines:
the first becomes the preset's YAML as shipped, the second the results table and learning curve that
``benchmarks/bench_algorithms.py`` wrote for it (``benchmarks/results/NAME.md``,
``docs/algorithms/images/NAME.png``), or the command that writes them if it has not run.

Nothing here lists a class, a group or a preset by name: what is in the code when the site is built is
what the reference shows.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import logging
import re
import sys
import tokenize
import tomllib
from functools import cache
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
MARKER = re.compile(r"^<!-- reference: (\w+) -->$", re.M)


# ------------------------------------------------------------------ comments
@cache
def field_comments(cls: type) -> dict[str, str]:
    """``{field: comment}`` for the fields that ``cls`` itself annotates: the ``#`` lines just above the
    field joined with its trailing comment (on any line of the statement)."""
    lines, _ = inspect.getsourcelines(cls)
    source = "".join(lines)
    trailing: dict[int, str] = {}
    whole_line: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            row, col = tok.start
            text = tok.string.lstrip("#").strip()
            (trailing if lines[row - 1][:col].strip() else whole_line)[row] = text
    classdef = ast.parse(source).body[0]
    comments = {}
    for node in classdef.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        above, row = [], node.lineno - 1
        while row in whole_line:
            above.insert(0, whole_line[row])
            row -= 1
        after = [trailing[r] for r in range(node.lineno, node.end_lineno + 1) if r in trailing]
        comments[node.target.id] = " ".join(above + after)
    return comments


def comment_of(cls: type, name: str) -> str:
    """The comment of field ``name``: from the nearest class in ``cls``'s MRO that annotates it with one."""
    for klass in cls.__mro__:
        if dataclasses.is_dataclass(klass) and name in klass.__dict__.get("__annotations__", {}):
            text = field_comments(klass).get(name, "")
            if text:
                return text
    return ""


# ---------------------------------------------------------------- formatting
def value_text(value: Any) -> str:
    """A value as YAML writes it on the command line (``null``, ``true``, ``[128, 128]``)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(value_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {value_text(v)}" for k, v in value.items()) + "}"
    return str(value)


def code(text: str) -> str:
    """A Markdown code span that survives a table cell."""
    text = text.replace("|", "\\|")
    ticks = "``" if "`" in text else "`"
    pad = " " if "`" in text else ""
    return f"{ticks}{pad}{text}{pad}{ticks}"


def prose(text: str) -> str:
    """Comment text for a table cell: code spans kept, everything else escaped so that Markdown and HTML
    read it literally (``<output dir>``, ``*``, ``_`` and ``|``)."""
    parts = re.split(r"(`[^`]*`)", text.replace("``", "`"))
    out = []
    for i, part in enumerate(parts):
        if i % 2:
            out.append(part.replace("|", "\\|"))
        else:
            part = part.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            out.append(re.sub(r"([\\*_|\[\]])", r"\\\1", part))
    return "".join(out)


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


# -------------------------------------------------------------------- config
def schemas() -> tuple[dict[str, dict[str, type]], list[type]]:
    """``({group: {option: dataclass}}, [root dataclass, ...])`` as Hydra's ConfigStore holds them."""
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from rl_lab.config import register_configs

    register_configs()
    repo = ConfigStore.instance().repo
    groups = {
        group: {name.removesuffix(".yaml"): OmegaConf.get_type(node.node) for name, node in options.items()}
        for group, options in repo.get("schema", {}).items()
    }
    roots = [OmegaConf.get_type(node.node) for name, node in repo.items()
             if name.startswith("rl_lab") and not isinstance(node, dict)]
    return groups, roots


def option_values(group: str, option: str) -> dict[str, Any]:
    """The keys that ``conf/<group>/<option>.yaml`` sets over its schema."""
    path = REPO / "conf" / group / f"{option}.yaml"
    data = yaml.safe_load(path.read_text()) if path.is_file() else None
    return {k: v for k, v in (data or {}).items() if k != "defaults"}


def field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return "???"


def config_rows(cls: type, prefix: str, set_by: dict[str, Any] | None = None, where: str = "",
                skip: frozenset[str] = frozenset()) -> list[list[str]]:
    from omegaconf import MISSING

    from rl_lab.config import _range_text

    rows = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = field_default(f)
        if dataclasses.is_dataclass(default):  # a nested schema: its keys under this one's
            rows += config_rows(type(default), f"{prefix}{f.name}.")
            continue
        default_cell = "required" if default == MISSING else code(value_text(default))
        if set_by and f.name in set_by:
            default_cell = f"{code(value_text(set_by[f.name]))} (set by {code(where)}; schema: {default_cell})"
        allowed = code(_range_text(dict(f.metadata))) if f.metadata else ""
        type_text = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        rows.append([code(prefix + f.name), code(type_text), default_cell, allowed, prose(comment_of(cls, f.name))])
    return rows


def class_summary(cls: type) -> str:
    """``: <the first paragraph of the class's own docstring>``, or nothing (a dataclass without one has
    its signature as ``__doc__``)."""
    doc = cls.__dict__.get("__doc__") or ""
    if not doc or doc.startswith(cls.__name__ + "("):
        return ""
    return ": " + prose(" ".join(inspect.cleandoc(doc).split("\n\n")[0].split()))


CONFIG_HEADER = ["key", "type", "default", "range / choices", "comment"]


def config_reference() -> str:
    groups, roots = schemas()
    out = []
    root_rows = []
    for root in roots:
        for row in config_rows(root, "", skip=frozenset(groups)):
            if row not in root_rows:
                root_rows.append(row)
    for group, options in groups.items():
        out.append(f"## `{group}`\n")
        names = ", ".join(f"`{group}={name}`" for name in options)
        out.append(f"Options: {names}.\n")
        for option, cls in options.items():
            out.append(f"### `{group}={option}`\n")
            out.append(f"Schema `{cls.__name__}` (`schema/{group}/{option}`){class_summary(cls)}\n")
            where = f"conf/{group}/{option}.yaml"
            out.append(table(CONFIG_HEADER, config_rows(cls, f"{group}.", option_values(group, option), where)) + "\n")
    out.append("## Other keys\n")
    out.append("Keys of the root schemas outside the groups (`evaluate.*` is `rl-lab-evaluate`'s).\n")
    out.append(table(CONFIG_HEADER, root_rows) + "\n")
    return "\n".join(out)


# ------------------------------------------------------------------- presets
def yaml_comment_lines(text: str) -> list[str]:
    """The leading comment block of a YAML file, without ``# @package`` lines."""
    lines = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        if not line.startswith("# @package"):
            lines.append(line[1:])
    return lines


def preset_summary(text: str) -> str:
    """The preset's first comment line, continued while the sentence goes on (up to a command line, a line
    ending a sentence or the end of the block)."""
    summary = []
    for line in yaml_comment_lines(text):
        if line.startswith("   ") or not line.strip():  # an indented command line, or a blank comment
            break
        summary.append(line.strip())
        if line.rstrip().endswith((".", ":", ")")):
            break
    return " ".join(summary).rstrip(":")


def preset_choice(name: str, group: str, seen: frozenset[str] = frozenset()) -> str:
    """The ``group`` option a preset picks: an override in its defaults, a sweep over it, or its parent
    preset's."""
    path = REPO / "conf" / "experiment" / f"{name}.yaml"
    if name in seen or not path.is_file():
        return ""
    data = yaml.safe_load(path.read_text()) or {}
    sweep = ((data.get("hydra") or {}).get("sweeper") or {}).get("params") or {}
    if group in sweep:
        return f"sweep: {sweep[group]}"
    for entry in data.get("defaults") or []:
        if isinstance(entry, dict):
            for key, value in entry.items():
                if key.removeprefix("override ").strip("/") == group:
                    return str(value)
    for entry in data.get("defaults") or []:
        if isinstance(entry, str) and entry != "_self_":
            found = preset_choice(entry, group, seen | {name})
            if found:
                return found
    return ""


def is_multirun(text: str) -> bool:
    return bool(re.search(r"^hydra:\s*\n\s+sweeper:|override /hydra/sweeper", text, re.M))


def presets_reference() -> str:
    rows = []
    for path in sorted((REPO / "conf" / "experiment").glob("*.yaml")):
        text = path.read_text()
        flag = "-m " if is_multirun(text) else ""
        rows.append([code(path.stem), code(f"rl-lab {flag}experiment={path.stem}"),
                     code(preset_choice(path.stem, "env") or "cartpole (default)"),
                     code(preset_choice(path.stem, "agent") or "tabular_q (default)"), prose(preset_summary(text))])
    return table(["preset", "command", "env", "agent", "what it is (its first comment)"], rows) + "\n"


# ----------------------------------------------------------------------- cli
def cli_reference() -> str:
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    rows, usage = [], []
    for command, target in scripts.items():
        module = target.split(":")[0]
        path = REPO / (module.replace(".", "/") + ".py")
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        first = re.sub(r"^``[^`]+``:\s*", "", doc.split("\n")[0]) if doc else ""
        first = first[:1].upper() + first[1:]
        rows.append([code(command), code(target), prose(first)])
        examples = [line.strip() for line in doc.splitlines() if re.match(rf"\s*{re.escape(command)}(\s|$)", line)]
        if examples:
            usage.append(f"### `{command}`\n\n{prose(first)}\n\n```\n" + "\n".join(examples) + "\n```\n")
    return table(["command", "entry point", "what it does (its module's docstring)"], rows) + "\n\n" + "\n".join(usage)


# -------------------------------------------------------------------- extras
def extras_reference() -> str:
    """``[project.optional-dependencies]``: each extra, its packages, and the ``#`` lines just above it."""
    text = (REPO / "pyproject.toml").read_text()
    extras = tomllib.loads(text)["project"].get("optional-dependencies", {})
    lines = text.splitlines()
    start = lines.index("[project.optional-dependencies]")
    comments, above = {}, []
    for line in lines[start + 1:]:
        if line.startswith("["):
            break
        if line.startswith("#"):
            above.append(line.lstrip("#").strip())
        elif "=" in line:
            comments[line.split("=")[0].strip()] = " ".join(above)
            above = []
    rows = [[code(name), ", ".join(code(re.split(r"[<>=!~ ;]", spec)[0]) for spec in specs), prose(comments.get(name, ""))]
            for name, specs in extras.items()]
    return table(["extra", "brings", "what for (its comment in pyproject.toml)"], rows) + "\n"


# -------------------------------------------------------------------- what is logged
def logged_reference() -> str:
    """:mod:`rl_lab.logged`: every metric of the parent and child runs (with what MLflow's step counts), every tag."""
    from rl_lab import logged

    def metrics(rows: dict[str, tuple[str, str]]) -> str:
        cells = [[code(name), step, prose(text)] for name, (step, text) in rows.items()]
        return table(["metric", "step", "what it is"], cells)

    tags = table(["tag", "what it holds"], [[code(name), prose(text)] for name, text in logged.TAGS.items()])
    return (f"### The experiment's run (the parent)\n\n{metrics(logged.PARENT_METRICS)}\n\n"
            f"### Each seed's run (a child)\n\n{metrics(logged.CHILD_METRICS)}\n\n### Tags\n\n{tags}\n")


GENERATORS = {"config": config_reference, "presets": presets_reference, "cli": cli_reference,
              "extras": extras_reference, "logged": logged_reference}


# --------------------------------------------------------------- mkdocs hooks
LOG = logging.getLogger("mkdocs.hooks.reference")  # under "mkdocs": a warning fails `mkdocs build --strict`
SOURCE_LINK = re.compile(r"\[([^\]]+)\]\(((?:\.\./)+[^)#\s]*)\)")


def source_links(markdown: str, page_path: str, docs_dir: Path) -> str:
    """A link from a page to a repository file outside ``docs/`` (``[`rl_lab/kit/`](../rl_lab/kit/__init__.py)``,
    which works on GitHub) shows as its text on the site, where that file is not served. A target that
    does not exist in the repository is a warning, so that such a link cannot break unseen."""
    page_dir = (docs_dir / page_path).parent

    def replace(match: re.Match) -> str:
        target = (page_dir / match.group(2)).resolve()
        if target.is_relative_to(docs_dir.resolve()):
            return match.group(0)  # a page of the site: mkdocs checks it
        if not target.exists():
            LOG.warning("%s links to %s, which does not exist", page_path, match.group(2))
        return match.group(1)

    return SOURCE_LINK.sub(replace, markdown)


# an algorithm page's preset and its results: ``<!-- preset: cartpole_ppo -->``, ``<!-- results: cartpole_ppo -->``
INCLUDE = re.compile(r"^<!-- (preset|results): (\w+) -->$", re.MULTILINE)


def included(kind: str, preset: str, page_path: str) -> str:
    """A preset's YAML as shipped, or the results ``benchmarks/bench_algorithms.py`` wrote for it
    (its table and the learning curve rl-lab drew), or, not run yet, the command that writes them."""
    if kind == "preset":
        path = REPO / "conf" / "experiment" / f"{preset}.yaml"
        if not path.exists():
            raise ValueError(f"{page_path}: no preset {preset!r}")
        return f"```yaml\n# conf/experiment/{preset}.yaml\n{path.read_text().rstrip()}\n```"
    results = REPO / "benchmarks" / "results" / f"{preset}.md"
    if not results.exists():
        return (f"Not measured yet on the docs' machine: `python benchmarks/bench_algorithms.py --presets {preset}` "
                f"writes this section (see [Benchmarks](../benchmarks.md) for the figures measured so far).")
    image = f"images/{preset}.png"
    return f"{results.read_text().rstrip()}\n\n![learning curve of {preset}: mean, confidence band, each run faint]({image})"


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    def replace(match: re.Match) -> str:
        name = match.group(1)
        if name not in GENERATORS:
            raise ValueError(f"{page.file.src_path}: unknown reference {name!r}; known: {', '.join(GENERATORS)}")
        return GENERATORS[name]()

    markdown = INCLUDE.sub(lambda m: included(m.group(1), m.group(2), page.file.src_path), markdown)
    markdown = source_links(markdown, page.file.src_path, Path(config["docs_dir"]))
    return MARKER.sub(replace, markdown)


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in GENERATORS:
        sys.exit(f"usage: python tools/reference.py {'|'.join(GENERATORS)}")
    print(GENERATORS[sys.argv[1]]())
