"""DeepPILCO's policy optimisation on a run's own data: does what it finds hold up?

For one iteration I of a run (of any model kind):

1) train the dropout network of the run's ``[bnn]`` settings (with ``--set`` and each
   setting's own values) on the training set of iteration I (every trial but the policy
   trials of iteration I and later, as ``pilco fit`` chooses), its generator seeded by
   ``--seed``, as the fit stage trains it (``pilco_cli.deepmodel.train_configured``);
2) optimise the policy the run started iteration I from (``iter-(I-1)/policy.npz``, or
   ``--start FILE``) with :func:`core.deep.adam_policy` as ``pilco optimize`` does: one
   fixed draw of ``bnn.particles`` masks and particles, or with ``bnn.resample`` each
   Adam step on its own draw (the ``rng("optimize")`` of the stage replaced by ``--seed``);
3) print, per setting: J0 and J on the optimisation's own draw; the mean, lowest and
   highest J over ``--fresh`` draws of masks and particles the optimisation never saw
   (how much of its J is the policy fitting its own draw); and the cost of ``--trials``
   trials of the policy on the system (simulated, each from its own seeded start), the
   start policy's first.

A setting is ``NAME=KEY=VALUE[,KEY=VALUE...]`` (config keys, as ``--set``), e.g.
``const=bnn.resample=true`` and ``cosine=bnn.resample=true,bnn.policy_lr_decay=cosine``.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bnn_policy.py RUN --iteration I \\
        --set bnn.particles=100 --setting NAME=KEY=V,... [--setting ...]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from core.dataset import augment, training_data
from core.rollout import policy_controller, run_trial
from pilco_cli.artifacts import load_policy, save_bnn
from pilco_cli.build import build_cost, require_deep
from pilco_cli.config import load_config
from pilco_cli.rundir import RunDir
from pilco_cli.stages.fit import training_trials
from pilco_cli.stages.optimize import _check_settings
from pilco_cli.systems import build_system
from pilco_cli.trials import read_trial


def system_costs(config, system, policy, seeds) -> list[float]:
    """The summed immediate cost of one trial of ``policy`` on ``system`` per seed."""
    cost = build_cost(config, system)
    out = []
    for seed in seeds:
        controller = policy_controller(policy, system.u_max, system.angle_indices)
        states, _ = run_trial(system, controller, config.system.steps, np.random.default_rng(seed))
        out.append(float(np.sum(cost.evaluate(augment(states[1:], system.angle_indices)))))
    return out


def evaluate(
    run: Path, iteration: int, sets, start: Path | None, seed: int, fresh: int, trials: int
):
    """One row per setting of ``sets`` ((name, overrides) pairs): see the module docstring.

    Returns
    -------
    list of dict
        ``name``, ``J0``, ``J``, ``fresh`` (list of J), ``system`` (list of trial costs),
        ``system_start`` (the start policy's), ``seconds`` (the optimisation's).
    """
    require_deep(str(run), "benchmarks/bnn_policy.py")
    from core.deep import adam_policy
    from pilco_cli.deepmodel import bnn_problems, train_configured

    rd = RunDir.open(run)
    records = training_trials(rd.ledger, iteration)
    pairs = [(t.states, t.controls) for t in (read_trial(rd.path / r.file) for r in records)]
    start = start or rd.iter_dir(iteration - 1) / "policy.npz"
    policy0 = load_policy(start)[0]
    seeds = range(seed, seed + trials)
    start_costs = None  # the start policy's trials: the same for every setting
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, overrides in sets:
            config = load_config(rd.config_path, ["model.kind=bnn", *overrides])
            system = build_system(config)
            names = tuple(range(len(system.state_names)))
            X, Y = training_data(pairs, system.angle_indices, names)
            _, net, info = train_configured(X, Y, config, np.random.default_rng(seed))
            path = Path(tmp) / f"{name}.npz"
            save_bnn(
                path,
                net,
                X,
                Y,
                info.curve,
                input_names=[f"x{i}" for i in range(X.shape[1])],
                output_names=list(system.state_names),
                extra={},
            )
            problem, plan, _, resample = bnn_problems(
                config, system, path, np.random.default_rng(seed)
            )
            bc = config.bnn
            if start_costs is None:
                start_costs = system_costs(config, system, policy0, seeds)
            t0 = time.perf_counter()
            policy, res = adam_policy(
                plan,
                policy0,
                steps=bc.policy_steps,
                learning_rate=bc.policy_learning_rate,
                lengthscale_range=_check_settings(rd, config),  # the stage's bounds
                resample=resample,
                decay=bc.policy_lr_decay,
            )
            seconds = time.perf_counter() - t0
            draws = [
                bnn_problems(config, system, path, np.random.default_rng(10_000 + seed + i))[0]
                for i in range(fresh)
            ]
            rows.append(
                {
                    "name": name,
                    "J0": res.J0,
                    "J": res.J,
                    "fresh": [float(d.predict(policy).J) for d in draws],
                    "system": system_costs(config, system, policy, seeds),
                    "system_start": start_costs,
                    "n": X.shape[0],
                    "seconds": seconds,
                }
            )
    return rows


def parse_setting(text: str) -> tuple[str, list[str]]:
    """``NAME=KEY=V,KEY=V`` -> (NAME, [KEY=V, ...]); ``NAME`` alone: no overrides."""
    name, _, rest = text.partition("=")
    if not name:
        raise argparse.ArgumentTypeError(f"setting {text!r}: NAME=KEY=VALUE[,KEY=VALUE...]")
    overrides = []
    for item in filter(None, rest.split(",")):
        if "=" not in item:
            raise argparse.ArgumentTypeError(f"setting {text!r}: {item!r} is not KEY=VALUE")
        overrides.append(item)
    return name, overrides


def main(argv: list[str] | None = None) -> None:
    """Print one line per setting."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--iteration", type=int, required=True, help="2 or later")
    ap.add_argument("--start", type=Path, default=None, help="policy.npz to start from")
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE for every setting")
    ap.add_argument("--setting", action="append", type=parse_setting, default=[])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fresh", type=int, default=5, help="fresh draws to score the policy on")
    ap.add_argument("--trials", type=int, default=3, help="trials on the system")
    args = ap.parse_args(argv)
    if args.iteration < 2 and args.start is None:
        ap.error("--iteration 1 has no policy to start from: give --start")
    sets = [(n, [*args.set, *o]) for n, o in (args.setting or [("config", [])])]
    rows = evaluate(args.run, args.iteration, sets, args.start, args.seed, args.fresh, args.trials)
    print(f"{args.run}, iteration {args.iteration}: n = {rows[0]['n']} training pairs")
    print(f"start policy on the system: {np.round(rows[0]['system_start'], 2).tolist()}")
    head = f"{'setting':<16} {'J0':>7} {'J':>7}  fresh draws: mean [min, max]   system trials"
    print(head)
    for r in rows:
        f = np.asarray(r["fresh"])
        print(
            f"{r['name']:<16} {r['J0']:7.2f} {r['J']:7.2f}  {f.mean():7.2f} "
            f"[{f.min():.2f}, {f.max():.2f}]   {np.round(r['system'], 2).tolist()} "
            f"({r['seconds']:.0f} s)"
        )


if __name__ == "__main__":
    main()
