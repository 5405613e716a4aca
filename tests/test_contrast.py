"""Contrast policies in a model: they make the learned reward rank the expert first where the paper's loop does not.

The ranking test is exact: a 7-state survival chain (both ends terminal) with known dynamics, an expert that
oscillates 2 <-> 3, a near-expert iterate ``pi_0`` that oscillates 3 <-> 4, and two state features, "in the centre"
(what the expert cares about) and the position (incidental). ``pi_0`` matches the expert on the first, so the
paper's QP against ``pi_0`` alone puts all its weight on the position, and a random policy that falls off the chain
then outranks the expert. Contrast roll-outs in the exact model add the missing constraints. Values are exact
discounted feature expectations from the data's start states.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_batchirl import BatchIRL, load_demonstrations
from sb3_batchirl.data import DemonstrationBuffer
from sb3_batchirl.dynamics import DynamicsEnsemble, TabularEnsemble
from sb3_batchirl.features import StateActionFeatures, quadratic_feature_map
from sb3_batchirl.irl import contrast as ctr
from sb3_batchirl.irl import discriminator as disc
from sb3_batchirl.irl.batch_irl import BATCHIRL_FILE_VERSION
from sb3_batchirl.irl.feature_expectations import expert_feature_expectations
from sb3_batchirl.irl.max_margin import max_margin_weights
from sb3_batchirl.irl.reward_transform import transformed_reward
from sb3_batchirl.rewards import TAIL_SHARE

N, A, GAMMA, T = 7, 2, 0.9, 20
EDGES = (0, N - 1)  # falling off the chain ends the episode
NEXT = np.array([[max(s - 1, 0), min(s + 1, N - 1)] for s in range(N)])
EXPERT = np.array([[0, 1] if s <= 2 else [1, 0] for s in range(N)], dtype=float)  # 2 <-> 3
PI0 = np.array([[0, 1] if s <= 3 else [1, 0] for s in range(N)], dtype=float)  # 3 <-> 4
RANDOM = np.full((N, A), 0.5)


class ChainFeatures(nn.Module):
    """``phi(s) = (1[2 <= s <= 4], s / N)`` from one-hot states."""

    def forward(self, onehot: th.Tensor) -> th.Tensor:
        s = onehot.argmax(dim=1).double()
        return th.stack([((s >= 2) & (s <= 4)).double(), s / N], dim=1).to(onehot.dtype)


class ExactChain:
    """The chain's true dynamics as a :class:`~sb3_batchirl.dynamics.DynamicsModel` (never unsure)."""

    def step(self, obs: np.ndarray, actions: np.ndarray, generator: np.random.Generator) -> tuple[np.ndarray, ...]:
        nxt = NEXT[np.asarray(obs, dtype=np.int64).reshape(-1), np.asarray(actions)]
        return nxt, np.isin(nxt, EDGES), np.zeros(len(nxt))


class TablePolicy:
    def __init__(self, table: np.ndarray) -> None:
        self.table = table

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:
        return self.table[np.asarray(obs, dtype=np.int64).reshape(-1)]


def chain_demos() -> DemonstrationBuffer:
    rows: dict[str, list[Any]] = {"obs": [], "act": [], "next": [], "trunc": []}
    for start in range(1, N - 1):
        s = start
        for t in range(T):
            a = int(EXPERT[s].argmax())
            for key, value in (("obs", s), ("act", a), ("next", NEXT[s, a]), ("trunc", t == T - 1)):
                rows[key].append(value)
            s = NEXT[s, a]
    n = len(rows["obs"])
    return DemonstrationBuffer(
        spaces.Discrete(N),
        spaces.Discrete(A),
        observations=np.array(rows["obs"]),
        actions=np.array(rows["act"]),
        next_observations=np.array(rows["next"]),
        terminations=np.zeros(n, dtype=bool),
        truncations=np.array(rows["trunc"]),
    )


FM = StateActionFeatures(ChainFeatures(), 2, A, 1.0)
PHI = FM(th.eye(N).repeat_interleave(A, 0), th.arange(A).repeat(N)).double().numpy().reshape(N, A, -1)


def exact_mu(policy: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """``sum_{t < T} gamma^t E[phi(s_t, a_t)]`` from ``p0``, exactly (terminal states absorb)."""
    d, total = p0.copy(), np.zeros(PHI.shape[2])
    for t in range(T):
        total += GAMMA**t * np.einsum("s,sa,sad->d", d, policy, PHI)
        nxt = np.zeros(N)
        for a in range(A):
            np.add.at(nxt, NEXT[:, a], d * policy[:, a])
        d = np.where(np.isin(np.arange(N), EDGES), 0.0, nxt)
    return total


def test_contrast_ranks_the_expert_first_where_the_papers_loop_does_not() -> None:
    demos = chain_demos()
    p0 = np.bincount(demos.flat()["observations"][demos.traj_starts].astype(int), minlength=N) / demos.n_trajectories
    mu_e = expert_feature_expectations(demos, FM, GAMMA)
    np.testing.assert_allclose(mu_e, exact_mu(EXPERT, p0), atol=1e-12)
    policies = {"expert": EXPERT, "pi0": PI0, "random": RANDOM, "pi0_eps0.5": 0.5 * PI0 + 0.5 * RANDOM}
    mus = {name: exact_mu(table, p0) for name, table in policies.items()}

    def ranks_expert_first(w: np.ndarray) -> bool:
        return all(w @ mus["expert"] > w @ mu for name, mu in mus.items() if name != "expert")

    paper = max_margin_weights(mu_e, [mus["pi0"]])
    assert paper.status == "optimal" and w_value(paper.w, mus, "random") > w_value(paper.w, mus, "expert")
    settings = ctr.ContrastSettings(horizon=10, n_starts=2000)
    rollouts = ctr.rollout_contrast(
        ("random", "pi0:0.5"), demos, demos, TablePolicy(PI0), settings, seed=0, model=ExactChain()
    )
    gaps = ctr.contrast_gaps(rollouts, demos, FM, GAMMA, settings.horizon)
    with_contrast = max_margin_weights(mu_e, [mus["pi0"]], contrast_gaps=gaps)
    assert with_contrast.status == "optimal" and ranks_expert_first(with_contrast.w)
    w_disc, accuracy = disc.discriminator_weights(rollouts, demos, FM, l2=1e-3)
    assert ranks_expert_first(w_disc) and accuracy > 0.5
    assert not ranks_expert_first(paper.w)


def w_value(w: np.ndarray, mus: dict[str, np.ndarray], name: str) -> float:
    return float(w @ mus[name])


def test_rollouts_end_at_terminal_states_and_stop_where_the_model_is_unsure() -> None:
    demos = chain_demos()
    settings = ctr.ContrastSettings(horizon=10, n_starts=500)
    (roll,) = ctr.rollout_contrast(("random",), demos, demos, None, settings, seed=1, model=ExactChain())
    assert not np.isin(roll.observations, EDGES).any()  # a roll-out ends on reaching an edge: never stepped from it
    assert roll.steps.max() == 9 and (roll.steps == 0).sum() == 500
    # The empirical tables have never seen the edges, nor the action "right" at 3: roll-outs stop before them.
    tables = TabularEnsemble(demos, n_members=5, seed=0)
    (roll,) = ctr.rollout_contrast(("random",), demos, demos, None, settings, seed=1, model=tables)
    assert roll.stopped > 0.4 and set(np.unique(roll.observations)) <= {1, 2, 3, 4, 5}


@pytest.mark.parametrize("share", [0.0, 0.3, 0.5, 1.0])
def test_a_share_of_rollouts_starts_where_the_trajectories_start(share: float) -> None:
    demos = chain_demos()
    settings = ctr.ContrastSettings(horizon=3, n_starts=200, initial_share=share)
    (roll,) = ctr.rollout_contrast(("random",), demos, demos, None, settings, seed=1, model=ExactChain())
    first = roll.starts[roll.steps == 0]
    n_initial = round(share * 200)
    assert np.isin(first[:n_initial], demos.traj_starts).all()
    if share < 1.0:  # the rest: the uniform draw over every data state
        assert np.isin(first[n_initial:], demos.traj_starts).mean() < 1.0
    if share == 0.5:  # the default
        (plain,) = ctr.rollout_contrast(
            ("random",), demos, demos, None, ctr.ContrastSettings(horizon=3, n_starts=200), seed=1, model=ExactChain()
        )
        np.testing.assert_array_equal(roll.observations, plain.observations)


def test_disagreement_grows_off_the_data() -> None:
    rng = np.random.default_rng(0)
    states = [rng.uniform(-1.0, 1.0, size=(12, 2))]  # 12 trajectories of 50 steps, staying inside [-1, 1]^2
    actions = rng.integers(2, size=(50, 12))
    for t in range(50):
        s = states[-1]
        states.append(0.9 * s + 0.1 * np.stack([np.sin(3 * s[:, 0]), 2.0 * actions[t] - 1.0], axis=1))
    path = np.stack(states)  # (51, 12, 2)
    obs = path[:-1].transpose(1, 0, 2).reshape(-1, 2).astype(np.float32)
    nxt = path[1:].transpose(1, 0, 2).reshape(-1, 2).astype(np.float32)
    actions = actions.T.reshape(-1)
    n = len(obs)
    space = spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float32)
    demos = DemonstrationBuffer(
        space,
        spaces.Discrete(2),
        observations=obs,
        actions=actions,
        next_observations=nxt,
        terminations=np.zeros(n, dtype=bool),
        truncations=(np.arange(n) % 50 == 49),
    )
    model = DynamicsEnsemble(demos, n_members=5, seed=0)
    assert not model.learns_terminations  # the data hold no terminal transition: none is invented
    on_data = model.disagreement(obs[:200], actions[:200]).mean()
    probe_actions = np.zeros(200, dtype=np.int64)
    for distance in (1.5, 3.0, 6.0, 9.0):  # the data lie in [-1, 1]^2
        off = model.disagreement(np.full((200, 2), distance, dtype=np.float32), probe_actions).mean()
        assert off > 3 * on_data, distance
    _, done, _ = model.step(obs, actions, np.random.default_rng(0))
    assert not done.any()
    again = DynamicsEnsemble(demos, n_members=5, seed=0)  # same seed, same model
    np.testing.assert_array_equal(again.predict(obs, actions)[0], model.predict(obs, actions)[0])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"contrast": ["bogus"]}, "contrast entry 'bogus' is unknown"),
        ({"contrast": ["pi0:1.5"]}, r"contrast entry 'pi0:1.5'.*\[0, 1\]"),
        ({"contrast": ["pi0:x"]}, r"contrast entry 'pi0:x'"),
        ({"contrast": []}, "contrast must be None or a non-empty list"),
        ({"contrast": "random"}, "contrast must be None or a non-empty list"),
        ({"contrast": [3]}, "contrast entry 3 is neither"),
        ({"contrast_kwargs": {"horizon": 0}}, r"contrast_kwargs\['horizon'\] must be an integer >= 1"),
        ({"contrast_kwargs": {"n_members": 1}}, r"contrast_kwargs\['n_members'\] must be an integer >= 2"),
        ({"contrast_kwargs": {"disagreement_quantile": 0.0}}, r"disagreement_quantile'\] must be in \(0, 1\]"),
        ({"contrast_kwargs": {"discriminator_l2": -1.0}}, r"discriminator_l2'\] must be a finite number >= 0"),
        ({"contrast_kwargs": {"disagreement_floor": -1}}, r"disagreement_floor'\] must be a number >= 0"),
        ({"contrast_kwargs": {"max_fit_transitions": 0}}, r"max_fit_transitions'\] must be an integer >= 1"),
        ({"contrast_kwargs": {"max_fit_transitions": 1e5}}, r"max_fit_transitions'\] must be an integer >= 1"),
        ({"contrast_kwargs": {"horizen": 3}}, r"contrast_kwargs has unknown names \['horizen'\]"),
        ({"contrast_kwargs": {"discriminator_features": "cubic"}}, r"discriminator_features'\] must be one of"),
        ({"contrast_kwargs": {"background_share": 1.0}}, r"background_share'\] must be in \[0, 1\)"),
        ({"contrast_kwargs": {"background_width": 0}}, r"background_width'\] must be a finite number > 0"),
        ({"contrast_kwargs": {"initial_share": 1.5}}, r"initial_share'\] must be in \[0, 1\]"),
        ({"weight_method": "discriminator", "contrast": None}, "'discriminator' needs contrast policies"),
        ({"weight_method": "projection"}, "'projection' does not use contrast policies"),
    ],
)
def test_bad_contrast_settings_raise_naming_them(kwargs: dict[str, Any], match: str) -> None:
    demos = load_demonstrations("CartPole-v1", n_trajectories=2, seed=0)
    with pytest.raises(ValueError, match=match):
        BatchIRL("MlpPolicy", demos, device="cpu", **kwargs)


def test_the_quadratic_basis_needs_box_observations() -> None:
    settings = ctr.ContrastSettings(discriminator_features="quadratic")
    with pytest.raises(ValueError, match=r"'quadratic' needs Box observations.*use 'phi'"):
        settings.discriminator_basis(spaces.Discrete(5))
    auto = ctr.ContrastSettings()
    assert auto.discriminator_basis(spaces.Discrete(5)) == "phi"
    assert auto.discriminator_basis(spaces.Box(-1, 1, (4,))) == "quadratic"
    assert auto.discriminator_basis(spaces.Box(0, 255, (3, 32, 32))) == "phi"  # too wide for the quadratic


def test_the_quadratic_discriminator_peaks_where_the_expert_is() -> None:
    """Expert states near 0, contrast spread around them on both sides: the quadratic reward falls off in both
    directions, which no reward linear in the state can (it must rise on one side)."""
    rng = np.random.default_rng(0)
    n = 400
    expert_obs = rng.normal(0.0, 0.1, size=(n, 1)).astype(np.float32)
    space = spaces.Box(-10.0, 10.0, (1,), dtype=np.float32)
    demos = DemonstrationBuffer(
        space,
        spaces.Discrete(2),
        observations=expert_obs,
        actions=rng.integers(2, size=n),
        next_observations=expert_obs,
        terminations=np.zeros(n, dtype=bool),
        truncations=np.ones(n, dtype=bool),  # one-step trajectories: only the states matter here
    )
    contrast_obs = rng.normal(0.0, 1.0, size=(n, 1)).astype(np.float32)
    roll = ctr.ContrastRollouts(
        "random",
        contrast_obs,
        rng.integers(2, size=n),
        rng.integers(2, size=n),
        np.ones(n, dtype=np.int64),
        np.zeros(n, dtype=np.int64),
        0.0,
    )
    fm = quadratic_feature_map(demos.flat()["observations"], 2)
    w, accuracy = disc.discriminator_weights([roll], demos, fm, l2=1e-3)
    probe = np.array([[-1.0], [0.0], [1.0]], dtype=np.float32)
    feats = fm(th.as_tensor(probe), th.zeros(3, dtype=th.long)).double().numpy()
    left, centre, right = feats @ w
    assert centre > left and centre > right and accuracy > 0.7


@pytest.mark.parametrize("n_actions", [2, 5])
def test_a_state_discriminator_fits_each_state_once(n_actions: int) -> None:
    """On a state basis every state meets every action at an equal share, so one row per state gives the same
    weights (the action columns none) as the n_actions rows per state it replaces, goals and background included."""
    rng = np.random.default_rng(1)
    n = 300
    walk = np.cumsum(rng.normal(0.0, 0.1, size=(10, 31, 2)), axis=1).astype(np.float32)
    obs, nxt = walk[:, :-1].reshape(n, 2), walk[:, 1:].reshape(n, 2)
    ends = np.zeros(n, dtype=bool)
    ends[29::30] = True  # ten trajectories of 30 steps ending at a goal: absorbing states on the expert's side
    demos = DemonstrationBuffer(
        spaces.Box(-10.0, 10.0, (2,), dtype=np.float32),
        spaces.Discrete(n_actions),
        observations=obs,
        actions=rng.integers(n_actions, size=n),
        next_observations=nxt,
        terminations=ends,
        truncations=np.zeros(n, dtype=bool),
    )
    roll = ctr.ContrastRollouts(
        "random",
        rng.normal(0.2, 1.0, size=(n, 2)).astype(np.float32),
        rng.integers(n_actions, size=n),
        rng.integers(n_actions, size=n),
        rng.integers(3, size=n),
        np.zeros(n, dtype=np.int64),
        0.0,
    )
    fm = quadratic_feature_map(obs, n_actions)
    background = (rng.normal(0.0, 2.0, size=(100, 2)).astype(np.float32), 0.3)
    kwargs: dict[str, Any] = dict(l2=1e-3, gamma=0.9, states_only=True, background=background)
    w_once, acc_once = disc.discriminator_weights([roll], demos, fm, **kwargs)
    w_all, acc_all = disc.discriminator_weights([roll], demos, fm, collapse_actions=False, **kwargs)
    assert np.all(w_once[-n_actions:] == 0.0) and np.abs(w_all[-n_actions:]).max() < 1e-9
    np.testing.assert_allclose(w_once, w_all, atol=1e-9)
    assert acc_once == pytest.approx(acc_all, abs=1e-12) and acc_once > 0.6


def test_background_states_spread_around_the_expert_within_the_bounds() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal([0.0, 5.0], [1.0, 0.1], size=(2000, 2)).astype(np.float32)
    space = spaces.Box(np.array([-1.0, -np.inf]), np.array([np.inf, np.inf]), dtype=np.float32)
    noise = disc.background_states(states, space, 20_000, width=3.0, seed=0)
    assert noise.shape == (20_000, 2) and noise.dtype == np.float32
    assert noise[:, 0].min() >= -1.0 and (noise[:, 0] == -1.0).mean() < 0.01  # outside dropped, not piled up
    assert noise[:, 1].mean() == pytest.approx(5.0, abs=0.01) and noise[:, 1].std() == pytest.approx(0.3, rel=0.03)
    np.testing.assert_array_equal(noise, disc.background_states(states, space, 20_000, width=3.0, seed=0))


def test_goal_states_weigh_as_absorbing_states() -> None:
    """Two trajectories, one of 2 steps ending at a goal, one of 3 cut by the time limit: only the first has an
    absorbing state, of weight T gamma^T / (1 - gamma^T) against its steps' 1 each."""
    obs = np.array([[0.0], [1.0], [5.0], [6.0], [7.0]], dtype=np.float32)
    nxt = np.array([[1.0], [2.0], [6.0], [7.0], [8.0]], dtype=np.float32)
    demos = DemonstrationBuffer(
        spaces.Box(-10.0, 10.0, (1,), dtype=np.float32),
        spaces.Discrete(2),
        observations=obs,
        actions=np.zeros(5, dtype=np.int64),
        next_observations=nxt,
        terminations=np.array([False, True, False, False, False]),
        truncations=np.array([False, False, False, False, True]),
    )
    goals, weights = disc.absorbing_states(demos, gamma=0.9)
    np.testing.assert_array_equal(goals, [[2.0]])
    np.testing.assert_allclose(weights, [2 * 0.81 / (1 - 0.81)])
    assert len(disc.absorbing_states(demos, gamma=1.0)[0]) == 0  # undiscounted: no finite share


def test_a_user_policy_is_a_contrast_policy() -> None:
    demos = chain_demos()
    settings = ctr.ContrastSettings(horizon=4, n_starts=50)

    def always_left(obs: np.ndarray) -> np.ndarray:
        return np.zeros(len(obs), dtype=np.int64)

    (roll,) = ctr.rollout_contrast((always_left,), demos, demos, None, settings, seed=0, model=ExactChain())
    assert roll.name == "user:function"  # a saved file holds a user policy by its type name only
    assert (roll.actions == 0).all() and roll.steps.max() == 3


# ----- BatchIRL with contrast: the reward users get, pi_0 as a candidate, model files ----------------------------
TINY: dict[str, Any] = {
    "n_iterations": 2,
    "solver_steps": 60,
    "tril_kwargs": {"max_steps": 200, "eval_interval": 100},
    "estimator_kwargs": {"max_steps": 120, "eval_interval": 60},
    "contrast_kwargs": {"n_starts": 200, "horizon": 5},
}


@pytest.fixture(scope="module")
def mountaincar() -> BatchIRL:
    demos = load_demonstrations("MountainCar-v0", n_trajectories=4, seed=0)
    return BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **TINY).learn()


def test_learned_reward_is_standardised_with_the_datas_sign(mountaincar: BatchIRL) -> None:
    assert mountaincar.weight_method == "discriminator" and mountaincar.reward_transform is not None
    flat = mountaincar.run_state.train.flat()
    steps = flat["observations"], flat["actions"], flat["next_observations"]  # a step is paid for where it leads
    reward = mountaincar.learned_reward(*steps).astype(np.float64)
    raw = mountaincar.learned_reward_raw(*steps).astype(np.float64)
    # MountainCar's demonstrations end at the goal: a cost, <= 0 on every demonstration step and goal state (the
    # best of them at 0), scaled by the range of the steps and goals together (the clip spans [-1, 0] there; the
    # default soft tail keeps the lowest quarter of the unit for below that range).
    goals = flat["next_observations"][mountaincar.run_state.train.traj_ends - 1]
    goal_raw = mountaincar.learned_reward_raw.all_actions(goals).reshape(-1).astype(np.float64)
    everything = np.concatenate([raw, goal_raw])
    assert mountaincar.reward_transform["sign"] == "cost" and mountaincar.reward_transform["tail"] == "soft"
    best = max(reward.max(), mountaincar.learned_reward.all_actions(goals).max())
    assert best == pytest.approx(0.0, abs=1e-5) and reward.max() <= 1e-6
    span = everything.max() - everything.min()
    u = (raw - everything.min()) / span
    np.testing.assert_allclose(reward, TAIL_SHARE + (1 - TAIL_SHARE) * u - 1.0, atol=1e-4)
    assert reward.min() >= TAIL_SHARE - 1.0 - 1e-5
    # The clip, when chosen, is the same line over the whole unit.
    clip = transformed_reward(mountaincar.learned_reward_raw, {**mountaincar.reward_transform, "tail": "clip"})
    np.testing.assert_allclose(clip(*steps), (raw - everything.max()) / span, rtol=1e-4, atol=1e-4)
    assert {r.name for r in mountaincar.contrast_rollouts} == set(ctr.DEFAULT_CONTRAST)


def test_the_reward_keeps_to_the_datas_range_off_the_data(mountaincar: BatchIRL) -> None:
    transform = mountaincar.reward_transform
    assert transform is not None and mountaincar.reward_features is not mountaincar.feature_map  # quadratic basis
    far = np.array([[-1.2, 0.07], [0.6, -0.07], [-0.5, 0.0]], dtype=np.float32) * np.array([[1.0, 1.0]])
    far = np.concatenate([far, far * 3.0]).astype(np.float32)  # outside the observation space too
    acts = np.zeros(len(far), dtype=np.int64)
    clip = {**transform, "tail": "clip"}
    lowest = (transform["low"] - clip["shift"]) / transform["scale"]
    reward = transformed_reward(mountaincar.learned_reward_raw, clip)(far, acts)
    assert reward.max() <= 1e-6 and reward.min() >= lowest - 1e-5  # a cost: never above 0, never below the worst
    raw = mountaincar.learned_reward_raw(far, acts).astype(np.float64)
    np.testing.assert_allclose(
        reward,
        (np.clip(raw, transform["low"], transform["high"]) - clip["shift"]) / transform["scale"],
        rtol=1e-5,
        atol=1e-5,
    )
    # The default soft tail keeps telling far states apart where the clip is flat, and stays in the unit.
    reward = mountaincar.learned_reward(far, acts)
    assert reward.max() <= 1e-6 and reward.min() > -1.0
    # Farther from the data is worse, but never flat: the reward still tells two far states apart.
    order = np.argsort(raw)
    assert np.all(np.diff(reward[order]) >= -1e-6) and len(set(np.round(reward, 6))) > 1


def test_the_shipped_policy_is_never_below_pi0_by_validation(mountaincar: BatchIRL) -> None:
    history = mountaincar.history
    assert mountaincar.best_iteration is not None
    assert history[mountaincar.best_iteration].val_accuracy >= history[0].val_accuracy
    demos = load_demonstrations("MountainCar-v0", n_trajectories=4, seed=0)
    # One solver step leaves the Q-network at its random start: pi_0 beats it, and is what the model ships.
    weak_kwargs = {**TINY, "solver_steps": 1, "n_iterations": 1, "solver_kwargs": {"behaviour": "none"}}
    weak = BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **weak_kwargs)
    weak.learn()
    assert weak.history[0].val_accuracy > weak.history[1].val_accuracy and weak.best_iteration == 0
    assert weak.tril is not None and weak.reward_iteration == 1
    obs = demos.flat()["observations"][:50]
    np.testing.assert_array_equal(
        weak.predict(obs, deterministic=True)[0], weak.tril.policy.predict(obs, deterministic=True)[0]
    )


def test_model_files_keep_the_reward_and_old_files_load(mountaincar: BatchIRL, tmp_path: Any) -> None:
    import json
    import zipfile

    path = tmp_path / "model.zip"
    mountaincar.save(path)
    loaded = BatchIRL.load(path, device="cpu")
    obs = mountaincar.run_state.train.flat()["observations"][:64]
    acts = np.zeros(64, dtype=np.int64)
    np.testing.assert_array_equal(loaded.learned_reward(obs, acts), mountaincar.learned_reward(obs, acts))
    assert loaded.contrast == ctr.DEFAULT_CONTRAST and loaded.best_iteration == mountaincar.best_iteration
    # The quadratic discriminator's reward scores where actions lead, and the file says so.
    assert mountaincar.reward_scores_next_state and loaded.reward_scores_next_state
    landed = mountaincar.run_state.train.flat()["next_observations"][:64]
    np.testing.assert_array_equal(loaded.learned_reward(obs, acts, landed), loaded.learned_reward(landed, acts))
    assert loaded.reward_features is not None and mountaincar.reward_features is not None
    assert loaded.reward_features.config() == mountaincar.reward_features.config()
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    header = json.loads(members["header.json"])
    # A header naming a reward basis whose tensors are gone (its hash entry too): refused, naming them.
    (basis_member,) = [name for name in members if "reward_features" in name]
    lost_header = json.loads(members["header.json"])
    lost_header["tensor_sha256"] = {k: v for k, v in lost_header["tensor_sha256"].items() if k != "reward_features"}
    lost = tmp_path / "lost.zip"
    with zipfile.ZipFile(lost, "w") as archive:
        for name, data in {**members, "header.json": json.dumps(lost_header).encode()}.items():
            if name != basis_member:
                archive.writestr(name, data)
    with pytest.raises(ValueError, match="no reward_features tensors"):
        BatchIRL.load(lost, device="cpu")
    # Before version 4 the reward scored the state itself, under the hard clip (no "tail" in the transform).
    old_transform = {
        k: v for k, v in header["reward_transform"].items() if k not in ("tail", "cap_quantile", "tail_share")
    }
    old_settings = {k: v for k, v in header["hyperparameters"].items() if k != "reward_tail"}
    v3_header = {**header, "batchirl_version": 3, "reward_transform": old_transform, "hyperparameters": old_settings}
    v3_path = tmp_path / "v3.zip"
    with zipfile.ZipFile(v3_path, "w") as archive:
        for name, data in {**members, "header.json": json.dumps(v3_header).encode()}.items():
            archive.writestr(name, data)
    v3 = BatchIRL.load(v3_path, device="cpu")
    assert not v3.reward_scores_next_state
    assert mountaincar.reward_tail == "soft" and v3.reward_tail == "clip"  # the tail such a file was made with
    assert BatchIRL.load(v3_path, device="cpu", custom_objects={"reward_tail": "soft"}).reward_tail == "soft"
    t = old_transform
    clipped = (np.clip(loaded.learned_reward_raw(obs, acts), t["low"], t["high"]) - t["shift"]) / t["scale"]
    np.testing.assert_allclose(v3.learned_reward(obs, acts, landed), clipped, rtol=1e-5, atol=1e-6)
    for version, expect in ((BATCHIRL_FILE_VERSION + 1, "newer"), (None, "old")):
        old = dict(header)
        if version is None:  # a file from before contrast: v1, no transform, the paper's loop
            for key in ("batchirl_version", "reward_transform"):
                old.pop(key)
            old["hyperparameters"] = {
                k: v for k, v in header["hyperparameters"].items() if k not in ("contrast", "contrast_kwargs")
            }
            old["hyperparameters"]["weight_method"] = "max_margin"
            old["best_iteration"] = 1
        else:
            old["batchirl_version"] = version
        target = tmp_path / f"{expect}.zip"
        with zipfile.ZipFile(target, "w") as archive:
            for name, data in {**members, "header.json": json.dumps(old).encode()}.items():
                archive.writestr(name, data)
        if expect == "newer":
            with pytest.raises(ValueError, match="newer than this sb3_batchirl reads"):
                BatchIRL.load(target, device="cpu")
            continue
        v1 = BatchIRL.load(target, device="cpu")
        assert v1.contrast is None and v1.reward_transform is None
        with pytest.warns(UserWarning, match="no reward transform"):
            reward = v1.learned_reward
        np.testing.assert_array_equal(reward(obs, acts), v1.learned_reward_raw(obs, acts))


def _transform_variant_round_trip(
    mountaincar: BatchIRL, tmp_path: Any, setting: str, value: str
) -> tuple[BatchIRL, tuple[np.ndarray, ...]]:
    """A model that differs from ``mountaincar`` in one reward-transform setting: same weights, and the setting, the
    transform and the reward survive a file. Returns the model and the demonstrations' steps."""
    demos = load_demonstrations("MountainCar-v0", n_trajectories=4, seed=0)
    model = BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **{setting: value}, **TINY).learn()
    np.testing.assert_array_equal(model.weights, mountaincar.weights)  # the setting is the transform's alone
    model.save(tmp_path / f"{value}.zip")
    loaded = BatchIRL.load(tmp_path / f"{value}.zip", device="cpu")
    assert getattr(loaded, setting) == value and loaded.reward_transform == model.reward_transform
    flat = demos.flat()
    steps = flat["observations"], flat["actions"], flat["next_observations"]
    np.testing.assert_array_equal(loaded.learned_reward(*steps), model.learned_reward(*steps))
    return model, steps


def test_the_clip_keeps_the_weights_and_survives_a_file(mountaincar: BatchIRL, tmp_path: Any) -> None:
    clip, _ = _transform_variant_round_trip(mountaincar, tmp_path, "reward_tail", "clip")
    assert mountaincar.reward_transform is not None and mountaincar.reward_transform["tail"] == "soft"
    assert clip.reward_transform == {**mountaincar.reward_transform, "tail": "clip"}


def test_a_centred_reward_keeps_the_weights_and_survives_a_file(mountaincar: BatchIRL, tmp_path: Any) -> None:
    centred, steps = _transform_variant_round_trip(mountaincar, tmp_path, "reward_sign", "centred")
    assert centred.reward_transform is not None and centred.reward_transform["sign"] == "centred"
    assert mountaincar.learned_reward(*steps).max() <= 1e-6 < centred.learned_reward(*steps).max()
