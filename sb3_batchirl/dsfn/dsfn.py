"""DSFN: off-policy feature expectations ``mu^pi`` of any policy, learned from expert-only data by TD.

Lee, Srinivasan & Doshi-Velez, "Truly Batch Apprenticeship Learning with Deep Successor Features", IJCAI 2019,
https://www.ijcai.org/proceedings/2019/0835.pdf (Section 4.1, Eqn. 2; Appendix Table 2 for the defaults).
"""

from __future__ import annotations

import copy
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import get_device
from torch import nn

from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.common.training import clip_grad_norm, torch_cpu_threads
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.dsfn.intervals import LowSupportWarning, StartBounds, start_bounds
from sb3_batchirl.dsfn.model_continuation import (
    ContinuationEstimate,
    DataWalk,
    check_walk_settings,
    model_continuation,
)
from sb3_batchirl.dsfn.model_rows import TransitionModel, with_model_rows
from sb3_batchirl.dsfn.policies import (
    FeatureMap,
    PolicyTables,
    SuccessorFeatureNetwork,
    TargetRule,
    mu_box,
    policy_tables,
    support_loss,
    transition_tensors,
)
from sb3_batchirl.dsfn.result import DSFNResult
from sb3_batchirl.dsfn.steps import StepPlan, predict, set_returns, step_batch, step_plan
from sb3_batchirl.dynamics.ensemble import DynamicsModel

__all__ = ["DSFN", "MODES", "DSFNResult", "LowSupportWarning"]

START_ESTIMATES = ("tree_backup", "network")
_MIN_REFRESH = 50  # gradient steps between tree-backup passes on data up to 50k transitions
_ROWS_PER_REFRESH_STEP = 1000  # beyond that, one pass per this many transitions of data
_MAX_CUTS = 3  # learning-rate cuts on a plateau: at most plateau_decay ** 3 of the base rate
_ERROR_FLOOR = 1e-8  # relative squared validation error below which progress is not measurable in float32

#: Per-mode defaults of the options left None. ``plain`` is the paper's estimator (Appendix Table 2: lr 3e-4,
#: target rate 0.01, one-step targets); ``robust`` holds the values chosen by measurement (see ``DSFN``).
MODES: dict[str, dict[str, Any]] = {
    "plain": dict(
        learning_rate=3e-4,
        tau=0.01,
        trace=0.0,
        residual=False,
        support_weight=0.0,
        clip_targets=False,
        max_grad_norm=None,
        plateau_decay=1.0,
    ),
    "robust": dict(
        learning_rate=3e-3,
        tau=0.05,
        trace=1.0,
        residual=True,
        support_weight=0.0,
        clip_targets=True,
        max_grad_norm=10.0,
        plateau_decay=0.5,
    ),
}


class DSFN:
    """Deep Successor Feature Network: evaluates ``mu^pi`` of any fixed policy from expert demonstrations.

    For every transition ``(s, a, s')`` the paper's TD target (Eqn. 2) is ``phi(s, a)`` when ``s'`` is terminal and
    ``phi(s, a) + gamma * E_{a' ~ pi(s')} mu_target(s', a')`` otherwise (a time-limit cut bootstraps). Expert-only
    data has one action per state, so ``mu(s', a')`` for the actions ``pi`` takes off the data's support is never
    fitted directly. ``mode="plain"`` is the paper's estimator. ``mode="robust"`` (default) follows the data's own
    continuation wherever ``pi`` agrees with it (tree-backup), learns only the continuation, clamps bootstraps and
    estimates to the feasible box, clips gradients and cuts the step size on plateaus; at the data's start states it
    reads ``mu`` off the tree-backup return (``start_estimate``). On 10 CartPole trajectories it
    reaches about 1% error on the expert in ~10k steps where plain needs 30k for 6%, and where plain diverges on a
    policy wholly off the support (norm 1000 against a bound of 68) it stays bounded
    (``python -m sb3_batchirl.benchmarks.dsfn_accuracy``). Options left None take the mode's value from ``MODES``.

    :param buffer: expert demonstrations to train on
    :param feature_map: ``StateActionFeatures``-like module with ``forward(obs, a)``, ``all_actions(obs)``,
        ``expected(obs, probs)`` and ``dim``, on flattened observations
    :param gamma: discount factor
    :param net_arch: hidden layer sizes of the successor-feature network
    :param activation_fn: activation class (tanh in the paper)
    :param learning_rate: Adam learning rate
    :param adam_eps: Adam epsilon
    :param batch_size: minibatch size
    :param max_steps: gradient-step budget of one :meth:`evaluate` call
    :param tau: Polyak rate of the target network
    :param validation_buffer: held-out demonstrations for the stopping rule; None checks the training data
    :param eval_interval: gradient steps between validation checks
    :param patience: stop after this many checks in a row without a relative improvement of ``tol``
    :param tol: relative improvement of the validation error that counts as progress
    :param mode: ``"robust"`` or ``"plain"``
    :param trace: tree-backup lambda: where ``pi`` agrees with the data's next action the data's own continuation
        replaces the bootstrap (no importance ratios, so no variance blow-up); 0 is the one-step target of Eqn. 2
    :param residual: learn only the continuation ``C``, ``mu(s, a) = phi(s, a) + gamma * C(s, a)``
    :param support_weight: weight of a regulariser pulling ``mu(s, a')`` for the actions the data did not take
        toward ``phi(s, a') - phi(s, a_data) + stopgrad(mu(s, a_data))`` (one deviating step keeps the
        continuation). It biases every state toward the data's continuation, covered or not (on data covering
        every action it is simply wrong), so DSFN leaves it off; BatchIRL, whose data are one expert's, turns it on
        (see ``EXPERT_DATA_DSFN``)
    :param clip_targets: clamp bootstrapped values and the returned estimates to the feasible box of ``mu``
        (see ``mu_box``)
    :param max_grad_norm: gradient-norm clip; ``inf`` for none
    :param plateau_decay: learning-rate factor per validation check without progress (at most 3 in a row; reset
        on progress and at each call); 1 for none
    :param refresh_interval: gradient steps between full passes computing the tree-backup returns along the data;
        None: 50, or one per 1000 transitions on more than 50k (500 on 500k), so a pass's O(N) cost per step stays
        bounded and time per iteration grows sublinearly
        (the one-step bootstrap itself is always fresh from the target network)
    :param feature_bounds: ``(lo, hi)`` per-component bounds of ``phi``; default its range over the data
    :param start_estimate: how ``mu^pi`` is read at the data's own start states: ``"tree_backup"`` uses, for each
        start's data action, the tree-backup return along its trajectory (the data's continuation as far as ``pi``
        follows it, then the target network's bootstrap) and the network for the other actions; ``"network"``
        reads the network for every action. Start states given to :meth:`evaluate` always use the network
    :param transition_model: ``(obs, actions) -> next obs`` (numpy, raw observations): adds, for every data state
        and every action the data did not take there, a row with the one-step target at the predicted next state
        (see :mod:`sb3_batchirl.dsfn.model_rows`); None trains on the data's rows only
    :param dynamics: a dynamics model fitted on the same data (:func:`~sb3_batchirl.dynamics.fit_dynamics`): the
        returned ``mu`` then follows the data while ``pi`` does and walks the model after ``pi`` leaves them
        (:mod:`sb3_batchirl.dsfn.model_continuation`), in place of the network's extrapolation there; the network's
        own estimate stays in ``DSFNResult.mu_network``. None: ``mu`` is the network's
    :param horizon: with ``dynamics``, the steps of each walk (the episode's time limit, as a Monte-Carlo return
        is cut); None walks until ``gamma^t < 1e-3``
    :param n_walkers: with ``dynamics``, walks per start state
    :param min_support: :meth:`evaluate` warns (:class:`LowSupportWarning`) when the result's ``support`` is below
        this
    :param num_threads: torch threads while training (these tiny networks run fastest on one); None keeps torch's
    :param device: torch device or ``"auto"``
    :param seed: seeds the network initialisation and the minibatch stream
    :param verbose: 1 prints a line per validation check
    """

    def __init__(
        self,
        buffer: DemonstrationBuffer,
        feature_map: FeatureMap,
        gamma: float = 0.99,
        net_arch: Sequence[int] = (64, 64),
        activation_fn: type[nn.Module] = nn.Tanh,
        learning_rate: float | None = None,
        adam_eps: float = 1e-4,
        batch_size: int = 32,
        max_steps: int = 50_000,
        tau: float | None = None,
        validation_buffer: DemonstrationBuffer | None = None,
        eval_interval: int = 500,
        patience: int = 3,
        tol: float = 5e-3,
        mode: str = "robust",
        trace: float | None = None,
        residual: bool | None = None,
        support_weight: float | None = None,
        clip_targets: bool | None = None,
        max_grad_norm: float | None = None,
        plateau_decay: float | None = None,
        refresh_interval: int | None = None,
        feature_bounds: tuple[np.ndarray, np.ndarray] | None = None,
        start_estimate: str = "tree_backup",
        transition_model: TransitionModel | None = None,
        dynamics: DynamicsModel | None = None,
        horizon: int | None = None,
        n_walkers: int = 10,
        min_support: float = 0.5,
        num_threads: int | None = 1,
        device: th.device | str = "auto",
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
        if start_estimate not in START_ESTIMATES:
            raise ValueError(f"start_estimate must be one of {START_ESTIMATES}, got {start_estimate!r}")
        if not 0.0 <= min_support <= 1.0:
            raise ValueError(f"min_support must lie in [0, 1] (0 never warns), got {min_support!r}")
        check_walk_settings(dynamics, horizon, n_walkers)
        self.start_estimate, self.min_support = start_estimate, float(min_support)
        self.dynamics, self.horizon, self.n_walkers = dynamics, horizon, int(n_walkers)
        given = dict(learning_rate=learning_rate, tau=tau, trace=trace, residual=residual)
        given.update(support_weight=support_weight, clip_targets=clip_targets, max_grad_norm=max_grad_norm)
        given.update(plateau_decay=plateau_decay)
        opts = MODES[mode] | {k: v for k, v in given.items() if v is not None}
        if not 0.0 <= gamma < 1.0 or not 0.0 < opts["tau"] <= 1.0 or not 0.0 <= opts["trace"] <= 1.0:
            raise ValueError(f"need 0 <= gamma < 1, 0 < tau <= 1, 0 <= trace <= 1; got {gamma}, {opts}")
        if refresh_interval is None:  # a full pass costs O(N): keep its share per step bounded on big data
            refresh_interval = max(_MIN_REFRESH, buffer.n_transitions // _ROWS_PER_REFRESH_STEP)
        if min(batch_size, eval_interval, patience, refresh_interval, max_steps) < 1:
            raise ValueError("batch_size, eval_interval, patience, refresh_interval and max_steps must be >= 1")
        self.mode, self.gamma, self.tau, self.trace = mode, float(gamma), float(opts["tau"]), float(opts["trace"])
        self.residual, self.support_weight = bool(opts["residual"]), float(opts["support_weight"])
        self.clip_targets, self.plateau_decay = bool(opts["clip_targets"]), float(opts["plateau_decay"])
        self.max_grad_norm = None if opts["max_grad_norm"] is None else float(opts["max_grad_norm"])
        self.batch_size, self.max_steps, self.eval_interval = int(batch_size), int(max_steps), int(eval_interval)
        self.patience, self.tol, self.refresh_interval = int(patience), float(tol), int(refresh_interval)
        self.num_threads, self.verbose = num_threads, verbose
        self.device = get_device(device)
        self.feature_map: FeatureMap = feature_map.to(self.device)
        self.n_actions, self.dim, self._obs_space = buffer.n_actions, int(feature_map.dim), buffer.observation_space
        self.seed = int(th.randint(2**31 - 1, (1,)).item()) if seed is None else int(seed)
        self.train = transition_tensors(buffer, self.feature_map, self.device)
        self.val = self.train
        if validation_buffer is not None:
            self.val = transition_tensors(validation_buffer, self.feature_map, self.device)
        self.raw_start_obs = buffer.flat()["observations"][buffer.traj_starts]
        self._walk = None if dynamics is None else DataWalk.from_buffer(buffer, self.seed)
        if transition_model is not None:  # after val: the stopping rule keeps measuring on the data's rows alone
            self.train = with_model_rows(
                self.train, buffer.flat()["observations"], transition_model, self.feature_map, self._obs_space
            )
        self._start_rows = th.as_tensor(np.asarray(buffer.traj_starts), dtype=th.long, device=self.device)
        self.low, self.high = mu_box(
            self.feature_map, th.cat([self.train.obs, self.train.next_obs]), gamma, feature_bounds
        )
        self.rule = TargetRule(self.gamma, self.trace, self.residual, self.clip_targets, self.low, self.high)
        self._arch = (tuple(int(n) for n in net_arch), activation_fn, float(opts["learning_rate"]), float(adam_eps))
        self._generator = th.Generator(device=self.device).manual_seed(self.seed)
        self._reset_networks()

    # ----- setup ---------------------------------------------------------------------------------
    def _reset_networks(self) -> None:
        arch, activation, lr, eps = self._arch
        with th.random.fork_rng(devices=[]):  # seeded init without touching the global stream
            th.manual_seed(self.seed)
            net = SuccessorFeatureNetwork.from_data(self.train.obs, self.n_actions, self.dim, arch, activation)
        self.network = net.to(self.device)
        self.target = copy.deepcopy(self.network).requires_grad_(False)
        self._params: list[th.Tensor] = list(self.network.parameters())
        self._target_params: list[th.Tensor] = list(self.target.parameters())
        try:  # the fused kernel is much cheaper per step for these tiny networks
            self.optimizer = th.optim.Adam(self._params, lr=lr, eps=eps, fused=True)
        except (RuntimeError, TypeError):
            self.optimizer = th.optim.Adam(self._params, lr=lr, eps=eps)

    # ----- training ------------------------------------------------------------------------------
    def _train_step(self, idx: th.Tensor, plan: StepPlan) -> None:
        obs, actions, target = step_batch(plan, self.rule, self.target, idx)
        out = self.network(obs)
        loss = nn.functional.mse_loss(predict(plan, out, actions), target)  # Eqn. 2 loss L(theta, pi)
        if self.support_weight > 0 and self.n_actions > 1:
            phi_all = None if self.residual else self.feature_map.all_actions(obs).float()
            loss = loss + self.support_weight * support_loss(out, actions, phi_all)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.max_grad_norm is not None and np.isfinite(self.max_grad_norm):
            clip_grad_norm(self._params, self.max_grad_norm)
        self.optimizer.step()
        with th.no_grad():  # Polyak: target <- target + tau * (online - target)
            th._foreach_lerp_(self._target_params, self._params, self.tau)

    @th.no_grad()
    def _val_error(self, tables: PolicyTables) -> float:
        """Validation error of the online network against its own targets, relative to their size."""
        targets, _ = self.rule.targets(self.network, self.val, tables)
        rows = [slice(start, start + 8192) for start in range(0, len(self.val.obs), 8192)]  # bounded memory
        pred = th.cat([self.rule.predict(self.network(self.val.obs[r]), self.val, r) for r in rows])
        return float(((pred - targets) ** 2).sum() / (targets**2).sum().clamp_min(1e-12))

    def _fit(self, tables: PolicyTables, val_tables: PolicyTables) -> tuple[int, bool, list[tuple[int, float]]]:
        """Train until the stopping rule fires or the budget ends: (steps, converged, history)."""
        best, bad, steps = np.inf, 0, 0
        history: list[tuple[int, float]] = []
        plan = step_plan(self.rule, self.train, tables)
        self._set_lr(self._arch[2])
        while steps < self.max_steps and bad < self.patience:
            chunk = min(self.eval_interval, self.max_steps - steps)
            batches = th.randint(
                len(self.train.obs), (chunk, self.batch_size), generator=self._generator, device=self.device
            )
            for idx in batches:
                if self.trace > 0 and steps % self.refresh_interval == 0:  # tree-backup returns from the target
                    returns = self.rule.targets(self.target, self.train, tables)[0]
                    set_returns(plan, self.rule, self.train, tables, returns)
                    del returns  # the plan holds what it needs; the next pass should not find this one alive
                self._train_step(idx, plan)
                steps += 1
            history.append((steps, self._val_error(val_tables)))
            if self.verbose:
                print(f"DSFN step {steps}: validation error {history[-1][1]:.4g}")
            # Stopping rule: `patience` checks in a row without a relative improvement of `tol`; below the floor
            # the error is float32 round-off and "improvements" are noise.
            error = history[-1][1]
            best, bad = (error, 0) if _ERROR_FLOOR < error < best * (1.0 - self.tol) else (best, bad + 1)
            # On a plateau smaller steps shrink the SGD noise left in the estimate (at most 3 cuts, so a long
            # patience cannot freeze training).
            self._set_lr(self._arch[2] * self.plateau_decay ** min(bad, _MAX_CUTS))
        return steps, bad >= self.patience, history

    def _set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    # ----- public API ----------------------------------------------------------------------------
    def evaluate(
        self, policy: Any, warm_start: bool = True, deterministic: bool = True, start_observations: Any = None
    ) -> DSFNResult:
        """Fit ``mu^pi`` for a fixed policy and return its value at the start states.

        :param policy: anything :func:`~sb3_batchirl.common.policies.action_probabilities` accepts
        :param warm_start: continue from the previous call's weights (else re-initialise, same seed)
        :param deterministic: greedy actions for SB3 policies
        :param start_observations: raw (n, *obs_shape) start states; default the training data's ``s_0``
        """
        began = time.perf_counter()
        with torch_cpu_threads(self.num_threads, self.device):
            if not warm_start:
                self._reset_networks()
            tables = policy_tables(policy, self.train, self.feature_map, deterministic)
            val_tables = (
                tables if self.val is self.train else policy_tables(policy, self.val, self.feature_map, deterministic)
            )
            steps, converged, history = self._fit(tables, val_tables)
            returns, clipped = self.rule.targets(self.target, self.train, tables)
            given = start_observations is not None
            raw = np.asarray(start_observations) if given else self.raw_start_obs
            probs = th.as_tensor(action_probabilities(policy, raw, self.n_actions, deterministic), dtype=th.float32)
            obs, probs = self._flat(raw), probs.to(self.device)
            mu = self._start_value(obs, probs, None if given else returns)
            bounds_began = time.perf_counter()
            bounds = start_bounds(
                self.train,
                tables,
                None if given else self._start_rows,
                probs,
                self.feature_map.all_actions(obs).float(),
                (self.low, self.high),
                self.gamma,
            )
            bound_seconds = time.perf_counter() - bounds_began
            walked = self._walk_model(policy, deterministic, raw if given else None)
        known = float(self.train.next_known.sum())
        result = DSFNResult(
            mu=mu if walked is None else self._walked_mu(walked),
            n_steps=steps,
            val_td_error=history[-1][1],
            train_seconds=time.perf_counter() - began,
            converged=converged,
            off_support_mass=1.0 - float(tables.next_prob.sum()) / known if known > 0 else 0.0,
            clipped_fraction=clipped,
            history=tuple(history),
            **self._bound_fields(bounds, bound_seconds),
            mu_network=mu,
            model_share=None if walked is None else walked.model_share,
            model_seconds=0.0 if walked is None else walked.seconds,
        )
        if result.support < self.min_support:
            warnings.warn(
                f"DSFN: the policy leaves the data early (support {result.support:.2f} < {self.min_support}): its "
                f"mu {'comes from the dynamics model' if self.dynamics is not None else 'is extrapolated'} where no "
                "data were seen; result.interval(0.9) says how far off it may be",
                LowSupportWarning,
                stacklevel=2,
            )
        return result

    def _walked_mu(self, walked: ContinuationEstimate) -> np.ndarray:
        """The walks' ``mu``, clamped to the feasible box as the network's estimates are (``clip_targets``)."""
        return walked.clamped_mean(self.low, self.high) if self.clip_targets else walked.mean

    def _walk_model(
        self, policy: Any, deterministic: bool, start_observations: np.ndarray | None
    ) -> ContinuationEstimate | None:
        """The model continuation's estimate (None without ``dynamics``), seeded by the DSFN's seed."""
        if self.dynamics is None or self._walk is None:
            return None
        return model_continuation(
            policy,
            self._walk,
            self.dynamics,
            self.feature_map,
            self._obs_space,
            self.gamma,
            self.n_actions,
            horizon=self.horizon,
            n_walkers=self.n_walkers,
            deterministic=deterministic,
            seed=self.seed,
            start_observations=start_observations,
            device=self.device,
        )

    def _bound_fields(self, bounds: StartBounds, seconds: float) -> dict[str, Any]:
        box = [b.double().cpu().numpy() for b in (self.low, self.high)]
        return dict(
            support=float(bounds.support.mean()),
            start_low=bounds.low,
            start_high=bounds.high,
            feasible_low=box[0],
            feasible_high=box[1],
            interval_seconds=seconds,
        )

    def training_state(self) -> dict[str, Any]:
        """What warm-started :meth:`evaluate` calls continue from, as tensor state for a checkpoint: both networks,
        the optimizer, the minibatch generator and the seed (used when ``warm_start=False`` re-initialises)."""
        return {
            "network": self.network.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self._generator.get_state(),
            "device_type": self._generator.device.type,
            "seed": self.seed,
        }

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`training_state` output of a DSFN built on the same data with the same options.

        :raises ValueError: if it comes from another device type (a CUDA generator state cannot seed a CPU one)
        """
        if state["device_type"] != self._generator.device.type:
            raise ValueError(f"the DSFN state was saved on {state['device_type']}, not {self._generator.device.type}")
        self.seed = int(state["seed"])
        self.network.load_state_dict(state["network"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self._generator.set_state(state["generator"].cpu())

    def _start_value(self, obs: th.Tensor, probs: th.Tensor, returns: th.Tensor | None) -> np.ndarray:
        """``mu^pi`` at start states ``obs`` (B, obs_dim) with ``pi(. | s0)`` ``probs``; ``returns`` are the
        tree-backup returns of the data's rows when the start states are the data's own (else None)."""
        mu_all = self._mu_all(obs)
        if returns is not None and self.start_estimate == "tree_backup":
            # mu(s0, a_data) from the tree-backup return along the data: for the data's own policy that is the
            # Monte-Carlo sum itself, with no function-approximation error at the start.
            actions = self.train.actions[self._start_rows]
            mu_all[th.arange(len(actions), device=mu_all.device), actions] = returns[self._start_rows]
        # mu^pi = mean over the start states s0 of E_{a ~ pi(s0)} mu(s0, a)
        expected = (probs.unsqueeze(2) * mu_all).sum(dim=1)
        return expected.mean(dim=0).double().cpu().numpy()

    def _flat(self, observations: Any) -> th.Tensor:
        return obs_array_to_tensor(np.asarray(observations), self._obs_space, self.device)

    @th.no_grad()
    def _mu_all(self, obs: th.Tensor) -> th.Tensor:
        return self.rule.mu_all(self.network(obs), self.feature_map.all_actions(obs).float())

    def mu_all(self, observations: np.ndarray) -> np.ndarray:
        """(B, A, d) estimates ``mu(s, a)`` for every action at raw observations (B, *obs_shape)."""
        return self._mu_all(self._flat(observations)).cpu().numpy()

    def mu_sa(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(B, d) estimates ``mu(s, a)`` for paired raw observations and integer actions."""
        mu_all = self.mu_all(observations)
        return mu_all[np.arange(len(mu_all)), np.asarray(actions, dtype=np.int64).reshape(-1)]
