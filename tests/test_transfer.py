"""The reward-transfer benchmark: reward modes, shaping, zoo configs, resuming, and a tiny end-to-end run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from torch import nn

from benchmarks import transfer, transfer_agents, transfer_rewards
from benchmarks import transfer_plots as results
from sb3_batchirl.common.kwargs_check import ConfigError
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.features import StateActionFeatures
from sb3_batchirl.irl.batch_irl import BatchIRL
from sb3_batchirl.rewards import LearnedReward, LearnedRewardVecEnvWrapper

th.set_num_threads(1)  # the machine's cores are shared


def random_reward(obs_dim: int, n_actions: int, seed: int = 0) -> LearnedReward:
    """``w . phi(s, a)`` with a random tanh feature layer and random unit ``w``."""
    gen = th.Generator().manual_seed(seed)
    layer = nn.Linear(obs_dim, 6)
    with th.no_grad():
        layer.weight.copy_(th.randn(6, obs_dim, generator=gen))
    features = StateActionFeatures(nn.Sequential(layer, nn.Tanh()), 6, n_actions, state_norm_bound=math.sqrt(6))
    w = np.random.default_rng(seed).normal(size=features.dim)
    box = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    return LearnedReward(features, w / np.linalg.norm(w), box)


@pytest.fixture(scope="module")
def cartpole_demos():
    return load_demonstrations("CartPole-v1").subsample(3, seed=0)


def test_parse_mode() -> None:
    assert transfer_rewards.parse_mode("state_action") == ("state_action", frozenset())
    assert transfer_rewards.parse_mode("normalised") == ("state_action", frozenset({"normalised"}))
    assert transfer_rewards.parse_mode("state_max+signed+shaped") == ("state_max", frozenset({"signed", "shaped"}))
    for bad in ("", "state_only+state_max", "normalised+normalised", "nonsense", "state_only+"):
        with pytest.raises(ValueError):
            transfer_rewards.parse_mode(bad)


def test_base_modes_are_mean_and_max_over_actions(cartpole_demos) -> None:
    learned = random_reward(4, 2)
    flat = cartpole_demos.flat()
    obs, acts = flat["observations"][:50], flat["actions"][:50]
    table = learned.all_actions(obs)
    for base, want in (
        ("state_action", learned(obs, acts)),
        ("state_only", table.mean(axis=1)),
        ("state_max", table.max(axis=1)),
    ):
        reward, shaped = transfer_rewards.make_reward(learned, base, cartpole_demos)
        got = reward(obs, acts)
        assert got.shape == (50,) and got.dtype == np.float32 and not shaped
        np.testing.assert_allclose(got, want, rtol=1e-6)
    state_only, _ = transfer_rewards.make_reward(learned, "state_only", cartpole_demos)
    np.testing.assert_array_equal(state_only(obs, acts), state_only(obs, 1 - acts))  # the action does not matter
    with pytest.raises(ValueError):
        state_only(obs, acts[:10])


@pytest.mark.parametrize("base", transfer_rewards.BASES)
def test_normalised_is_standard_on_the_demonstrations(base: str, cartpole_demos) -> None:
    reward, _ = transfer_rewards.make_reward(random_reward(4, 2), f"{base}+normalised", cartpole_demos)
    flat = cartpole_demos.flat()
    values = reward(flat["observations"], flat["actions"]).astype(np.float64)
    assert abs(values.mean()) < 1e-5 and abs(values.std() - 1.0) < 1e-5


def test_signed_follows_how_the_demonstrations_end(cartpole_demos) -> None:
    # CartPole's expert is cut by the time limit (survival pays: R >= 0); MountainCar's reaches the goal (R <= 0).
    mountain = load_demonstrations("MountainCar-v0").subsample(3, seed=0)
    for demos, obs_dim, sign in ((cartpole_demos, 4, 1.0), (mountain, 2, -1.0)):
        reward, _ = transfer_rewards.make_reward(random_reward(obs_dim, demos.n_actions), "signed", demos)
        flat = demos.flat()
        values = sign * reward(flat["observations"], flat["actions"])
        assert values.min() == pytest.approx(0.0, abs=1e-5) and values.max() > 0.1


def test_potential_shaping_adds_the_discounted_potential_difference() -> None:
    gamma, potential = 0.9, (lambda obs: np.asarray(obs)[:, 2] * 10.0)  # pole angle
    zero = lambda obs, acts: np.zeros(len(obs), dtype=np.float32)  # noqa: E731
    venv = transfer_rewards.PotentialShaping(
        LearnedRewardVecEnvWrapper(make_vec_env("CartPole-v1", 2, seed=0), zero), potential, gamma
    )
    obs, ended = venv.reset(), 0
    for _ in range(60):
        nxt, rewards, dones, infos = venv.step(np.ones(2, dtype=np.int64))  # always push right: the pole falls
        for i in range(2):
            if not dones[i]:
                after = potential(nxt[i][None])[0]
            elif infos[i].get("TimeLimit.truncated", False):  # cut by the limit: s' still counts
                after = potential(infos[i]["terminal_observation"][None])[0]
            else:  # a true termination: Phi(absorbing) = 0
                after = 0.0
            assert rewards[i] == pytest.approx(gamma * after - potential(obs[i][None])[0], abs=1e-5)
            ended += int(dones[i])
        obs = nxt
    assert ended >= 2  # terminations were exercised


def test_agent_config_takes_the_zoo_entry_and_scales_it() -> None:
    full = transfer_agents.agent_config("dqn", "CartPole-v1")
    assert full["n_timesteps"] == 50_000 and full["kwargs"]["learning_starts"] == 1000
    assert full["kwargs"]["policy_kwargs"] == {"net_arch": [256, 256]}
    small = transfer_agents.agent_config("dqn", "CartPole-v1", scale=0.01)
    assert small["n_timesteps"] == 500 and small["kwargs"]["learning_starts"] == 100  # still trains
    ppo = transfer_agents.agent_config("ppo", "sb3_batchirl/MountainCarWeak-v0")  # a variant: its original's entry
    assert ppo["normalize"] and ppo["n_envs"] == 16 and ppo["n_timesteps"] == 1_000_000
    schedule = transfer_agents._decode(transfer_agents.agent_config("ppo", "CartPole-v1")["kwargs"])["learning_rate"]
    assert schedule(1.0) == pytest.approx(1e-3) and schedule(0.0) == 0.0
    with pytest.raises(ConfigError):
        transfer_agents.agent_config("a2c", "CartPole-v1")


def settings(*argv: str) -> dict:
    return transfer.settings_from(transfer.build_parser().parse_args(list(argv)))


def jobs(scale: float = 0.01) -> list[transfer.Job]:
    return transfer.build_jobs(
        settings(
            *("--envs", "CartPole-v1", "--n-demos", "10", "--seeds", "0", "1", "--agents", "dqn"),
            *("--reward-modes", "state_action", "normalised", "--timesteps-scale", str(scale), "--episodes", "5"),
        )
    )


def test_jobs_cover_every_condition() -> None:
    grid = jobs()
    per_target = {"learned": 2 * 2, "true": 2, "copied": 2 * 2}  # modes x seeds, seeds, policies x seeds
    for target in ("CartPole-v1", "sb3_batchirl/CartPoleLongPole-v1"):
        for condition, count in per_target.items():
            assert sum(j.target == target and j.condition == condition for j in grid) == count
    assert all(j.n_demos == 0 for j in grid if j.condition == "true")
    assert len({j.key for j in grid}) == len(grid)


def test_a_row_in_the_csv_is_skipped(tmp_path) -> None:
    grid, path = jobs(), tmp_path / "runs.csv"
    done, failed = grid[0], grid[1]
    for job, status in ((done, "ok"), (failed, "error")):
        results.append_row(
            path,
            {
                "env": job.env_id,
                "target": job.target,
                "n_demos": job.n_demos,
                "seed": job.seed,
                "agent": job.agent,
                "condition": job.condition,
                "reward_mode": job.reward_mode,
                "config_hash": transfer.config_hash(job.config),
                "status": status,
                "config": job.config,
            },
        )
    rows = results.read_rows(path)
    assert [j.key for j in results.pending_jobs(grid, rows)] == [j.key for j in grid[2:]]
    assert failed in results.pending_jobs(grid, rows, retry_failed=True)
    # Another budget is another config: nothing of it is done yet.
    assert len(results.pending_jobs(jobs(scale=0.02), rows)) == len(grid)


def test_a_run_on_an_older_model_file_version_is_not_reused(monkeypatch) -> None:
    """A BatchIRL source's runs carry the model-file version (a new one may score the same weights differently);
    the true reward's do not."""
    from sb3_batchirl.irl import batch_irl

    before = {j.key: j for j in jobs()}
    monkeypatch.setattr(batch_irl, "BATCHIRL_FILE_VERSION", batch_irl.BATCHIRL_FILE_VERSION + 1)
    after = {j.key for j in jobs()}
    kept = {j.condition for key, j in before.items() if key in after}
    assert kept == {"true"} and all(j.config["batchirl_file_version"] for j in before.values() if j.condition != "true")


@pytest.mark.slow
def test_quick_run_end_to_end_and_resume(tmp_path, capsys) -> None:
    out = tmp_path / "quick"
    argv = ["--quick", "--reward-modes", "state_action", "state_only+shaped", "--out", str(out)]
    transfer.main(argv)
    rows = results.read_rows(out / "runs.csv")
    assert len(rows) == len(transfer.build_jobs(settings(*argv)))
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows if r["status"] != "ok"]
    assert all(math.isfinite(float(r["score"])) for r in rows)
    assert {r["target"] for r in rows} == {"CartPole-v1", "sb3_batchirl/CartPoleLongPole-v1"}
    assert len(list((out / "models").glob("*.zip"))) == 1  # one BatchIRL, reused by every run
    for name in ("table.md", "summary.json", "transfer.png"):
        assert (out / name).is_file()
    capsys.readouterr()
    transfer.main(argv)  # resumes: nothing left to do
    assert "0 to do" in capsys.readouterr().out
    assert len(results.read_rows(out / "runs.csv")) == len(rows)
    (out / "table.md").unlink()
    transfer.main(["--report-only", "--envs", "MountainCar-v0", "--out", str(out)])  # runs nothing, tabulates all
    assert len(results.read_rows(out / "runs.csv")) == len(rows)
    assert len(list((out / "models").glob("*.zip"))) == 1
    table = (out / "table.md").read_text()
    assert "| sb3_batchirl/CartPoleLongPole-v1 | learned | ppo | state_only+shaped | 10 | 1 |" in table


def test_an_unreadable_cached_model_is_trained_again(tmp_path) -> None:
    irl = {k: v for k, v in transfer.QUICK_OVERRIDES.items() if k != "scirl"}
    path = transfer.irl_path(tmp_path, "CartPole-v1", 2, 0, irl)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a model file")  # e.g. written before the networks' layout changed
    assert transfer.train_irl(("CartPole-v1", 2, 0, irl, str(path))).startswith("cache unreadable")
    assert transfer.train_irl(("CartPole-v1", 2, 0, irl, str(path))) == "cached"


def test_summary_counts_the_seeds_where_the_random_policy_gets_more_reward() -> None:
    base = {
        "target": "T",
        "condition": "learned",
        "agent": "ppo",
        "reward_mode": "m",
        "n_demos": "10",
        "status": "ok",
        "score": "0.5",
        "return_mean": "1.0",
        "seconds": "1",
    }
    rows = [
        dict(base, seed=str(s), reward_demo=str(d), reward_random=str(r))
        for s, (d, r) in enumerate([(1.0, 2.0), (3.0, 1.0), (0.0, 0.5)])
    ]
    rows.append(
        dict(base, condition="true", reward_mode="true", n_demos="0", seed="0", reward_demo="", reward_random="")
    )
    learned, true = results.summarise(rows)
    assert learned["ranked_wrong"] == 2 and learned["ranked"] == 3
    assert learned["reward_demo"] == pytest.approx(4 / 3) and learned["reward_random"] == pytest.approx(3.5 / 3)
    assert "ranked" not in true
    table = results.markdown_table([learned, true])
    assert "| 1.33 / 1.17 (2/3) |" in table and "| 1.0 ± 0.0 |  |" in table


# ----- fixed-horizon targets and baseline rewards --------------------------------------------------------------------
def test_targets_map_to_the_fixed_horizon_and_variant_envs() -> None:
    want = {
        "original": "CartPole-v1",
        "variant": "sb3_batchirl/CartPoleLongPole-v1",
        "fixed_horizon": "sb3_batchirl/FixedHorizonCartPole-v1",
        "fixed_horizon_variant": "sb3_batchirl/FixedHorizonCartPoleLongPole-v1",
    }
    for target, env_id in want.items():
        assert transfer.target_env("CartPole-v1", target) == env_id
    # Scored in the env with early ends it was made from; the zoo entry is the original task's.
    assert transfer_agents.scoring_env("sb3_batchirl/FixedHorizonCartPole-v1") == "CartPole-v1"
    assert transfer_agents.scoring_env(want["fixed_horizon_variant"]) == want["variant"]
    assert transfer_agents.scoring_env("Acrobot-v1") == "Acrobot-v1"
    weak = transfer_agents.agent_config("ppo", "sb3_batchirl/FixedHorizonMountainCarWeak-v0")
    assert weak == transfer_agents.agent_config("ppo", "MountainCar-v0")
    with pytest.raises(ValueError, match="target"):
        transfer.target_env("CartPole-v1", "elsewhere")


def test_jobs_of_every_reward_source() -> None:
    st = settings(
        *("--envs", "MountainCar-v0", "--n-demos", "10", "100", "--seeds", "0", "1", "--agents", "ppo"),
        *("--targets", "fixed_horizon", "--rewards", *transfer.REWARDS, "--reward-modes", "state_action"),
        *("--baseline-modes", "state_action+signed", "normalised", "--set", "red.n_steps:7", "scirl.l2:0.5"),
    )
    grid = transfer.build_jobs(st)
    assert {j.target for j in grid} == {"sb3_batchirl/FixedHorizonMountainCar-v0"}
    count = lambda c: sum(j.condition == c for j in grid)  # noqa: E731
    assert count("true") == 2 and count("copied") == 2 * 2 * 2 and count("learned") == 2 * 2
    for constant in ("sign", "antisign"):
        assert count(constant) == 2 * 2 and {j.reward_mode for j in grid if j.condition == constant} == {"-"}
    for source in ("paper_loop", "lstd_mu", "scirl", "red", "bc"):
        assert count(source) == 2 * 2 * 2  # |D_e| x modes x seeds
    red = next(j for j in grid if j.condition == "red")
    assert red.config["reward"] == {"red_kwargs": {"n_steps": 7}}
    learned = next(j for j in grid if j.condition == "learned")
    assert "red" not in learned.config["irl"] and "scirl" not in learned.config["irl"]
    assert len({j.key for j in grid}) == len(grid)


def test_source_configs() -> None:
    overrides = {"gamma": 0.9, "tril_kwargs": {"max_steps": 10}, "bc": {"batch_size": 8}, "scirl": {"l2": 1.0}}
    cfg = transfer_rewards.source_config
    # The learned reward's tail is named even at the default, so a change of default changes the runs' identity
    assert cfg("learned", overrides) == {"gamma": 0.9, "tril_kwargs": {"max_steps": 10}, "reward_tail": "soft"}
    assert cfg("learned", {"reward_tail": "clip"}) == {"reward_tail": "clip"}
    bc = cfg("bc", overrides)
    assert bc["tril_kwargs"] == {"max_steps": 10, "batch_size": 8, "transition_weight": 0.0}
    assert bc["validation_fraction"] == 0.3
    lstd = cfg("lstd_mu", overrides)
    assert lstd["estimator"] == "lstd_mu" and lstd["features"] == "handmade" and lstd["gamma"] == 0.9
    assert cfg("scirl", overrides) == {"scirl_kwargs": {"l2": 1.0}, "validation_fraction": 0.3, "gamma": 0.9}
    new = {"weight_method": "discriminator", "contrast_kwargs": {"horizon": 3}, "reward_tail": "soft"}
    paper = cfg("paper_loop", {**overrides, **new})
    expected = {**cfg("learned", overrides), **transfer_rewards.paper_loop_overrides(), "reward_tail": "clip"}
    assert paper == expected
    # The paper's weight step and the clip, whatever BatchIRL's defaults: the contrast-free loop must build
    assert paper["weight_method"] == "max_margin" and paper["contrast"] is None
    assert (
        lstd["reward_tail"] == "clip"
        and cfg("paper_loop", {"paper_loop": {"reward_tail": "soft"}})["reward_tail"] == "soft"
    )
    BatchIRL("MlpPolicy", load_demonstrations("CartPole-v1").subsample(3, seed=0), **paper)
    with pytest.raises(ValueError, match="unknown reward source"):
        cfg("gail", overrides)


def test_baseline_rewards_closed_forms(cartpole_demos) -> None:
    mountain = load_demonstrations("MountainCar-v0").subsample(3, seed=0)
    assert transfer_rewards.data_sign(cartpole_demos) == 1.0 and transfer_rewards.data_sign(mountain) == -1.0
    sign = transfer_rewards.baseline_reward("sign", "MountainCar-v0", mountain, 0, {})
    obs = mountain.flat()["observations"][:4]
    np.testing.assert_array_equal(sign(obs, np.zeros(4)), -np.ones(4, dtype=np.float32))
    assert sign.all_actions(obs).shape == (4, 3)
    antisign = transfer_rewards.baseline_reward("antisign", "MountainCar-v0", mountain, 0, {})
    np.testing.assert_array_equal(antisign.all_actions(obs), np.ones((4, 3), dtype=np.float32))

    class Fixed:  # pi(a | s) known: [0.25, 0.75] everywhere
        def action_probabilities(self, observations: np.ndarray) -> np.ndarray:
            return np.tile([0.25, 0.75], (len(observations), 1))

    log_pi = transfer_rewards.LogPolicyReward(Fixed())
    np.testing.assert_allclose(
        log_pi(obs[:, :1].repeat(4, 1), np.array([0, 1, 1, 0])), np.log([0.25, 0.75, 0.75, 0.25])
    )
    state = transfer_rewards.StateTableReward(lambda o, a=None: np.asarray(o)[:, 0], 3)
    np.testing.assert_allclose(state.all_actions(obs), np.repeat(obs[:, :1], 3, axis=1))
    with pytest.raises(ValueError, match="observations but"):
        state(obs, np.zeros(3))


def test_a_fixed_horizon_run_trains_there_and_is_scored_in_the_original(monkeypatch, cartpole_demos) -> None:
    seen: dict[str, object] = {}

    def fake_train(cfg, env_id, seed, reward=None, shaped=False):
        seen["train"], seen["reward"] = env_id, reward
        return "policy", None

    def fake_score(policy, env_id, episodes, seed, norm=None):
        seen["score"] = env_id
        return 21.61, 0.0

    monkeypatch.setattr(transfer, "train_agent", fake_train)
    monkeypatch.setattr(transfer, "score", fake_score)
    st = settings("--quick", "--targets", "fixed_horizon", "--rewards", "sign", "--agents", "ppo")
    (job,) = transfer.build_jobs(st)
    row = transfer.run_job(job, "unused")
    assert row["status"] == "ok" and row["score"] == pytest.approx(0.0)  # 21.61 is the random reference
    assert seen["train"] == "sb3_batchirl/FixedHorizonCartPole-v1" and seen["score"] == "CartPole-v1"
    assert row["reward_demo"] == row["reward_random"] == 1.0  # CartPole's demonstrations survive: +1


@pytest.mark.slow
def test_quick_baselines_in_the_fixed_horizon_env_end_to_end(tmp_path) -> None:
    out = tmp_path / "fixed"
    transfer.main(
        [
            *("--quick", "--targets", "fixed_horizon", "--rewards", "sign", "red", "bc", "scirl", "--agents", "ppo"),
            *("--timesteps-scale", "0.005", "--episodes", "2", "--out", str(out)),
        ]
    )
    rows = results.read_rows(out / "runs.csv")
    assert sorted(r["condition"] for r in rows) == ["bc", "red", "scirl", "sign"]
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows if r["status"] != "ok"]
    assert not (out / "models").exists()  # no BatchIRL was needed
    table = (out / "table.md").read_text()
    assert "### Fixed horizon" in table and "### Original tasks" not in table
    assert "| sb3_batchirl/FixedHorizonCartPole-v1 | red | ppo | state_action+signed | 10 | 1 |" in table
