"""Memory: each stage's peak estimated from its sizes, the memory available, and the check.

Every stage that allocates by size (``fit``, ``optimize``, ``collect``, ``import``; ``run``
per stage) calls :func:`check_memory` with its :class:`Estimate` before it writes anything: an
estimate above the memory available ends the command with one ``error:`` naming the estimate,
the sizes it came from, what is available and how to proceed (a smaller setting, or
``--max-memory SIZE`` / ``--max-memory none``).

The estimates
-------------
The formulas below count the float64 arrays (8 bytes an entry) the stage holds at its peak,
from the arrays :mod:`core.gp`, :mod:`core.kernels`, :mod:`core.policy`, :mod:`core.chain`
and the stages actually allocate, plus :data:`OVERHEAD` for the stage's Python objects. They
are upper bounds of the measured peak (tracemalloc, which sees numpy's allocations) within a
small factor; ``tests/cli/test_resources.py`` checks that at several sizes. Symbols:

* n -- GP training points (every transition of every training trial), D_gp -- GP inputs
  (augmented state and controls), E -- GP outputs (one per state);
* D -- states, A -- angles among them, F -- controls, D_pol = D + A -- policy inputs;
* n_b -- ``policy.n_basis``, P -- policy parameters, H -- steps of a trial
  (``system.horizon / system.dt``); N = 2 D + 2 A + 1 + 2 F -- the longest joint vector of
  one prediction step (:mod:`core.propagate`).

Memory available
----------------
:func:`available_memory`: ``MemAvailable`` of ``/proc/meminfo``, and, where the process runs
in a cgroup with a memory limit, that limit less the cgroup's current use (v2 ``memory.max``
and ``memory.current`` of the process's cgroup and its ancestors; v1 ``memory.limit_in_bytes``
and ``memory.usage_in_bytes``); the smallest of them. ``--max-memory SIZE`` replaces it (and
the ``PILCO_MAX_MEMORY`` environment variable, the option's default); ``none`` skips the check.

Threads
-------
:func:`parse_threads` reads ``--threads N`` of ``pilco optimize`` and ``pilco run`` (and the
``PILCO_THREADS`` environment variable, the option's default): the number of threads one
evaluation of J and dJ/dθ uses (:mod:`core.parallel`), ``all`` for every core this process may
run on, ``auto`` or unset for :func:`auto_threads`' choice once the model's size is known. It
is a property of the machine, not of the experiment, so it is not a config value: the results
are the same for any N. Each extra thread holds its own moment-matching matrices, which
:func:`optimize_estimate` counts.

Why ``auto``: the threads share out the output pairs of the kernel expectations, numpy tasks
that pay only where they are large enough to outweigh handing them over. Measured on the
2-core machine with nothing else running (``benchmarks/propagation.py``, J + dJ/dθ, 2 threads
against 1, since the pairs' n x n work alone became the tasks): 1.07 x the time at n = 100
(cart-pole sizes, E = 4), 1.01 x at n = 150, 0.93 x at n = 200, 0.83 x at the cart-pole size
(n = 250), 0.58 x at n = 500, 0.68 x at the cart-double-pendulum size (sparse, M = 400,
E = 6). So ``auto`` uses the cores from :data:`AUTO_MIN_SUPPORT` support points on (n, or M
of a sparse model) and one thread below -- the cores, that is, which the stage's processes
leave: several optimisations (a restart) in separate processes gain more (0.56-0.60 x the
stage's time, README "Processes") than threads inside one, so with ``--jobs`` unset each
optimisation gets its process first (:func:`auto_threads`).

Processes
---------
:func:`parse_jobs` reads ``--jobs N`` of ``pilco optimize`` and ``pilco run`` (and
``PILCO_JOBS``): how many processes one optimize stage runs its optimisations on (the start
policy's and each of ``optimizer.restarts`` restarts', which are independent; README "The
policy optimiser"). Unlike threads inside one evaluation, whole optimisations in separate
processes share nothing and so use both cores of a small machine fully. ``auto`` (the
default) gives :func:`auto_jobs`: one process per optimisation, at most as many as the cores
left by the threads. Again not a config value: the results are the same for any N. Each extra
process holds its own model and problem, which the stage's memory check counts.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from pilco_cli.errors import UserError

__all__ = [
    "OVERHEAD",
    "Available",
    "Estimate",
    "available_memory",
    "check_memory",
    "collect_estimate",
    "fit_estimate",
    "format_bytes",
    "import_estimate",
    "optimize_estimate",
    "parse_size",
    "AUTO_MIN_SUPPORT",
    "auto_jobs",
    "auto_threads",
    "parse_jobs",
    "parse_threads",
]

#: Bytes of one float64.
FLOAT = 8
#: Bytes of the Python objects of a stage besides its arrays (config, ledger, trial messages,
#: tables), measured under 1 MiB on the tests' runs.
OVERHEAD = 2 * 2**20

# n x n matrices live at the peak of one GP training (core.gp.neg_log_likelihood with its
# gradient: K, K̃, the Cholesky factor, K̃⁻¹ (W), ββᵀ and W ∘ K, with se_kernel's temporaries,
# and the model of the previous output kept by the stage).
_FIT_TRAIN_NN = 9
# ... beside the E matrices K̃_a⁻¹ of the finished model: the last output's one-output model,
# the Gram matrix, its factor and se_kernel's temporaries while it is built.
_FIT_BUILD_NN = 8
# n x M arrays held by the FITC likelihood and its gradient (core.sparse.fitc_nll), and
# M x M arrays per output of the FITC likelihood and of the sparse model.
_FITC_NM = 8
_FITC_MM = 8
# n x n matrices of one moment-matching step beyond the model's E K̃⁻¹ (core.kernels.se_moments:
# expm1(Δ^ab) and a temporary, per thread), and those of building the model from model.npz
# (core.gp.GP: K̃, L, temporaries).
_MM_STEP_NN = 2
_GP_BUILD_NN = 6
# n_b x n_b matrices of the RBF policy: gram and chol of the current and the previous policy,
# K and K + sn2 I while one is built.
_POLICY_NB = 7
# Adjoint arrays (N, N, 2) alive at once in the backward sweep of core.propagate (the sweep's
# own, the block's split and the returned ones).
_ADJOINT_NN = 6
# (E, P, n) arrays of one step that reverse-mode autodiff of the particle J recomputes for the
# backward pass (core.jaxblocks.gp_predict: the squared distances, k and cotangents), beyond
# the H saved products k iK; and JAX's own memory at the first evaluation (its runtime and the
# compilation). Measured (peak RSS above the imports; cart-pole sizes, n = 400, H = 40):
# 210 MB at P = 10, 510 MB at P = 400, 1225 MB at P = 1600.
_PARTICLE_EPN = 8
_JAX_RUNTIME = 256 * 2**20


@dataclass(frozen=True)
class Estimate:
    """A stage's estimated peak memory and what it was computed from.

    Attributes
    ----------
    stage : str
        What is estimated, e.g. ``"fit of iteration 3"``.
    bytes : int
        The estimated peak, bytes.
    sizes : str
        The sizes it comes from, e.g. ``"n = 600 training points, D = 4 GP inputs, E = 2
        outputs"``.
    dominant : str
        Which arrays dominate it.
    remedy : str
        The smaller settings that lower it.
    """

    stage: str
    bytes: int
    sizes: str
    dominant: str
    remedy: str


@dataclass(frozen=True)
class Available:
    """Memory available to the stage, bytes, and where the number comes from."""

    bytes: int
    source: str


# ----------------------------------------------------------------------------- the estimates


def fit_estimate(
    n: int,
    D: int,
    E: int,
    *,
    M: int | None = None,
    n_hyp: int | None = None,
    n_mean: int | None = None,
    stage: str = "fit",
) -> Estimate:
    """Peak memory of ``pilco fit``: training E GP outputs on n points of D inputs.

    Dominant arrays: n x n matrices. Training one output (:func:`core.gp.neg_log_likelihood`
    with its gradient) holds :data:`_FIT_TRAIN_NN` of them at once; the finished model
    (:class:`core.gp.GP`) holds E matrices K̃_a⁻¹ (E, n, n) and is built beside
    :data:`_FIT_BUILD_NN` more. The inputs and targets, (n, D) and (n, E), and their centred
    and scaled copies are the linear term. A sparse fit (``M`` pseudo-inputs) trains the
    hyperparameters on ``n_hyp`` points (a subset; None: all n), so its n x n matrices are
    n_hyp x n_hyp, and then holds :data:`_FITC_NM` n x M and :data:`_FITC_MM` E x M x M
    arrays of the FITC likelihood, its gradient and the sparse model
    (:mod:`core.sparse`). The residual selection (``n_mean``: the points its posterior mean
    is conditioned on) adds that mean's two n_mean x n_mean arrays and its n x n_mean
    kernel (:func:`core.sparse.posterior_mean`), and the E x n x M factor of the selection.

    Returns
    -------
    Estimate
    """
    m = n if n_hyp is None else min(n, n_hyp)
    k = max(_FIT_TRAIN_NN, E + _FIT_BUILD_NN)
    nn = FLOAT * m * m * k
    if M is not None:
        nn += FLOAT * (n * M * (_FITC_NM + D) + E * M * M * _FITC_MM)
    if M is not None and n_mean is not None:
        nn += FLOAT * (2 * n_mean * n_mean + n * n_mean + E * (n + M) * M)
    linear = FLOAT * n * (D + E) * 8
    sparse = f", M = {M} pseudo-inputs (hyperparameters on {m} points)" if M is not None else ""
    return Estimate(
        stage=stage,
        bytes=int(nn + linear + OVERHEAD),
        sizes=f"n = {n} training points (every step of the training trials), D = {D} GP "
        f"inputs, E = {E} outputs{sparse}",
        dominant=f"the {k} n x n matrices of the GP ({format_bytes(FLOAT * m * m)} each)",
        remedy="train on fewer or shorter trials (system.horizon; each step is a training point)"
        + (", or a smaller model.hyp_subset / model.inducing" if M is not None else ""),
    )


def _policy_terms(
    kind: str, n_basis: int, D_pol: int, F: int, *, grad: bool = True
) -> tuple[int, int]:
    """(P, bytes) of the policy: its parameter count and its arrays at one evaluation.

    RBF: :data:`_POLICY_NB` n_b x n_b matrices and, with ``grad`` (the policy gradient), the
    (F, n_b, D_pol, D_pol) and (O, P) arrays of :func:`core.kernels.se_moments` with parameter
    derivatives and of the chain rule through the weights (which multiplies K by
    O F (1 + D_pol) columns, no n_b x n_b matrix per output entry). Linear: P = F D_pol + F.
    """
    if kind != "rbf":
        P = F * D_pol + F
        return P, FLOAT * P * (F + F * F + D_pol * F) * 4
    nb = n_basis
    P = nb * D_pol + nb * F + D_pol
    if not grad:
        return P, FLOAT * (nb * nb * _POLICY_NB + nb * (D_pol + F) * 4)
    O = F + F * F + D_pol * F
    nbnb = FLOAT * nb * nb * _POLICY_NB
    per_basis = FLOAT * nb * (6 * F * D_pol * D_pol + 10 * F * D_pol + 8 + 4 * O * (1 + D_pol))
    params = FLOAT * 4 * O * (P + F * D_pol)
    return P, int(nbnb + per_basis + params)


def _tape_floats(D: int, A: int, F: int, P: int, N: int) -> int:
    """Floats one step of the prediction's tape holds (:func:`core.propagate.predict_trajectory`).

    Per block of D_in inputs, E outputs and P_b parameters (trig on the A angles, the cost, the
    policy, the squashing, the GP): ``s[:, idx]`` (N, D_in), the moments and their input
    derivatives ``E (1 + E + D_in) (1 + D_in + D_in²)`` and the parameter derivatives
    ``E (1 + E + D_in) P_b``; with the step's affine map (D, N) and a risk's g_s (N, N).
    """
    D_pol = D + A
    blocks = [(D_pol, 1, 0), (D_pol, F, P), (F, F, 0), (D_pol + F, D, 0)]
    if A:
        blocks.append((A, 2 * A, 0))
    per = sum(N * d + e * (1 + e + d) * (1 + d + d * d) + e * (1 + e + d) * p for d, e, p in blocks)
    return per + D * N + N * N


def optimize_estimate(
    *,
    n: int,
    D: int,
    A: int,
    F: int,
    policy_kind: str,
    n_basis: int,
    H: int,
    propagation: str,
    stage: str = "optimize",
    particles: int = 0,
    threads: int = 1,
) -> Estimate:
    """Peak memory of ``pilco optimize``: J(θ) and dJ/dθ over H steps under the GP.

    With ``propagation = "particles"`` (``particles`` = P > 0) the forward-mode joint is
    replaced by reverse-mode autodiff through the H steps: the particles of every step
    (H, P, D + A + F) and the GP's products ``k iK`` (H, E, P, n) are kept, and one step at a
    time (the steps are checkpointed, :func:`core.particles.simulate`) :data:`_PARTICLE_EPN`
    (E, P, n) kernel arrays of :func:`core.jaxblocks.gp_predict` are recomputed for the
    backward pass.

    Dominant arrays: the model's E = D matrices K̃_a⁻¹ (E, n, n) with, while it is built from
    model.npz, :data:`_GP_BUILD_NN` more and, in each moment-matching step
    (:func:`core.kernels.se_moments`), :data:`_MM_STEP_NN` per thread (expm1(Δ) and a temporary of
    the output pair each of the ``threads`` threads works on; linearisation and the mean mode
    need none); the RBF policy's n_b x n_b matrices (:func:`_policy_terms`); the
    reverse-mode tape of the prediction (:func:`_tape_floats`: every step's block
    derivatives, the policy's (F + F² + (D + A) F) P of them, kept until the backward sweep)
    and the sweep's :data:`_ADJOINT_NN` adjoints of the joint (N, N, 2); the (pairs, n, D_gp)
    arrays of the moment matching; the predicted trajectory, (H + 1, D, D), twice (the
    prediction and the one for the start distribution).

    Returns
    -------
    Estimate
    """
    E, D_pol = D, D + A
    D_gp = D_pol + F
    pairs = E * (E + 1) // 2
    P, policy = _policy_terms(policy_kind, n_basis, D_pol, F)
    N = 2 * D + 2 * A + 1 + 2 * F
    mm = propagation == "moment_matching"
    extra_nn = _MM_STEP_NN if mm else 1
    model_nn = E
    gp = FLOAT * n * n * (model_nn + max(_GP_BUILD_NN, extra_nn * min(threads, pairs)))
    per_point = FLOAT * n * (pairs * (D_gp + 2) * 12 + E * D_gp * 4 + D_gp + E)
    joint = FLOAT * ((H + 1) * _tape_floats(D, A, F, P, N) + _ADJOINT_NN * N * N * 2)
    if propagation == "particles":
        joint = FLOAT * particles * (E * n * (H + _PARTICLE_EPN) + 4 * H * (D + A + F))
        joint += _JAX_RUNTIME
    trajectory = FLOAT * (H + 1) * (D * D + D + 2) * 4
    lbfgs = FLOAT * P * 30
    total = gp + per_point + policy + joint + trajectory + lbfgs + OVERHEAD
    sizes = (
        f"n = {n} training points, D = {D} states, F = {F} controls, "
        + (f"{policy_kind} policy of n_basis = {n_basis}, " if policy_kind == "rbf" else "")
        + f"P = {P} policy parameters, H = {H} steps, {propagation}"
        + (f" of {particles} particles" if propagation == "particles" else "")
    )
    step_nn = max(_GP_BUILD_NN, extra_nn * min(threads, pairs))
    parts = {
        f"the model's {model_nn} + {step_nn} n x n matrices": gp,
        "the policy's n_basis x n_basis matrices": policy,
        (
            f"the {particles} particles' kernel arrays (H x E x P x n) and JAX's runtime"
            if propagation == "particles"
            else "the prediction's reverse-mode tape (H steps of block derivatives)"
        ): joint,
    }
    main = max(parts, key=parts.get)
    return Estimate(
        stage=stage,
        bytes=int(total),
        sizes=sizes,
        dominant=f"{main} ({format_bytes(parts[main])})",
        remedy="a smaller policy.n_basis, fewer or shorter trials (n), "
        + (
            "fewer model.particles, or a sparse model (model.kind)"
            if propagation == "particles"
            else "or model.propagation = 'linearization'"
        ),
    )


def collect_estimate(
    *, T: int, D: int, F: int, trials: int, policy_kind: str | None, n_basis: int, A: int
) -> Estimate:
    """Peak memory of ``pilco collect``: ``trials`` trials of T steps.

    Dominant arrays: the trial's states (T + 1, D) and controls (T, F) with their copies
    (measurement, clipping, MCAP messages); with an RBF policy its n_b x n_b matrices
    (:func:`_policy_terms` without the gradient). One trial at a time is held.
    """
    trial = FLOAT * (T + 1) * (D + F + 1) * 8 + 400 * (T + 1)
    policy = 0
    if policy_kind is not None:
        _, policy = _policy_terms(policy_kind, n_basis, D + A, F, grad=False)
    return Estimate(
        stage="collect",
        bytes=int(trial + policy + OVERHEAD),
        sizes=f"{trials} trial(s) of T = {T} steps, D = {D} states, F = {F} controls"
        + (f", {policy_kind} policy of n_basis = {n_basis}" if policy_kind == "rbf" else ""),
        dominant="the policy's n_basis x n_basis matrices" if policy > trial else "the trial",
        remedy="a shorter system.horizon or a smaller policy.n_basis",
    )


#: Bytes per cell of a parsed CSV at the import's peak: the float64 arrays (8), their checks'
#: boolean masks and differences, and the copies of the clipped controls and shifted times.
_IMPORT_CELL = 24
#: Bytes per message of an MCAP trial while :func:`pilco_cli.trials.read_trial` decodes it.
_IMPORT_MCAP_MESSAGE = 2000


def import_estimate(files: list[tuple[int, int, bool]], columns: int) -> Estimate:
    """Peak memory of ``pilco import`` of files given as (bytes, rows, is_mcap).

    Dominant arrays: every accepted trial's arrays (rows x columns float64, with the masks
    and copies of the checks: :data:`_IMPORT_CELL` bytes a cell) are held until all are
    written; the largest file's bytes are read once whole (its SHA-256). A CSV is parsed
    row by row (:func:`pilco_cli.csvtrials.read_csv_trial`); an MCAP trial's messages are
    decoded at once (:data:`_IMPORT_MCAP_MESSAGE` bytes a message).
    """
    cells = sum(rows * columns for _, rows, _ in files)
    mcap = sum(rows for _, rows, is_mcap in files if is_mcap) * _IMPORT_MCAP_MESSAGE
    largest = max((size for size, _, _ in files), default=0)
    total = cells * _IMPORT_CELL + mcap + largest + OVERHEAD
    rows = sum(r for _, r, _ in files)
    size = sum(s for s, _, _ in files)
    return Estimate(
        stage="import",
        bytes=int(total),
        sizes=f"{len(files)} file(s) of {format_bytes(size)}, at most {rows} rows of {columns} "
        "columns",
        dominant="the parsed trials",
        remedy="import fewer files at a time",
    )


# ----------------------------------------------------------------------------- sizes


_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
_SIZE_RE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([KMGT]?)(?:I?B)?\s*$", re.IGNORECASE)


def parse_size(text: str | None) -> int | None | str:
    """Parse a ``--max-memory`` value.

    Returns
    -------
    int, None or "none"
        Bytes (``8G``, ``512M``, ``1.5G``, ``1000000``; K, M, G, T are powers of 1024, with
        or without a trailing ``B`` / ``iB``), None when ``text`` is None (detect), or
        ``"none"`` for ``none`` / ``off`` (no check).

    Raises
    ------
    UserError
        For anything else.
    """
    if text is None:
        return None
    if text.strip().lower() in ("none", "off"):
        return "none"
    match = _SIZE_RE.match(text)
    if match is None:
        raise UserError(
            f"--max-memory {text!r}: expected a size such as 8G, 512M or 1.5G (K, M, G, T: "
            "powers of 1024), or none to skip the memory check"
        )
    return int(float(match.group(1)) * _UNITS[match.group(2).upper()])


#: The largest ``--threads`` accepted.
MAX_THREADS = 256


#: The model support (n, or M of a sparse model) from which ``--threads auto`` uses threads.
AUTO_MIN_SUPPORT = 200


def _parse_count(text: str | None, option: str, noun: str) -> int | None:
    """``N``, ``all`` (every core), ``auto`` / None (None) for ``--threads`` and ``--jobs``."""
    from core.parallel import default_threads

    if text is None or text.strip().lower() == "auto":
        return None
    if text.strip().lower() == "all":
        return default_threads()
    t = text.strip()
    if not t.isdigit() or not 1 <= int(t) <= MAX_THREADS:
        raise UserError(
            f"{option} {text!r}: expected a whole number of {noun} from 1 to {MAX_THREADS} "
            f"(e.g. 2), all for every core of this machine ({default_threads()}) or auto"
        )
    return int(t)


def parse_threads(text: str | None, option: str = "--threads") -> int | None:
    """Parse a ``--threads`` value (module docstring, Threads).

    Returns
    -------
    int or None
        The number of threads: ``N`` for a whole number 1 <= N <= :data:`MAX_THREADS`, every
        core this process may run on (:func:`core.parallel.default_threads`) for ``all``, or
        None (:func:`auto_threads` decides) for ``auto`` or None (the option not given).

    Raises
    ------
    UserError
        For anything else.
    """
    return _parse_count(text, option, "threads")


def parse_jobs(text: str | None, option: str = "--jobs") -> int | None:
    """Parse a ``--jobs`` value (module docstring, Processes), as :func:`parse_threads`.

    Returns
    -------
    int or None
        The number of processes (``N``, or every core for ``all``), or None for ``auto``
        (:func:`auto_jobs` decides).

    Raises
    ------
    UserError
        For anything else.
    """
    return _parse_count(text, option, "processes")


def auto_threads(
    threads: int | None, support: int, optimisations: int = 1, jobs: int | None = None
) -> int:
    """The threads of one optimisation: ``threads`` if given, else ``auto``'s choice.

    Parameters
    ----------
    threads : int or None
        A :func:`parse_threads` result.
    support : int
        The model's support: its n training points, or the M pseudo-inputs of a sparse model.
    optimisations : int
        The optimisations the stage runs (the start and its restarts).
    jobs : int or None
        A :func:`parse_jobs` result (None: :func:`auto_jobs` will choose).

    Returns
    -------
    int
        ``threads``; for None, 1 below ``AUTO_MIN_SUPPORT`` (module docstring, Threads: where
        threads pay), else the cores (:func:`core.parallel.default_threads`) divided among
        the processes: ``jobs`` of them, or with ``jobs`` None one per optimisation (at most
        one per core), at least 1.
    """
    from core.parallel import default_threads

    if threads is not None:
        return threads
    if support < AUTO_MIN_SUPPORT:
        return 1
    cores = default_threads()
    processes = jobs if jobs is not None else min(max(1, optimisations), cores)
    return max(1, cores // max(1, processes))


def auto_jobs(jobs: int | None, optimisations: int, threads: int) -> int:
    """The processes of one optimize stage: at most one per optimisation.

    Parameters
    ----------
    jobs : int or None
        A :func:`parse_jobs` result.
    optimisations : int
        The optimisations the stage runs at once: the start and its restarts.
    threads : int
        The threads each process uses (:func:`auto_threads`).

    Returns
    -------
    int
        ``min(jobs, optimisations)``; for None, ``min(cores // threads, optimisations)``
        (every core busy, none shared by two processes), at least 1.
    """
    from core.parallel import default_threads

    limit = jobs if jobs is not None else default_threads() // max(1, threads)
    return max(1, min(limit, optimisations))


def format_bytes(n: float) -> str:
    """``n`` bytes as ``"3.2 GiB"``."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} B"


def _suggest(n: float) -> str:
    """A ``--max-memory`` value a little above ``n`` bytes, e.g. ``"8G"``."""
    x = 1.1 * n
    for unit, size in (("T", 2**40), ("G", 2**30), ("M", 2**20), ("K", 2**10)):
        if x >= size:
            return f"{math.ceil(x / size * 10) / 10:g}{unit}"
    return "1K"


# ----------------------------------------------------------------------------- availability


def _read_int(path: Path) -> int | None:
    """The integer in a cgroup file (None: unreadable, or ``max``: no limit)."""
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _meminfo(proc: Path) -> int | None:
    try:
        for line in (proc / "meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _cgroup_limits(proc: Path, cgroup_root: Path) -> list[Available]:
    """Limit less use of the process's cgroup and its ancestors (v2), or of v1's memory one."""
    out = []
    try:
        lines = (proc / "self" / "cgroup").read_text().splitlines()
    except OSError:
        return out
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, rel = parts
        if controllers == "":  # v2 unified hierarchy: check every level up to the root
            d = cgroup_root / rel.lstrip("/")
            while True:
                limit = _read_int(d / "memory.max")
                if limit is not None:
                    used = _read_int(d / "memory.current") or 0
                    out.append(Available(max(limit - used, 0), f"cgroup limit {d / 'memory.max'}"))
                if d == cgroup_root or cgroup_root not in d.parents:
                    break
                d = d.parent
        elif "memory" in controllers.split(","):
            for d in (cgroup_root / "memory" / rel.lstrip("/"), cgroup_root / "memory"):
                limit = _read_int(d / "memory.limit_in_bytes")
                if limit is not None and limit < 2**60:  # v1 writes a huge number for none
                    used = _read_int(d / "memory.usage_in_bytes") or 0
                    src = f"cgroup limit {d / 'memory.limit_in_bytes'}"
                    out.append(Available(max(limit - used, 0), src))
                    break
    return out


def available_memory(
    proc: Path = Path("/proc"), cgroup_root: Path = Path("/sys/fs/cgroup")
) -> Available | None:
    """The memory available to this process now (module docstring), or None if unknown.

    Steps
    -----
    1. ``MemAvailable`` of ``/proc/meminfo``.
    2. Each cgroup memory limit (v2 up the hierarchy, or v1) less the cgroup's use.
    3. The smallest.
    """
    # 1) the machine
    found = []
    mem = _meminfo(proc)
    if mem is not None:
        found.append(Available(mem, f"MemAvailable in {proc / 'meminfo'}"))
    # 2) the cgroups
    found += _cgroup_limits(proc, cgroup_root)
    # 3) the smallest
    return min(found, key=lambda a: a.bytes, default=None)


def check_memory(estimate: Estimate, max_memory: str | None) -> None:
    """Refuse ``estimate`` if it exceeds the memory available (or ``--max-memory``).

    Parameters
    ----------
    estimate : Estimate
    max_memory : str or None
        The ``--max-memory`` value: a size (the limit), ``none`` (no check) or None (the
        memory available now, :func:`available_memory`).

    Raises
    ------
    UserError
        Naming the estimate, its sizes, the limit and its source, and how to proceed.
    """
    limit = parse_size(max_memory)
    if limit == "none":
        return
    if limit is None:
        available = available_memory()
        if available is None:  # nothing to compare with (no /proc): no check
            return
    else:
        available = Available(limit, f"--max-memory {max_memory}")
    if estimate.bytes <= available.bytes:
        return
    raise UserError(
        f"{estimate.stage} would need about {format_bytes(estimate.bytes)} of memory ("
        f"{estimate.sizes}; mostly {estimate.dominant}), more than the "
        f"{format_bytes(available.bytes)} available ({available.source}); nothing was done. "
        f"Lower it ({estimate.remedy}), or if the estimate is too cautious for this machine "
        f"allow more with --max-memory {_suggest(estimate.bytes)} (--max-memory none skips "
        "the check)"
    )
