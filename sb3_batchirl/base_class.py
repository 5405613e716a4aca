"""What an SB3 algorithm needs to learn from a fixed buffer: ``learn`` set-up without an env, callbacks
and a progress bar that work with ``env=None``, and save/load through the safe archive format.

SB3's ``OffPolicyAlgorithm.learn`` resets the env and ``BaseCallback.training_env`` asserts one, so an
offline algorithm overrides ``learn`` (SB3 itself considers offline RL out of scope). While it learns
without an env, :meth:`OfflineLearnMixin.get_env` hands callbacks a placeholder ``DummyVecEnv`` with the
data's spaces that refuses to be stepped: ``EvalCallback``, ``CheckpointCallback`` and friends work, and
anything that does try to step it fails loudly instead of silently training on a simulator.

Model files are :func:`~sb3_batchirl.common.save_util.save_archive` archives (JSON header + tensor state
dicts), never SB3's cloudpickle zip: loading one cannot run code.
"""

from __future__ import annotations

import inspect
import io
import os
import time
import warnings
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import configure_logger
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_batchirl.common.activations import ACTIVATIONS, resolve_activation
from sb3_batchirl.common.chunks import even_slices
from sb3_batchirl.common.save_util import ModelFileError, load_archive, save_archive, space_from_dict, space_to_dict
from sb3_batchirl.common.type_aliases import RewardFn
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.io import DemonstrationFileError
from sb3_batchirl.rewards import transition_rewards

_ACTIVATION_NAMES = {cls: name for name, cls in ACTIVATIONS.items()}
_REWARD_CHUNK = 1 << 18  # transitions per reward_fn call when relabelling big data


class _NoStepEnv(gym.Env):
    """Placeholder env with the data's spaces: lets callbacks read ``training_env``, refuses reset/step."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        raise RuntimeError("offline algorithms learn from a fixed buffer and never reset or step an environment")

    def step(self, action: Any) -> Any:
        raise RuntimeError("offline algorithms learn from a fixed buffer and never reset or step an environment")


class OfflineProgressBarCallback(BaseCallback):
    """Progress bar over gradient steps, drawn with ``rich``; unlike SB3's it needs no env (nor tqdm)."""

    def __init__(self) -> None:
        super().__init__()
        try:
            from rich.progress import Progress
        except ImportError as err:
            raise ImportError("progress_bar=True needs the `rich` package: pip install rich") from err
        self._progress_class = Progress

    def _on_training_start(self) -> None:
        total = max(int(self.locals["total_timesteps"]) - self.model.num_timesteps, 0)
        self._progress = self._progress_class()
        self._task = self._progress.add_task("gradient steps", total=total)
        self._progress.start()
        # Redrawing ~100 times per run is plenty; a per-step update would cost more than a gradient step.
        self._every = max(1, total // 100)
        self._pending = 0

    def _on_step(self) -> bool:
        self._pending += 1
        if self._pending >= self._every:
            self._progress.advance(self._task, self._pending)
            self._pending = 0
        return True

    def _on_training_end(self) -> None:
        self._progress.advance(self._task, self._pending)
        self._pending = 0
        self._progress.stop()


def encode_policy_kwargs(policy_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """``policy_kwargs`` as JSON data: activation classes by name, optimizer classes by ``torch.optim`` name.

    :raises TypeError: for an activation outside :data:`~sb3_batchirl.common.activations.ACTIVATIONS`, or a
        foreign optimizer
    """
    out = decode_policy_kwargs(policy_kwargs)  # names given as strings (zoo YAML) are normalised first
    if "activation_fn" in out:
        if out["activation_fn"] not in _ACTIVATION_NAMES:
            raise TypeError(f"cannot save activation_fn {out['activation_fn']!r}; supported: {sorted(ACTIVATIONS)}")
        out["activation_fn"] = _ACTIVATION_NAMES[out["activation_fn"]]
    if "optimizer_class" in out:
        name = out["optimizer_class"].__name__
        if getattr(th.optim, name, None) is not out["optimizer_class"]:
            raise TypeError(f"cannot save optimizer_class {out['optimizer_class']!r}: only torch.optim classes")
        out["optimizer_class"] = name
    return out


def decode_policy_kwargs(data: dict[str, Any] | None) -> dict[str, Any]:
    """Resolve activation and optimizer names (as saved, or from a zoo YAML) to classes; classes pass through.

    Names go through fixed tables (``sb3_batchirl.common.activations.ACTIVATIONS``, ``torch.optim``), never ``eval``.
    """
    out = dict(data or {})
    if "activation_fn" in out:
        out["activation_fn"] = resolve_activation(out["activation_fn"])
    if "optimizer_class" in out:
        cls = out["optimizer_class"]
        cls = cls if isinstance(cls, type) else getattr(th.optim, str(cls), None)
        if not (isinstance(cls, type) and issubclass(cls, th.optim.Optimizer)):
            raise ValueError(f"unknown optimizer_class {out['optimizer_class']!r}; expected a torch.optim name")
        out["optimizer_class"] = cls
    return out


def check_discrete_actions(space: spaces.Space, owner: str, algorithm: str) -> None:
    """Raise ``ValueError`` unless ``space`` is ``Discrete``; ``owner`` names whose space it is."""
    if not isinstance(space, spaces.Discrete):
        raise ValueError(f"{algorithm} needs a Discrete action space, but {owner} action space is {space}")


def as_demonstration_buffer(buffer: Any, name: str = "buffer") -> DemonstrationBuffer | None:
    """Accept a ``DemonstrationBuffer``, an SB3 ``ReplayBuffer`` (converted) or a path to a saved buffer."""
    if buffer is None or isinstance(buffer, DemonstrationBuffer):
        return buffer
    if isinstance(buffer, str | os.PathLike):
        return DemonstrationBuffer.load(Path(buffer))
    if isinstance(buffer, ReplayBuffer):
        check_discrete_actions(buffer.action_space, f"the {name}'s", "an offline algorithm")
        return DemonstrationBuffer.from_replay_buffer(buffer)
    raise TypeError(f"{name} must be a DemonstrationBuffer, an SB3 ReplayBuffer or a path, got {type(buffer).__name__}")


def relabel_rewards(buffer: DemonstrationBuffer, reward_fn: RewardFn | None, device: th.device) -> th.Tensor:
    """(N,) float32 rewards of every transition: ``reward_fn(raw obs, actions)`` (with the next observations for
    a reward that scores them, :func:`~sb3_batchirl.rewards.transition_rewards`) a chunk at a time, or the
    buffer's own rewards when ``reward_fn`` is None.

    :raises ValueError: if the result is not N finite numbers, or the buffer has no rewards to fall back on
    """
    n = buffer.n_transitions
    if reward_fn is None:
        if not buffer.has_rewards:
            raise ValueError("the buffer holds no rewards: pass reward_fn=(obs, actions) -> rewards")
        return th.as_tensor(buffer.flat()["rewards"], dtype=th.float32, device=device)
    flat = buffer.flat()
    obs, actions = flat["observations"], flat["actions"]
    # A reward is a function of one (s, a): on big data it is asked a chunk at a time, which bounds the memory
    # of what it computes on the way (the whole feature table phi(s, a) of 1e6 transitions is 260 MB).
    nxt = flat["next_observations"]
    chunks = [(obs[r], actions[r], nxt[r]) for r in even_slices(n, _REWARD_CHUNK)]
    parts = [transition_rewards(reward_fn, o, a, s) for o, a, s in chunks]
    for (o, _, _), part in zip(chunks, parts, strict=True):
        if part.shape != (len(o),) or not np.issubdtype(part.dtype, np.number):
            got = f"{part.dtype} {part.shape}" if len(parts) == 1 else f"{part.dtype} {part.shape} for {len(o)} of them"
            raise ValueError(f"reward_fn must return {n} numbers of shape ({n},), got {got}")
    rewards = parts[0] if len(parts) == 1 else np.concatenate(parts)
    if not np.all(np.isfinite(rewards)):
        bad = int(np.flatnonzero(~np.isfinite(rewards))[0])
        raise ValueError(f"reward_fn returned a non-finite reward ({rewards[bad]}) for transition {bad}")
    return th.as_tensor(rewards, dtype=th.float32, device=device)


@contextmanager
def _header_errors(path: Any, what: str) -> Iterator[None]:
    """Turn a failure to build ``what`` from a saved header into a ``ModelFileError`` naming the file."""
    try:
        yield
    except DemonstrationFileError:  # the buffer argument's own problem, already named
        raise
    except (TypeError, ValueError, KeyError, AttributeError, RuntimeError) as err:
        raise ModelFileError(
            f"{path}: its header does not build a {what} ({type(err).__name__}: {err}); "
            "the file is corrupted or was edited (check the overrides passed to load too)"
        ) from err


class OfflineLearnMixin(BaseAlgorithm):
    """Offline ``learn`` plumbing and safe save/load for an SB3 algorithm; put it first among the bases.

    Subclasses provide :meth:`_hyperparameters` (JSON-able constructor arguments) and may extend
    :meth:`_extra_tensor_state` / :meth:`_restore_extra_state`. The constructor must accept
    ``(policy, env=..., device=..., _init_setup_model=False, **hyperparameters)`` with no data.
    """

    #: Constructor keyword for the data; ``load`` passes its ``buffer`` argument there.
    data_argument: ClassVar[str] = "buffer"
    #: Constructor settings added after files were first written, with the value every earlier file was made with:
    #: ``load`` gives a file that lacks one that value, not today's default (the caller's overrides still win).
    settings_before_saved: ClassVar[dict[str, Any]] = {}
    _env_stub: VecEnv | None = None

    # ----- learning without an env -------------------------------------------------------------
    def get_env(self) -> VecEnv | None:
        """The env, or while learning without one, a placeholder that callbacks can read but not step."""
        return self.env if self.env is not None else self._env_stub

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, OfflineProgressBarCallback()])
        callback.init_callback(self)
        return callback

    def _setup_offline_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback,
        reset_num_timesteps: bool,
        tb_log_name: str,
        progress_bar: bool,
    ) -> tuple[int, BaseCallback]:
        """``_setup_learn`` without the env reset: counters, logger, callbacks. Returns (total, callback)."""
        if int(total_timesteps) < 0:
            raise ValueError(f"total_timesteps must be >= 0, got {total_timesteps}")
        self.start_time = time.time_ns()
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = int(total_timesteps)
        self._num_timesteps_at_start = self.num_timesteps
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        if self.env is None:
            self._env_stub = DummyVecEnv([lambda: _NoStepEnv(self.observation_space, self.action_space)])
        return self._total_timesteps, self._init_callback(callback, progress_bar)

    def _finish_offline_learn(self) -> None:
        self._env_stub = None

    def _dump_offline_logs(self) -> None:
        """Record throughput (gradient steps per second) and dump the logger at the current step."""
        elapsed = max((time.time_ns() - self.start_time) / 1e9, 1e-9)
        self.logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    # ----- safe save / load ---------------------------------------------------------------------
    def _hyperparameters(self) -> dict[str, Any]:
        """JSON-able constructor keyword arguments (``policy_kwargs`` excluded: it is encoded here)."""
        raise NotImplementedError

    def _extra_tensor_state(self) -> dict[str, Any]:
        """Further tensor entries to store (e.g. RNG states)."""
        return {}

    def _extra_header(self) -> dict[str, Any]:
        """Further JSON-able header entries to store (read back by an overridden :meth:`_restore_state`)."""
        return {}

    def _restore_extra_state(self, tensors: dict[str, Any]) -> None:
        """Restore what :meth:`_extra_tensor_state` stored."""

    def _policy_name(self) -> str:
        for alias, cls in self.policy_aliases.items():
            if cls is self.policy_class:
                return alias
        return self.policy_class.__name__  # load then needs custom_objects={"policy": TheClass}

    def save(self, path: str | Path | io.BufferedIOBase, exclude: Any = None, include: Any = None) -> None:
        """Write the model as a safe archive (JSON header, policy and optimizer state dicts).

        :param path: target file; ``.zip`` is appended when it has no suffix
        :param exclude: not supported (the archive holds exactly what ``load`` needs); ignored with a warning
        :param include: likewise
        """
        if isinstance(path, io.BufferedIOBase):
            raise TypeError("save() writes to a path (the archive is replaced atomically), not to a file object")
        if exclude is not None or include is not None:
            warnings.warn("save(): exclude/include are ignored by the safe archive format", stacklevel=2)
        hyper = self._hyperparameters()
        hyper["policy_kwargs"] = encode_policy_kwargs(self.policy_kwargs)
        header = {
            "kind": type(self).__name__,
            "policy": self._policy_name(),
            "hyperparameters": hyper,
            "observation_space": space_to_dict(self.observation_space),
            "action_space": space_to_dict(self.action_space),
            "num_timesteps": int(self.num_timesteps),
            "n_updates": int(self._n_updates),
            **self._extra_header(),
        }
        tensors = {"policy": self.policy.state_dict(), "optimizer": self.policy.optimizer.state_dict()}
        save_archive(path, header, {**tensors, **self._extra_tensor_state()})

    @classmethod
    def load(  # type: ignore[override]
        cls,
        path: str | os.PathLike[str],
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        buffer: Any = None,
        **kwargs: Any,
    ) -> Any:
        """Rebuild a model written by :meth:`save`; nothing from the file is unpickled or executed.

        :param path: the archive
        :param env: optional env (its spaces must match the saved ones); never stepped
        :param device: where to put the networks
        :param custom_objects: overrides: constructor arguments (e.g. ``learning_rate``, or ``policy`` for a
            custom policy class) replace saved values, other names are set as attributes after loading
        :param buffer: data to continue training on (passed as the constructor's data argument)
        :param kwargs: as ``custom_objects`` (``print_system_info`` and ``force_reset`` are accepted and ignored)
        """
        header, tensors = load_archive(path, device="cpu", expected_kind=cls.__name__)
        try:
            hyper = dict(header["hyperparameters"])
            hyper["policy_kwargs"] = decode_policy_kwargs(hyper.get("policy_kwargs"))
            saved_spaces = space_from_dict(header["observation_space"]), space_from_dict(header["action_space"])
            policy: Any = header["policy"]
        except (KeyError, TypeError, ValueError) as err:
            raise ModelFileError(f"{path}: corrupted header ({type(err).__name__}: {err}); save it again") from err
        overrides = {**(custom_objects or {}), **kwargs}
        overrides.pop("print_system_info", None)
        overrides.pop("force_reset", None)
        accepted = inspect.signature(cls.__init__).parameters
        policy = overrides.pop("policy", policy)
        if isinstance(policy, str) and policy not in cls.policy_aliases:
            raise ModelFileError(f"{path}: policy {policy!r} is not built in; pass custom_objects={{'policy': cls}}")
        extra = {k: overrides.pop(k) for k in list(overrides) if k not in accepted}
        hyper = {**cls.settings_before_saved, **hyper, **overrides}
        hyper.pop(cls.data_argument, None)
        constructor: Any = cls
        with _header_errors(path, cls.__name__):
            model = constructor(
                policy, env=env, device=device, _init_setup_model=False, **{cls.data_argument: buffer}, **hyper
            )
        model._adopt_spaces(*saved_spaces)
        with _header_errors(path, f"{cls.__name__} policy"):
            model._setup_model()
        model._restore_state(header, tensors, path)
        for key, value in extra.items():
            setattr(model, key, value)
        return model

    def _adopt_data_spaces(self, **buffers: DemonstrationBuffer | None) -> None:
        """Take the spaces from the first buffer given, or check that each buffer's equal the model's (or env's)."""
        for name, buf in buffers.items():
            if buf is None:
                continue
            if getattr(self, "observation_space", None) is None:
                self.observation_space = buf.observation_space
                self.action_space = buf.action_space
            elif (buf.observation_space, buf.action_space) != (self.observation_space, self.action_space):
                owner = "env's" if self.env is not None else "model's"
                raise ValueError(
                    f"the {name}'s spaces ({buf.observation_space}, {buf.action_space}) do not match the {owner} "
                    f"({self.observation_space}, {self.action_space})"
                )

    def _adopt_spaces(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """Take the saved spaces, or check that those already set (from data or env) equal them."""
        for attr, saved in (("observation_space", observation_space), ("action_space", action_space)):
            current = getattr(self, attr, None)
            if current is None:
                setattr(self, attr, saved)
            elif current != saved:
                raise ValueError(f"the saved model's {attr} {saved} does not match the given data/env's {current}")
        if self.env is None:
            self.n_envs = 1

    def _restore_state(self, header: dict[str, Any], tensors: dict[str, Any], path: Any) -> None:
        try:
            self.policy.load_state_dict(tensors["policy"])
            self.policy.optimizer.load_state_dict(tensors["optimizer"])
            self.num_timesteps = int(header.get("num_timesteps", 0))
            self._n_updates = int(header.get("n_updates", 0))
            self._restore_extra_state(tensors)
        except (KeyError, RuntimeError, ValueError) as err:
            raise ModelFileError(
                f"{path}: its tensors do not fit this model ({type(err).__name__}: {err}); "
                "were policy_kwargs overridden?"
            ) from err
