"""The documentation site builds in strict mode, and its generated reference matches the code.

`make docs` runs the same build; this test builds into a tmp dir and reads the HTML the hook in
tools/reference.py produced: the configuration tables, the presets, the commands and the extras.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import subprocess
import sys
import tomllib
from html.parser import HTMLParser
from pathlib import Path

import pytest

from rl_lab.config import SCHEMAS, DQNConfig
from tests.conftest import REPO


class Tables(HTMLParser):
    """Every table row of a page (its header rows left out) as its cells' text, with the heading (h2/h3) it
    stands under."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[tuple[str, list[str]]] = []
        self.heading, self._text, self._cells, self._in = "", "", None, None

    def handle_starttag(self, tag, attrs):
        if tag in ("h2", "h3", "td"):
            self._in, self._text = tag, ""
        elif tag == "tr":
            self._cells = []

    def handle_endtag(self, tag):
        if tag in ("h2", "h3") and self._in == tag:
            self.heading, self._in = self._text.replace("¶", "").strip(), None
        elif tag == "td" and self._in == tag:
            self._cells.append(" ".join(self._text.split()))
            self._in = None
        elif tag == "tr" and self._cells:
            self.rows.append((self.heading, self._cells))
            self._cells = None

    def handle_data(self, data):
        if self._in:
            self._text += data


def page_rows(site: Path, page: str) -> list[tuple[str, list[str]]]:
    parser = Tables()
    parser.feed((site / page / "index.html").read_text())
    return parser.rows


def row(rows, key: str, heading: str | None = None) -> list[str]:
    found = [cells for head, cells in rows if cells[0] == key and (heading is None or head == heading)]
    assert len(found) == 1, f"{key} under {heading}: {len(found)} rows"
    return found[0]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("mkdocs and mkdocs-material are not installed: pip install -c constraints.txt -e '.[docs]'")
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [str(Path(sys.executable).with_name("mkdocs")), "build", "--strict", "--site-dir", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "WARNING" not in proc.stderr, proc.stderr[-4000:]
    return out


def test_the_configuration_reference_has_every_key_with_its_default_range_and_comment(site):
    rows = page_rows(site, "reference/configuration")
    assert row(rows, "runner.runs", "runner=default")[1:4] == ["int", "20", "1 <= value"]
    assert row(rows, "runner.runs")[4] == "R independent runs, trained together as one batch"  # a trailing comment
    # a comment on the line above its field
    assert row(rows, "runner.envs_per_run")[4].startswith("E sub-envs per run (R x E in one vector env)")
    gamma = next(f for f in dataclasses.fields(DQNConfig) if f.name == "gamma")
    cells = row(rows, "agent.gamma", "agent=dqn")
    assert cells[2] == str(gamma.default) and cells[3] == "0.0 <= value <= 1.0"
    assert cells[4].startswith("discount factor")
    assert row(rows, "env.integrator", "env=dpoac")[3] == "one of 'rk4', 'dop853'"
    # a key that the option's YAML sets shows that value
    assert row(rows, "env.bins", "env=cartpole")[2] == "[3, 3, 8, 10] (set by conf/env/cartpole.yaml; schema: null)"
    assert row(rows, "objective")[2] == "final_return_mean"
    assert row(rows, "evaluate.episodes")[2] == "500"
    # every field of every schema the code registers, under its option
    for group, options in SCHEMAS.items():
        for option, cls in options.items():
            keys = {cells[0] for head, cells in rows if head == f"{group}={option}"}
            assert keys == {f"{group}.{f.name}" for f in dataclasses.fields(cls)}, f"{group}={option}"


def test_the_presets_commands_and_extras_are_every_file_script_and_extra(site):
    presets = page_rows(site, "reference/presets")
    names = sorted(path.stem for path in (REPO / "conf" / "experiment").glob("*.yaml"))
    assert [cells[0] for _, cells in presets] == names
    assert row(presets, "cartpole_ppo")[1:4] == ["rl-lab experiment=cartpole_ppo", "cartpole", "ppo"]
    assert row(presets, "compare_cartpole")[1] == "rl-lab -m experiment=compare_cartpole"
    assert row(presets, "cartpole_tabular")[4].startswith("The foundation's reference figure")

    commands = page_rows(site, "reference/cli")
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert {cells[0]: cells[1] for _, cells in commands} == scripts
    assert row(commands, "rl-lab-evaluate")[2].startswith("Greedy episodes of saved agents")

    extras = page_rows(site, "getting-started/install")
    optional = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert [cells[0] for _, cells in extras if _ == "Extras"] == list(optional)
    assert row(extras, "tune")[1:] == ["optuna", "hyperparameter search: rl-lab -m hydra/sweeper=optuna (the sweeper "
                                       "plugin in hydra_plugins/rl_lab_optuna_sweeper)"]


def test_no_page_is_left_with_a_reference_marker_or_a_link_to_a_missing_page(site):
    for page in site.rglob("*.html"):
        assert "<!-- reference:" not in page.read_text(), page
    # a link from a page to a repository file (works on GitHub) shows as its text on the site
    plugin = (site / "writing-a-plugin" / "index.html").read_text()
    assert "<code>rl_lab/agents/base.py</code>" in plugin and 'href="../rl_lab/' not in plugin


def test_each_algorithm_page_shows_its_presets_and_what_the_benchmark_wrote_for_them(site):
    """docs/algorithms/<page>.md names the presets benchmarks/bench_algorithms.py runs for it; the built page
    holds each preset's YAML as shipped, and its results table and learning curve where the script wrote
    them (else the command that writes them): no figure on an algorithm page is typed by hand."""
    spec = importlib.util.spec_from_file_location("bench_algorithms", REPO / "benchmarks" / "bench_algorithms.py")
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        bench = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench)
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    for page, presets in bench.PAGES.items():
        source = (REPO / "docs" / "algorithms" / f"{page}.md").read_text()
        assert [line.split()[-2] for line in source.splitlines() if line.startswith("<!-- results:")] == presets, page
        html = (site / "algorithms" / page / "index.html").read_text()
        assert "<!-- results:" not in html and "<!-- preset:" not in html
        for preset in presets:
            assert f"# conf/experiment/{preset}.yaml" in html
            results = REPO / "benchmarks" / "results" / f"{preset}.md"
            if results.exists():
                # the benchmark that ran it (bench_algorithms.py, or bench_offpolicy.py --page beside SB3) and the command
                assert re.search(r"Measured by <code>python benchmarks/bench_\w+\.py [^<]*</code> \(the command "
                                 rf"<code>rl-lab experiment={preset}</code>\)", html), preset
                assert (site / "algorithms" / "images" / f"{preset}.png").exists()
            else:
                assert f"bench_algorithms.py --presets {preset}</code> writes this section" in html
