"""``pilco init``: create a run directory with the validated config snapshot and the ledger."""

from __future__ import annotations

from pathlib import Path

import typer

from pilco_cli import __code_id__
from pilco_cli.config import Config, config_hash, config_values_hash, load_config, to_toml
from pilco_cli.errors import UserError
from pilco_cli.rundir import (
    Ledger,
    RunDir,
    StageRecord,
    atomic_write_text,
    now,
    package_versions,
    snapshot_matches,
)
from pilco_cli.systems import build_system

__all__ = ["default_run_path", "init_run"]


def default_run_path(config_path: Path) -> Path:
    """The default run directory of a config: ``runs/<config stem>`` under the current one."""
    return Path("runs") / config_path.stem


def init_run(
    config_path: Path,
    *,
    run: Path | None = None,
    seed: int | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    force: bool = False,
) -> RunDir:
    """Create (or confirm) the run directory of a config.

    Steps
    -----
    1. Load and validate the config, with ``--set`` items and ``--seed`` (= ``run.seed``).
    2. Build the system once, which checks the config against it.
    3. Compare with an existing run: same config → nothing to do; different → refuse unless
       ``force`` (which deletes the old run's artifacts). The same config: the same hash, or
       (where this version of pilco has other defaults than the one that made the run) an
       unedited snapshot whose values are the config's (:func:`_same_as_snapshot`).
    4. Write config.toml (the validated snapshot), then run.json (its presence marks a run)
       with the config's hash and the snapshot's values hash.

    Raises
    ------
    UserError
        For an invalid config, or an existing run directory with a different config.
    """
    # 1) config
    overrides = [*overrides, *([f"run.seed={seed}"] if seed is not None else [])]
    config = load_config(config_path, overrides)
    digest = config_hash(config)
    # 2) system
    build_system(config, source=str(config_path))
    # 3) existing directory
    rd = RunDir(run if run is not None else default_run_path(config_path))
    if rd.ledger_path.exists() and not force:
        old = rd.load_ledger()
        if old.config_hash == digest or _same_as_snapshot(rd, old, config):
            typer.echo(f"{rd.path} is already initialised with this config: nothing to do")
            rd.ledger = old
            return rd
        raise UserError(
            f"{rd.path} already holds a run with a different config (sha256 "
            f"{old.config_hash[:12]} there, {digest[:12]} now); pick another --run, or add "
            "--force to delete that run's trials and results and start again"
        )
    if force:
        removed = rd.clear()
        if removed:
            typer.echo(f"--force: removed {', '.join(removed)} from {rd.path}")
    elif rd.path.exists() and not _empty_or_interrupted_init(rd):
        raise UserError(
            f"{rd.path} exists and is not a pilco run directory (no run.json); pick another "
            "--run, or add --force to initialise it anyway"
        )
    # 4) snapshot, then ledger
    header = (
        f"Validated config snapshot written by `pilco init` from {config_path}.\n"
        f"sha256 of the validated config: {digest}\n"
        "Every stage of the run reads this file; edit the source config and re-init instead."
    )
    atomic_write_text(rd.config_path, to_toml(config, header))
    values = config_values_hash(load_config(rd.config_path))
    t = now()
    rd.ledger = Ledger(
        created=t,
        config_source=str(config_path),
        config_hash=digest,
        config_values_hash=values,
        seed=config.run.seed,
        versions=package_versions(),
        stages={
            "init": StageRecord(state="done", started=t, finished=t, code=__code_id__),
            "collect": StageRecord(),
        },
    )
    rd.save_ledger()
    typer.echo(f"initialised {rd.path} from {config_path} (seed {config.run.seed})")
    return rd


def _same_as_snapshot(rd: RunDir, ledger: Ledger, config: Config) -> bool:
    """Whether the run's unedited config snapshot has every value of ``config``.

    Only for runs that recorded their snapshot's values hash (``snapshot_matches`` can then
    tell an unedited snapshot from an edited one whatever the defaults); a snapshot that is
    missing or invalid is not the same config.
    """
    if ledger.config_values_hash is None:
        return False
    try:
        snapshot = load_config(rd.config_path)
    except UserError:
        return False
    return snapshot_matches(snapshot, ledger) and snapshot.model_dump() == config.model_dump()


def _empty_or_interrupted_init(rd: RunDir) -> bool:
    """True for an empty directory, or one an ``init`` killed before writing run.json left:
    nothing but its config snapshot and temporary files (which this init then replaces)."""
    if not rd.path.is_dir():
        return False
    return all(
        p.name == RunDir.CONFIG or (p.name.startswith(".") and p.name.endswith(".tmp"))
        for p in rd.path.iterdir()
    )
