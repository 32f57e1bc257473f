"""``pilco sweep``: many ``pilco run`` of a grid of settings × seeds, on Dask, resumable.

``pilco sweep CONFIG --seeds 0-19 [--grid section.key=v1,v2 ...] [--set ...] --out DIR
[--workers W | --scheduler ADDRESS]`` makes the sweep directory (its ledger and base config,
:mod:`pilco_cli.sweep`) and runs every (grid point, seed) as one task on a Dask cluster: a
``LocalCluster`` of W single-threaded worker processes on 127.0.0.1 (default W: the cores this
process may use), or the scheduler at ADDRESS (``tcp://host:8786``; then DIR must be at the
same path on every worker, a shared file system, and pilco installed there). ``pilco sweep
DIR`` (or the same CONFIG, grid and seeds with ``--out DIR``) resumes it: done runs are
skipped, interrupted and failed ones started again, each resuming from its own files.
``pilco sweep DIR --seeds 0-39`` (or the same CONFIG, grid and sets with more seeds) adds
the seeds it lacks to every grid point and runs them; a sweep's seeds only grow.

Each task (:func:`run_task`) runs ``pilco run`` as a subprocess of the worker
(:mod:`pilco_cli.child`), with one BLAS thread (``OPENBLAS_NUM_THREADS=1`` ...), its output in
``DIR/<point>/seed-SSS.log``. A subprocess rather than the worker's own interpreter: the run
gets a fresh process (its BLAS thread count read at start, no state left from an earlier
task, the run's lock and partial-file marks tied to its own pid), and a crash of the run
(a segfault, the out-of-memory killer) ends that process only, not the worker. The
subprocess dies with the worker (:mod:`pilco_cli.child`), so a killed worker's task, which
Dask runs again on another worker, resumes the run from its files: because a resumed run
equals an uninterrupted one, the sweep's result is the same.

Outcomes of a task: exit 0 → ``done`` with the run's key figures (:func:`run_figures`); exit
2 (a user error: the run's config, a run directory that is not one, a full disk) or 1 (a
bug, its traceback in the log) → ``failed`` with the error line, not retried; any other end
(a signal) raises, and Dask retries the task (``retries``). A worker that dies is Dask's to
reschedule (up to ``distributed.scheduler.allowed-failures`` deaths per task). One code per
sweep (:data:`pilco_cli.__code_id__`): a worker whose code is not the client's fails its runs
before they start, and a run whose stages another code made (the checkout edited under a
running sweep: the runs start new processes, the workers keep the code they loaded) is
``failed`` saying so, its files kept, instead of being read by the worker's code; ``pilco
sweep DIR`` with one code then reads it.

Progress goes to stderr (:func:`pilco_cli.progress.progress_console`): one line per change
(a run started or ended), led by the UTC time, with the runs done / running / failed /
pending and the best and median interaction time to the first successful trial among the
done runs; a final table per grid point goes to stdout.
"""

from __future__ import annotations

import json
import os
import queue
import statistics
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from pilco_cli import __code_id__
from pilco_cli.child import python_argv, python_env
from pilco_cli.config import config_hash, config_values_hash, load_config, to_toml
from pilco_cli.errors import UserError
from pilco_cli.hints import arg
from pilco_cli.lock import RunLock, lock_holder
from pilco_cli.progress import progress_console, timestamp
from pilco_cli.rundir import RunDir, atomic_write_text, now
from pilco_cli.runsummary import code_ids
from pilco_cli.sweep import (
    BASE_CONFIG,
    LEDGER,
    SweepLedger,
    SweepRun,
    grid_points,
    load_sweep,
    parse_grid,
    parse_seeds,
    point_items,
    point_slug,
    run_id,
    save_sweep,
)
from pilco_cli.systems import build_system

__all__ = [
    "BLAS_ENV",
    "DROP_ENV",
    "EVENTS",
    "RunCrashed",
    "extend_seeds",
    "run_figures",
    "run_task",
    "sweep",
]

#: One BLAS / OpenMP thread in every run, one pilco thread (``--threads``) and one process
#: (``--jobs``): the sweep already runs one run per core.
BLAS_ENV = {
    "PILCO_THREADS": "1",
    "PILCO_JOBS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "BLIS_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}
#: Variables of the worker's environment that a run does not inherit. Dask's nanny sets
#: ``MALLOC_TRIM_THRESHOLD_=65536`` for its workers (to hand freed memory back to the system
#: quickly); inherited by a run it fixes glibc's thresholds, so that every numpy temporary of
#: 128 KiB or more is mapped and unmapped afresh: 70-110 thousand page faults and 27-37 %
#: system time per second of a pendubot policy optimisation, 0.70-0.89 s per J + dJ/dθ
#: against 0.48 s without it (README, "Sweeps: many seeds and settings on Dask").
DROP_ENV = ("MALLOC_TRIM_THRESHOLD_",)
#: The Dask event topic on which the tasks announce their start.
EVENTS = "pilco-sweep"
#: How long a task waits for a run's lock held by another live process (a killed worker's
#: run on a system without :mod:`pilco_cli.child`'s parent-death signal), s.
LOCK_WAIT_S = 120.0


class RunCrashed(RuntimeError):
    """A run's process ended by a signal or an unknown exit status (Dask retries the task)."""


# ----------------------------------------------------------------------------- the task


def run_figures(run_path: str | Path) -> dict[str, Any]:
    """Key figures of a run from its run.json and config: what the sweep's progress shows.

    ``trials`` (recorded), ``first_success`` (1-based position of the first successful
    trial, random trials counted; None), ``interaction_s`` (the interaction time up to and
    including it; None), ``last_success``, ``solved`` (the stopping rule: the last
    ``loop.success.consecutive`` trials succeeded), ``total_interaction_s``.
    """
    rd = RunDir.open(run_path)
    K = rd.load_config().loop.success.consecutive
    trials = rd.ledger.trials
    ok = [t.figures.get("success") is True for t in trials]
    first = next((k for k, s in enumerate(ok) if s), None)
    return {
        "trials": len(trials),
        "first_success": None if first is None else first + 1,
        "interaction_s": None if first is None else trials[first].figures.get("interaction_s"),
        "last_success": bool(ok and ok[-1]),
        "solved": len(ok) >= K and all(ok[-K:]),
        "total_interaction_s": trials[-1].figures.get("interaction_s") if trials else 0.0,
    }


def _error_line(log: Path, start: int) -> str:
    """The last ``error: ...`` line of the log after byte ``start`` (else its last line)."""
    with suppress(OSError):
        with open(log, "rb") as f:
            f.seek(start)
            lines = [x.strip() for x in f.read().decode("utf-8", "replace").splitlines()]
        lines = [x for x in lines if x]
        errors = [x for x in lines if x.startswith("error: ")]
        if errors:
            return errors[-1][len("error: ") :]
        if lines:
            return lines[-1]
    return "no output"


def _wait_for_lock(run_path: Path) -> None:
    """Wait until no other live process holds the run's lock (at most :data:`LOCK_WAIT_S`)."""
    deadline = time.monotonic() + LOCK_WAIT_S
    while run_path.is_dir() and lock_holder(run_path) is not None:
        if time.monotonic() > deadline:
            return  # `pilco run` refuses with the holder's pid: the run fails with that line
        time.sleep(0.2)


def _run_code_ids(run_path: Path) -> list[str]:
    """The code ids of a run's stages (:func:`pilco_cli.runsummary.code_ids`), run.json read as
    plain JSON so that another code's fields cannot stop it; empty when it cannot be read (the
    run's figures or its report then say what is wrong)."""
    try:
        return code_ids(json.loads((run_path / "run.json").read_text(encoding="utf-8")))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return []


def _code_mismatch(run_path: Path, mine: str) -> str | None:
    """The error when the run's stages carry a code id other than ``mine``; None when they
    all match (or none can be read: :func:`_run_code_ids`)."""
    other = [c for c in _run_code_ids(run_path) if c != mine]
    if not other:
        return None
    return (
        f"{run_path} was made (in part) by pilco code {', '.join(other)}, but this sweep's "
        f"worker runs code {mine}: the code changed under the running sweep, or the workers "
        "do not run the pilco of the runs; `pilco sweep` again with one code (restarting the "
        "workers) reads the run's figures or finishes it"
    )


def run_task(
    sweep_dir: str, rid: str, seed: int, items: list[str], code: str | None = None
) -> dict[str, Any]:
    """One run of the sweep, in a Dask worker: ``pilco run`` in a subprocess (module doc).

    Steps
    -----
    1. Announce the start on the :data:`EVENTS` topic (the sweep's progress). A worker
       whose code (:data:`pilco_cli.__code_id__`) is not ``code``, the client's, fails the
       run before it starts, naming both.
    2. Wait for the run's lock if a live process still holds it.
    3. ``pilco run DIR/config.toml --run DIR/RID --seed SEED --set ITEM ...`` through
       :mod:`pilco_cli.child`, one BLAS thread (:data:`BLAS_ENV`), without the worker's
       :data:`DROP_ENV`, output appended to ``DIR/RID.log``.
    4. Exit 0: the run's figures, unless its stages were made by code other than the
       worker's (:func:`_code_mismatch`: failed, saying so, rather than figures read by other
       code); 1 or 2: failed with the error line; else raise :class:`RunCrashed` (Dask
       retries).

    Returns
    -------
    dict
        ``id``, ``state`` (``done`` / ``failed``), ``error``, ``rc``, ``wall_s``, ``figures``.
    """
    base = Path(sweep_dir)
    run_path = base / rid
    log = base / f"{rid}.log"
    # 1) started; the worker's code is the client's
    with suppress(Exception):  # outside a worker (a test calling it directly): no events
        from distributed import get_worker

        get_worker().log_event(EVENTS, {"id": rid, "pid": os.getpid(), "started": now()})
    if code is not None and code != __code_id__:
        error = (
            f"this worker runs pilco code {__code_id__}, the sweep's client {code}: give every "
            "worker the client's pilco (the same version and checkout), restart the workers, "
            "and `pilco sweep` again"
        )
        return {
            "id": rid,
            "state": "failed",
            "error": error,
            "rc": None,
            "wall_s": 0.0,
            "figures": {},
        }
    # 2) a killed attempt's process may still be ending
    _wait_for_lock(run_path)
    # 3) the run
    args = ["run", str(base / BASE_CONFIG), "--run", str(run_path), "--seed", str(seed)]
    for item in items:
        args += ["--set", item]
    cmd = python_argv(str(os.getpid()), *args)
    env = python_env({k: v for k, v in os.environ.items() if k not in DROP_ENV} | BLAS_ENV)
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "ab") as f:
        start = f.tell()
        f.write(f"--- {now()} pilco {' '.join(args)}\n".encode())
        f.flush()
        rc = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=f, env=env).returncode
    wall = time.perf_counter() - t0
    # 4) outcome
    result: dict[str, Any] = {"id": rid, "rc": rc, "wall_s": wall, "error": None, "figures": {}}
    if rc == 0:
        if (error := _code_mismatch(run_path, __code_id__)) is not None:
            return {**result, "state": "failed", "error": error}
        try:
            result["figures"] = run_figures(run_path)
        except UserError as e:
            return {**result, "state": "failed", "error": str(e)}
        return {**result, "state": "done"}
    if rc in (1, 2):
        what = "" if rc == 2 else "internal error (its traceback is in the log): "
        return {**result, "state": "failed", "error": what + _error_line(log, start)}
    raise RunCrashed(f"pilco run of {rid} ended with exit status {rc}: {_error_line(log, start)}")


# ----------------------------------------------------------------------------- the sweep


def _base_config_text(config_path: Path, sets: list[str]) -> tuple[str, str, str]:
    """The validated base config (CONFIG with ``--set``) as TOML, its hash and the hash of
    the values CONFIG and ``--set`` give (:func:`~pilco_cli.config.config_values_hash`)."""
    config = load_config(config_path, sets)
    digest = config_hash(config)
    header = (
        f"Base config of a pilco sweep, validated from {config_path} with --set {sets or 'none'}.\n"
        f"sha256 of the validated config: {digest}\n"
        "Each run of the sweep is made from this file with its grid point and seed."
    )
    return to_toml(config, header), digest, config_values_hash(config)


def _check_points(config_path: Path, sets: list[str], points: list[dict[str, Any]]) -> None:
    """Validate every grid point's config and build its system once (errors → UserError)."""
    for point in points:
        items = point_items(point)
        try:
            config = load_config(config_path, [*sets, *items])
            build_system(config, source=str(config_path))
        except UserError as e:
            raise UserError(f"grid point {point_slug(point)} ({', '.join(items)}): {e}") from None


def _new_ledger(
    config_path: Path, sets: list[str], grid_items: list[str], seeds_text: str
) -> tuple[SweepLedger, str]:
    """The ledger of a new sweep (every run pending) and the base config's TOML."""
    seeds = parse_seeds(seeds_text)
    grid = parse_grid(grid_items, sets)
    text, digest, values_digest = _base_config_text(config_path, sets)
    points = grid_points(grid)
    slugs = [point_slug(p) for p in points]
    if len(set(slugs)) < len(slugs):  # only if two values differ by case alone, etc.
        raise UserError("two grid points have the same directory name; use distinct values")
    _check_points(config_path, sets, points)
    runs = [SweepRun(id=run_id(p, s), point=p, seed=s) for p in points for s in seeds]
    ledger = SweepLedger(
        created=now(),
        config_source=str(config_path),
        config_hash=digest,
        config_values_hash=values_digest,
        sets=list(sets),
        grid=grid,
        seeds=seeds,
        runs=runs,
    )
    return ledger, text


def _resolve(
    target: Path,
    out: Path | None,
    seeds: str | None,
    grid: list[str],
    sets: list[str],
) -> tuple[Path, SweepLedger]:
    """The sweep directory and its ledger: an existing sweep, or a new one from a config.

    Raises
    ------
    UserError
        A sweep directory with options that only apply to a new sweep; a config without
        ``--out`` or ``--seeds``; an ``--out`` that holds another sweep or other files.
    """
    if target.is_dir():
        ledger = load_sweep(target)
        extra = [o for o, v in (("--grid", grid), ("--set", sets)) if v]
        if extra or (out is not None and out.resolve() != target.resolve()):
            raise UserError(
                f"{target} is a sweep directory: {', '.join(extra) or '--out'} only apply to a "
                f"new sweep from a config (`pilco sweep CONFIG --seeds ... --out DIR`); "
                f"`pilco sweep {arg(target)}` resumes this one as it is, `pilco sweep "
                f"{arg(target)} --seeds ...` adds seeds to it"
            )
        if seeds is not None:
            _added_seeds(target, ledger, parse_seeds(seeds))  # checks only; added under the lock
        return target, ledger
    if not target.is_file():
        raise UserError(f"{target} not found: give a config file or a sweep directory")
    if out is None:
        raise UserError(f"--out DIR is needed: where the sweep of {target} goes")
    if seeds is None:
        raise UserError("--seeds is needed with a config, e.g. --seeds 0-19")
    new, text = _new_ledger(target, sets, grid, seeds)
    if (out / LEDGER).exists():
        old = load_sweep(out)
        what = old.differences(new)
        if what:
            raise UserError(
                f"{out} holds another sweep (its {' and '.join(what)} differ from these); pick "
                f"another --out, or resume that one with `pilco sweep {arg(out)}`"
            )
        _added_seeds(out, old, new.seeds)  # checks only; added under the lock
        return out, old
    if out.exists() and (not out.is_dir() or any(p.name != BASE_CONFIG for p in out.iterdir())):
        raise UserError(
            f"{out} exists and is not a sweep directory (no {LEDGER}); pick another --out"
        )
    atomic_write_text(out / BASE_CONFIG, text)
    save_sweep(out, new)  # its presence marks the sweep
    return out, new


def _added_seeds(path: Path, ledger: SweepLedger, seeds: list[int]) -> list[int]:
    """The seeds of ``seeds`` that ``ledger`` lacks (in their order); a UserError if
    ``seeds`` leaves out one of the sweep's seeds (a sweep's seeds only grow)."""
    dropped = [s for s in ledger.seeds if s not in seeds]
    if dropped:
        raise UserError(
            f"{path} already has seed(s) {', '.join(map(str, dropped))}, which --seeds leaves "
            f"out: a sweep's seeds can only grow; give all of them and the new ones (e.g. "
            f"--seeds {min(ledger.seeds)}-{max([*ledger.seeds, *seeds])}), or use another --out"
        )
    return [s for s in seeds if s not in ledger.seeds]


def extend_seeds(ledger: SweepLedger, seeds: list[int]) -> SweepLedger:
    """``ledger`` with every grid point's run of each new seed added, pending.

    The existing runs keep their records; the runs are ordered by grid point, then seed, as
    in a new sweep. ``seeds`` must contain every seed of the ledger (:func:`_added_seeds`).
    """
    new = [s for s in seeds if s not in ledger.seeds]
    if not new:
        return ledger
    all_seeds = [*ledger.seeds, *new]
    old = {r.id: r for r in ledger.runs}
    runs = [
        old.get(run_id(p, s)) or SweepRun(id=run_id(p, s), point=p, seed=s)
        for p in grid_points(list(ledger.grid))
        for s in all_seeds
    ]
    return ledger.model_copy(update={"seeds": all_seeds, "runs": runs})


def _cores() -> int:
    """The cores this process may run on."""
    with suppress(AttributeError):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


@contextmanager
def _client(workers: int | None, scheduler: str | None) -> Iterator[Any]:
    """A Dask client: of a new LocalCluster (127.0.0.1, status pages on a free port) or of
    ``scheduler``."""
    import logging

    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)  # the sweep's lines say it
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as e:
            raise UserError(
                f"--scheduler {scheduler}: cannot connect ({e}); give the address of a running "
                "Dask scheduler, e.g. tcp://host:8786"
            ) from None
        with client:
            yield client
        return
    n = workers if workers is not None else _cores()
    with (
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",  # the HTTP server always starts: no fixed port
            env=BLAS_ENV,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def _median(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} s" if values else "-"


def progress_text(ledger: SweepLedger) -> str:
    """Runs done / running / failed / pending and the interaction time to the first success."""
    c = ledger.counts()
    inter = [
        r.figures["interaction_s"]
        for r in ledger.runs
        if r.state == "done" and r.figures.get("interaction_s") is not None
    ]
    best = f"best {min(inter):.1f} s, median {_median(inter)}" if inter else "none yet"
    return (
        f"{c['done']}/{len(ledger.runs)} done, {c['running']} running, {c['failed']} failed, "
        f"{c['pending']} pending; interaction time to the first success: {best} "
        f"({len(inter)} of {c['done']} done run(s) succeeded)"
    )


def point_table(ledger: SweepLedger) -> list[str]:
    """One line per grid point: runs done, success, interaction to the first success, solved."""
    lines = [
        f"{'grid point':<32}  {'done':>5}  {'failed':>6}  {'success':>7}  "
        f"{'median s':>8}  {'worst s':>7}  {'solved':>6}"
    ]
    for slug in dict.fromkeys(r.id.split("/")[0] for r in ledger.runs):
        runs = [r for r in ledger.runs if r.id.split("/")[0] == slug]
        done = [r for r in runs if r.state == "done"]
        inter = [
            r.figures["interaction_s"] for r in done if r.figures.get("interaction_s") is not None
        ]
        solved = sum(bool(r.figures.get("solved")) for r in done)
        lines.append(
            f"{slug:<32}  {len(done):>5}  {sum(r.state == 'failed' for r in runs):>6}  "
            f"{f'{len(inter)}/{len(runs)}':>7}  "
            f"{statistics.median(inter) if inter else '-':>8}  "
            f"{max(inter) if inter else '-':>7}  {f'{solved}/{len(runs)}':>6}"
        )
    return lines


def sweep(
    target: Path,
    *,
    seeds: str | None = None,
    grid: list[str] | tuple[str, ...] = (),
    sets: list[str] | tuple[str, ...] = (),
    out: Path | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    retries: int = 2,
    console: Console | None = None,
) -> SweepLedger:
    """Run (or resume) a sweep; returns its final ledger.

    Steps
    -----
    1. Resolve the sweep: an existing sweep directory, or a new one from a config
       (:func:`_resolve`: seeds, grid, every point's config checked; DIR/config.toml and
       sweep.json written). Take the directory's lock (:class:`pilco_cli.lock.RunLock`: a
       second ``pilco sweep`` on it is refused) and read sweep.json again under it. Seeds
       given for an existing sweep (``pilco sweep DIR --seeds 0-19``, or the same CONFIG,
       grid and sets with more seeds) that it lacks are added, every grid point's run of
       each pending (:func:`extend_seeds`); save.
    2. Mark the runs that are not done ``pending`` (a killed call's ``running`` ones, and
       the failed ones, are tried again); save. With runs to do, a note when done runs were
       made by other code (:func:`_other_code`).
    3. Connect to the cluster (:func:`_client`), subscribe to the tasks' start events,
       submit one :func:`run_task` per run that is not done (``retries`` for crashes).
    4. Until every task ended: on each start or end, update the run in sweep.json (atomic)
       and write a progress line.
    5. Print the table per grid point; a sweep with failed runs ends with a UserError
       naming the first and how to retry.

    Raises
    ------
    UserError
        Bad options or a sweep in use (step 1), an unreachable scheduler, or failed runs
        (step 5).
    KeyboardInterrupt
        Ctrl-C: the running runs are marked ``pending`` (their stages are left incomplete,
        redone by the next call).
    """
    progress = progress_console(console)
    # 1) the sweep, then its lock (one `pilco sweep` at a time per directory); new seeds
    #    are added under it
    path, _ = _resolve(Path(target), out, seeds, list(grid), list(sets))
    lock = RunLock(path)
    try:
        lock.acquire()
    except UserError:
        raise UserError(
            f"{path} is in use by another `pilco sweep` (process {lock_holder(path)}); wait for "
            f"it to finish or stop it, then `pilco sweep {arg(path)}` resumes"
        ) from None
    try:
        ledger = load_sweep(path)
        if seeds is not None:
            wanted = parse_seeds(seeds)
            if _added_seeds(path, ledger, wanted):
                ledger = extend_seeds(ledger, wanted)
                save_sweep(path, ledger)
        return _sweep(path, ledger, workers, scheduler, retries, progress)
    finally:
        lock.release()


def _other_code(base: Path, ledger: SweepLedger) -> int:
    """How many done runs carry a code id other than this process's (:func:`_run_code_ids`;
    the report and ``pilco status`` say more)."""
    return sum(
        any(c != __code_id__ for c in _run_code_ids(base / r.id))
        for r in ledger.runs
        if r.state == "done"
    )


def _sweep(
    path: Path,
    ledger: SweepLedger,
    workers: int | None,
    scheduler: str | None,
    retries: int,
    progress: Console,
) -> SweepLedger:
    """Steps 2-5 of :func:`sweep`, holding the sweep directory's lock."""
    base = path.resolve()
    # 2) what is left
    todo = [r for r in ledger.runs if r.state != "done"]
    for r in todo:
        r.state, r.error, r.rc = "pending", None, None
    save_sweep(path, ledger)
    by_id = {r.id: r for r in ledger.runs}

    def line(text: str) -> None:
        progress.print(f"{timestamp()} sweep {path}: {text}", highlight=False, soft_wrap=True)

    skipped = len(ledger.runs) - len(todo)
    line(
        f"{len(ledger.runs)} run(s), {skipped} done already, {len(todo)} to run; "
        + progress_text(ledger)
    )
    if todo and (other := _other_code(base, ledger)):
        line(
            f"note: {other} of the {skipped} done run(s) were made by other code than this "
            f"pilco's ({__code_id__}), which makes the rest; `pilco sweep-report {arg(path)}` "
            "names them"
        )
    if todo:
        # 3) the cluster and the tasks
        events: queue.Queue = queue.Queue()
        with _client(workers, scheduler) as client:
            client.subscribe_topic(EVENTS, lambda event: events.put(("started", event[1])))
            futures = {}
            for r in todo:
                fut = client.submit(
                    run_task,
                    str(base),
                    r.id,
                    r.seed,
                    point_items(r.point),
                    __code_id__,
                    key=f"pilco-run-{r.id}-{os.getpid()}-{time.time_ns()}",
                    pure=False,
                    retries=retries,
                )
                fut.add_done_callback(lambda f, rid=r.id: events.put(("ended", (rid, f))))
                futures[r.id] = fut
            left, seen = set(futures), set()
            # 4) events
            try:
                while left:
                    kind, payload = events.get()
                    if kind == "started":
                        rec = by_id.get(payload.get("id"))
                        if rec is None or rec.id not in left:
                            continue
                        rec.state, rec.started = "running", payload.get("started", now())
                        rec.attempts += 1
                        seen.add(rec.id)
                        what = f"{rec.id} started (attempt {rec.attempts})"
                    else:
                        rid, fut = payload
                        if rid not in left:
                            continue
                        left.discard(rid)
                        rec = by_id[rid]
                        rec.finished = now()
                        if rid not in seen:  # its start event came late (or never)
                            rec.attempts += 1
                            rec.started = rec.started or rec.finished
                        try:
                            res = fut.result()
                        except Exception as e:  # a crash after the retries, a killed worker
                            rec.state, rec.error = "failed", f"{type(e).__name__}: {e}"
                        else:
                            rec.state, rec.error = res["state"], res["error"]
                            rec.wall_s, rec.figures = res["wall_s"], res["figures"]
                            rec.rc = res["rc"]
                        what = f"{rid} {rec.state}" + (f": {rec.error}" if rec.error else "")
                    save_sweep(path, ledger)
                    line(f"{what}; {progress_text(ledger)}")
            except BaseException:
                with suppress(Exception):
                    for r in ledger.runs:
                        if r.state == "running":
                            r.state = "pending"
                    save_sweep(path, ledger)
                raise
    # 5) the table
    for text in point_table(ledger):
        typer.echo(text)
    failed = [r for r in ledger.runs if r.state == "failed"]
    if failed:
        raise UserError(
            f"{len(failed)} of {len(ledger.runs)} run(s) failed, the first {failed[0].id}: "
            f"{failed[0].error} (its output: {path / (failed[0].id + '.log')}); fix the cause "
            f"and `pilco sweep {arg(path)}` runs them again"
        )
    typer.echo(f"{path}: all {len(ledger.runs)} run(s) done; `pilco sweep-report {arg(path)}`")
    return ledger
