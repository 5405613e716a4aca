"""Speed and scale: update throughput of OfflineDDQN and DSFN against SB3 and a bare PyTorch loop, and BatchIRL's
end-to-end wall time, score and peak memory at growing data sizes.

Throughput is measured in one process on the same data (bundled CartPole-v1 demonstrations), the same network and
the same batch size, one torch thread each, timed round-robin (best of 3 rounds):

- ``OfflineDDQN.train`` with ``behaviour="none"`` (plain Double DQN, the update SB3's DQN makes plus the
  Double-DQN argmax and Polyak step), and with the default ``"bcq"`` (the support mask of each next state, from
  the behaviour network fitted once before Q-learning; that one-off fit is timed on its own);
- SB3's own ``DQN.train`` on the same transitions (its replay buffer is our ``DemonstrationBuffer``, an SB3
  ``ReplayBuffer``), the reference a user would otherwise reach for;
- a bare PyTorch loop of each same update, written inline on pre-sampled index tensors: the practical limit;
- ``DSFN`` in ``plain`` mode (the paper's Eqn. 2) against a bare loop of that update, and in the default
  ``robust`` mode.

End-to-end runs each get a fresh process, so each peak RSS (``ru_maxrss``) is that run's own.

    python -m benchmarks.speed --sizes 10 100 1000 --out benchmarks/results/speed.json
"""

from __future__ import annotations

import argparse
import copy
import json
import multiprocessing
import platform
import resource
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional

from sb3_batchirl.common.training import clip_grad_norm
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.bundled import load_demonstrations

ENV_ID = "CartPole-v1"
ODQN_NET, ODQN_BATCH = [128, 128], 64  # OfflineDDQN's defaults (paper Table 2)
DSFN_BATCH = 32  # DSFN's default


def interleaved_rates(
    updates: dict[str, Callable[[int], None]], steps: int, warmup: int = 200, repeats: int = 3
) -> dict[str, float]:
    """Updates per second of each ``update(n)``: the best of ``repeats`` timings of ``steps`` updates.

    The timings go round-robin (every update once, then again), so a slow spell of a shared machine falls on
    all of them alike instead of on whichever ran then: the ratios are what the benchmark reports.
    """
    for update in updates.values():
        update(warmup)
    best = dict.fromkeys(updates, np.inf)
    for _ in range(repeats):
        for name, update in updates.items():
            began = time.perf_counter()
            update(steps)
            best[name] = min(best[name], time.perf_counter() - began)
    return {name: steps / seconds for name, seconds in best.items()}


def _offline_ddqn(buffer: DemonstrationBuffer, behaviour: str, seed: int) -> Any:
    from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN

    policy_kwargs = {"net_arch": ODQN_NET, "activation_fn": nn.Tanh}
    return OfflineDDQN(
        "MlpPolicy",
        buffer,
        behaviour=behaviour,
        batch_size=ODQN_BATCH,
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
    )


def offline_ddqn_update(buffer: DemonstrationBuffer, behaviour: str, seed: int = 0) -> Callable[[int], None]:
    """``n -> OfflineDDQN.train(n)``."""
    model = _offline_ddqn(buffer, behaviour, seed)
    return lambda n: model.train(n, ODQN_BATCH)


def sb3_dqn_update(buffer: DemonstrationBuffer, seed: int = 0) -> Callable[[int], None]:
    """``n -> DQN.train(n)``, SB3's own, on the same transitions, network and batch size."""
    import gymnasium as gym
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import configure

    policy_kwargs = {"net_arch": ODQN_NET, "activation_fn": nn.Tanh, "optimizer_kwargs": {"eps": 1e-4}}
    model = DQN(
        "MlpPolicy",
        gym.make(ENV_ID),
        batch_size=ODQN_BATCH,
        learning_starts=0,
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
    )
    model.replay_buffer = buffer  # a ReplayBuffer subclass: SB3's own sample() serves the minibatches
    model.set_logger(configure(None, [""]))
    return lambda n: model.train(gradient_steps=n, batch_size=ODQN_BATCH)


def bare_ddqn_update(buffer: DemonstrationBuffer, behaviour: str, seed: int = 0) -> Callable[[int], None]:
    """The same update as ``OfflineDDQN.train`` in a bare loop (same networks, optimizer).

    For BCQ the loop reads the model's own next-state masks, made once per ``learn`` by its frozen behaviour
    network, as ``OfflineDDQN`` does.
    """
    from sb3_batchirl.offline_dqn.policies import masked_argmax

    model = _offline_ddqn(buffer, behaviour, seed)
    model.train(1, ODQN_BATCH)  # fits the scale (and the behaviour network) and packs the data
    packed, _ = model.packed_data()
    d = model.policy.obs_dim
    masks = packed[:, 2 * d + 2 :] > 0.5 if behaviour == "bcq" else None
    q_net = copy.deepcopy(model.q_net)
    target = copy.deepcopy(q_net).requires_grad_(False)
    params, offline = list(q_net.parameters()), list(target.parameters())
    optimizer = th.optim.Adam(params, lr=3e-4, eps=1e-4, fused=True)  # the fastest CPU Adam, as OfflineDDQN's
    t = buffer.to_tensors(th.device("cpu"))
    obs, next_obs, actions = t.observations, t.next_observations, t.actions
    rewards, nonterminal = th.as_tensor(buffer.rewards[:, 0]).float(), 1.0 - t.terminals
    gen = th.Generator().manual_seed(seed)

    def loop(n: int) -> None:
        for idx in th.randint(len(actions), (n, ODQN_BATCH), generator=gen):
            s, s2, a = obs[idx], next_obs[idx], actions[idx]
            q = q_net(s)
            with th.no_grad():
                best = masked_argmax(q_net(s2), None if masks is None else masks[idx])
                y = rewards[idx] + 0.99 * nonterminal[idx] * target(s2).gather(1, best[:, None]).squeeze(1)
            loss = functional.smooth_l1_loss(q.gather(1, a[:, None]).squeeze(1), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            clip_grad_norm(params, 10.0)
            optimizer.step()
            with th.no_grad():
                th._foreach_lerp_(offline, params, 0.01)

    return loop


def behaviour_fit_seconds(buffer: DemonstrationBuffer, seed: int = 0) -> float:
    """Seconds of OfflineDDQN's one-off BCQ behaviour fit (its default ``behaviour_steps``), for the record."""
    model = _offline_ddqn(buffer, "bcq", seed)
    began = time.perf_counter()
    model.packed_data()  # the first call fits the behaviour network
    return time.perf_counter() - began


def _dsfn(buffer: DemonstrationBuffer, mode: str, steps: int, seed: int) -> Any:
    from benchmarks.dsfn_accuracy import random_features
    from sb3_batchirl.dsfn.dsfn import DSFN

    phi = random_features(int(np.prod(buffer.obs_shape)), buffer.n_actions, seed=seed)
    # One validation check per timed call and no early stop, so the count is of TD updates.
    dsfn = DSFN(
        buffer, phi, mode=mode, max_steps=steps, eval_interval=steps, patience=10**9, tol=0.0, seed=seed, device="cpu"
    )
    return dsfn


def dsfn_update(buffer: DemonstrationBuffer, mode: str, steps: int, seed: int = 0) -> Callable[[int], None]:
    """``n -> DSFN.evaluate`` of a uniform policy for ``n`` updates (including its one table pass per call)."""
    dsfn = _dsfn(buffer, mode, steps, seed)
    n = buffer.n_actions

    def uniform(o: np.ndarray) -> np.ndarray:
        return np.full((len(o), n), 1.0 / n)

    def run(k: int) -> None:
        dsfn.max_steps = k
        dsfn.eval_interval = k
        dsfn.evaluate(uniform)

    return run


def _bare_networks(dsfn: Any, lr: float) -> tuple[nn.Module, nn.Module, list[th.Tensor], list[th.Tensor], Any]:
    """Copies of a DSFN's network for a bare loop: (online, frozen target, their parameters, fused Adam)."""
    net = copy.deepcopy(dsfn.network)
    target = copy.deepcopy(net).requires_grad_(False)
    online, offline = list(net.parameters()), list(target.parameters())
    return net, target, online, offline, th.optim.Adam(online, lr=lr, eps=1e-4, fused=True)


def bare_dsfn_update(buffer: DemonstrationBuffer, steps: int, seed: int = 0) -> Callable[[int], None]:
    """The plain DSFN update (Eqn. 2, uniform policy) in a bare loop on the same network."""
    dsfn = _dsfn(buffer, "plain", steps, seed)
    net, target, online, offline, optimizer = _bare_networks(dsfn, lr=3e-4)
    tr = dsfn.train
    probs = th.full((len(tr.obs), buffer.n_actions), 1.0 / buffer.n_actions)
    rows = th.arange(DSFN_BATCH)
    gen = th.Generator().manual_seed(seed)

    def loop(n: int) -> None:
        for idx in th.randint(len(tr.obs), (n, DSFN_BATCH), generator=gen):
            with th.no_grad():  # mu(s, a) target: phi(s, a) + gamma * E_{a' ~ pi} mu_target(s', a')
                value = th.bmm(probs[idx].unsqueeze(1), target(tr.next_obs[idx])).squeeze(1)
                y = tr.phi[idx] + 0.99 * tr.nonterminal[idx] * value
            loss = functional.mse_loss(net(tr.obs[idx])[rows, tr.actions[idx]], y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            with th.no_grad():
                th._foreach_lerp_(offline, online, dsfn.tau)

    return loop


def bare_dsfn_robust_update(buffer: DemonstrationBuffer, steps: int, seed: int = 0) -> Callable[[int], None]:
    """The robust DSFN update in a bare loop on the same network and folded rows.

    The tree-backup pass every ``refresh_interval`` updates is DSFN's own (``targets`` and ``set_returns``), so the
    comparison measures the per-update overhead; the update itself is written inline.
    """
    from sb3_batchirl.dsfn.policies import policy_tables
    from sb3_batchirl.dsfn.steps import set_returns, step_plan

    dsfn = _dsfn(buffer, "robust", steps, seed)
    net, target, online, offline, optimizer = _bare_networks(dsfn, lr=3e-3)
    n = buffer.n_actions
    tables = policy_tables(lambda o: np.full((len(o), n), 1.0 / n), dsfn.train, dsfn.feature_map, False)
    plan = step_plan(dsfn.rule, dsfn.train, tables)
    o, cols, gamma = plan.obs_dim, plan.offset_columns, dsfn.gamma
    rows = th.arange(DSFN_BATCH)
    gen = th.Generator().manual_seed(seed)

    def loop(k: int) -> None:
        for i, idx in enumerate(th.randint(len(dsfn.train.obs), (k, DSFN_BATCH), generator=gen)):
            if i % dsfn.refresh_interval == 0:
                set_returns(plan, dsfn.rule, dsfn.train, tables, dsfn.rule.targets(target, dsfn.train, tables)[0])
            batch, acts = plan.floats[idx], plan.longs[idx]
            with th.no_grad():  # y = offset + v * E_pi C(s', .) + k * C(s', a_next), C clamped to mu's box
                out = target(batch[:, o : 2 * o]).clamp(dsfn.low, dsfn.high)
                value = th.bmm(batch[:, 2 * o : 2 * o + n].unsqueeze(1), out).squeeze(1)
                y = batch[:, cols] + batch[:, cols.stop : cols.stop + 1] * value
                y = y + batch[:, cols.stop + 1 :] * out[rows, acts[:, 1]]
            loss = functional.mse_loss(gamma * net(batch[:, :o])[rows, acts[:, 0]], y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            clip_grad_norm(online, 10.0)
            optimizer.step()
            with th.no_grad():
                th._foreach_lerp_(offline, online, dsfn.tau)

    return loop


def throughput(steps: int, seed: int = 0) -> dict[str, float]:
    """Every update rate, in updates per second, on 10 bundled CartPole-v1 trajectories."""
    buffer = load_demonstrations(ENV_ID).subsample(10, seed=seed)
    updates = {
        "sb3_dqn_train": sb3_dqn_update(buffer, seed),
        "offline_ddqn_none": offline_ddqn_update(buffer, "none", seed),
        "bare_ddqn_none": bare_ddqn_update(buffer, "none", seed),
        "offline_ddqn_bcq": offline_ddqn_update(buffer, "bcq", seed),
        "bare_ddqn_bcq": bare_ddqn_update(buffer, "bcq", seed),
        "dsfn_plain": dsfn_update(buffer, "plain", steps, seed),
        "bare_dsfn_plain": bare_dsfn_update(buffer, steps, seed),
        "dsfn_robust": dsfn_update(buffer, "robust", steps, seed),
        "bare_dsfn_robust": bare_dsfn_robust_update(buffer, steps, seed),
    }
    return interleaved_rates(updates, steps)


def _peak_rss_mb() -> float:
    # ru_maxrss is in KiB on Linux and bytes on macOS
    scale = 1.0 if platform.system() == "Darwin" else 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale / 2**20


def end_to_end(n_trajectories: int, data_dir: str, seed: int = 0, episodes: int = 20) -> dict[str, Any]:
    """One default BatchIRL run on ``n_trajectories`` CartPole-v1 trajectories: wall time, score, peak RSS.

    Meant for a fresh process (see :func:`run_isolated`) so the RSS is this run's alone.
    """
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy

    from benchmarks.methods import BUNDLED_TRAJECTORIES, ensure_data, generated_path
    from benchmarks.quality import normalised
    from sb3_batchirl.irl.batch_irl import BatchIRL

    th.set_num_threads(1)
    if n_trajectories <= BUNDLED_TRAJECTORIES:
        full = load_demonstrations(ENV_ID)
    else:
        path = generated_path(data_dir, ENV_ID, n_trajectories)
        ensure_data([(ENV_ID, n_trajectories, str(path))])
        full = DemonstrationBuffer.load(path)
    buffer = full.subsample(n_trajectories, seed=seed) if n_trajectories < full.n_trajectories else full
    rss_data = _peak_rss_mb()
    began = time.perf_counter()
    model = BatchIRL("MlpPolicy", buffer, seed=seed, device="cpu").learn()
    seconds = time.perf_counter() - began
    env = gym.make(ENV_ID)
    env.reset(seed=10_000 + seed)
    ret, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    per_iteration = [row.seconds for row in model.history[1:]]
    return {
        "n_trajectories": n_trajectories,
        "transitions": buffer.n_transitions,
        "seconds": seconds,
        "tril_seconds": seconds - sum(per_iteration),
        "iterations": len(per_iteration),
        "seconds_per_iteration": float(np.mean(per_iteration)) if per_iteration else float("nan"),
        "return": float(ret),  # type: ignore[arg-type]
        "score": normalised(float(ret), float(full.expert_return), float(full.random_return)),  # type: ignore[arg-type]
        "peak_rss_mb": _peak_rss_mb(),
        "rss_after_data_mb": rss_data,
    }


def run_isolated(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a fresh spawned process (clean peak-RSS accounting, no state shared with this one)."""
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def print_tables(result: dict[str, Any]) -> None:
    """The throughput table (with ratios against SB3 and the bare loop) and the end-to-end table."""
    rates = result.get("throughput", {})
    if rates:
        sb3 = rates["sb3_dqn_train"]
        print(f"{'update':<22}{'steps/s':>10}{'vs SB3 DQN.train':>18}{'vs bare loop':>14}")
        bare_of = {
            "offline_ddqn_none": "bare_ddqn_none",
            "offline_ddqn_bcq": "bare_ddqn_bcq",
            "dsfn_plain": "bare_dsfn_plain",
            "dsfn_robust": "bare_dsfn_robust",
        }
        for name, rate in rates.items():
            bare = f"{rate / rates[bare_of[name]]:>14.2f}" if name in bare_of else ""
            print(f"{name:<22}{rate:>10.0f}{rate / sb3:>18.2f}{bare}")
    if "bcq_behaviour_fit_seconds" in result:
        print(f"(one-off BCQ behaviour fit before Q-learning: {result['bcq_behaviour_fit_seconds']:.2f} s)")
    runs = result.get("end_to_end", [])
    if runs:
        print(
            f"\n{'trajectories':>12}{'transitions':>12}{'seconds':>9}{'TRIL s':>8}{'iters':>6}{'s/iter':>8}"
            f"{'score':>7}{'peak RSS MB':>12}"
        )
        for r in runs:
            print(
                f"{r['n_trajectories']:>12}{r['transitions']:>12}{r['seconds']:>9.1f}{r['tril_seconds']:>8.1f}"
                f"{r['iterations']:>6}{r['seconds_per_iteration']:>8.1f}{r['score']:>7.3f}"
                f"{r['peak_rss_mb']:>12.0f}"
            )


def environment() -> dict[str, Any]:
    """What the figures were measured on."""
    import stable_baselines3

    return {
        "torch": th.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": multiprocessing.cpu_count(),
        "torch_threads": th.get_num_threads(),
    }


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Entry point."""
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.speed",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--steps", type=int, default=3000, help="updates per throughput timing (best of 3)")
    parser.add_argument("--sizes", type=int, nargs="*", default=[10, 100, 1000], help="trajectories per BatchIRL run")
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data-dir", default="benchmarks/results/speed_data", help="cache of generated demonstrations")
    parser.add_argument("--out", default="benchmarks/results/speed.json")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    result: dict[str, Any] = {"environment": environment(), "argv": list(argv) if argv is not None else None}
    if not args.skip_throughput:
        result["throughput"] = throughput(args.steps, args.seed)
        buffer = load_demonstrations(ENV_ID).subsample(10, seed=args.seed)
        result["bcq_behaviour_fit_seconds"] = behaviour_fit_seconds(buffer, args.seed)
    result["end_to_end"] = [run_isolated(end_to_end, n, args.data_dir, args.seed) for n in args.sizes]
    print_tables(result)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
