"""How the particle J's autodiff gradient behaves with the horizon, on a run's own model.

For one iteration of a run (its GP model, the previous iteration's policy, the optimiser's
start distribution) and for H = 2 .. the run's horizon: the particle J, the norm of its
autodiff gradient dJ/dθ, the gradient's derivative along a fixed random unit direction v,
and the central differences (J(θ + h v) - J(θ - h v)) / 2h at h = 1e-3, 1e-5 and 1e-7 --
once with the particles left free (MC-PILCO) and once with the cloud refitted after every
step (``model.particle_refit``, DeepPILCO's moment matching), each with the random numbers
its optimize stage draws (the same z0 and eps; the refit's normals after them). Where the
autodiff value and the differences at every h agree, J is smooth at those scales; where the
gradient's norm grows geometrically with H and the differences depend on h, the particle
trajectories are chaotic and the pathwise gradient says nothing about J's slope at the scale
a line search steps on.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/particle_gradient.py RUN
--iteration I``
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from pilco_cli.artifacts import load_model, load_policy
from pilco_cli.build import particle_numbers, policy_problem, require_deep
from pilco_cli.rundir import RunDir
from pilco_cli.systems import build_system

STEPS = (1e-3, 1e-5, 1e-7)


def rows(problem, policy, v: np.ndarray, horizons) -> list[tuple]:
    """(H, J, |dJ/dθ|, dJ/dθ · v, [central differences at STEPS]) for each H.

    The problem is cut to its first H steps (its random numbers too)."""
    p = np.asarray(policy.params, dtype=float)
    n = problem.numbers
    out = []
    for H in horizons:
        cut = dataclasses.replace(n, eps=n.eps[:H], refit=None if n.refit is None else n.refit[:H])
        prob = dataclasses.replace(problem, H=H, numbers=cut)
        pred = prob.predict(policy, grad=True)

        def J(q, prob=prob):
            return prob.predict(policy.with_params(q)).J

        fd = [(J(p + h * v) - J(p - h * v)) / (2 * h) for h in STEPS]
        out.append((H, pred.J, float(np.linalg.norm(pred.dJdp)), float(pred.dJdp @ v), fd))
    return out


def main() -> None:
    """Print the two tables (free particles, refitted cloud)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--iteration", type=int, required=True, help="2 or later")
    parser.add_argument("--horizons", type=int, nargs="+", default=[2, 5, 10, 15, 20, 30, 40])
    parser.add_argument("--seed", type=int, default=0, help="seed of the direction v")
    args = parser.parse_args()
    require_deep("particle_gradient.py", "the particle J")

    rd = RunDir.open(args.run)
    config = rd.load_config()
    system = build_system(config, source=str(rd.config_path))
    it = args.iteration
    gp = load_model(rd.iter_dir(it) / "model.npz")
    policy, _ = load_policy(rd.iter_dir(it - 1) / "policy.npz")
    scale = config.optimizer.init_std_scale
    problems = {}
    for label, refit in (("free particles (MC-PILCO)", False), ("refitted cloud", True)):
        # the optimize stage's own problem of each kind: its numbers from its generator
        model = config.model.model_copy(
            update={"propagation": "particles", "particle_refit": refit}
        )
        cfg = config.model_copy(update={"model": model})
        numbers = particle_numbers(cfg, system, rd.rng("optimize", it))
        problems[label] = policy_problem(cfg, system, gp, numbers=numbers, std_scale=scale)
    rng = np.random.default_rng(args.seed)
    v = rng.standard_normal(policy.n_params)
    v /= np.linalg.norm(v)
    horizons = [H for H in args.horizons if H <= config.system.steps]
    print(
        f"{args.run} iteration {it}: GP of n = {gp.X.shape[0]} points, "
        f"P = {config.model.particles} particles, policy of iteration {it - 1} "
        f"({policy.n_params} parameters), x0 of {scale:g} x init_std"
    )
    for label, prob in problems.items():
        print(f"\n{label}")
        print(
            f"{'H':>3} {'J':>10} {'|dJ/dθ|':>10} {'dJ/dθ·v':>11} "
            + " ".join(f"{'FD h=' + format(h, 'g'):>11}" for h in STEPS)
        )
        for H, J, g, gv, fd in rows(prob, policy, v, horizons):
            print(f"{H:3d} {J:10.4f} {g:10.3g} {gv:11.4g} " + " ".join(f"{f:11.4g}" for f in fd))


if __name__ == "__main__":
    main()
