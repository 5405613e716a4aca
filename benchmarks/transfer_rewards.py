"""Rewards of the reward-transfer benchmark (:mod:`benchmarks.transfer`): the modes a learned reward is used in,
and the baseline rewards learned from the same demonstrations.

Reward sources (:data:`SOURCES`), the ``condition`` of a run: ``learned`` is BatchIRL at the run's settings;
``paper_loop`` is BatchIRL with ``contrast=None`` (the paper's loop; where BatchIRL has no ``contrast`` option yet,
its default, which is that loop); ``lstd_mu`` is the same loop with LSTD-mu and the hand-made features (the paper's
baseline); ``scirl`` is SCIRL's ``theta . phi(s)`` on the hand-made features; ``red`` is random expert distillation
(:class:`~sb3_batchirl.baselines.red.RED`); ``bc`` is ``log pi_BC(a | s)`` with TRIL's network and
``transition_weight=0``; ``sign`` is the constant of the data's sign (+1 when the demonstrations are cut by the
time limit, -1 when they end by termination), and ``antisign`` the opposite constant, a diagnostic of that
control: at a fixed horizon neither teaches anything, so what an agent gets from either comes from how the agent
meets a constant of that sign. Every method sees the same demonstrations, and those that
validate (BatchIRL, SCIRL, BC) the same 70/30 split by trajectory.

Overrides (``--set``) are BatchIRL's; a key prefixed by a source's name (``scirl.n_iterations:200``,
``red.n_steps:1000``, ``bc.max_steps:500``, ``lstd_mu.estimator_kwargs.reg:1e-2``) reaches that source only.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from benchmarks.methods import METHOD_NAMES, PAPER_LOOP, method_config
from sb3_batchirl.cli.zoo import deep_merge
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.rewards import transition_rewards

BASES = ("state_action", "state_only", "state_max")
TRANSFORMS = ("normalised", "signed", "shaped")
#: Reward source -> what an agent of that condition trains on.
SOURCES: dict[str, str] = {
    "learned": "BatchIRL's learned_reward at the run's settings",
    "paper_loop": "BatchIRL with contrast=None (the paper's loop)",
    "lstd_mu": "the paper's loop with LSTD-mu and hand-made features",
    "scirl": "SCIRL's theta . phi(s), hand-made features",
    "red": "random expert distillation (Wang et al. 2019)",
    "bc": "log pi_BC(a | s) (TRIL, transition_weight=0)",
    "sign": "a constant of the data's sign",
    "antisign": "a constant of the opposite sign (a diagnostic of the sign-only control)",
}
#: The constant sources: the factor on the data's sign.
CONSTANT_SOURCES = {"sign": 1.0, "antisign": -1.0}
BATCHIRL_SOURCES = ("learned", "paper_loop", "lstd_mu")  # trained once per (task, |D_e|, seed) and cached
_OWN_KEYS = (*METHOD_NAMES, *SOURCES)  # override prefixes that reach one source only
_NEW_REWARD_KEYS = ("weight_method", "contrast", "contrast_kwargs", "reward_tail")
#: The tail of the paper's loop and LSTD-mu: the clip, with which their rows were measured.
PAPER_TAIL: dict[str, Any] = {"reward_tail": "clip"}


class TableReward(Protocol):
    """A batched reward with every action's value: what :class:`ModeReward` transforms."""

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray: ...

    def all_actions(self, observations: np.ndarray) -> np.ndarray: ...


# ----- reward modes ------------------------------------------------------------------------------------------------
def parse_mode(mode: str) -> tuple[str, frozenset[str]]:
    """``"state_only+normalised"`` -> ``("state_only", {"normalised"})``; the base defaults to ``state_action``."""
    parts = mode.split("+")
    base = parts.pop(0) if parts[0] in BASES else "state_action"
    if not set(parts) <= set(TRANSFORMS) or len(set(parts)) != len(parts) or (not parts and mode not in BASES):
        raise ValueError(f"reward mode {mode!r}: want a base of {BASES} and/or '+'-joined transforms of {TRANSFORMS}")
    return base, frozenset(parts)


class ModeReward:
    """A batched reward ``(obs, actions) -> (B,) float32`` from a :class:`TableReward`: a base, then ``(r - shift)
    / scale``. With ``phi(s, a) = concat(phi(s), onehot(a))`` the action adds a bonus ``w_a`` that is the same in
    every state, learned only where the expert was: ``state_only``/``state_max`` drop it (then they differ from each
    other by a constant, which matters only through when episodes end)."""

    def __init__(self, reward: TableReward, base: str = "state_action", shift: float = 0.0, scale: float = 1.0):
        if base not in BASES or not scale > 0:
            raise ValueError(f"base must be one of {BASES} and scale > 0")
        self.reward = reward
        self.next_state = bool(getattr(reward, "next_state", False))  # it scores where actions lead: pass s' on
        self.base = base
        self.shift = float(shift)
        self.scale = float(scale)

    def state_value(self, observations: np.ndarray) -> np.ndarray:
        """The action-free part: mean (``state_max``: max) over actions, transformed: (B,)."""
        table = self.reward.all_actions(observations)
        raw = table.max(axis=1) if self.base == "state_max" else table.mean(axis=1)
        return ((raw - self.shift) / self.scale).astype(np.float32)

    def __call__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        next_observations: np.ndarray | None = None,
        dones: Any = None,
    ) -> np.ndarray:
        if self.base == "state_action":
            if next_observations is None:
                raw = self.reward(observations, actions)
            else:
                raw = transition_rewards(self.reward, observations, actions, next_observations)
            return ((raw - self.shift) / self.scale).astype(np.float32)
        if len(np.asarray(actions).reshape(-1)) != len(observations):
            raise ValueError(f"got {len(observations)} observations but {np.asarray(actions).size} actions")
        scored = next_observations if self.next_state and next_observations is not None else observations
        return self.state_value(scored)


def make_reward(learned: TableReward, mode: str, demos: DemonstrationBuffer) -> tuple[ModeReward, bool]:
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
        values = reward(flat["observations"], flat["actions"], flat["next_observations"]).astype(np.float64)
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


# ----- baseline rewards --------------------------------------------------------------------------------------------
class ConstantReward:
    """The same reward for every (s, a).

    :param value: the reward
    :param n_actions: number of actions (for :meth:`all_actions`)
    """

    def __init__(self, value: float, n_actions: int) -> None:
        self.value = float(value)
        self.n_actions = int(n_actions)

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        if len(np.asarray(actions).reshape(-1)) != len(observations):
            raise ValueError(f"got {len(observations)} observations but {np.asarray(actions).size} actions")
        return np.full(len(observations), self.value, dtype=np.float32)

    def all_actions(self, observations: np.ndarray) -> np.ndarray:
        return np.full((len(observations), self.n_actions), self.value, dtype=np.float32)


class LogPolicyReward:
    """``log pi(a | s)`` of a policy with ``action_probabilities(obs) -> (B, n_actions)``, floored at ``log 1e-8``.

    :param policy: e.g. a trained :class:`~sb3_batchirl.tril.tril.TRIL`
    """

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def all_actions(self, observations: np.ndarray) -> np.ndarray:
        probs = np.asarray(self.policy.action_probabilities(np.asarray(observations)), dtype=np.float64)
        return np.log(np.maximum(probs, 1e-8)).astype(np.float32)

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        acts = np.asarray(actions, dtype=np.int64).reshape(-1)
        table = self.all_actions(observations)
        if len(acts) != len(table):
            raise ValueError(f"got {len(table)} observations but {len(acts)} actions")
        return table[np.arange(len(acts)), acts]


class StateTableReward:
    """A state-only reward ``r(s)`` (SCIRL's) seen as a table: every action gets ``r(s)``.

    :param reward: ``(obs, actions=None) -> (B,)``
    :param n_actions: number of actions
    """

    def __init__(self, reward: Callable[..., np.ndarray], n_actions: int) -> None:
        self.reward = reward
        self.n_actions = int(n_actions)

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        if len(np.asarray(actions).reshape(-1)) != len(observations):
            raise ValueError(f"got {len(observations)} observations but {np.asarray(actions).size} actions")
        return np.asarray(self.reward(observations), dtype=np.float32)

    def all_actions(self, observations: np.ndarray) -> np.ndarray:
        return np.repeat(np.asarray(self.reward(observations), dtype=np.float32)[:, None], self.n_actions, axis=1)


def data_sign(demos: DemonstrationBuffer) -> float:
    """+1 when most demonstrations are cut by the time limit (survival pays), -1 when they end by termination."""
    ends = demos.flat()["terminations"][np.cumsum(demos.trajectory_lengths()) - 1]
    return -1.0 if ends.mean() > 0.5 else 1.0


def paper_loop_overrides() -> dict[str, Any]:
    """The paper's loop in BatchIRL's keywords: no contrast, the max-margin QP (a copy of :data:`PAPER_LOOP`)."""
    return dict(PAPER_LOOP)


def source_config(source: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """What a source is trained with, from the ``--set`` overrides: BatchIRL keywords for :data:`BATCHIRL_SOURCES`,
    the baseline's own settings otherwise (hashed into the runs' identity)."""
    if source not in SOURCES:
        raise ValueError(f"unknown reward source {source!r}; choose from {sorted(SOURCES)}")
    shared = {k: v for k, v in overrides.items() if k not in _OWN_KEYS}
    if source == "learned":  # the tail always named, so that a change of its default is a change of identity
        return {"reward_tail": default_reward_tail(), **shared}
    # The paper's loop and its LSTD-mu baseline keep the paper's weight step and the clip: the new reward's settings
    # do not apply (a source's own prefix may still set them, e.g. paper_loop.reward_tail).
    paper = {k: v for k, v in shared.items() if k not in _NEW_REWARD_KEYS}
    if source == "paper_loop":
        return deep_merge(paper, {**PAPER_TAIL, **overrides.get("paper_loop", {}), **paper_loop_overrides()})
    if source == "lstd_mu":
        config = method_config(source, {**paper, source: overrides.get(source, {})}, "handmade")
        return {**PAPER_TAIL, **config["batchirl_kwargs"], **paper_loop_overrides()}
    if source == "scirl":
        config = method_config(source, {**shared, source: overrides.get(source, {})}, "handmade")
        return {k: config[k] for k in ("scirl_kwargs", "validation_fraction", "gamma")}
    if source == "bc":
        tril = deep_merge(shared.get("tril_kwargs", {}), overrides.get("bc", {}))
        return {"tril_kwargs": {**tril, "transition_weight": 0.0}, "validation_fraction": _fraction(shared)}
    if source == "red":
        return {"red_kwargs": dict(overrides.get("red", {}))}
    return {}


def _batchirl_default(name: str) -> Any:
    from sb3_batchirl.irl.batch_irl import BatchIRL

    return inspect.signature(BatchIRL.__init__).parameters[name].default


def default_reward_tail() -> str:
    """BatchIRL's default ``reward_tail``."""
    return str(_batchirl_default("reward_tail"))


def _fraction(shared: dict[str, Any]) -> float:
    return float(shared.get("validation_fraction", _batchirl_default("validation_fraction")))


def baseline_reward(
    source: str, env_id: str, demos: DemonstrationBuffer, seed: int, config: dict[str, Any]
) -> TableReward:
    """Train the reward of a source outside :data:`BATCHIRL_SOURCES` on ``demos`` (``config`` from
    :func:`source_config`)."""
    if source in CONSTANT_SOURCES:
        return ConstantReward(CONSTANT_SOURCES[source] * data_sign(demos), demos.n_actions)
    if source == "red":
        from sb3_batchirl.baselines.red import RED

        return RED(demos, seed=seed, **config["red_kwargs"]).learn().reward
    fraction = config["validation_fraction"]
    train, val = demos.split((1.0 - fraction, fraction), seed=seed)  # BatchIRL's own split of these demos
    if source == "bc":
        from sb3_batchirl.tril.tril import TRIL

        return LogPolicyReward(TRIL(train, val, seed=seed, device="cpu", **config["tril_kwargs"]).learn())
    if source == "scirl":
        from sb3_batchirl.baselines.scirl import SCIRL
        from sb3_batchirl.features import handmade_feature_map

        features = handmade_feature_map(env_id, train, seed=seed)
        scirl = SCIRL(train, features, gamma=config["gamma"], seed=seed, **config["scirl_kwargs"]).learn()
        return StateTableReward(scirl.reward, demos.n_actions)
    raise ValueError(f"{source!r} is not a baseline reward (BatchIRL sources are trained as models)")
