"""``OfflineDDQN``: Double DQN trained from a fixed :class:`~sb3_batchirl.data.DemonstrationBuffer` only.

Step 3 of the paper's Algorithm 1 (Lee et al., IJCAI 2019) solves the MDP whose reward is the current
IRL estimate ``R_w = w . phi`` with an offline Double DQN on the expert data. The data never grow and
no env is stepped, so everything lives on the device as tensors, rewards are relabelled once per
``learn``, and the loop avoids host synchronisation (losses are read back once per log interval).
On expert-only data every state has one action, so Q of the others is never trained yet the max in
the target picks them (extrapolation error, Fujimoto et al. 2019); ``behaviour="bcq"`` or ``"cql"``
guard against it.
"""

from __future__ import annotations

import math
import os
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule, configure_logger

from sb3_batchirl.base_class import (
    as_demonstration_buffer,
    check_discrete_actions,
    decode_policy_kwargs,
    relabel_rewards,
)
from sb3_batchirl.common.training import PatienceStopper, clip_grad_norm, torch_cpu_threads
from sb3_batchirl.common.type_aliases import RewardFn
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.offline_dqn.acting import GreedyActing
from sb3_batchirl.offline_dqn.files import OfflineDDQNFiles
from sb3_batchirl.offline_dqn.losses import DoubleDQNLoss
from sb3_batchirl.offline_dqn.policies import DEFAULT_BCQ_THRESHOLD, OfflineQPolicy

SelfOfflineDDQN = TypeVar("SelfOfflineDDQN", bound="OfflineDDQN")
BEHAVIOURS = ("bcq", "cql", "none")
#: The default BCQ behaviour fit: at least this many minibatches...
MIN_BEHAVIOUR_STEPS = 3000
#: ...or this many passes over the training transitions, whichever is more. On 1000 CartPole-v1 trajectories
#: (350k transitions) 3000 left the mask under-fitted: with 30k steps (5.5 passes) the IRL policy's return on
#: the two seeds that fell short rose from 354 and 476 to 476 and 500 (README, "Fig. 3 grid").
BEHAVIOUR_PASSES = 5
#: ...but at most this many minibatches (the 30k measured above): beyond ``MAX_BEHAVIOUR_STEPS * batch_size /
#: BEHAVIOUR_PASSES`` transitions (384k at batch 64) the minibatch grows instead, so the fit's step count, and
#: its time, stop growing with the data (1e6 transitions: 30k minibatches of 117 instead of 78k of 64)...
MAX_BEHAVIOUR_STEPS = 30_000
#: ...up to this multiple of ``batch_size``, which caps the samples the fit draws (30k x 512 at batch 64: about
#: 2 passes over 7e6 transitions).
MAX_BEHAVIOUR_BATCH_FACTOR = 8
_CHUNK_BYTES = 64 * 2**20  # pre-gathered minibatches of one train() call stay under this


class OfflineDDQN(GreedyActing, OfflineDDQNFiles, DQN):
    """Offline Double DQN (van Hasselt et al. 2016, https://arxiv.org/abs/1509.06461) on a fixed buffer, with
    discrete BCQ (Fujimoto et al. 2019, https://arxiv.org/abs/1910.01708) or CQL (Kumar et al. 2020,
    https://arxiv.org/abs/2006.04779) against extrapolation error. Never steps an env; exploration is 0.

    :param policy: ``"MlpPolicy"`` or an :class:`OfflineQPolicy` subclass
    :param buffer: the transitions to learn from: a ``DemonstrationBuffer``, an SB3 ``ReplayBuffer``
        (converted) or a path to a saved buffer. Sets the spaces. May be None when loading or with an env
    :param env: optional env, never stepped (kept for SB3/zoo compatibility); its spaces must match the buffer's
    :param reward_fn: ``(raw observations (N, *obs_shape), actions (N,)) -> rewards (N,)`` in numpy, applied to
        every transition once at the start of each ``learn`` (a reward with ``next_state = True`` also gets the
        next observations); None uses the buffer's rewards
    :param learning_rate: Adam learning rate (paper Table 2: 3e-4), or a schedule of the remaining progress
    :param batch_size: minibatch size (Table 2: 64)
    :param gamma: discount factor
    :param tau: Polyak coefficient of the target network (Table 2: 0.01); 1 is a hard copy
    :param target_update_interval: gradient steps between target updates
    :param max_grad_norm: gradient-norm clip (None: no clipping)
    :param behaviour: ``"bcq"`` (mask actions the data's behaviour policy does not take, in the target argmax
        and in ``predict``), ``"cql"`` (conservative penalty) or ``"none"`` (plain Double DQN)
    :param bcq_threshold: BCQ keeps action a where ``pi_b(a|s) / max_a' pi_b(a'|s) >= bcq_threshold``. 0.6 (not
        discrete BCQ's usual 0.3) by measurement: inside BatchIRL on the bundled data (3 tasks x 5 seeds) it raised
        the scores with 1 and 10 trajectories and lowered DSFN's errors on the iterates
    :param behaviour_steps: gradient steps (minibatches of ``batch_size``) of the behaviour-cloning fit that BCQ's
        mask comes from, made once, at the first training, before any Q update; the network is then frozen and the
        mask of every transition's next state computed once per ``learn``. Fitting it first rather than jointly
        with Q (as discrete BCQ does) makes a BCQ update cost what a plain Double-DQN update costs. None: 3000, or
        5 passes over the data where those are more (from about 38k transitions on, at batch 64): a fixed 3000
        left the mask, which picks the action in most states, under-fitted on 1000 CartPole trajectories (see
        ``BEHAVIOUR_PASSES``); at most 30000, with minibatches grown past ``batch_size`` (to at most 8 times it) so
        that 30000 of them still make 5 passes: the fit's cost stops growing with the data (see
        :meth:`resolved_behaviour_budget`)
    :param cql_alpha: weight of the CQL term ``logsumexp_a Q(s, a) - Q(s, a_data)``
    :param validation_buffer: held-out transitions; if given, ``learn`` stops early on their greedy
        action-match error
    :param validation_interval: gradient steps between validation checks
    :param patience: stop after this many checks without an improvement larger than ``min_delta``
    :param min_delta: smallest decrease of the validation error that counts (Table 2: 1e-2)
    :param cpu_threads: torch intra-op threads while learning on CPU (restored afterwards); small networks run
        fastest on one. None keeps torch's setting
    :param policy_kwargs: for the policy: ``net_arch`` (default [128, 128]), ``activation_fn`` (default
        ``nn.Tanh``), ``optimizer_class``, ``optimizer_kwargs`` (default ``{"eps": 1e-4}``), per paper Table 2, and
        ``normalize_observations`` (default True: inputs standardised by the first training data's statistics)
    :param tensorboard_log: tensorboard folder (None: no tensorboard)
    :param verbose: 0 silent, 1 log to stdout
    :param seed: seeds network initialisation and minibatch sampling
    :param device: torch device, ``"auto"`` picks CUDA when available
    :param _init_setup_model: build the networks now (``load`` passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": OfflineQPolicy}
    policy: OfflineQPolicy  # type: ignore[assignment]
    _train_callback: BaseCallback | None = None  # the active learn() callback, called by train()
    _stop_requested = False  # set when a callback or early stopping ends training

    def __init__(
        self,
        policy: str | type[OfflineQPolicy],
        buffer: DemonstrationBuffer | ReplayBuffer | str | os.PathLike[str] | None = None,
        env: GymEnv | str | None = None,
        reward_fn: RewardFn | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 64,
        gamma: float = 0.99,
        tau: float = 0.01,
        target_update_interval: int = 1,
        max_grad_norm: float | None = 10,
        behaviour: str = "bcq",
        bcq_threshold: float = DEFAULT_BCQ_THRESHOLD,
        behaviour_steps: int | None = None,
        cql_alpha: float = 1.0,
        validation_buffer: DemonstrationBuffer | ReplayBuffer | str | os.PathLike[str] | None = None,
        validation_interval: int = 500,
        patience: int = 5,
        min_delta: float = 1e-2,
        cpu_threads: int | None = 1,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if behaviour not in BEHAVIOURS:
            raise ValueError(f"behaviour must be one of {BEHAVIOURS}, got {behaviour!r}")
        if not 0.0 <= bcq_threshold <= 1.0:
            raise ValueError(f"bcq_threshold must be in [0, 1], got {bcq_threshold}")
        if behaviour_steps is not None and (
            isinstance(behaviour_steps, bool) or not isinstance(behaviour_steps, int) or behaviour_steps < 1
        ):
            raise ValueError(f"behaviour_steps must be a positive integer or None, got {behaviour_steps!r}")
        if isinstance(env, str):
            env = maybe_make_env(env, verbose)
        if env is not None:  # checked before SB3 sees the env: it would only assert
            check_discrete_actions(env.action_space, "the env's", "OfflineDDQN")
        super().__init__(
            policy,  # type: ignore[arg-type]
            env,  # type: ignore[arg-type]
            learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            target_update_interval=target_update_interval,
            exploration_initial_eps=0.0,
            exploration_final_eps=0.0,
            max_grad_norm=max_grad_norm,  # type: ignore[arg-type]
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,  # type: ignore[arg-type]
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.reward_fn = reward_fn
        self.behaviour = behaviour
        self.bcq_threshold = bcq_threshold
        self.cql_alpha = cql_alpha
        self.behaviour_steps = behaviour_steps
        self.behaviour_loss = float("nan")  # final cross-entropy of the BCQ behaviour fit
        self.validation_interval = validation_interval
        self.patience = patience
        self.min_delta = min_delta
        self._stopper = PatienceStopper(patience, min_delta)
        self.cpu_threads = cpu_threads
        self.n_envs = 1 if env is None else self.n_envs
        self.set_buffer(buffer, validation_buffer)
        if _init_setup_model:
            if getattr(self, "observation_space", None) is None:
                raise ValueError("OfflineDDQN needs a buffer (or at least an env) to know its spaces")
            self._setup_model()

    # ----- data ---------------------------------------------------------------------------------
    def set_buffer(self, buffer: Any, validation_buffer: Any = None) -> None:
        """Use new training (and validation) data; spaces must match the model's. Tensors are rebuilt lazily.

        :param buffer: as the constructor's ``buffer``
        :param validation_buffer: as the constructor's ``validation_buffer``
        """
        self.buffer = as_demonstration_buffer(buffer, "buffer")
        self.validation_buffer = as_demonstration_buffer(validation_buffer, "validation_buffer")
        self._adopt_data_spaces(buffer=self.buffer, validation_buffer=self.validation_buffer)
        self.replay_buffer = self.buffer
        self._data: tuple[th.Tensor, th.Tensor] | None = None  # (packed float rows, actions)
        self._val_data: tuple[th.Tensor, th.Tensor] | None = None

    def _prepare_data(self) -> tuple[th.Tensor, th.Tensor]:
        """Rows ``[s, s', r, terminal, BCQ mask of s']`` on the device, with freshly relabelled rewards.

        The rows are built once per buffer (the mask columns only with ``behaviour="bcq"``; the behaviour fit
        happens then, the first time): the behaviour network is frozen once fitted, so only the reward column
        changes between ``learn`` calls, and it is rewritten in place (no second copy of the data).
        """
        if self.buffer is None:
            raise ValueError("OfflineDDQN has no data: pass buffer=... (or call set_buffer) before learn()")
        rewards = relabel_rewards(self.buffer, self.reward_fn, self.device)
        if self._data is None:
            t = self.buffer.to_tensors(self.device)
            self.policy.fit_observation_scale(t.observations)
            d, n = self.policy.obs_dim, len(t.actions)
            width = 2 * d + 2 + (self.policy.n_actions if self.policy.behaviour_net is not None else 0)
            packed = th.empty((n, width), device=self.device)
            packed[:, :d], packed[:, d : 2 * d], packed[:, 2 * d + 1] = t.observations, t.next_observations, t.terminals
            if self.policy.behaviour_net is not None:
                packed[:, 2 * d + 2 :] = self._next_state_mask(t.observations, t.actions, t.next_observations)
            self._data = (packed, t.actions)
            del t
        self._data[0][:, 2 * self.policy.obs_dim] = rewards
        return self._data

    def packed_data(self) -> tuple[th.Tensor, th.Tensor]:
        """The training data as the update reads them, on the device: (N, 2 obs_dim + 2 [+ A]) float rows
        ``[s, s', r, terminal, BCQ mask of s']`` and (N,) actions. Made on first use (``learn`` or ``train``), which
        relabels the rewards and, with ``behaviour="bcq"``, fits the behaviour network."""
        return self._data if self._data is not None else self._prepare_data()

    def _next_state_mask(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """(N, A) BCQ mask of every next state, from the behaviour network (fitted first if it is not yet)."""
        with torch_cpu_threads(self.cpu_threads, self.device):
            if not bool(self.policy.behaviour_fitted):
                lr = float(self.lr_schedule(1.0))
                steps, batch = self.resolved_behaviour_budget(len(obs))
                self.behaviour_loss = self.policy.fit_behaviour(obs, actions, steps, batch, lr, self._generator)
            with th.no_grad():
                self.policy.set_training_mode(False)
                masks = [self.policy.allowed_actions(chunk) for chunk in next_obs.split(65536)]
        return th.cat([m for m in masks if m is not None])

    def resolved_behaviour_budget(self, n_transitions: int) -> tuple[int, int]:
        """(minibatches, minibatch size) of the BCQ behaviour fit on ``n_transitions`` training transitions.

        A given ``behaviour_steps`` is used at ``batch_size``. The default makes ``BEHAVIOUR_PASSES`` passes in at
        least ``MIN_BEHAVIOUR_STEPS`` and at most ``MAX_BEHAVIOUR_STEPS`` minibatches, growing the minibatch past
        ``batch_size`` (up to ``MAX_BEHAVIOUR_BATCH_FACTOR`` times it) where the cap would cut the passes short.
        """
        if self.behaviour_steps is not None:
            return int(self.behaviour_steps), self.batch_size
        samples = BEHAVIOUR_PASSES * n_transitions
        steps = min(MAX_BEHAVIOUR_STEPS, max(MIN_BEHAVIOUR_STEPS, math.ceil(samples / self.batch_size)))
        batch = min(MAX_BEHAVIOUR_BATCH_FACTOR * self.batch_size, max(self.batch_size, math.ceil(samples / steps)))
        return steps, batch

    def resolved_behaviour_steps(self, n_transitions: int) -> int:
        """Minibatches of the BCQ behaviour fit on ``n_transitions`` (see :meth:`resolved_behaviour_budget`)."""
        return self.resolved_behaviour_budget(n_transitions)[0]

    # ----- model --------------------------------------------------------------------------------
    def _setup_model(self) -> None:
        # Not DQN._setup_model: that would allocate an SB3 replay buffer; the data are the given buffer.
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        threshold = self.bcq_threshold if self.behaviour == "bcq" else None
        kwargs = {**decode_policy_kwargs(self.policy_kwargs), "bcq_threshold": threshold}
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **kwargs)  # type: ignore[assignment]
        self.policy = self.policy.to(self.device)
        self._create_aliases()
        self.batch_norm_stats = []
        self.batch_norm_stats_target = []
        self.exploration_schedule = LinearSchedule(0.0, 0.0, 1.0)
        self.exploration_rate = 0.0
        self._online_params: list[th.Tensor] = list(self.q_net.parameters())
        self._target_params: list[th.Tensor] = list(self.q_net_target.parameters())
        self._trainable = self.policy.trainable_parameters()
        self._generator = th.Generator(device=self.device)
        if self.seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(self.seed))

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Run ``gradient_steps`` updates on minibatches of ``batch_size`` drawn with the seeded generator.

        Calls the active ``learn`` callback after each step and stops early when it returns False.
        :raises FloatingPointError: when a loss was NaN or infinite (checked once, at the end)
        """
        if not hasattr(self, "_logger"):  # train() called directly, before any learn()
            self._logger = configure_logger(self.verbose)
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        packed, all_actions = self._data if self._data is not None else self._prepare_data()
        steps = min(gradient_steps, max(1, _CHUNK_BYTES // (batch_size * packed.shape[1] * 4)))
        callback = self._train_callback
        first = self.num_timesteps
        cql_alpha = self.cql_alpha if self.behaviour == "cql" else 0.0
        loss_fn = DoubleDQNLoss(self.policy.obs_dim, self.gamma, self.policy.behaviour_net is not None, cql_alpha)
        stats = th.empty((gradient_steps, 4), device=self.device)
        done = 0
        self._stop_requested = False
        while done < gradient_steps and not self._stop_requested:
            steps = min(steps, gradient_steps - done)
            idx = th.randint(len(all_actions), (steps, batch_size), generator=self._generator, device=self.device)
            batches, actions = packed[idx], all_actions[idx]  # one gather per chunk, not per step
            for i in range(steps):
                loss, stats[done] = loss_fn(self.q_net, self.q_net_target, batches[i], actions[i])
                self.policy.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if self.max_grad_norm is not None:
                    clip_grad_norm(self._trainable, self.max_grad_norm)
                self.policy.optimizer.step()
                self._n_updates += 1
                self.num_timesteps += 1
                done += 1
                if self._n_updates % self.target_update_interval == 0:
                    with th.no_grad():  # Polyak: target <- (1 - tau) target + tau online, fused over all tensors
                        th._foreach_lerp_(self._target_params, self._online_params, self.tau)
                if callback is not None and not callback.on_step():
                    self._stop_requested = True
                    break
        self._record_train_stats(stats[:done], first)

    def _record_train_stats(self, stats: th.Tensor, first_step: int) -> None:
        if len(stats) == 0:
            return
        bad = ~th.isfinite(stats[:, 0])
        if bool(bad.any()):  # the one host sync of a train() call
            step = first_step + int(bad.nonzero()[0, 0]) + 1
            raise FloatingPointError(f"OfflineDDQN: NaN/inf loss at gradient step {step}")
        loss, td, extra, q_mean = stats.mean(dim=0).tolist()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", loss)
        self.logger.record("train/td_loss", td)
        if self.behaviour == "cql":
            self.logger.record("train/cql_loss", extra)
        elif self.behaviour == "bcq" and np.isfinite(self.behaviour_loss):  # the fit's (this process's, if any)
            self.logger.record("train/bcq_loss", self.behaviour_loss)
        self.logger.record("train/q_mean", q_mean)

    # ----- learning -----------------------------------------------------------------------------
    def learn(
        self: SelfOfflineDDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "OfflineDDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOfflineDDQN:
        """Train for ``total_timesteps`` *gradient steps* (no env steps exist offline).

        :param total_timesteps: number of gradient steps
        :param callback: SB3 callback(s), called after every gradient step; returning False stops training
        :param log_interval: gradient steps between logger dumps (<= 0: never dump)
        :param tb_log_name: tensorboard run name
        :param reset_num_timesteps: restart the step counter (False continues a previous run)
        :param progress_bar: show a progress bar over gradient steps (needs ``rich``; no env needed)
        :return: self
        """
        # Rewards relabelled once per learn, for every transition, on the same thread count as training: a
        # reduction split over more threads rounds differently, and a resumed run must match bit for bit.
        with torch_cpu_threads(self.cpu_threads, self.device):
            self._prepare_data()
        self._val_data = None
        self._stopper = PatienceStopper(self.patience, self.min_delta)
        # Rebinding total_timesteps matters: callbacks (the progress bar) read it from locals().
        total_timesteps, cb = self._setup_offline_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        cb.on_training_start(locals(), globals())
        self._train_callback = cb
        self._stop_requested = False
        try:
            with torch_cpu_threads(self.cpu_threads, self.device):
                self._learn_loop(total_timesteps, log_interval)
        finally:  # also on errors, so a progress bar is closed and no placeholder env outlives learn
            self._train_callback = None
            self._finish_offline_learn()
            cb.on_training_end()
        return self

    def _learn_loop(self, total: int, log_interval: int) -> None:
        """train() in chunks that end at each validation check and log dump."""
        while self.num_timesteps < total and not self._stop_requested:
            chunk = self._steps_to_next_event(total, log_interval)
            self._update_current_progress_remaining(self.num_timesteps, total)
            self.train(chunk, self.batch_size)
            since_start = self.num_timesteps - self._num_timesteps_at_start
            if self.validation_buffer is not None and since_start % self.validation_interval == 0:
                self._validate()
            if log_interval > 0 and (since_start % log_interval == 0 or self.num_timesteps >= total):
                self._dump_offline_logs()

    def _steps_to_next_event(self, total: int, log_interval: int) -> int:
        since_start = self.num_timesteps - self._num_timesteps_at_start
        intervals = [log_interval if log_interval > 0 else 1000]
        if self.validation_buffer is not None:
            intervals.append(self.validation_interval)
        return min([k - since_start % k for k in intervals] + [total - self.num_timesteps])

    def _validate(self) -> None:
        error = self.validation_error()
        self.logger.record("validation/action_error", error)
        if self._stopper.update(error):
            if self.verbose >= 1:
                print(f"OfflineDDQN: validation error has not improved for {self.patience} checks; stopping")
            self._stop_requested = True

    @property
    def best_validation_error(self) -> float:
        """Lowest validation action error seen by the last ``learn`` (inf before any check)."""
        return self._stopper.best

    def validation_error(self) -> float:
        """Fraction of validation transitions whose greedy (BCQ-masked) action differs from the data's."""
        if self.validation_buffer is None:
            raise ValueError("no validation_buffer was given")
        if self._val_data is None:
            t = self.validation_buffer.to_tensors(self.device)
            self._val_data = (t.observations, t.actions)
        obs, actions = self._val_data
        self.policy.set_training_mode(False)
        with th.no_grad():
            return float((self.policy.greedy_actions(obs) != actions).float().mean())
