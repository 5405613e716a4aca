"""What a learned reward is worth: fresh online agents trained on it, scored by the TRUE return.

For each task, |D_e| and seed, each reward source (:data:`~benchmarks.transfer_rewards.SOURCES`: BatchIRL, the
paper's loop, LSTD-mu, SCIRL, RED, ``log pi_BC``, a constant of the data's sign) is learned from the same bundled
demonstrations; BatchIRL-type models are cached under ``OUT/models``. The reward (in a reward mode) replaces the
simulator's and a fresh SB3 agent (DQN or PPO with rl-baselines3-zoo's hyperparameters,
``zoo_configs/transfer_agents.yml``, the same budget for every reward) trains online on it; the greedy agent is then
scored by the true return of ``--episodes`` episodes, normalised ``(R - R_random) / (R_expert - R_random)`` with the
bundled data's references. References: the same agent trained on the target's true reward (``--rewards true``),
and TRIL's ``pi_0`` and BatchIRL's own policy copied as is (``copied``).

Targets: ``original`` (the task the demonstrations come from), ``variant`` (its changed-dynamics variant,
:mod:`sb3_batchirl.envs.variants`), ``fixed_horizon`` and ``fixed_horizon_variant`` (their fixed-horizon versions,
:mod:`sb3_batchirl.envs.fixed_horizon`: no early end, so a reward of one sign teaches nothing). An agent trained in
a fixed-horizon env is scored in the env it was made from, by that task's true return. The rewards and the copied
policies are always learned on the original task.

Reward modes (:func:`~benchmarks.transfer_rewards.make_reward`): a base, ``state_action`` (``r(s, a)``),
``state_only`` or ``state_max`` (mean or max over actions), and ``+``-joined transforms ``normalised``, ``signed``
and ``shaped``. ``--reward-modes`` applies to ``learned``, ``--baseline-modes`` to the other learned rewards; the
``sign`` and ``antisign`` constants are used as they are.

One CSV row per run is appended to ``OUT/runs.csv`` as it finishes; rows already there are skipped, so a killed
benchmark resumes. A run's identity holds its source's settings, the learned reward's tail always among them
(``reward_tail``, whether ``--set`` or BatchIRL's default chose it), and the model-file version. Then
``OUT/table.md`` (fixed-horizon targets first, original tasks second), ``OUT/summary.json`` and ``OUT/transfer.png``
are written.

    python -m benchmarks.transfer --envs CartPole-v1 MountainCar-v0 Acrobot-v1 --n-demos 10 100 \\
        --seeds 0 1 2 --agents dqn ppo --reward-modes state_action state_only+normalised \\
        --out benchmarks/results/transfer
    python -m benchmarks.transfer --targets fixed_horizon --rewards true sign learned --n-demos 100 \\
        --agents ppo --out benchmarks/results/transfer_fixed_horizon
    python -m benchmarks.transfer --quick        # smoke run: one env, tiny budgets
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
from stable_baselines3.common.vec_env import VecNormalize

import sb3_batchirl.envs  # noqa: F401  (registers the variants and fixed-horizon envs, also in spawned workers)
from benchmarks import transfer_plots as results
from benchmarks.grid import EVAL_SEED_OFFSET, QUICK_OVERRIDES, _single_thread, config_hash
from benchmarks.quality import normalised
from benchmarks.transfer_agents import ALGOS, agent_config, score, scoring_env, train_agent
from benchmarks.transfer_rewards import (
    BATCHIRL_SOURCES,
    CONSTANT_SOURCES,
    SOURCES,
    ModeReward,
    baseline_reward,
    make_reward,
    parse_mode,
    source_config,
)
from sb3_batchirl.common.kwargs_check import ConfigError
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.collect import collect_demonstrations, random_policy
from sb3_batchirl.envs.fixed_horizon import FIXED_HORIZON_OF
from sb3_batchirl.envs.variants import VARIANTS

TARGETS = ("original", "variant", "fixed_horizon", "fixed_horizon_variant")
REWARDS = ("true", "copied", *SOURCES)
#: Defaults of the full benchmark and of ``--quick`` (command-line options override them).
FULL: dict[str, Any] = {
    "envs": ["CartPole-v1", "MountainCar-v0", "Acrobot-v1"],
    "n_demos": [10, 100],
    "seeds": [0, 1, 2],
    "reward_modes": ["state_action", "state_only", "normalised"],
    "baseline_modes": ["state_action+signed"],
    "timesteps_scale": 1.0,
    "episodes": 20,
    "out": "benchmarks/results/transfer",
}
QUICK: dict[str, Any] = {
    "envs": ["CartPole-v1"],
    "n_demos": [10],
    "seeds": [0],
    "reward_modes": ["state_action", "state_only+signed"],
    "baseline_modes": ["state_action+signed"],
    "timesteps_scale": 0.01,
    "episodes": 5,
    "out": "benchmarks/results/transfer_quick",
}
VARIANT_OF = {original: variant for variant, (original, _) in VARIANTS.items()}


def target_env(env_id: str, target: str) -> str:
    """The env id of ``target`` (one of :data:`TARGETS`) for the original task ``env_id``."""
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    task = VARIANT_OF[env_id] if target.endswith("variant") else env_id
    return FIXED_HORIZON_OF[task] if target.startswith("fixed_horizon") else task


# ----- jobs ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """One run. ``condition``: a reward source of :data:`~benchmarks.transfer_rewards.SOURCES` (``learned`` is
    BatchIRL: an agent on that reward), ``true`` (an agent on the target's true reward, ``n_demos`` 0) or ``copied``
    (``agent`` is ``tril`` or ``batchirl``: the policy learned from the demos, run as is)."""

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


def _model_version(source: str) -> dict[str, int]:
    """A BatchIRL source's model-file version, part of its runs' identity: a new version may score the same
    weights differently (its reward transform), so a run made under an older one is not reused."""
    from sb3_batchirl.irl.batch_irl import BATCHIRL_FILE_VERSION

    return {"batchirl_file_version": BATCHIRL_FILE_VERSION} if source in BATCHIRL_SOURCES else {}


def _agent_jobs(env_id: str, target: str, agent: str, st: dict[str, Any]) -> list[Job]:
    cfg, jobs = agent_config(agent, target, st["timesteps_scale"]), []
    base = {"agent": cfg, "episodes": st["episodes"]}
    for source in st["rewards"]:
        if source == "true":
            jobs += [Job(env_id, target, 0, s, agent, "true", "true", base) for s in st["seeds"]]
            continue
        if source == "copied":
            continue
        key = "irl" if source in BATCHIRL_SOURCES else "reward"
        config = {**base, key: source_config(source, st["overrides"]), **_model_version(source)}
        modes = ["-"] if source in CONSTANT_SOURCES else st["reward_modes" if source == "learned" else "baseline_modes"]
        jobs += [
            Job(env_id, target, n, s, agent, source, m, config)
            for n in st["n_demos"]
            for m in modes
            for s in st["seeds"]
        ]
    return jobs


def build_jobs(st: dict[str, Any]) -> list[Job]:
    """Every run of the settings ``st`` (:func:`settings_from`): per target, per agent, per reward source."""
    jobs, version = [], _model_version("learned")
    irl = source_config("learned", st["overrides"])
    for env_id in st["envs"]:
        for target in [target_env(env_id, t) for t in st["targets"]]:
            for agent in st["agents"]:
                jobs += _agent_jobs(env_id, target, agent, st)
            if "copied" in st["rewards"]:
                jobs += [
                    Job(env_id, target, n, s, p, "copied", "-", {"irl": irl, "episodes": st["episodes"], **version})
                    for n in st["n_demos"]
                    for s in st["seeds"]
                    for p in ("tril", "batchirl")
                ]
    return jobs


def irl_path(out: str | Path, env_id: str, n_demos: int, seed: int, irl: dict[str, Any]) -> Path:
    """Cache file of the BatchIRL model of ``(env, n_demos, seed)`` under this IRL config and model-file version
    (a file of an older version gives the reward that version defined)."""
    from sb3_batchirl.irl.batch_irl import BATCHIRL_FILE_VERSION

    key = config_hash({**irl, "batchirl_file_version": BATCHIRL_FILE_VERSION})
    return Path(out) / "models" / f"{env_id.replace('/', '_')}_n{n_demos}_s{seed}_{key}.zip"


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
    # Is the reward at least higher on the expert's (s, a) than on a random policy's, where training starts?
    env = gym.make(target)
    env.action_space.seed(seed)
    means = [
        float(reward(f["observations"], f["actions"], f["next_observations"]).mean())
        for f in (demos.flat(), collect_demonstrations(random_policy(env), env, 5, seed=seed).flat())
    ]
    return {"reward_demo": means[0], "reward_random": means[1]}


def _reward(job: Job, out: str, demos: DemonstrationBuffer, row: dict[str, Any]) -> tuple[ModeReward, bool]:
    """The reward ``job``'s agent trains on, learned from ``demos`` (BatchIRL-type: the cached model)."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    if job.condition in CONSTANT_SOURCES:
        return ModeReward(baseline_reward(job.condition, job.env_id, demos, job.seed, {})), False
    if job.condition not in BATCHIRL_SOURCES:
        began = time.perf_counter()
        with _single_thread():
            learned = baseline_reward(job.condition, job.env_id, demos, job.seed, job.config["reward"])
        row["irl_seconds"] = time.perf_counter() - began
        return make_reward(learned, job.reward_mode, demos)
    path = irl_path(out, job.env_id, job.n_demos, job.seed, job.config["irl"])
    if not path.is_file():
        raise FileNotFoundError(f"no BatchIRL model {path}: its training failed (see the log)")
    row["irl_seconds"] = json.loads(path.with_suffix(".json").read_text())["seconds"]
    return make_reward(BatchIRL.load(path, device="cpu").learned_reward, job.reward_mode, demos)


def _policy(job: Job, out: str, full: DemonstrationBuffer, row: dict[str, Any]) -> tuple[Any, VecNormalize | None]:
    """The policy ``job`` scores: a fresh agent (on the true or a learned reward) or a copied one."""
    from sb3_batchirl.irl.batch_irl import BatchIRL

    if job.condition == "true":
        return train_agent(job.config["agent"], job.target, job.seed)
    if job.condition == "copied":
        path = irl_path(out, job.env_id, job.n_demos, job.seed, job.config["irl"])
        if not path.is_file():
            raise FileNotFoundError(f"no BatchIRL model {path}: its training failed (see the log)")
        row["irl_seconds"] = json.loads(path.with_suffix(".json").read_text())["seconds"]
        model = BatchIRL.load(path, device="cpu")
        return (model.tril if job.agent == "tril" else model), None
    demos = full.subsample(job.n_demos, seed=job.seed)  # the very demonstrations BatchIRL learned from
    reward, shaped = _reward(job, out, demos, row)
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
            seed = EVAL_SEED_OFFSET + job.seed
            mean, std = score(policy, scoring_env(job.target), job.config["episodes"], seed, norm)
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
    add = parser.add_argument
    add("--envs", nargs="+", help=f"original tasks (default {' '.join(FULL['envs'])})")
    add("--n-demos", type=int, nargs="+", help="|D_e| values (default 10 100)")
    add("--seeds", type=int, nargs="+", help="default 0 1 2")
    add("--agents", nargs="+", choices=sorted(ALGOS), default=["dqn", "ppo"])
    add("--rewards", nargs="+", choices=REWARDS, default=["learned", "true", "copied"], help="conditions to run")
    add("--reward-modes", nargs="+", help=f"modes of 'learned' (default {' '.join(FULL['reward_modes'])})")
    add("--baseline-modes", nargs="+", help="modes of the other learned rewards (default state_action+signed)")
    add("--targets", nargs="+", choices=TARGETS, default=["original", "variant"])
    add("--timesteps-scale", type=float, help="times the zoo's n_timesteps (default 1.0)")
    add("--episodes", type=int, help="scoring episodes per run (default 20)")
    add("--set", nargs="*", default=[], metavar="KEY:VALUE", help="BatchIRL overrides (dotted nest; source.key: one's)")
    add("--quick", action="store_true", help="smoke run: one env, 10 demos, seed 0, tiny budgets")
    add("--workers", type=int, default=1)
    add("--retry-failed", action="store_true", help="redo runs recorded with an error")
    add("--report-all", action="store_true", help="tabulate every run in OUT/runs.csv, not only these")
    add("--report-only", action="store_true", help="run nothing: tabulate every run in OUT/runs.csv")
    add("--out", help="output folder (default benchmarks/results/transfer; --quick: ..._quick)")
    return parser


def settings_from(args: argparse.Namespace) -> dict[str, Any]:
    """The arguments, with the defaults of :data:`QUICK` (``--quick``) or :data:`FULL` where not given."""
    from sb3_batchirl.cli.zoo import deep_merge, parse_overrides

    defaults = QUICK if args.quick else FULL
    st = {key: defaults[key] if getattr(args, key) is None else getattr(args, key) for key in FULL}
    quick = {k: v for k, v in QUICK_OVERRIDES.items() if k != "scirl"} if args.quick else {}
    if args.quick:  # the baselines' own budgets shrink too
        quick.update(scirl=QUICK_OVERRIDES["scirl"], red={"n_steps": 100})
    st.update(
        agents=args.agents,
        targets=args.targets,
        rewards=args.rewards,
        quick=args.quick,
        overrides=deep_merge(quick, parse_overrides(args.set)),
    )
    st["irl"] = source_config("learned", st["overrides"])
    for mode in (*st["reward_modes"], *st["baseline_modes"]):
        parse_mode(mode)  # fail before anything trains
    if st["episodes"] < 1 or args.workers < 1 or not st["timesteps_scale"] > 0:
        raise ValueError("--episodes and --workers must be >= 1 and --timesteps-scale > 0")
    return st


def _train_models(jobs: Sequence[Job], out: Path, workers: int) -> None:
    """Train (or find cached) every BatchIRL-type model the jobs need."""
    specs = sorted(
        {
            (j.env_id, j.n_demos, j.seed, json.dumps(j.config["irl"], sort_keys=True))
            for j in jobs
            if j.condition in (*BATCHIRL_SOURCES, "copied")
        }
    )
    irl_specs = [(e, n, s, json.loads(c), str(irl_path(out, e, n, s, json.loads(c)))) for e, n, s, c in specs]
    log_irl = lambda spec, msg: print(f"BatchIRL {spec[0]} |D_e|={spec[1]} seed {spec[2]}: {msg}", flush=True)  # noqa: E731
    results.execute(train_irl, irl_specs, workers, log_irl)


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark (resuming from ``OUT/runs.csv``) and write the reports."""
    args = build_parser().parse_args(argv)
    try:
        st = settings_from(args)
        jobs = build_jobs(st)
    except (ValueError, ConfigError) as err:
        raise SystemExit(f"error: {err}") from err
    st["report_only"] = args.report_only  # its summary's other settings are defaults, not what made the rows
    out, csv_path = Path(st["out"]), Path(st["out"]) / "runs.csv"
    todo = []
    if not args.report_only:
        todo = results.pending_jobs(jobs, results.read_rows(csv_path), args.retry_failed)
        print(f"{len(jobs)} runs, {len(jobs) - len(todo)} already in {csv_path}, {len(todo)} to do", flush=True)
    _train_models(todo, out, args.workers)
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
