"""How much J each policy optimiser gets out of its evaluations (issue 19).

Problems (``--problem``):

* ``synthetic``: the cart-pole-sized problem of the peer timings, rebuilt from its
  description. State ``[x, v, w, theta]`` (4-D, no angle augmentation: the policy and the GP
  see the raw state), one control ``u`` in [-1, 1]. The map (dt = 0.1, semi-implicit Euler)::

      a_x     = 10 u - 0.1 v
      a_theta = (9.81 sin theta - a_x cos theta) / 0.5 - 0.1 w
      v' = v + dt a_x,  x' = x + dt v',  w' = w + dt a_theta,  theta' = theta + dt w'

  (a cart and an inverted pole of length 0.5 whose theta = 0 is upright and unstable). The GP
  (:func:`core.gp.fit`, no restarts) is trained on n = 250 transitions from states
  ``~ N(0, diag(1, 2², 3², 1.5²))`` and controls ``~ U[-1, 1]`` (seed 0), targets the state
  change plus N(0, 0.01²) noise. Saturating cost ``1 - exp(-½ xᵀ W x)``, ``W = diag(1, .1,
  .1, 1)``, target 0; x0 ~ N(0, 0.01 I); H = 40; an RBF policy of 50 basis functions (254
  parameters), moment matching.
* ``cartpole``: the GP models of a real cart-pole run (``--run DIR`` made by ``pilco run
  configs/cartpole.toml``; ``--iterations`` picks iter-III/model.npz, default 1 3 6), with
  the run's own J (its config: cost, H, ``optimizer.init_std_scale``) built as ``pilco
  optimize`` builds it (:func:`pilco_cli.build.policy_problem`).

Starts: ``--starts`` seeded initial policies (seeds 0..S-1) per problem, from ``--init``:
``ours`` (:func:`core.policy.init_rbf_policy` as ``pilco`` does: centres from the augmented
initial state distribution, targets 0.1 N(0, 1), log length scales 0 for ``synthetic`` and
``policy.init_log_lengthscales`` for ``cartpole``), ``peer`` (nrontsis/PILCO's
RbfController: centres N(0, I), targets 0.1 N(0, 1), length scales 1) or, for ``cartpole``
from its iteration 2, ``warm``: the run's policy of the previous iteration, as ``pilco
optimize`` starts (the same start for every seed: use ``--starts 1``). ``--policy-sn2`` sets
the policy's regularising noise (ours 1e-4). ``--squash`` chooses ``reference`` ((9 sin y +
sin 3y)/8, ours) or ``sine`` (u_max sin y, nrontsis/PILCO's).

Optimisers (``--optimizers``, each with the budget of ``--line-searches``' largest value as
line searches and 30 evaluations per line search):

* ``lbfgsb``: scipy L-BFGS-B with the settings ``pilco optimize`` uses (memory 10, ftol
  ``1e-8``, gtol 1e-10, the RBF length scales bounded to [0.05, 10] unless ``--bounds off``);
* ``lbfgsb-mK``: the same with memory (maxcor) K, e.g. ``lbfgsb-m3``, ``lbfgsb-m50``;
* ``lbfgsb-tight``: ftol 1e-15 (never stops on the relative decrease);
* ``scipy-cg``: scipy's CG (gtol 1e-8; no bounds);
* ``minimize-cg``: :func:`core.minimize.minimize_cg` (no bounds);
* ``minimize-bfgs``: the same line search with BFGS directions (``directions="bfgs"``, the
  method the MATLAB reference's PILCO runs; no bounds).
* ``minimize-bfgs-warm`` (``--problem cartpole --init warm`` only): ``minimize-bfgs`` from the
  inverse Hessian its own optimisation of the previous iteration ended with, as ``pilco
  optimize`` does with ``optimizer.warm_curvature = true``. The chain starts at iteration 1
  (``ours`` start of seed 0, the identity) and runs through every iteration up to the largest
  of ``--iterations``, each from the run's policy of the iteration before (the same warm
  start as the other optimisers) and the previous link's inverse Hessian; the rows show the
  listed iterations.

Every evaluation is timed and traced; "J after k line searches" is the lowest J evaluated
until the end of the k-th iteration (an optimiser that stopped earlier keeps its final J),
"J after E evaluations" the lowest of the first E. Tables: per optimiser, the median (and
min-max) over the starts of J at each mark, the evaluations used, the wall time of the whole
optimisation (the evaluations take all but a fraction of it). Run (one
core)::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/optimizer.py --starts 3 \\
        --line-searches 25 50 --optimizers lbfgsb minimize-cg
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from core.cost import SaturatingCost
from core.dataset import InputMap
from core.gp import GPBlock, fit
from core.learn import PolicyProblem, augmented_gaussian, policy_bounds
from core.minimize import minimize_cg
from core.policy import RBFPolicy, init_rbf_policy
from core.squash import SineSquash

DT = 0.1
OPTIMIZERS = (
    "lbfgsb",
    "lbfgsb-m3",
    "lbfgsb-m50",
    "lbfgsb-tight",
    "scipy-cg",
    "minimize-cg",
    "minimize-bfgs",
)
#: Chained over a run's iterations (``--problem cartpole --init warm``), not in the default list.
WARM_CURVATURE = "minimize-bfgs-warm"


def cartpole_like_step(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """The synthetic map (module docstring): states (N, 4) and controls (N, 1) -> next states."""
    x, v, w, th = X.T
    u = U[:, 0]
    ax = 10.0 * u - 0.1 * v
    ath = (9.81 * np.sin(th) - ax * np.cos(th)) / 0.5 - 0.1 * w
    v1 = v + DT * ax
    w1 = w + DT * ath
    return np.stack([x + DT * v1, v1, w1, th + DT * w1], axis=1)


@dataclass(frozen=True)
class Case:
    """One problem to optimise on: the problem, and how start policies are made."""

    name: str
    problem: PolicyProblem
    n_basis: int
    log_ell: np.ndarray
    start_scale: float = 1.0  # init_std_scale of the problem: ours draws centres unscaled
    warm: RBFPolicy | None = None  # the run's policy of the previous iteration (cart-pole)


def synthetic_case(n: int = 250) -> Case:
    """The synthetic cart-pole-sized problem (module docstring)."""
    rng = np.random.default_rng(0)
    X = rng.standard_normal((n, 4)) * np.array([1.0, 2.0, 3.0, 1.5])
    U = rng.uniform(-1.0, 1.0, (n, 1))
    Y = cartpole_like_step(X, U) - X + 0.01 * rng.standard_normal((n, 4))
    gp, _ = fit(np.hstack([X, U]), Y, rng=rng, restarts=0)
    imap = InputMap(4, 1, ())
    cost = SaturatingCost(np.diag([1.0, 0.1, 0.1, 1.0]), np.zeros(4))
    problem = PolicyProblem(
        np.ones(1), GPBlock(gp, "moment_matching"), cost, imap, np.zeros(4), 0.01 * np.eye(4), 40
    )
    return Case(f"synthetic (n = {gp.n})", problem, 50, np.zeros(4))


def cartpole_cases(run: Path, iterations: list[int]) -> list[Case]:
    """The run's models of ``iterations`` with J as ``pilco optimize`` builds it."""
    from pilco_cli.artifacts import load_model, load_policy
    from pilco_cli.build import policy_problem
    from pilco_cli.rundir import RunDir
    from pilco_cli.systems import build_system

    rd = RunDir.open(run)
    config = rd.load_config()
    system = build_system(config)
    pc = config.policy
    cases = []
    for it in iterations:
        gp = load_model(rd.iter_dir(it) / "model.npz")
        problem = policy_problem(config, system, gp, std_scale=config.optimizer.init_std_scale)
        D = problem.imap.D_aug
        log_ell = (
            np.zeros(D)
            if pc.init_log_lengthscales is None
            else np.array(pc.init_log_lengthscales, float)
        )
        name = f"cart-pole iter {it} (n = {gp.n})"
        prev = rd.iter_dir(it - 1) / "policy.npz"
        warm = load_policy(prev)[0] if it > 1 and prev.is_file() else None
        scale = config.optimizer.init_std_scale
        cases.append(Case(name, problem, pc.n_basis, log_ell, scale, warm))
    return cases


def start_policy(case: Case, seed: int, init: str, sn2: float) -> RBFPolicy:
    """Start ``seed`` of ``case``: ``ours``, ``peer`` or ``warm`` (module docstring)."""
    rng = np.random.default_rng(seed)
    pr = case.problem
    F = pr.u_max.size
    if init == "warm":
        if case.warm is None:
            raise SystemExit(f"--init warm: {case.name} has no policy of the previous iteration")
        w = case.warm
        return RBFPolicy(w.centres, w.targets, w.log_ell, sn2=sn2)
    if init == "ours":  # as pilco_cli.build.initial_policy: the trials' own x0 distribution
        Sigma0 = pr.Sigma0 / case.start_scale**2
        p = init_rbf_policy(
            rng, *augmented_gaussian(pr.mu0, Sigma0, pr.imap), case.n_basis, F, case.log_ell
        )
        return RBFPolicy(p.centres, p.targets, p.log_ell, sn2=sn2)
    D = pr.imap.D_aug
    centres = rng.standard_normal((case.n_basis, D))
    targets = 0.1 * rng.standard_normal((case.n_basis, F))
    return RBFPolicy(centres, targets, np.zeros(D), sn2=sn2)


@dataclass
class Trace:
    """Every evaluation's J and time, and the evaluation count at the end of each iteration."""

    J: list[float]
    seconds: list[float]
    ends: list[int]
    wall: float = 0.0  # the whole optimisation, the optimiser's own work included
    Hinv: np.ndarray | None = None  # minimize-bfgs: the inverse Hessian at its end

    def best_after_evals(self, E: int) -> float:
        return min(self.J[:E])

    def best_after_searches(self, k: int) -> float:
        E = self.ends[k - 1] if k <= len(self.ends) else len(self.J)
        return min(self.J[:E])

    def seconds_after_searches(self, k: int) -> float:
        E = self.ends[k - 1] if k <= len(self.ends) else len(self.J)
        return float(sum(self.seconds[:E]))


def run_optimizer(
    name: str, problem: PolicyProblem, policy, searches: int, bounds: bool, Hinv0=None
) -> Trace:
    """One optimisation of J from ``policy`` with ``searches`` line searches at most, timed
    (``Hinv0``: the inverse Hessian ``minimize-bfgs`` starts from, None: the identity)."""
    t0 = time.perf_counter()
    tr = _optimise(name, problem, policy, searches, bounds, Hinv0)
    tr.wall = time.perf_counter() - t0
    return tr


def _optimise(
    name: str, problem: PolicyProblem, policy, searches: int, bounds: bool, Hinv0
) -> Trace:
    tr = Trace([], [], [])
    if Hinv0 is not None and name != "minimize-bfgs":
        raise ValueError(f"a start inverse Hessian is for minimize-bfgs, not {name}")

    def fun(p):
        t0 = time.perf_counter()
        with np.errstate(all="ignore"):  # a far step overflows: J = 1e10 below, quietly
            pred = problem.predict(policy.with_params(p), grad=True)
        J, g = float(pred.J), pred.dJdp
        if not np.isfinite(J) or not np.all(np.isfinite(g)):
            J, g = 1e10, np.zeros_like(p)
        tr.J.append(J)
        tr.seconds.append(time.perf_counter() - t0)
        return J, g

    p0 = policy.params
    max_evals = 30 * searches
    if name in ("minimize-cg", "minimize-bfgs"):
        res = minimize_cg(
            fun,
            p0,
            searches,
            max_evals=max_evals,
            callback=lambda k, n, f: tr.ends.append(n),
            directions=name.split("-")[1],
            Hinv0=Hinv0,
        )
        tr.Hinv = res.Hinv
        return tr
    if name == "scipy-cg":
        options = {"maxiter": searches, "gtol": 1e-8}
        minimize(
            fun,
            p0,
            jac=True,
            method="CG",
            options=options,
            callback=lambda xk: tr.ends.append(len(tr.J)),
        )
        return tr
    maxcor, ftol = 10, 1e-8
    if name.startswith("lbfgsb-m"):
        maxcor = int(name[len("lbfgsb-m") :])
    elif name == "lbfgsb-tight":
        ftol = 1e-15
    elif name != "lbfgsb":
        known = ", ".join(OPTIMIZERS)
        raise SystemExit(f"unknown optimiser {name!r}; known: {known}, lbfgsb-mK, {WARM_CURVATURE}")
    b = policy_bounds(policy, (0.05, 10.0)) if bounds else None
    if b is not None:
        p0 = np.clip(p0, b[:, 0], b[:, 1])
    options = {
        "maxiter": searches,
        "maxfun": max_evals,
        "ftol": ftol,
        "gtol": 1e-10,
        "maxcor": maxcor,
    }
    minimize(
        fun,
        p0,
        jac=True,
        method="L-BFGS-B",
        bounds=b,
        options=options,
        callback=lambda xk: tr.ends.append(len(tr.J)),
    )
    return tr


def curvature_chain(cases: dict[int, Case], upto: int, searches: int, sn2: float):
    """The ``minimize-bfgs-warm`` chain (module docstring): yields (iteration, trace) for
    iterations 1..``upto``, each optimisation starting from the previous one's inverse Hessian
    (iteration 1 from the ``ours`` start of seed 0 and the identity)."""
    Hinv = None
    for it in range(1, upto + 1):
        case = cases[it]
        policy = start_policy(case, 0, "ours" if it == 1 else "warm", sn2)
        tr = run_optimizer("minimize-bfgs", case.problem, policy, searches, False, Hinv)
        Hinv = tr.Hinv
        yield it, tr


def _med(values: list[float]) -> str:
    return f"{statistics.median(values):7.3f} [{min(values):.2f}-{max(values):.2f}]"


def main() -> None:
    """Steps: 1) the problems; 2) per problem, optimiser and start, one traced optimisation;
    3) the tables."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problem", choices=("synthetic", "cartpole"), default="synthetic")
    ap.add_argument("--run", type=Path, help="a cart-pole run directory (--problem cartpole)")
    ap.add_argument("--iterations", type=int, nargs="+", default=[1, 3, 6])
    ap.add_argument("--starts", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--optimizers", nargs="+", default=list(OPTIMIZERS))
    ap.add_argument("--line-searches", type=int, nargs="+", default=[25, 50, 100, 150])
    ap.add_argument("--evals", type=int, nargs="+", default=[50, 86, 150, 300])
    ap.add_argument("--squash", choices=("reference", "sine"), default="reference")
    ap.add_argument("--bounds", choices=("on", "off"), default="on")
    ap.add_argument("--init", choices=("ours", "peer", "warm"), default="ours")
    ap.add_argument("--policy-sn2", type=float, default=1e-4)
    args = ap.parse_args()

    # 1) problems
    t0 = time.perf_counter()
    if args.problem == "synthetic":
        cases = [synthetic_case()]
    else:
        if args.run is None:
            raise SystemExit("--problem cartpole needs --run DIR (a `pilco run` of the cart-pole)")
        cases = cartpole_cases(args.run, args.iterations)

    def squashed(cases: list[Case]) -> list[Case]:
        if args.squash == "reference":
            return cases
        return [
            replace(c, problem=replace(c.problem, squash=SineSquash(c.problem.u_max)))
            for c in cases
        ]

    cases = squashed(cases)
    searches = max(args.line_searches)
    print(
        f"problems built in {time.perf_counter() - t0:.1f} s; starts {args.first_seed}.."
        f"{args.first_seed + args.starts - 1} ({args.init} init, policy sn2 {args.policy_sn2:g}), "
        f"squash {args.squash}, length-scale bounds {args.bounds} (L-BFGS-B only), at most "
        f"{searches} line searches and {30 * searches} evaluations"
    )
    chain = {}  # minimize-bfgs-warm: iteration -> its trace (one start: the warm start)
    if WARM_CURVATURE in args.optimizers:
        if args.problem != "cartpole" or args.init != "warm" or args.starts != 1:
            raise SystemExit(f"{WARM_CURVATURE} needs --problem cartpole --init warm --starts 1")
        upto = max(args.iterations)
        extra = [it for it in range(1, upto + 1) if it not in args.iterations]
        every = dict(zip(args.iterations, cases, strict=True))
        every.update(zip(extra, squashed(cartpole_cases(args.run, extra)), strict=True))
        for it, tr in curvature_chain(every, upto, searches, args.policy_sn2):
            chain[it] = tr
            print(
                f"  {WARM_CURVATURE} chain, iteration {it}: J {tr.J[0]:.4g} -> {min(tr.J):.4g} "
                f"in {len(tr.J)} evaluations, {tr.wall:.1f} s",
                flush=True,
            )
    seeds = range(args.first_seed, args.first_seed + args.starts)
    for i, case in enumerate(cases):
        # 2) the optimisations
        results: dict[str, list[Trace]] = {}
        J0 = []
        for name in args.optimizers:
            results[name] = []
            if name == WARM_CURVATURE:
                results[name].append(chain[args.iterations[i]])
                if name == args.optimizers[0]:
                    J0.append(chain[args.iterations[i]].J[0])
                continue
            for seed in seeds:
                policy = start_policy(case, seed, args.init, args.policy_sn2)
                tr = run_optimizer(name, case.problem, policy, searches, args.bounds == "on")
                results[name].append(tr)
                print(
                    f"  {case.name}, {name}, start {seed}: J {tr.J[0]:.4g} -> {min(tr.J):.4g} in "
                    f"{len(tr.J)} evaluations, {len(tr.ends)} iterations, {tr.wall:.1f} s",
                    flush=True,
                )
                if name == args.optimizers[0]:
                    J0.append(tr.J[0])
        # 3) tables
        print(f"\n## {case.name}: J0 median {_med(J0)} over {args.starts} starts")
        print(
            "median [min-max] over the starts of the lowest J evaluated (LS: line searches, "
            "ev: evaluations; *: some start had stopped before, its final J counts)"
        )
        head = "| optimiser | " + " | ".join(f"J @ {k} LS" for k in args.line_searches)
        head += " | " + " | ".join(f"J @ {e} ev" for e in args.evals) + " | evals | wall s |"
        print(head)
        print("|" + "---|" * (3 + len(args.line_searches) + len(args.evals)))
        for name, trs in results.items():
            row = [_med([t.best_after_searches(k) for t in trs]) for k in args.line_searches]
            for e in args.evals:  # * : some start stopped before e evaluations (its final J)
                star = "*" if any(len(t.J) < e for t in trs) else ""
                row.append(_med([t.best_after_evals(e) for t in trs]) + star)
            n = statistics.median(len(t.J) for t in trs)
            wall = statistics.median(t.wall for t in trs)
            print(f"| {name} | " + " | ".join(row) + f" | {n:.0f} | {wall:.1f} |")
        print("\nevaluations used to reach each line-search mark (median)")
        for name, trs in results.items():
            marks = []
            for k in args.line_searches:
                ev = [t.ends[k - 1] if k <= len(t.ends) else len(t.J) for t in trs]
                marks.append(f"{k} LS: {statistics.median(ev):.0f}")
            print(f"  {name}: " + ", ".join(marks))


if __name__ == "__main__":
    main()
