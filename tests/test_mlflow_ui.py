"""The MLflow UI, in a real browser, on an experiment the `rl-lab` CLI wrote (issue 16).

One finished experiment (a parent run and R child runs) is served by a real ``mlflow server``
and opened in Debian's Chromium through Playwright. Every assertion is on what the browser
rendered: the parent's row in the runs table, its R children nested under it (shown after the
parent's expand toggle), and the parent's ``return_mean`` chart in the runs page's chart view.
A screenshot of the runs table with the parent expanded is saved to ``tmp_path``, and also to
/tmp/mlflow_ui_runs.png when ``RL_LAB_UI_SCREENSHOT`` is set. With ``RL_LAB_DOCS_SCREENSHOTS=docs/images``
the runs table and the ``return_mean`` chart are saved there as ``mlflow-runs.png`` and
``mlflow-chart.png``: the MLflow guide's pictures (docs/guide/mlflow.md) are these.

Needs Debian's ``chromium`` (``apt-get install -y chromium``); Playwright drives that binary,
it never downloads a browser of its own (no ``playwright install``).
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from tests.conftest import rl_lab_cli
from tests.servers import MlflowServer

pytestmark = pytest.mark.e2e

R = 3
EPISODES = 30
RUN_NAME = "ui-test"
EXPERIMENT = "rl-lab"
SHOT_ENV = "RL_LAB_UI_SCREENSHOT"
SHOT_COPY = Path("/tmp/mlflow_ui_runs.png")
DOCS_ENV = "RL_LAB_DOCS_SCREENSHOTS"  # a directory: the docs' screenshots go there
TIMEOUT_MS = 30_000  # the SPA loads, then fetches the runs; generous for a loaded 2-core machine


def chromium_executable() -> str:
    """Debian's Chromium; a missing browser is a failure, not a skip."""
    path = shutil.which("chromium") or "/usr/bin/chromium"
    if not os.access(path, os.X_OK):
        pytest.fail("Chromium not found (the MLflow UI test drives Debian's browser): "
                    "apt-get install -y chromium")
    return path


def run_name_cell(page, run_id: str):
    """The Run Name cell of a run's row in the runs table (ag-grid: one row per run id)."""
    return page.locator(f"[role=row][row-id='{run_id}'] [role=gridcell][col-id*='Run Name']")


def run_link(page, run_id: str):
    """The run's name in its Run Name cell: a link to that run's page."""
    return run_name_cell(page, run_id).locator(f"a[href*='/runs/{run_id}']")


def test_mlflow_ui_shows_parent_children_and_return_mean_chart(tmp_path: Path):
    from playwright.sync_api import expect, sync_playwright

    chromium = chromium_executable()
    t0 = time.monotonic()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = rl_lab_cli(f"runner.runs={R}", f"runner.episodes={EPISODES}", "runner.eval_episodes=0",
                      "runner.progress=none", f"tracking.uri={uri}", f"tracking.run_name={RUN_NAME}",
                      f"tracking.experiment={EXPERIMENT}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]

    # what the store holds: the page must show exactly these
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(EXPERIMENT)
    assert exp is not None
    (parent,) = client.search_runs([exp.experiment_id], f"tags.`mlflow.runName` = '{RUN_NAME}'")
    children = client.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    child_names = {c.info.run_id: c.info.run_name for c in children}
    assert sorted(child_names.values()) == [f"{RUN_NAME}/run-{k}" for k in range(R)]
    assert "return_mean" in parent.data.metrics

    shot = tmp_path / "mlflow_ui_runs.png"
    t_cli = time.monotonic()
    with MlflowServer(tmp_path / "server", backend_uri=uri) as server, sync_playwright() as pw:
        t_server = time.monotonic()
        browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        page.set_default_timeout(TIMEOUT_MS)
        expect.set_options(timeout=TIMEOUT_MS)
        try:
            page.goto(f"{server.url}/#/experiments/{exp.experiment_id}/runs?workflowType=machine_learning")

            # the parent's row, by its run name
            parent_cell = run_name_cell(page, parent.info.run_id)
            expect(run_link(page, parent.info.run_id)).to_have_text(RUN_NAME)
            expect(page.get_by_text(f"{R + 1} matching runs")).to_be_visible()

            # children are nested under the parent: shown once its expand toggle is clicked
            toggle = parent_cell.locator("button[data-component-id*='runnamecellrenderer']")
            expect(toggle).to_have_count(1)  # a run with children gets the toggle
            first_child = next(iter(child_names))
            if not run_link(page, first_child).count():
                toggle.click()
            parent_index = int(page.locator(f"[role=row][row-id='{parent.info.run_id}']").first.get_attribute("row-index"))
            child_indexes = set()
            for run_id, name in child_names.items():
                link = run_link(page, run_id)
                expect(link).to_have_text(name)
                expect(link).to_be_visible()
                row = page.locator(f"[role=row][row-id='{run_id}']").first
                child_indexes.add(int(row.get_attribute("row-index")))
            # right below their parent in the table
            assert child_indexes == set(range(parent_index + 1, parent_index + 1 + R))

            # the assistant side panel covers half of the table; close it for the screenshot
            close = page.get_by_role("button", name="Close", exact=True)
            if close.count() == 1 and close.is_visible():
                close.click()
                expect(close).to_have_count(0)
            for run_id in [parent.info.run_id, *child_names]:
                expect(run_link(page, run_id)).to_be_visible()
            page.screenshot(path=str(shot))

            # the parent's return_mean chart: the runs page's chart view, filtered to that metric
            page.locator("label:has(input[name=runs-view-mode][value=CHART])").click()
            page.get_by_placeholder("Search metric charts").fill("return_mean")
            card = page.locator("[data-testid=experiment-view-compare-runs-card]").filter(
                has=page.locator("h4[title='return_mean']"))
            expect(card).to_have_count(1)
            expect(card).to_contain_text(RUN_NAME)  # the legend: the parent's curve
            line = card.locator("svg.main-svg g.trace.scatter path.js-line")
            expect(line.first).to_have_attribute("d", re.compile(r"^M[^L]+L"))  # a drawn curve, 2+ points
            if os.environ.get(DOCS_ENV):
                docs = Path(os.environ[DOCS_ENV])
                shutil.copyfile(shot, docs / "mlflow-runs.png")
                card.screenshot(path=str(docs / "mlflow-chart.png"))
        except Exception:
            page.screenshot(path=str(tmp_path / "mlflow_ui_failure.png"))
            print(f"MLflow UI test failed; screenshot {tmp_path / 'mlflow_ui_failure.png'}, "
                  f"server log {server.log}")
            raise
        finally:
            browser.close()
            if os.environ.get(SHOT_ENV) and shot.exists():
                shutil.copyfile(shot, SHOT_COPY)

    t_end = time.monotonic()
    print(f"\nMLflow UI test: rl-lab CLI {t_cli - t0:.1f} s, mlflow server start {t_server - t_cli:.1f} s, "
          f"browser checks and shutdown {t_end - t_server:.1f} s; screenshot {shot}")

    # a real PNG of the rendered table (not an empty or error page: it has some size)
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
