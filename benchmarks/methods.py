"""One run of the Fig. 3 grid: its data, its method (demonstrations -> a policy, and a reward if learned), its score.

Every method gets the same subsample of demonstrations and splits it 70/30 by trajectory with the run's seed,
exactly as :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` does inside ``learn``: TRIL, IL and SCIRL therefore see
BatchIRL's own training and validation trajectories, and TRIL trained alone reproduces BatchIRL's ``pi_0``.

Overrides (``--set key:value`` of the runner) go to the BatchIRL-based methods; a key prefixed by a method name
(``scirl.n_iterations:200``, ``lstd_mu.estimator_kwargs.reg:1e-2``, ``il.max_steps:500``) reaches that method only.
TRIL and IL take the shared ``tril_kwargs`` so a budget change applies to every TRIL in the grid; SCIRL takes the
shared solver budget (``solver_steps``, ``solver_kwargs``, ``policy_kwargs``, ``gamma``) since the spec gives it
BatchIRL's per-iteration MDP solver.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_batchirl.cli.zoo import deep_merge
from sb3_batchirl.data.buffer import DemonstrationBuffer

__all__ = [
    "BASELINE_FEATURES",
    "METHOD_NAMES",
    "PAPER_LOOP",
    "MethodOutput",
    "RandomPolicy",
    "RunSpec",
    "data_source",
    "deep_merge",
    "ensure_data",
    "env_references",
    "generated_path",
    "method_config",
    "run_method",
    "score_policy",
    "versions",
]

#: Every method the grid knows, in the order of the table's columns.
METHOD_NAMES = ("batchirl", "lstd_mu", "scirl", "tril", "il", "random")
BUNDLED_TRAJECTORIES = 100  # trajectories per env in the package's data; larger sizes need a generated file
GENERATION_SEED = 0  # seeds the expert's rollouts of a generated file (part of the runs' config)
#: The paper's loop in BatchIRL's keywords (no contrast, the max-margin QP): LSTD-mu's weight step, here and in the
#: transfer benchmark, whatever BatchIRL's default weight step is.
PAPER_LOOP: dict[str, Any] = {"contrast": None, "weight_method": "max_margin"}
#: Feature maps of the linear baselines (LSTD-mu, SCIRL): the paper's hand-made ones, or TRIL's learned ones.
BASELINE_FEATURES = ("handmade", "tril")


@dataclass
class MethodOutput:
    """What a method hands back.

    :param policy: anything with SB3's ``predict(obs, state, episode_start, deterministic)``
    :param reward: the learned reward ``(obs, actions) -> rewards``, or None for pure imitation / random
    :param info: small JSON-able diagnostics recorded with the run
    """

    policy: Any
    reward: Callable[..., np.ndarray] | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RunSpec:
    """One run's inputs.

    :param env_id: the gymnasium id (names the hand-made features)
    :param buffer: the run's demonstrations, before the 70/30 split
    :param seed: seeds the split and every network
    :param config: the method's settings, from :func:`method_config`
    :param device: torch device
    """

    env_id: str
    buffer: DemonstrationBuffer
    seed: int
    config: dict[str, Any]
    device: str = "cpu"


class RandomPolicy:
    """The uniform random policy, seeded, with SB3's ``predict`` signature.

    :param observation_space: the env's observation space (tells a single observation from a batch)
    :param action_space: a ``Discrete`` action space
    :param seed: seeds the draws
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Discrete, seed: int = 0) -> None:
        self.observation_space = observation_space
        self.action_space = action_space
        self._rng = np.random.default_rng(seed)

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[np.ndarray, None]:
        """One uniform action per observation: an array for a batch, a scalar array for a single observation."""
        single = np.shape(observation) == self.observation_space.shape
        start, size = int(self.action_space.start), int(self.action_space.n)
        actions = self._rng.integers(start, start + size, size=None if single else len(observation))
        return np.asarray(actions), None


def _batchirl_default(name: str) -> Any:
    # Read from BatchIRL's signature so the baselines follow its defaults if they ever change.
    from sb3_batchirl.irl.batch_irl import BatchIRL

    return inspect.signature(BatchIRL.__init__).parameters[name].default


def method_config(method: str, overrides: dict[str, Any], baseline_features: str = "handmade") -> dict[str, Any]:
    """The settings one method runs with: only what changes its result, so it can be hashed for resuming.

    :param method: one of :data:`METHOD_NAMES`
    :param overrides: parsed ``--set`` overrides; top-level keys named after a method are that method's own
    :param baseline_features: feature map of ``lstd_mu`` and ``scirl``, one of :data:`BASELINE_FEATURES`
    """
    if method not in METHOD_NAMES:
        raise ValueError(f"unknown method {method!r}; choose from {METHOD_NAMES}")
    if baseline_features not in BASELINE_FEATURES:
        raise ValueError(f"baseline features must be one of {BASELINE_FEATURES}, got {baseline_features!r}")
    shared = {k: v for k, v in overrides.items() if k not in METHOD_NAMES}
    own = overrides.get(method, {})
    fraction = shared.get("validation_fraction", _batchirl_default("validation_fraction"))
    if method == "random":
        return dict(own)
    if method in ("tril", "il"):
        return {"tril_kwargs": deep_merge(shared.get("tril_kwargs", {}), own), "validation_fraction": fraction}
    if method == "batchirl":
        return {"batchirl_kwargs": deep_merge(shared, own)}
    if method == "lstd_mu":
        # The shared estimator_kwargs are DSFN's (LSTDMu rejects them); LSTD-mu's come from lstd_mu.estimator_kwargs.
        # The new reward's settings do not apply: LSTD-mu is the paper's baseline, in the paper's loop.
        dropped = ("estimator_kwargs", *PAPER_LOOP, "contrast_kwargs")
        kwargs = {k: v for k, v in shared.items() if k not in dropped}
        own_kwargs = {"estimator": "lstd_mu", "features": baseline_features, **own, **PAPER_LOOP}
        return {"batchirl_kwargs": deep_merge(kwargs, own_kwargs)}
    config = {
        "features": baseline_features,
        "scirl_kwargs": dict(own),
        "validation_fraction": fraction,
        "gamma": shared.get("gamma", _batchirl_default("gamma")),
        "solver_steps": shared.get("solver_steps", _batchirl_default("solver_steps")),
        "solver_kwargs": shared.get("solver_kwargs", {}),
        "policy_kwargs": shared.get("policy_kwargs"),
    }
    if baseline_features == "tril":
        config["tril_kwargs"] = shared.get("tril_kwargs", {})
    return config


def _split(spec: RunSpec, fraction: float) -> tuple[DemonstrationBuffer, DemonstrationBuffer]:
    train, val = spec.buffer.split((1.0 - fraction, fraction), seed=spec.seed)
    return train, val


def _run_batchirl(spec: RunSpec) -> MethodOutput:
    from sb3_batchirl.irl.batch_irl import BatchIRL

    model = BatchIRL("MlpPolicy", spec.buffer, seed=spec.seed, device=spec.device, **spec.config["batchirl_kwargs"])
    model.learn()
    best = model.history[model.best_iteration] if model.best_iteration is not None else model.history[-1]
    info = {
        "iterations": len(model.history) - 1,
        "best_iteration": model.best_iteration,
        "val_accuracy": best.val_accuracy,
        "distance": best.distance,
    }
    reward = model.learned_reward if model.best_iteration is not None else None
    return MethodOutput(model, reward, info)


def _train_tril(spec: RunSpec, tril_kwargs: dict[str, Any], fraction: float) -> tuple[Any, DemonstrationBuffer]:
    from sb3_batchirl.tril.tril import TRIL

    train, val = _split(spec, fraction)
    return TRIL(train, val, seed=spec.seed, device=spec.device, **tril_kwargs).learn(), val


def _run_tril(spec: RunSpec) -> MethodOutput:
    tril, val = _train_tril(spec, spec.config["tril_kwargs"], spec.config["validation_fraction"])
    return MethodOutput(tril.policy, None, {"val_accuracy": tril.validation_accuracy(val)})


def _run_il(spec: RunSpec) -> MethodOutput:
    # Behavioural cloning with TRIL's network: the transition channel's weight is forced to 0, whatever was set.
    kwargs = {**spec.config["tril_kwargs"], "transition_weight": 0.0}
    tril, val = _train_tril(spec, kwargs, spec.config["validation_fraction"])
    return MethodOutput(tril.policy, None, {"val_accuracy": tril.validation_accuracy(val)})


def _run_scirl(spec: RunSpec) -> MethodOutput:
    from sb3_batchirl.baselines.scirl import SCIRL
    from sb3_batchirl.features import handmade_feature_map

    cfg = spec.config
    train, _ = _split(spec, cfg["validation_fraction"])
    if cfg["features"] == "tril":
        feature_map = _train_tril(spec, cfg["tril_kwargs"], cfg["validation_fraction"])[0].feature_map()
    else:  # as BatchIRL's make_feature_map: the training split standardises the random features
        feature_map = handmade_feature_map(spec.env_id, train, seed=spec.seed)
    scirl = SCIRL(train, feature_map, gamma=cfg["gamma"], seed=spec.seed, **cfg["scirl_kwargs"]).learn()
    dqn_kwargs: dict[str, Any] = {"gamma": cfg["gamma"], "device": spec.device, **cfg["solver_kwargs"]}
    if cfg["policy_kwargs"] is not None:
        dqn_kwargs["policy_kwargs"] = cfg["policy_kwargs"]
    model = scirl.solve(cfg["solver_steps"], **dqn_kwargs)
    return MethodOutput(model, scirl.reward, {"classifier_accuracy": scirl.training_accuracy})


def _run_random(spec: RunSpec) -> MethodOutput:
    space = spec.buffer.action_space
    assert isinstance(space, spaces.Discrete)
    return MethodOutput(RandomPolicy(spec.buffer.observation_space, space, seed=spec.seed))


_RUNNERS: dict[str, Callable[[RunSpec], MethodOutput]] = {
    "batchirl": _run_batchirl,
    "lstd_mu": _run_batchirl,  # the same loop; method_config sets estimator="lstd_mu" and the baseline features
    "scirl": _run_scirl,
    "tril": _run_tril,
    "il": _run_il,
    "random": _run_random,
}


def run_method(method: str, spec: RunSpec) -> MethodOutput:
    """Train ``method`` on ``spec``'s data.

    :param method: one of :data:`METHOD_NAMES`
    :param spec: the run's data, seed and settings (``spec.config`` from :func:`method_config`)
    """
    if method not in _RUNNERS:
        raise ValueError(f"unknown method {method!r}; choose from {METHOD_NAMES}")
    return _RUNNERS[method](spec)


def versions() -> dict[str, str]:
    """Versions of the libraries a result depends on."""
    import gymnasium
    import stable_baselines3

    from sb3_batchirl.version import __version__

    return {
        "sb3_batchirl": __version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": th.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
    }


def score_policy(policy: Any, env_id: str, episodes: int, seed: int) -> tuple[float, float]:
    """Mean and standard deviation of the return of ``episodes`` deterministic episodes from seed ``seed``.

    :param policy: anything with SB3's ``predict``
    :param env_id: gymnasium id
    :param episodes: number of episodes
    :param seed: seeds the episodes' start states
    """
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: Monitor(gym.make(env_id))])
    env.seed(seed)  # applied at evaluate_policy's reset: every method meets the same start states
    try:
        returns, _ = evaluate_policy(
            policy, env, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True
        )
    finally:
        env.close()
    return float(np.mean(returns)), float(np.std(returns))


def data_source(n_trajectories: int) -> dict[str, Any]:
    """Where a run of ``n_trajectories`` draws its data from (recorded in its config)."""
    if n_trajectories <= BUNDLED_TRAJECTORIES:
        return {"source": "bundled"}
    return {"source": "generated", "n_total": n_trajectories, "seed": GENERATION_SEED}


def generated_path(out: str | Path, env_id: str, n_trajectories: int) -> Path:
    """Cache path of a generated demonstration file."""
    return Path(out) / "data" / f"{env_id}_{n_trajectories}traj_seed{GENERATION_SEED}.npz"


def ensure_data(needed: Iterable[tuple[str, int, str]]) -> None:
    """Generate with the bundled expert each demonstration file that is needed and not yet cached.

    :param needed: ``(env id, number of trajectories, path)`` of each file
    """
    from sb3_batchirl.data.bundled import generate_demonstrations

    for env_id, n, path in sorted(needed):
        if not Path(path).is_file():
            print(f"generating {n} expert trajectories of {env_id} into {path} (once; cached)", flush=True)
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            generate_demonstrations(env_id, n, seed=GENERATION_SEED).save(path)


def env_references(envs: Sequence[str]) -> dict[str, tuple[float, float]]:
    """``env -> (expert return, random return)`` measured with the bundled data (one reference for all sizes)."""
    from sb3_batchirl.data.bundled import load_demonstrations

    out = {}
    for env_id in envs:
        buf = load_demonstrations(env_id)
        expert, random = buf.expert_return, buf.random_return
        out[env_id] = (float("nan") if expert is None else expert, float("nan") if random is None else random)
    return out
