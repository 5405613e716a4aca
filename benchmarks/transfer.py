"""What the learned reward is worth: fresh online agents trained on BatchIRL's reward, scored by the TRUE return.

For each task, |D_e| and seed, BatchIRL is trained once on the bundled demonstrations and cached under
``OUT/models``. Its reward ``R_w`` (in a ``--reward-mode``) replaces the simulator's reward and a fresh SB3 agent
(DQN or PPO with rl-baselines3-zoo's hyperparameters, ``zoo_configs/transfer_agents.yml``) trains online on it; the
agent is then scored by the true return of ``--episodes`` episodes, normalised ``(R - R_random) / (R_expert -
R_random)`` with the bundled data's references. References: the same agent trained on the true reward, and TRIL's
``pi_0`` and BatchIRL's own policy copied as is. ``--targets variant`` does all of it on the changed-dynamics
variants (:mod:`sb3_batchirl.envs.variants`) with the reward and the policies still learned on the original task.

Reward modes (:func:`make_reward`): a base, ``state_action`` (``w . phi(s, a)``), ``state_only`` or ``state_max``
(mean or max over actions), and ``+``-joined transforms ``normalised``, ``signed`` and ``shaped``.

One CSV row per run is appended to ``OUT/runs.csv`` as it finishes; rows already there are skipped, so a killed
benchmark resumes. Then ``OUT/table.md`` and ``OUT/transfer.png`` are written.

    python -m benchmarks.transfer --envs CartPole-v1 MountainCar-v0 Acrobot-v1 --n-demos 10 100 \\
        --seeds 0 1 2 --agents dqn ppo --reward-modes state_action state_only+normalised \\
        --out benchmarks/results/transfer
    python -m benchmarks.transfer --quick        # smoke run: one env, tiny budgets
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

import sb3_batchirl.envs  # noqa: F401  (registers the changed-dynamics variants, also in spawned workers)
from benchmarks import transfer_plots as results
from benchmarks.grid import EVAL_SEED_OFFSET, QUICK_OVERRIDES, _single_thread, config_hash
from benchmarks.quality import normalised
from sb3_batchirl.cli.zoo import CONFIG_DIR, env_hyperparams, read_yaml
from sb3_batchirl.common.activations import resolve_activation
from sb3_batchirl.common.kwargs_check import ConfigError
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.collect import collect_demonstrations, random_policy
from sb3_batchirl.envs.variants import VARIANTS
from sb3_batchirl.rewards import LearnedReward, LearnedRewardVecEnvWrapper

AGENTS_YML = CONFIG_DIR / "transfer_agents.yml"
ALGOS: dict[str, type[DQN] | type[PPO]] = {"dqn": DQN, "ppo": PPO}
BASES = ("state_action", "state_only", "state_max")
TRANSFORMS = ("normalised", "signed", "shaped")
#: Defaults of the full benchmark and of ``--quick`` (command-line options override them).
FULL: dict[str, Any] = {
    "envs": ["CartPole-v1", "MountainCar-v0", "Acrobot-v1"],
    "n_demos": [10, 100],
    "seeds": [0, 1, 2],
    "reward_modes": ["state_action", "state_only", "normalised"],
    "timesteps_scale": 1.0,
    "episodes": 20,
    "out": "benchmarks/results/transfer",
}
QUICK: dict[str, Any] = {
    "envs": ["CartPole-v1"],
    "n_demos": [10],
    "seeds": [0],
    "reward_modes": ["state_action", "state_only+signed"],
    "timesteps_scale": 0.01,
    "episodes": 5,
    "out": "benchmarks/results/transfer_quick",
}
VARIANT_OF = {original: variant for variant, (original, _) in VARIANTS.items()}


# ----- reward modes ------------------------------------------------------------------------------------------------
def parse_mode(mode: str) -> tuple[str, frozenset[str]]:
    """``"state_only+normalised"`` -> ``("state_only", {"normalised"})``; the base defaults to ``state_action``."""
    parts = mode.split("+")
    base = parts.pop(0) if parts[0] in BASES else "state_action"
    if not set(parts) <= set(TRANSFORMS) or len(set(parts)) != len(parts) or (not parts and mode not in BASES):
        raise ValueError(f"reward mode {mode!r}: want a base of {BASES} and/or '+'-joined transforms of {TRANSFORMS}")
    return base, frozenset(parts)


class ModeReward:
    """A batched reward ``(obs, actions) -> (B,) float32`` from a :class:`LearnedReward`: a base, then ``(r - shift)
    / scale``. With ``phi(s, a) = concat(phi(s), onehot(a))`` the action adds a bonus ``w_a`` that is the same in
    every state, learned only where the expert was: ``state_only``/``state_max`` drop it (then they differ from each
    other by a constant, which matters only through when episodes end)."""

    def __init__(self, reward: LearnedReward, base: str = "state_action", shift: float = 0.0, scale: float = 1.0):
        if base not in BASES or not scale > 0:
            raise ValueError(f"base must be one of {BASES} and scale > 0")
        self.reward = reward
        self.base = base
        self.shift = float(shift)
        self.scale = float(scale)

    def state_value(self, observations: np.ndarray) -> np.ndarray:
        """The action-free part: mean (``state_max``: max) over actions, transformed: (B,)."""
        table = self.reward.all_actions(observations)
        raw = table.max(axis=1) if self.base == "state_max" else table.mean(axis=1)
        return ((raw - self.shift) / self.scale).astype(np.float32)

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        if self.base == "state_action":
            return ((self.reward(observations, actions) - self.shift) / self.scale).astype(np.float32)
        if len(np.asarray(actions).reshape(-1)) != len(observations):
            raise ValueError(f"got {len(observations)} observations but {np.asarray(actions).size} actions")
        return self.state_value(observations)


def make_reward(learned: LearnedReward, mode: str, demos: DemonstrationBuffer) -> tuple[ModeReward, bool]:
    """The reward of ``mode`` (see :func:`parse_mode`), statistics from the demonstrations: ``(reward, shaped)``.

    ``normalised`` standardises by the reward's mean and std on the demonstrations. ``signed`` standardises, then
    shifts so the reward is <= 0 on the demonstrations when they end by termination (the goal: a cost, so ending
    sooner pays) and >= 0 when the time limit cuts them (survival pays): an arbitrary offset of ``R_w`` (the
    one-hot action features sum to a constant) cannot then reward ending an episode the expert keeps going, or
    prolonging one it ends. ``shaped`` asks for :class:`PotentialShaping` with the reward's state-only value.
    """
    base, transforms = parse_mode(mode)
    reward = ModeReward(learned, base)
    if transforms & {"normalised", "signed"}:
        flat = demos.flat()
        values = reward(flat["observations"], flat["actions"]).astype(np.float64)
        shift, scale = float(values.mean()), max(float(values.std()), 1e-8)
        if "signed" in transforms:  # did the expert end its episodes (goal reached) or keep going (cut by the limit)?
            ends = flat["terminations"][np.cumsum(demos.trajectory_lengths()) - 1]
            shift = float(values.max() if ends.mean() > 0.5 else values.min())
        reward = ModeReward(learned, base, shift, scale)
    return reward, "shaped" in transforms


class PotentialShaping(VecEnvWrapper):
    """Add ``gamma Phi(s') - Phi(s)`` to the reward (Ng, Harada & Russell, 1999): the optimal policies stay those of
    the reward underneath. ``Phi = 0`` after a true termination, and ``s'`` is the terminal observation on a reset."""

    def __init__(self, venv: VecEnv, potential: Callable[[np.ndarray], np.ndarray], gamma: float) -> None:
        super().__init__(venv)
        self.potential = potential
        self.gamma = gamma
        self._phi = np.zeros(venv.num_envs, dtype=np.float32)

    def reset(self) -> Any:
        obs = self.venv.reset()
        self._phi = self.potential(obs)  # type: ignore[arg-type]
        return obs

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        nxt = np.array(obs, copy=True)
        for i in np.flatnonzero(dones):
            nxt[i] = infos[i]["terminal_observation"]
        terminated = dones & ~np.array([info.get("TimeLimit.truncated", False) for info in infos])
        phi_next = np.where(terminated, 0.0, self.potential(nxt))
        shaped = rewards + self.gamma * phi_next - self._phi
        # After a reset ``obs`` already starts the next episode: that state's potential is the next step's Phi(s).
        self._phi = np.where(dones, self.potential(obs), phi_next).astype(np.float32)  # type: ignore[arg-type]
        return obs, shaped.astype(np.float32), dones, infos


# ----- agents ------------------------------------------------------------------------------------------------------
def agent_config(agent: str, env_id: str, scale: float = 1.0, path: str | Path = AGENTS_YML) -> dict[str, Any]:
    """The zoo entry of ``agent`` for ``env_id`` (a variant takes its original's), budget scaled; JSON-able."""
    data = read_yaml(path)
    if agent not in data:
        raise ConfigError(f"{path} has no {agent!r} section; has {sorted(data)}")
    hyper = env_hyperparams(data[agent], VARIANTS.get(env_id, (env_id,))[0], f"{path}:{agent}")
    n_timesteps = max(int(float(hyper.pop("n_timesteps")) * scale), 1)
    if "learning_starts" in hyper:  # a scaled-down smoke budget must still train at all
        hyper["learning_starts"] = min(int(hyper["learning_starts"]), n_timesteps // 5)
    return {
        "algo": agent,
        "n_timesteps": n_timesteps,
        "n_envs": int(hyper.pop("n_envs", 1)),
        "normalize": bool(hyper.pop("normalize", False)),
        "policy": hyper.pop("policy", "MlpPolicy"),
        "kwargs": hyper,
    }


def _decode(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Zoo strings to objects: ``lin_x`` schedules, activation names."""
    out = dict(kwargs)
    for key, value in kwargs.items():
        if isinstance(value, str) and value.startswith("lin_"):
            start = float(value.removeprefix("lin_"))
            out[key] = lambda progress, start=start: progress * start  # progress_remaining runs from 1 to 0
    if "activation_fn" in out.get("policy_kwargs", {}):
        out["policy_kwargs"] = {
            **out["policy_kwargs"],
            "activation_fn": resolve_activation(out["policy_kwargs"]["activation_fn"]),
        }
    return out


def train_agent(
    cfg: dict[str, Any], env_id: str, seed: int, reward: ModeReward | None = None, shaped: bool = False
) -> tuple[Any, VecNormalize | None]:
    """Train a fresh agent on ``env_id``, on ``reward`` when given (else the true reward)."""
    kwargs = _decode(cfg["kwargs"])
    venv: VecEnv = make_vec_env(env_id, n_envs=cfg["n_envs"], seed=seed)  # Monitor inside: logs the TRUE return
    if reward is not None:
        venv = LearnedRewardVecEnvWrapper(venv, reward)
        if shaped:
            venv = PotentialShaping(venv, reward.state_value, kwargs.get("gamma", 0.99))
    norm = VecNormalize(venv, gamma=kwargs.get("gamma", 0.99)) if cfg["normalize"] else None
    model = ALGOS[cfg["algo"]](cfg["policy"], norm or venv, seed=seed, device="cpu", verbose=0, **kwargs)
    model.learn(cfg["n_timesteps"])
    return model, norm


def score(policy: Any, env_id: str, episodes: int, seed: int, norm: VecNormalize | None = None) -> tuple[float, float]:
    """Mean and std of the TRUE return of ``episodes`` deterministic episodes (observations normalised as trained)."""
    venv: VecEnv = make_vec_env(env_id, n_envs=1, seed=seed)
    if norm is not None:
        venv = VecNormalize(venv, training=False, norm_reward=False)
        venv.obs_rms = norm.obs_rms
    mean, std = evaluate_policy(policy, venv, n_eval_episodes=episodes, deterministic=True)
    return float(mean), float(std)  # type: ignore[arg-type]  # floats without return_episode_rewards


# ----- jobs ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """One run. ``condition``: ``learned`` (agent on R_w), ``true`` (agent on the true reward, ``n_demos`` 0) or
    ``copied`` (``agent`` is ``tril`` or ``batchirl``: the policy learned from the demos, run as is)."""

    env_id: str
    target: str
    n_demos: int
    seed: int
    agent: str
    condition: str
    reward_mode: str
    config: dict[str, Any] = field(hash=False, compare=False)

    @property
    def key(self) -> tuple[str, str, int, int, str, str, str, str]:
        """What identifies a finished run in the CSV."""
        return (
            self.env_id,
            self.target,
            self.n_demos,
            self.seed,
            self.agent,
            self.condition,
            self.reward_mode,
            config_hash(self.config),
        )


def build_jobs(
    envs: Sequence[str],
    n_demos: Sequence[int],
    seeds: Sequence[int],
    agents: Sequence[str],
    modes: Sequence[str],
    targets: Sequence[str],
    scale: float,
    irl: dict[str, Any],
    episodes: int,
) -> list[Job]:
    """Every run: per target, the learned-reward agents, the true-reward agents and the copied policies."""
    jobs = []
    for env_id in envs:
        for target in [env_id if t == "original" else VARIANT_OF[env_id] for t in targets]:
            for agent in agents:
                cfg = agent_config(agent, target, scale)
                jobs += [
                    Job(env_id, target, 0, s, agent, "true", "true", {"agent": cfg, "episodes": episodes})
                    for s in seeds
                ]
                learned = {"agent": cfg, "irl": irl, "episodes": episodes}
                jobs += [
                    Job(env_id, target, n, s, agent, "learned", m, learned)
                    for n in n_demos
                    for m in modes
                    for s in seeds
                ]
            jobs += [
                Job(env_id, target, n, s, p, "copied", "-", {"irl": irl, "episodes": episodes})
                for n in n_demos
                for s in seeds
                for p in ("tril", "batchirl")
            ]
    return jobs


def irl_path(out: str | Path, env_id: str, n_demos: int, seed: int, irl: dict[str, Any]) -> Path:
    """Cache file of the BatchIRL model of ``(env, n_demos, seed)`` under this IRL config."""
    return Path(out) / "models" / f"{env_id.replace('/', '_')}_n{n_demos}_s{seed}_{config_hash(irl)}.zip"


def train_irl(spec: tuple[str, int, int, dict[str, Any], str]) -> str:
    """Train and cache one BatchIRL model unless cached (seconds also in a ``.json``); returns a line for the log.

    A failure is reported, not raised: each of the model's runs then records it and the other runs go on.
    """
    from sb3_batchirl.common.save_util import ModelFileError
    from sb3_batchirl.data.bundled import load_demonstrations
    from sb3_batchirl.irl.batch_irl import BatchIRL

    env_id, n_demos, seed, irl, path = spec
    if Path(path).is_file():
        try:
            BatchIRL.load(path, device="cpu")
            return "cached"
        except ModelFileError as err:  # written by an older layout of the networks: train it again
            stale = f"cache unreadable ({str(err)[:80]}...), trained again: "
    else:
        stale = ""
    began = time.perf_counter()
    try:
        with _single_thread():  # parallel workers share the cores
            buffer = load_demonstrations(env_id).subsample(n_demos, seed=seed)
            model = BatchIRL("MlpPolicy", buffer, seed=seed, device="cpu", **irl).learn()
    except Exception as err:
        return f"FAILED {type(err).__name__}: {err}"
    meta = {
        "seconds": time.perf_counter() - began,
        "best_iteration": model.best_iteration,
        "iterations": len(model.history) - 1,
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).with_suffix(".json").write_text(json.dumps(meta))
    model.save(path)  # last: the .zip's presence means the cache entry is complete
    return f"{stale}{meta['seconds']:.1f}s, {meta['iterations']} IRL iterations, best {meta['best_iteration']}"


def _reward_check(reward: ModeReward, demos: DemonstrationBuffer, target: str, seed: int) -> dict[str, float]:
    # Is R_w at least higher on the expert's (s, a) than on a random policy's, which is where training starts?
    env = gym.make(target)
    env.action_space.seed(seed)
    means = [
        float(reward(f["observations"], f["actions"]).mean())
        for f in (demos.flat(), collect_demonstrations(random_policy(env), env, 5, seed=seed).flat())
    ]
    return {"reward_demo": means[0], "reward_random": means[1]}


def _policy(job: Job, out: str, full: DemonstrationBuffer, row: dict[str, Any]) -> tuple[Any, VecNormalize | None]:
    """The policy ``job`` scores: a fresh agent (on the true or the learned reward) or a copied one."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    if job.condition == "true":
        return train_agent(job.config["agent"], job.target, job.seed)
    path = irl_path(out, job.env_id, job.n_demos, job.seed, job.config["irl"])
    if not path.is_file():
        raise FileNotFoundError(f"no BatchIRL model {path}: its training failed (see the log)")
    row["irl_seconds"] = json.loads(path.with_suffix(".json").read_text())["seconds"]
    model = BatchIRL.load(path, device="cpu")
    if job.condition == "copied":
        return (model.tril if job.agent == "tril" else model), None
    demos = full.subsample(job.n_demos, seed=job.seed)  # the very demonstrations BatchIRL learned from
    reward, shaped = make_reward(model.learned_reward, job.reward_mode, demos)
    row.update(_reward_check(reward, demos, job.target, job.seed))
    return train_agent(job.config["agent"], job.target, job.seed, reward, shaped)


def run_job(job: Job, out: str) -> dict[str, Any]:
    """Train (if an agent) and score one run; a failure becomes a row with ``status="error"``."""
    from sb3_batchirl.data.bundled import load_demonstrations

    began = time.perf_counter()
    full = load_demonstrations(job.env_id)
    expert, random = float(full.expert_return), float(full.random_return)  # type: ignore[arg-type]
    row: dict[str, Any] = {
        "env": job.env_id,
        "target": job.target,
        "n_demos": job.n_demos,
        "seed": job.seed,
        "agent": job.agent,
        "condition": job.condition,
        "reward_mode": job.reward_mode,
        "config_hash": config_hash(job.config),
        "episodes": job.config["episodes"],
        "expert_return": expert,
        "random_return": random,
        "config": job.config,
        "timesteps": job.config.get("agent", {}).get("n_timesteps", 0),
    }
    try:
        with _single_thread():  # parallel runs share the cores
            policy, norm = _policy(job, out, full, row)
            mean, std = score(policy, job.target, job.config["episodes"], EVAL_SEED_OFFSET + job.seed, norm)
        row.update(status="ok", return_mean=mean, return_std=std, score=normalised(mean, expert, random))
    except Exception as err:  # one failed run is recorded, not fatal to the benchmark
        row.update(status="error", error=f"{type(err).__name__}: {err}")
    row.update(seconds=time.perf_counter() - began, finished_at=time.strftime("%Y-%m-%dT%H:%M:%S"))
    return row


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's command line (options left out take :data:`FULL`'s values, or :data:`QUICK`'s)."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.transfer",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--envs", nargs="+", help=f"original tasks (default {' '.join(FULL['envs'])})")
    parser.add_argument("--n-demos", type=int, nargs="+", help="|D_e| values (default 10 100)")
    parser.add_argument("--seeds", type=int, nargs="+", help="default 0 1 2")
    parser.add_argument("--agents", nargs="+", choices=sorted(ALGOS), default=["dqn", "ppo"])
    parser.add_argument("--reward-modes", nargs="+", help=f"default {' '.join(FULL['reward_modes'])}")
    parser.add_argument("--targets", nargs="+", choices=("original", "variant"), default=["original", "variant"])
    parser.add_argument("--timesteps-scale", type=float, help="times the zoo's n_timesteps (default 1.0)")
    parser.add_argument("--episodes", type=int, help="scoring episodes per run (default 20)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY:VALUE", help="BatchIRL overrides (dotted nest)")
    parser.add_argument("--quick", action="store_true", help="smoke run: one env, 10 demos, seed 0, tiny budgets")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--retry-failed", action="store_true", help="redo runs recorded with an error")
    parser.add_argument("--report-all", action="store_true", help="tabulate every run in OUT/runs.csv, not only these")
    parser.add_argument("--report-only", action="store_true", help="run nothing: tabulate every run in OUT/runs.csv")
    parser.add_argument("--out", help="output folder (default benchmarks/results/transfer; --quick: ..._quick)")
    return parser


def settings_from(args: argparse.Namespace) -> dict[str, Any]:
    """The arguments, with the defaults of :data:`QUICK` (``--quick``) or :data:`FULL` where not given."""
    from sb3_batchirl.cli.zoo import deep_merge, parse_overrides

    defaults = QUICK if args.quick else FULL
    st = {key: defaults[key] if getattr(args, key) is None else getattr(args, key) for key in FULL}
    irl = {k: v for k, v in QUICK_OVERRIDES.items() if k != "scirl"} if args.quick else {}  # scirl: not BatchIRL's
    st.update(
        agents=args.agents, targets=args.targets, quick=args.quick, irl=deep_merge(irl, parse_overrides(args.set))
    )
    for mode in st["reward_modes"]:
        parse_mode(mode)  # fail before anything trains
    if st["episodes"] < 1 or args.workers < 1 or not st["timesteps_scale"] > 0:
        raise ValueError("--episodes and --workers must be >= 1 and --timesteps-scale > 0")
    return st


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark (resuming from ``OUT/runs.csv``) and write the reports."""
    args = build_parser().parse_args(argv)
    try:
        st = settings_from(args)
    except (ValueError, ConfigError) as err:
        raise SystemExit(f"error: {err}") from err
    st["report_only"] = args.report_only  # its summary's other settings are defaults, not what made the rows
    out, csv_path = Path(st["out"]), Path(st["out"]) / "runs.csv"
    jobs = build_jobs(
        st["envs"],
        st["n_demos"],
        st["seeds"],
        st["agents"],
        st["reward_modes"],
        st["targets"],
        st["timesteps_scale"],
        st["irl"],
        st["episodes"],
    )
    todo = []
    if not args.report_only:
        todo = results.pending_jobs(jobs, results.read_rows(csv_path), args.retry_failed)
        print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already in {csv_path}, {len(todo)} to do", flush=True)
    specs = sorted({(j.env_id, j.n_demos, j.seed) for j in todo if j.condition != "true"})
    irl_specs = [(e, n, s, st["irl"], str(irl_path(out, e, n, s, st["irl"]))) for e, n, s in specs]
    log_irl = lambda spec, msg: print(f"BatchIRL {spec[0]} |D_e|={spec[1]} seed {spec[2]}: {msg}", flush=True)  # noqa: E731
    results.execute(train_irl, irl_specs, args.workers, log_irl)
    done = iter(range(1, len(todo) + 1))

    def on_row(job: Job, row: dict[str, Any]) -> None:
        results.append_row(csv_path, row)
        print(f"[{next(done)}/{len(todo)}] {results.progress_line(row)}", flush=True)

    results.execute(functools.partial(run_job, out=str(out)), todo, args.workers, on_row)
    wanted = {job.key for job in jobs}
    latest = {results.row_key(r): r for r in results.read_rows(csv_path)}  # of repeated runs, the last
    every = args.report_all or args.report_only
    print(results.write_reports(out, [row for key, row in latest.items() if every or key in wanted], st))
    print(f"wrote {csv_path}, {out / 'table.md'}, {out / 'summary.json'} and {out / 'transfer.png'}")


if __name__ == "__main__":
    main()
