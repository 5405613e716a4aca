"""``BatchIRL``: Algorithm 1 of the paper (batch max-margin IRL with a TRIL warm start and DSFN), in SB3's API.

Data flows one way: demonstrations -> TRIL (``pi_0`` and ``phi``) -> ``mu_E`` -> for each iteration:
``mu^{pi_i}`` off-policy (DSFN, or LSTD-mu for the baseline) -> max-margin QP -> ``w_i`` -> offline Double DQN on
the relabelled data -> ``pi_{i+1}``. Nothing ever steps an environment.

With ``checkpoint_path`` set, the run is checkpointed after TRIL and after every iteration, and
``learn(resume_from=path)`` on a model built with the same data and arguments continues it bit-identically
(:mod:`sb3_batchirl.irl.checkpoint`). Everything the run makes lives in one public object, ``model.run_state``
(:class:`~sb3_batchirl.irl.run_state.BatchIRLRunState`), which checkpoints and model files serialise.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import configure_logger

from sb3_batchirl.base_class import check_discrete_actions, decode_policy_kwargs
from sb3_batchirl.common import progress
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.validation import check_splittable
from sb3_batchirl.features.handmade import check_handmade_env
from sb3_batchirl.irl import checkpoint as ckpt
from sb3_batchirl.irl import contrast as ctr
from sb3_batchirl.irl.estimators import ESTIMATORS, FEATURES, make_estimator, make_feature_map, resolve_demonstrations
from sb3_batchirl.irl.feature_expectations import expert_feature_expectations
from sb3_batchirl.irl.iteration_steps import IterationSteps
from sb3_batchirl.irl.model_file import BATCHIRL_FILE_VERSION
from sb3_batchirl.irl.model_io import BatchIRLFiles
from sb3_batchirl.irl.records import IRLIteration
from sb3_batchirl.irl.reward_properties import LearnedRewardProperties
from sb3_batchirl.irl.reward_transform import REWARD_CAP_QUANTILE, check_reward_settings, fit_reward_transform
from sb3_batchirl.irl.run_state import BatchIRLRunState
from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN
from sb3_batchirl.offline_dqn.policies import DEFAULT_BCQ_THRESHOLD, OfflineQPolicy
from sb3_batchirl.rewards import LearnedReward
from sb3_batchirl.tril.tril import TRIL

SelfBatchIRL = TypeVar("SelfBatchIRL", bound="BatchIRL")
WEIGHT_METHODS = ("max_margin", "projection", "discriminator")


def _check_choices_and_tolerances(
    policy: Any, weight_method: Any, estimator: Any, features: Any, *tolerances: Any
) -> None:
    """Refuse bad names and stopping thresholds when the model is built, not after TRIL has trained in learn()."""
    if not (isinstance(policy, str) or (isinstance(policy, type) and issubclass(policy, BasePolicy))):
        raise TypeError(f"policy must be a name such as 'MlpPolicy' or a policy class, got {policy!r}")
    for name, value, allowed in (
        ("weight_method", weight_method, WEIGHT_METHODS),
        ("estimator", estimator, ESTIMATORS),
        ("features", features, FEATURES),
    ):
        if value not in allowed:
            raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    for name, value in zip(("epsilon", "delta", "accuracy_change_tol"), tolerances, strict=True):
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
        if not value >= 0:  # NaN too: it would silently disable the stopping rule
            raise ValueError(f"{name} must be >= 0, got {value}")


class BatchIRL(LearnedRewardProperties, IterationSteps, BatchIRLFiles, BaseAlgorithm):
    """Truly batch apprenticeship learning: a reward ``R_w = w . phi(s, a)`` and its policy, from demonstrations only.

    Paper: Lee, Srinivasan & Doshi-Velez, "Truly Batch Apprenticeship Learning with Deep Successor Features",
    IJCAI 2019, https://www.ijcai.org/proceedings/2019/0835.pdf (Algorithm 1; defaults from Appendix Table 2).

    :param policy: the MDP solver's policy: ``"MlpPolicy"`` (OfflineDDQN's Q-network with a BCQ support mask)
    :param buffer: expert demonstrations: a ``DemonstrationBuffer``, a bundled env id or a ``.npz`` path; None
        takes the bundled demonstrations of ``env``'s id
    :param env: optional env, never stepped (SB3 and the zoo pass one); its spaces must match the data's
    :param n_trajectories: keep this many trajectories of ``buffer`` (drawn with ``seed``); None keeps all
    :param validation_fraction: share of trajectories held out (paper: 70/30 by trajectory)
    :param gamma: discount factor
    :param n_iterations: most IRL iterations (paper: 10)
    :param epsilon: stop when ``||mu_E - mu^{pi_i}|| < epsilon`` (paper: 0.1)
    :param delta: stop when the validation action error of ``pi_i`` is below ``delta``
    :param accuracy_change_tol: stop when validation accuracy changes by less than this fraction between two
        consecutive IRL policies (paper: 5%); 0 disables the rule
    :param weight_method: ``"discriminator"`` (a logistic regression, the expert against the contrast roll-outs,
        on a basis of its own: by default quadratic in the state, :attr:`reward_features`; ``R_w`` is linear in
        it), ``"max_margin"`` (the QP over all earlier
        policies, plus a constraint per contrast policy when ``contrast`` is set) or ``"projection"`` (Abbeel &
        Ng; no contrast). The default, chosen by ``benchmarks/reward_ranking.py``, is the discriminator
    :param contrast: contrast policies rolled out in a dynamics ensemble fitted on the demonstrations
        (:mod:`sb3_batchirl.irl.contrast`): ``"random"``, ``"pi0:EPS"`` (TRIL's ``pi_0`` with a share ``EPS`` of
        uniform random actions) or any policy object; None with ``weight_method="max_margin"`` is the paper's loop
    :param contrast_kwargs: :class:`~sb3_batchirl.irl.contrast.ContrastSettings` (horizon, starts, ensemble size,
        stopping quantile, the discriminator's L2, basis and background, the most transitions its closed-form fits
        read)
    :param reward_cap_quantile: where :attr:`learned_reward` is a gain (the demonstrations mostly end by a time
        limit), its upper clip is this quantile of ``w . phi`` on the training demonstrations (1.0: their largest
        value); a cost keeps its largest value (:mod:`sb3_batchirl.irl.reward_transform`)
    :param reward_sign: the sign of :attr:`learned_reward`: ``"auto"`` (a gain when most demonstrations are cut by
        a time limit; when most end by termination, a cost if the states they end in tell the endings apart, read as
        goals reached, else centred, :mod:`sb3_batchirl.irl.data_cues`), ``"cost"``, ``"gain"``, or ``"centred"``
        (mean 0 on the demonstrations: for episodes that end by outcomes good and bad, such as discharge and death,
        where neither ending nor going on should pay by itself)
    :param reward_tail: :attr:`learned_reward` below the demonstrations' least ``w . phi``: ``"soft"`` (a slope
        that keeps pointing back to the data, in the lowest quarter of the unit,
        :class:`~sb3_batchirl.rewards.LearnedReward`) or ``"clip"`` (flat at it); measured in
        :mod:`sb3_batchirl.irl.reward_transform`
    :param estimator: ``"dsfn"`` (the paper) or ``"lstd_mu"`` (the LSTD-mu baseline in the same loop)
    :param features: ``"tril"`` (the paper) or ``"handmade"`` (the paper's baseline features for the env)
    :param solver_steps: gradient steps of the offline Double DQN per iteration (warm-started across iterations)
    :param tril_kwargs: keyword arguments of :class:`~sb3_batchirl.tril.TRIL`
    :param estimator_kwargs: keyword arguments of :class:`~sb3_batchirl.dsfn.DSFN` (or ``LSTDMu``); a robust DSFN
        also gets ``support_weight=1.0`` unless given (expert-only data, see ``irl.estimators.EXPERT_DATA_DSFN``)
    :param solver_kwargs: keyword arguments of :class:`~sb3_batchirl.offline_dqn.OfflineDDQN`
    :param policy_kwargs: the solver policy's keyword arguments (``net_arch``, ``activation_fn``)
    :param tensorboard_log: tensorboard folder (None: none)
    :param verbose: 0 quiet; 1 (default) a line when learning starts and one per IRL iteration (for bars with an
        ETA inside each stage: ``with sb3_batchirl.common.progress.show_progress(): model.learn()``)
    :param seed: seeds the split, every network and every minibatch stream
    :param device: torch device or ``"auto"``
    :param checkpoint_path: replace this file atomically after TRIL and after every IRL iteration, so that
        ``learn(resume_from=checkpoint_path)`` on a model built with the same data and arguments continues a
        killed run exactly (same seed: bit-identical weights and history); None writes no checkpoints
    :param _init_setup_model: build the networks now (``load`` passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": OfflineQPolicy}
    policy: OfflineQPolicy

    def __init__(
        self,
        policy: str | type[OfflineQPolicy] = "MlpPolicy",
        buffer: DemonstrationBuffer | str | None = None,
        env: GymEnv | str | None = None,
        n_trajectories: int | None = None,
        validation_fraction: float = 0.3,
        gamma: float = 0.99,
        n_iterations: int = 10,
        epsilon: float = 0.1,
        delta: float = 0.0,
        accuracy_change_tol: float = 0.05,
        weight_method: str = "discriminator",
        contrast: Sequence[Any] | None = ctr.DEFAULT_CONTRAST,
        contrast_kwargs: dict[str, Any] | None = None,
        reward_cap_quantile: float = REWARD_CAP_QUANTILE,
        reward_sign: str = "auto",
        reward_tail: str = "soft",
        estimator: str = "dsfn",
        features: str = "tril",
        solver_steps: int = 3000,
        tril_kwargs: dict[str, Any] | None = None,
        estimator_kwargs: dict[str, Any] | None = None,
        solver_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 1,
        seed: int | None = None,
        device: th.device | str = "auto",
        checkpoint_path: str | os.PathLike[str] | None = None,
        _init_setup_model: bool = True,
    ) -> None:
        _check_choices_and_tolerances(policy, weight_method, estimator, features, epsilon, delta, accuracy_change_tol)
        self.contrast = ctr.check_contrast_choice(weight_method, contrast, contrast_kwargs)
        self.contrast_kwargs = dict(contrast_kwargs or {})
        check_reward_settings(reward_cap_quantile, reward_sign, reward_tail)
        self.reward_cap_quantile, self.reward_sign = float(reward_cap_quantile), reward_sign
        self.reward_tail = reward_tail
        if not 0.0 < validation_fraction < 1.0 or not 0.0 <= gamma < 1.0 or n_iterations < 1 or solver_steps < 1:
            raise ValueError("need 0 < validation_fraction < 1, 0 <= gamma < 1, n_iterations >= 1, solver_steps >= 1")
        super().__init__(
            policy,
            env,
            learning_rate=3e-4,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            supported_action_spaces=None,
        )
        if self.env is not None:
            check_discrete_actions(self.env.action_space, "the env's", "BatchIRL")
        self.n_trajectories = n_trajectories
        self.validation_fraction = validation_fraction
        self.gamma = gamma
        self.n_iterations = n_iterations
        self.epsilon = epsilon
        self.delta = delta
        self.accuracy_change_tol = accuracy_change_tol
        self.weight_method = weight_method
        self.estimator = estimator
        self.features = features
        self.solver_steps = solver_steps
        self.tril_kwargs = dict(tril_kwargs or {})
        self.estimator_kwargs = dict(estimator_kwargs or {})
        self.solver_kwargs = dict(solver_kwargs or {})
        self.buffer = resolve_demonstrations(buffer, self.env, n_trajectories, seed)
        if self.buffer is not None:  # learn() splits off validation data: refuse data too small for it now
            check_splittable(self.buffer.n_trajectories, self.buffer.n_transitions)
            if features == "handmade":  # the features read the env id's observation space: check it before TRIL
                check_handmade_env(self.buffer.env_id)
        self._adopt_data_spaces(buffer=self.buffer)
        self.n_envs = 1 if self.env is None else self.n_envs
        self.run_state = BatchIRLRunState()
        self.reward_transform: dict[str, Any] | None = None
        self._file_version = BATCHIRL_FILE_VERSION  # a loaded file's: it fixes what the reward scores
        self.contrast_rollouts: list[ctr.ContrastRollouts] = []  # the last learn()'s (not saved)
        self.checkpoint_path = checkpoint_path
        self._writer = ckpt.CheckpointWriter(None, seeded=True)
        if _init_setup_model:
            if getattr(self, "observation_space", None) is None:
                raise ValueError("BatchIRL needs demonstrations: pass buffer=... or an env with bundled data")
            self._setup_model()

    # ----- model ----------------------------------------------------------------------------------
    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        behaviour = self.solver_kwargs.get("behaviour", "bcq")
        threshold = self.solver_kwargs.get("bcq_threshold", DEFAULT_BCQ_THRESHOLD) if behaviour == "bcq" else None
        kwargs = decode_policy_kwargs(self.policy_kwargs)  # names from a config ("tanh") as OfflineDDQN takes them
        try:
            policy = self.policy_class(
                self.observation_space, self.action_space, self.lr_schedule, **kwargs, bcq_threshold=threshold
            )
        except (RuntimeError, ValueError) as err:  # the policy's (or torch's) refusal of, e.g., a bad layer width
            raise ValueError(f"policy_kwargs {self.policy_kwargs} do not build a policy: {err}") from err
        self.policy = policy.to(self.device)  # type: ignore[assignment]

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """The shipped policy's action: the chosen IRL iterate's, or TRIL's ``pi_0`` when it was chosen."""
        if self.best_iteration == 0 and self.tril is not None:
            return self.tril.policy.predict(observation, state, episode_start, deterministic)
        return self.policy.predict(observation, state, episode_start, deterministic)

    def iterate_policy(self, iteration: int) -> BasePolicy:
        """The policy of one IRL iteration (0 is TRIL's ``pi_0``), usable with ``evaluate_policy``."""
        if iteration == 0:
            if self.tril is None:
                raise RuntimeError("no TRIL warm start yet: call learn() first")
            return self.tril.policy
        if not 1 <= iteration <= len(self.iterate_states):
            raise ValueError(f"iteration must be in [0, {len(self.iterate_states)}], got {iteration}")
        policy = copy.deepcopy(self.policy)
        policy.load_state_dict(self.iterate_states[iteration - 1])
        policy.set_training_mode(False)
        return policy

    # ----- Algorithm 1 --------------------------------------------------------------------------
    def learn(
        self: SelfBatchIRL,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "BatchIRL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        checkpoint_path: str | os.PathLike[str] | None = None,
        resume_from: str | os.PathLike[str] | None = None,
    ) -> SelfBatchIRL:
        """Run the warm start and up to ``n_iterations`` IRL iterations; keep the best by validation accuracy.

        :param total_timesteps: most IRL iterations in this call (one "timestep" is one IRL iteration, since
            nothing steps an env); None uses ``n_iterations``. When resuming: None, or the interrupted call's value
        :param callback: SB3 callback(s), called once per IRL iteration; returning False stops the loop
        :param log_interval: IRL iterations between logger dumps
        :param tb_log_name: tensorboard run name
        :param reset_num_timesteps: start counting iterations from 0 (ignored when resuming)
        :param progress_bar: a progress bar over IRL iterations
        :param checkpoint_path: checkpoint file of this call; default the constructor's ``checkpoint_path``,
            else ``resume_from`` when resuming
        :param resume_from: a checkpoint of an interrupted run of a model built with the same data and arguments
            (on a fresh model: anything learned before is replaced); the run goes on from the checkpoint's last
            finished step and ends as the uninterrupted run would have
        :raises ModelFileError: ``resume_from`` is missing, damaged or not a BatchIRL checkpoint
        :raises CheckpointMismatchError: it was written with other data, arguments, budget or device
        :raises FloatingPointError: a NaN/inf loss or estimate, naming the iteration and the component
        """
        if self.buffer is None:
            raise ValueError("BatchIRL has no demonstrations: pass buffer=... when creating or loading it")
        resume = None if resume_from is None else ckpt.read_checkpoint(resume_from)
        budget = self.n_iterations if total_timesteps is None else int(total_timesteps)
        if resume is not None:
            budget = resume.check_budget(total_timesteps)
            reset_num_timesteps = True
        target = checkpoint_path or self.checkpoint_path or (resume.path if resume is not None else None)
        self._writer = ckpt.CheckpointWriter(target, seeded=self.seed is not None)
        custom_logger = self._custom_logger
        if not custom_logger:  # verbose 1 prints one line per iteration; SB3's log tables from verbose 2
            quiet_tables = max(self.verbose - 1, 0)  # SB3 treats any verbose other than 0 as stdout
            self.set_logger(configure_logger(quiet_tables, self.tensorboard_log, tb_log_name, reset_num_timesteps))
        self.run_state.budget = budget
        total = resume.header["total_timesteps"] if resume is not None else budget
        total_timesteps, cb = self._setup_offline_learn(total, callback, reset_num_timesteps, tb_log_name, progress_bar)
        self.run_state.total_timesteps = total_timesteps
        if resume is not None:
            self.num_timesteps = int(resume.header["num_timesteps"])
            self._num_timesteps_at_start = self.num_timesteps
        self._custom_logger = custom_logger
        cb.on_training_start(locals(), globals())
        if self.verbose >= 1 and resume is None:
            n = self.buffer.n_transitions
            print(f"BatchIRL: TRIL warm start on {n} transitions, then up to {budget} IRL iterations")
        try:
            self._run(total_timesteps, cb, log_interval, resume)
        finally:
            self._finish_offline_learn()
            cb.on_training_end()
        return self

    def _run(self, total: int, callback: Any, log_interval: int, resume: ckpt.Checkpoint | None) -> None:
        assert self.buffer is not None  # learn() checked
        train, val = self.buffer.split((1 - self.validation_fraction, self.validation_fraction), seed=self.seed)
        run = self.run_state
        run.train = train
        run.val = val
        run.fingerprint = ckpt.data_fingerprint(train, val)
        run.config = self._run_config()
        if resume is not None:
            resume.check_model(self)
            resume.restore_run(self)
        began = time.perf_counter()  # iteration 0's seconds include TRIL's training
        if self.tril is None:  # Step 0: the TRIL warm start gives pi_0 and phi
            with ckpt.guard(0, "TRIL", self._writer):
                tril = TRIL(train, val, seed=self.seed, device=self.device, **self.tril_kwargs)
                with progress.stage("TRIL warm start", tril.max_steps, lambda: tril.num_steps):
                    self.tril = tril.learn()
            self._writer.write(self, "tril")
        if resume is not None and resume.stage == "tril":
            resume.restore_components(self)  # the global RNGs as they were right after TRIL
        fm = run.feature_map or make_feature_map(self.features, self.tril, train, self.observation_space, self.seed)
        self._contrast_gaps, self._discriminator_w = self._contrast_step(train, val, fm)
        # Step 1: mu_E, discounted per trajectory from its own start
        self.mu_expert = expert_feature_expectations(train, fm, self.gamma)
        if not np.all(np.isfinite(self.mu_expert)):
            raise FloatingPointError(f"BatchIRL iteration 0, feature map: mu_E is NaN/inf{self._writer.note()}")
        run.estimator = make_estimator(
            self.estimator, train, val, fm, self.gamma, self.seed, self.device, self.estimator_kwargs, self.tril
        )
        policy_class: Any = self.policy_class  # an OfflineQPolicy class: _setup_model built one
        run.solver = OfflineDDQN(
            policy_class,
            train,
            gamma=self.gamma,
            seed=self.seed,
            device=self.device,
            policy_kwargs=self.policy_kwargs,
            **self.solver_kwargs,
        )
        run.feature_map = fm
        if resume is not None and resume.stage == "iteration":
            resume.restore_components(self)  # estimator, solver and RNGs as they were after the last iteration
        stopped = resume is not None and resume.finished
        if not self.history:
            self._record(self._evaluate_policy(0, self.tril, began))
            self._writer.write(self, "iteration")
        while not stopped and self.num_timesteps < total:
            row = self._iteration(len(self.history))
            self._record(row)
            self.num_timesteps += 1
            callback.update_locals(locals())
            if self.num_timesteps % max(1, log_interval) == 0:
                self._dump_offline_logs()
            stopped = not callback.on_step() or self._should_stop()
            self._writer.write(self, "iteration", stopped)
        self._select_best()

    def _iteration(self, i: int) -> IRLIteration:
        began = time.perf_counter()
        with ckpt.guard(i, "QP", self._writer):
            solution = self._weights()  # Step 2: the max-margin QP over every earlier policy
        solver = self.run_state.solver
        assert self.feature_map is not None and solver is not None  # set by _run before the first iteration
        basis = self.reward_features
        assert basis is not None
        reward = LearnedReward(
            basis, solution.w, self.observation_space, device=self.device, next_state=self.reward_scores_next_state
        )
        solver.reward_fn = reward  # Step 3: solve the MDP for R = w . phi, warm-started from pi_{i-1}
        with ckpt.guard(i, "OfflineDDQN", self._writer):
            first = solver.num_timesteps
            with progress.stage(
                f"iteration {i}: solver (OfflineDDQN)", self.solver_steps, lambda: solver.num_timesteps - first
            ):
                solver.learn(self.solver_steps, reset_num_timesteps=False, log_interval=0)
        self.iterate_states.append({k: v.detach().clone() for k, v in solver.policy.state_dict().items()})
        row = self._evaluate_policy(i, solver, began)
        return IRLIteration(
            **{
                **row.to_dict(),
                "weights": solution.w.tolist(),
                "margin": None if np.isnan(solution.margin) else solution.margin,
                "qp_status": solution.status,
                "solver_steps": self.solver_steps,
            }
        )

    def _select_best(self) -> None:
        """Ship the best policy by validation accuracy, TRIL's ``pi_0`` included (chosen only when strictly
        better, so BatchIRL never ships a policy its own criterion ranks below TRIL's), and fit the reward's
        transform to the training demonstrations."""
        if len(self.history) < 2:
            return
        best = max(self.history, key=lambda row: (row.val_accuracy, row.iteration >= 1, -row.iteration))
        self.best_iteration = best.iteration
        solver_iterate = best.iteration if best.iteration >= 1 else self.reward_iteration
        self.policy.load_state_dict(self.iterate_states[solver_iterate - 1])
        self.policy.set_training_mode(False)
        assert self.run_state.train is not None  # set by _run
        self.reward_transform = fit_reward_transform(
            self.learned_reward_raw,
            self.run_state.train,
            self.reward_cap_quantile,
            self.reward_sign,
            self.reward_tail,
            read_endings=self.run_state.reads_cues,
        )
