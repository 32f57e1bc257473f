"""Progress on stderr: timestamped stage lines off a terminal, live displays on one.

``pilco run``'s table stays alone on stdout in both modes.
"""

from __future__ import annotations

import io
import re
from datetime import datetime

from rich.console import Console

from pilco_cli.progress import LINE
from pilco_cli.stages.run import header, run
from tests.cli.conftest import PENDULUM
from tests.cli.test_run import TINY, ok, tiny


def lines(text):
    """The progress lines of ``text`` as match objects (every line must be one)."""
    out = []
    for line in text.splitlines():
        m = LINE.match(line)
        assert m is not None, line
        out.append(m)
    return out


def test_off_a_terminal_every_stage_writes_a_timestamped_start_and_end_line(cli, tmp_path):
    run_dir = tmp_path / "R"
    result = cli("run", PENDULUM, "--run", run_dir, *tiny("loop.iterations=1"))
    out = ok(result)
    # stdout: the report and the table, no progress line
    assert header() in out.splitlines()
    assert not any(LINE.match(line) for line in out.splitlines())
    # stderr: a start and an end line per stage, in order, with the sizes
    got = lines(result.stderr)
    assert [(m["what"], m["seconds"] is None) for m in got] == [
        ("collect", True),
        ("collect", False),
        ("iteration 1 fit", True),
        ("iteration 1 fit", False),
        ("iteration 1 optimize", True),
        ("iteration 1 optimize", False),
        ("iteration 1 rollout", True),
        ("iteration 1 rollout", False),
    ]
    details = [m["details"] for m in got]
    assert details[0] == "1 random trial(s), H = 10 steps each"
    assert details[1] == "1 trial(s): trials/trial-000.mcap"
    assert details[2] == "n = 10 training points from 1 trial(s), D = 4 inputs, E = 2 outputs"
    assert re.fullmatch(r"NLL \S+ \(summed over the outputs\)", details[3])
    assert details[4].startswith("rbf policy, n_basis = 5 (")
    assert "H = 10 steps, model of n = 10 training points and E = 2 outputs" in details[4]
    assert re.fullmatch(r"J \S+ → \S+ in \d+ evaluations", details[5])
    assert details[6] == "trial 1, H = 10 steps of 0.1 s, the policy of iteration 1"
    assert re.fullmatch(r"cost sum \S+, (no )?success", details[7])
    times = [datetime.strptime(m["time"], "%Y-%m-%dT%H:%M:%SZ") for m in got]
    assert times == sorted(times)
    # the single-stage commands write the same lines (nothing for a stage that is skipped)
    for args, what, sizes in (
        (("collect", run_dir, "--random", "--trials", 1), "collect", "1 random trial(s)"),
        (("fit", run_dir), "iteration 2 fit", "n = 30 training points from 3 trial(s)"),
        (("optimize", run_dir), "iteration 2 optimize", "n_basis = 5"),
        (("rollout", run_dir), "iteration 2 rollout", "trial 3, H = 10 steps"),
    ):
        result = cli(*args)
        ok(result)
        start, end = lines(result.stderr)
        assert (start["what"], end["what"]) == (what, what)
        assert start["seconds"] is None and sizes in start["details"]
        assert end["seconds"] is not None
    result = cli("fit", run_dir, "--iteration", 2)
    assert "is up to date" in ok(result) and result.stderr == ""


def test_on_a_terminal_run_shows_the_optimisers_live_J_and_writes_no_lines(tmp_path, capsys):
    buf = io.StringIO()
    terminal = Console(file=buf, force_terminal=True, color_system=None, width=120)
    overrides = [*TINY_SETS, "loop.iterations=1"]
    run(PENDULUM, run_dir=tmp_path / "R", overrides=overrides, console=terminal)
    shown = buf.getvalue()
    assert "iteration 1: fitting the model ..." in shown
    assert "iteration 1: optimising the policy ..." in shown
    # the optimiser's bar: evaluations so far of the budget, J, the best J, the elapsed time
    assert re.search(r"  optimising .* \d+/150 evaluations  J \d\S*  best \d\S* 0:00:\d\d", shown)
    assert "iteration 1: running the policy ..." in shown
    assert not LINE.search(shown)
    # stdout: the table, untouched by the live displays
    out = capsys.readouterr().out
    assert header() in out.splitlines()
    assert "\x1b" not in out and "optimising" not in out


TINY_SETS = list(TINY)
