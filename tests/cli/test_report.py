"""``pilco report``: report/index.html (self-contained), report/*.png and summary.json."""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import os
import shutil
import subprocess
import warnings
from datetime import datetime
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pilco_cli.artifacts import load_prediction, load_rollout, read_model
from pilco_cli.recording import load_run_content
from pilco_cli.report import REPORT_DIR, summarize, write_report
from pilco_cli.rundir import RunDir
from pilco_cli.trials import read_trial
from tests.cli.conftest import CARTPOLE, user_error

#: Elements without an end tag in HTML.
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "wbr"}
#: Where .ci/run installs Chromium, the browser test requires it.
REQUIRE_CHROMIUM = os.environ.get("PILCO_REQUIRE_CHROMIUM") == "1"


@pytest.fixture(scope="module")
def run(tiny_run, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("report") / "cartpole"
    shutil.copytree(tiny_run, path)
    return path


@pytest.fixture(scope="module")
def written(run):
    """``pilco report RUN`` once for the module: (click result, report directory)."""
    from typer.testing import CliRunner

    from pilco_cli.app import app

    result = CliRunner().invoke(app, ["report", str(run)])
    assert result.exit_code == 0, (result.output, result.exception)
    return result, run / REPORT_DIR


def _json(path: Path):
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=refuse)


class _Page(HTMLParser):
    """Checks that tags nest, and collects images, links, scripts and table rows."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack, self.errors, self.images, self.links = [], [], [], []
        self.scripts = 0
        self.rows: list[list[str]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "img":
            self.images.append(attrs)
        if tag == "script":
            self.scripts += 1
        for key in ("href", "src"):
            if key in attrs and tag != "img":
                self.links.append(attrs[key])
        if tag == "tr":
            self.rows.append([])
        if tag in ("td", "th"):
            self._cell = []
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:]}")
        else:
            self.stack.pop()
        if tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    return page


def test_files_and_message(run, written):
    result, out = written
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "index.html",
        "learning_curve.png",
        "prediction-iter-002.png",
        "summary.json",
        "timings.png",
    ]
    assert f"wrote {out / 'index.html'}" in result.output
    assert "no successful trial yet" in result.output  # the tiny run does not succeed
    assert not list(out.glob(".*.tmp"))


def test_html_is_well_formed_self_contained_and_every_image_decodes(written):
    _, out = written
    page = _parse(out / "index.html")
    assert page.errors == [] and page.stack == []
    assert page.scripts == 0 and page.links == []  # no scripts, no external resources
    summary = _json(out / "summary.json")
    assert len(page.images) == len(summary["images"]) == 3
    files = {name: (out / name).read_bytes() for name in summary["images"].values()}
    for img in page.images:
        prefix = "data:image/png;base64,"
        assert img["src"].startswith(prefix)
        data = base64.b64decode(img["src"][len(prefix) :], validate=True)
        assert data in files.values()  # the same PNG as the file beside the page
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            assert im.format == "PNG" and im.size[0] > 300 and im.size[1] > 200
            assert np.unique(np.asarray(im.convert("L"))).size > 10  # not blank
    for data in files.values():
        with Image.open(io.BytesIO(data)) as im:
            im.verify()


def test_tables_iterations_hyperparameters_timings(run, written):
    _, out = written
    rows = _parse(out / "index.html").rows
    rd = RunDir.open(run)
    iteration_rows = [r for r in rows if len(r) == 10 and r[0] in ("1", "2")]
    assert [r[0] for r in iteration_rows] == ["1", "2"]
    for r in iteration_rows:
        figs = rd.ledger.iterations[int(r[0])].figures
        assert r[7] == f"{figs['trial_cost']:.4g}" and r[6] == f"{figs['predicted_J']:.4g}"
        assert r[8] == ("yes" if figs["success"] else "no")
    _, doc = read_model(run / "iter-002" / "model.npz")
    for output in doc["output_names"]:
        (row,) = [r for r in rows if r and r[0] == output]
        assert row[1] == f"{doc['summary'][output]['signal_std']:.4g}"
    stage_rows = [r for r in rows if len(r) == 7 and r[1] in ("fit", "optimize", "rollout")]
    assert len(stage_rows) == 6


def test_summary_has_the_same_figures(run, written):
    _, out = written
    s = _json(out / "summary.json")
    rd = RunDir.open(run)
    assert s["format_version"] == 1 and s["run"]["config_hash"] == rd.ledger.config_hash
    assert s["run"]["config_matches"] is True
    for row in s["iterations"]:
        figs = rd.ledger.iterations[row["iteration"]].figures
        assert row["trial_cost"] == figs["trial_cost"] and row["predicted_J"] == figs["predicted_J"]
        assert row["train_nll"] == figs["train_nll"] and row["success"] == figs["success"]
    assert s["learning_curve"]["iteration"] == [1, 2]
    assert s["latest_iteration"] == 2 and s["first_success_iteration"] is None
    # the prediction shown: equal to prediction.npz, rollout.npz and the trial
    p = s["predictions"]["002"]
    pred, _ = load_prediction(run / "iter-002" / "prediction.npz")
    roll, _ = load_rollout(run / "iter-002" / "rollout.npz")
    trial = read_trial(run / "trials" / f"trial-{p['trial']:03d}.mcap")
    for i, name in enumerate(s["run"]["state_names"]):
        np.testing.assert_array_equal(p["predicted_mean"][name], pred["mu"][:, i])
        np.testing.assert_array_equal(p["predicted_std"][name], np.sqrt(pred["Sigma"][:, i, i]))
        np.testing.assert_array_equal(p["actual"][name], trial.states[:, i])
    np.testing.assert_array_equal(p["cost"], roll["cost"])
    np.testing.assert_array_equal(p["predicted_cost_std"], np.sqrt(pred["cost_var"]))
    # the model and the timings
    _, doc = read_model(run / "iter-002" / "model.npz")
    assert s["model"]["iteration"] == 2 and s["model"]["hyperparameters"] == doc["hyperparameters"]
    stages = [(t["iteration"], t["stage"]) for t in s["timings"]]
    want = [(None, n) for n in rd.ledger.stages] + [
        (i, n) for i, it in sorted(rd.ledger.iterations.items()) for n in it.stages
    ]
    assert stages == want
    for t in s["timings"]:
        start, end = datetime.fromisoformat(t["started"]), datetime.fromisoformat(t["finished"])
        assert t["duration_s"] == (end - start).total_seconds()


def test_first_success_and_stale_images(run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    content = load_run_content(copy)
    # pretend iteration 1 succeeded: the first success and the latest are both shown
    it1 = content.iterations[1]
    iterations = {
        **content.iterations,
        1: dataclasses.replace(it1, figures={**it1.figures, "success": True}),
    }
    rep = write_report(copy, content=dataclasses.replace(content, iterations=iterations))
    s = rep.summary
    assert s["first_success_iteration"] == 1 and s["latest_iteration"] == 2
    assert sorted(s["predictions"]) == ["001", "002"]
    out = copy / REPORT_DIR
    assert (out / "prediction-iter-001.png").is_file()
    assert "First successful trial: iteration 1 (trial 1)" in (out / "index.html").read_text()
    # written again from the run as it is: the image of iteration 1 goes
    write_report(copy)
    assert not (out / "prediction-iter-001.png").exists()
    assert (out / "prediction-iter-002.png").is_file()


def test_summary_is_the_figures_of_the_content(run):
    content = load_run_content(run)
    s = summarize(content)
    assert [t["index"] for t in s["trials"]] == [t.index for t, _ in content.trials]
    assert s["trials"][-1]["interaction_s"] == pytest.approx(
        sum(t.steps for t, _ in content.trials) * content.dt
    )


def test_errors(cli, tmp_path):
    user_error(cli("report", tmp_path / "nowhere"), "is not a run directory")
    assert cli("init", CARTPOLE, "--run", tmp_path / "empty").exit_code == 0
    user_error(cli("report", tmp_path / "empty"), "no trials yet")


def _chromium() -> str | None:
    return next(
        (p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p),
        None,
    )


def render_page(browser: str, page: Path, tmp_path: Path, size: tuple[int, int]) -> np.ndarray:
    """Screenshot ``page`` in headless Chromium at ``size``; its grey levels (H, W).

    Chromium runs with a throw-away profile and home, so nothing is written outside
    ``tmp_path``.
    """
    from PIL import Image

    shot, home = tmp_path / "page.png", tmp_path / "home"
    env = {
        **os.environ,
        "HOME": str(home),
        "XDG_CONFIG_HOME": str(home / "config"),
        "XDG_CACHE_HOME": str(home / "cache"),
    }
    result = subprocess.run(
        [
            browser,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--no-first-run",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--window-size={size[0]},{size[1]}",
            f"--screenshot={shot}",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    with Image.open(shot) as im:
        assert im.size == size
        return np.asarray(im.convert("L"), dtype=float)


def test_report_renders_in_headless_chromium(written, tmp_path):
    _, out = written
    browser = _chromium()
    if browser is None:
        assert not REQUIRE_CHROMIUM, "PILCO_REQUIRE_CHROMIUM=1 but no chromium on PATH"
        warnings.warn(
            "no Chromium on PATH: the report was only validated as HTML "
            "(test_html_is_well_formed_self_contained_and_every_image_decodes); "
            "install it (apt-get install chromium) to render it in a browser",
            stacklevel=1,
        )
        return
    grey = render_page(browser, out / "index.html", tmp_path, (1280, 2400))
    # the page drew something: text, the images' lines and the tables, on a white page
    assert grey.std() > 10 and (grey < 128).mean() > 0.01


def test_a_config_that_no_longer_matches_its_hash_is_shown_with_a_note(cli, run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    config = copy / "config.toml"
    text = config.read_text(encoding="utf-8")
    assert "\nseed = 0" in text
    config.write_text(text.replace("\nseed = 0", "\nseed = 1"), encoding="utf-8")
    result = cli("report", copy)
    assert result.exit_code == 0, (result.output, result.exception)
    assert "no longer matches the hash in run.json" in result.stderr
    assert _json(copy / REPORT_DIR / "summary.json")["run"]["config_matches"] is False
    assert "no longer matches the hash" in (copy / REPORT_DIR / "index.html").read_text()
