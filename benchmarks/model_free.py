"""Model-free baseline: stable-baselines3 SAC on pilco's own systems, judged as pilco is.

The same system as a pilco config (the MuJoCo cart-pole or pendulum by default), the same
episode length (``system.horizon``), the same cost (reward = -c(x_t), the config's
``[cost]``) and the same success criterion (``[loop.success]``: every immediate cost in the
last ``window_s`` seconds below ``threshold``, :func:`pilco_cli.stages.rollout.judge_trial`).
SAC with its default hyperparameters, on the CPU, is evaluated every ``--eval-every`` (1000)
environment steps on ``--eval-episodes`` (5) episodes of its deterministic policy; the figure
reported is the interaction time (environment steps × dt) at the first evaluation where at
least ``--need`` (4) of them succeed, per seed, as PILCO's "interaction time to the first
success" (evaluation episodes are not counted as interaction, which favours SAC).

Needs the optional extra: ``.venv/bin/pip install -e '.[baselines]'`` (stable-baselines3 and
its PyTorch; gymnasium comes with it).

    .venv/bin/python benchmarks/model_free.py --scenario cartpole --seeds 3 --max-steps 50000
    .venv/bin/python benchmarks/model_free.py --scenario pendulum --seeds 3 --json sac.json

``--json FILE`` also writes the results (the settings and, per seed, the steps, interaction
time, wall time and every evaluation's successes), rewritten after each seed; ``pilco
sweep-report DIR --baseline FILE`` shows them beside a sweep of the same system.

This is a script, not a product command; :class:`PilcoEnv` is the part the tests check (a
Gymnasium environment whose episodes are pilco trials: the same states as
:func:`core.rollout.run_trial` for the same generator and controls).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

REPO = Path(__file__).resolve().parents[1]


class PilcoEnv(gym.Env):
    """A pilco system as a Gymnasium environment with pilco's cost and success criterion.

    Observation: the augmented state (non-angle states, then sin and cos of each angle, as
    the policies see it). Action: in [-1, 1]^F, scaled to ``[-u_max, u_max]``. Reward:
    ``-c(x_{t+1})``. An episode is one trial of ``system.steps`` control steps (truncated
    then, never terminated early); :meth:`episode_success` judges its states.
    """

    metadata = {"render_modes": []}

    def __init__(self, config_path: str | Path, overrides: tuple[str, ...] = ()) -> None:
        from pilco_cli.build import build_cost
        from pilco_cli.config import load_config
        from pilco_cli.systems import build_system

        self.config = load_config(config_path, overrides)
        self.system = build_system(self.config, str(config_path))
        self.cost = build_cost(self.config, self.system)
        self.u_max = np.asarray(self.system.u_max, dtype=float)
        self.angles = tuple(self.system.angle_indices)
        self.T = self.config.system.steps
        D = len(self.system.state_names) + len(self.angles)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(D,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=self.u_max.shape, dtype=np.float32)
        self.states: list[np.ndarray] = []

    def _obs(self, x: np.ndarray) -> np.ndarray:
        from core.dataset import augment

        return np.asarray(augment(np.asarray(x, float), self.angles), dtype=np.float64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        x = np.asarray(self.system.reset(self.np_random), dtype=float)
        self.states = [x]
        return self._obs(x), {}

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=float).reshape(-1), -1.0, 1.0) * self.u_max
        x = np.asarray(self.system.step(u), dtype=float)
        self.states.append(x)
        c = float(self.cost.evaluate(self._obs(x)[None, :])[0])
        truncated = len(self.states) > self.T
        return self._obs(x), -c, False, truncated, {}

    def episode_success(self) -> bool:
        """The success criterion of ``[loop.success]`` on the episode's states."""
        from pilco_cli.stages.rollout import judge_trial

        outcome = judge_trial(
            self.cost,
            np.asarray(self.states),
            self.config.system.dt,
            self.angles,
            self.config.loop.success,
        )
        return bool(outcome.success)


def evaluate(model, env: PilcoEnv, episodes: int, seed: int) -> int:
    """Successful episodes of the deterministic policy out of ``episodes``."""
    wins = 0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        wins += env.episode_success()
    return wins


def run_seed(config: Path, seed: int, args: argparse.Namespace) -> dict:
    """Train SAC for one seed until ``--need`` of ``--eval-episodes`` succeed or the budget."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    env, eval_env = PilcoEnv(config, tuple(args.overrides)), PilcoEnv(config, tuple(args.overrides))
    dt = env.config.system.dt
    found: dict = {"steps": None, "evals": []}

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % args.eval_every:
                return True
            wins = evaluate(self.model, eval_env, args.eval_episodes, 10_000 * (seed + 1))
            found["evals"].append((self.num_timesteps, wins))
            if wins >= args.need:
                found["steps"] = self.num_timesteps
                return False  # stop training
            return True

    t0 = time.perf_counter()
    model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=args.max_steps, callback=Evaluate())
    return {
        "seed": seed,
        "steps": found["steps"],
        "interaction_s": None if found["steps"] is None else found["steps"] * dt,
        "evals": found["evals"],
        "wall_s": time.perf_counter() - t0,
    }


def results_document(method: str, config: Path, args: argparse.Namespace, rows: list[dict]) -> dict:
    """The results as one JSON document: the method, the settings and one row per seed
    (:class:`pilco_cli.sweepreport.Baseline`, which ``pilco sweep-report --baseline`` reads)."""
    from pilco_cli.config import load_config
    from pilco_cli.sweepreport import BASELINE_FORMAT
    from pilco_cli.systems import scenario_name

    cfg = load_config(config, tuple(args.overrides))
    return {
        "format": BASELINE_FORMAT,
        "format_version": 1,
        "method": method,
        "config": str(config),
        "overrides": list(args.overrides),
        "system": scenario_name(cfg),
        "dt": cfg.system.dt,
        "horizon": cfg.system.horizon,
        "max_steps": args.max_steps,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "need": args.need,
        "seeds": [{**r, "evals": [list(e) for e in r["evals"]]} for r in rows],
    }


def write_json(
    path: Path, method: str, config: Path, args: argparse.Namespace, rows: list[dict]
) -> None:
    """Write :func:`results_document` to ``path`` atomically."""
    from pilco_cli.rundir import atomic_write_text

    text = json.dumps(results_document(method, config, args, rows), indent=2, allow_nan=False)
    atomic_write_text(path, text + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="cartpole", help="configs/NAME.toml")
    ap.add_argument("--config", type=Path, default=None, help="another config file")
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..K-1")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
    ap.add_argument("--max-steps", type=int, default=100_000, help="training budget, steps")
    ap.add_argument("--eval-every", type=int, default=1000, help="steps between evaluations")
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--need", type=int, default=4, help="successes that count as solved")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()
    try:
        import stable_baselines3
    except ImportError:
        sys.exit(
            "error: stable-baselines3 is not installed: .venv/bin/pip install -e '.[baselines]'"
        )

    config = (args.config or REPO / "configs" / f"{args.scenario}.toml").resolve()
    method = f"SAC (stable-baselines3 {stable_baselines3.__version__}, defaults, CPU)"
    print(
        f"{config.stem}: SAC (stable-baselines3 defaults, CPU), seeds 0..{args.seeds - 1}, "
        f"evaluated every {args.eval_every} steps on {args.eval_episodes} episodes, solved at "
        f">= {args.need} successes, budget {args.max_steps} steps",
        flush=True,
    )
    rows = []
    for s in range(args.seeds):
        rows.append(run_seed(config, s, args))
        if args.json is not None:  # after every seed: a stopped run keeps what it measured
            write_json(args.json, method, config, args, rows)
    print(f"\n{'seed':>4}  {'steps':>7}  {'interaction s':>13}  {'wall s':>7}")
    for r in rows:
        inter = "-" if r["interaction_s"] is None else f"{r['interaction_s']:.0f}"
        print(f"{r['seed']:>4}  {r['steps'] or '-':>7}  {inter:>13}  {r['wall_s']:>7.0f}")
    solved = [r["interaction_s"] for r in rows if r["interaction_s"] is not None]
    print(f"\nsolved {len(solved)}/{len(rows)}", end="")
    if solved:
        print(f"; interaction time to solve: median {statistics.median(solved):.0f} s", end="")
    print()


if __name__ == "__main__":
    main()
