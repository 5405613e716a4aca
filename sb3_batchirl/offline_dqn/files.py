"""What an :class:`~sb3_batchirl.offline_dqn.OfflineDDQN` model file and a checkpoint keep of it: its
hyperparameters, the minibatch generator, and the training state a warm-started ``learn`` continues from."""

from __future__ import annotations

import warnings
from typing import Any

import torch as th

from sb3_batchirl.base_class import OfflineLearnMixin

__all__ = ["OfflineDDQNFiles"]


class OfflineDDQNFiles(OfflineLearnMixin):
    """The offline base class with :class:`~sb3_batchirl.offline_dqn.OfflineDDQN`'s own file parts."""

    _generator: th.Generator
    _data: tuple[th.Tensor, th.Tensor] | None

    def _hyperparameters(self) -> dict[str, Any]:
        lr = self.learning_rate
        if callable(lr):
            lr = float(self.lr_schedule(self._current_progress_remaining))
            warnings.warn(f"learning_rate schedule saved as its current value {lr}", stacklevel=3)
        names = (
            "batch_size",
            "gamma",
            "tau",
            "target_update_interval",
            "max_grad_norm",
            "behaviour",
            "bcq_threshold",
            "behaviour_steps",
            "cql_alpha",
            "validation_interval",
            "patience",
            "min_delta",
            "cpu_threads",
            "tensorboard_log",
            "verbose",
            "seed",
        )
        return {"learning_rate": float(lr), **{name: getattr(self, name) for name in names}}

    def _extra_tensor_state(self) -> dict[str, Any]:
        return {"rng": {"minibatch": self._generator.get_state(), "device_type": self._generator.device.type}}

    def _restore_extra_state(self, tensors: dict[str, Any]) -> None:
        rng = tensors.get("rng", {})
        if rng.get("device_type") == self._generator.device.type:  # a CPU state cannot seed a CUDA generator
            self._generator.set_state(rng["minibatch"].cpu())

    def training_state(self) -> dict[str, Any]:
        """What a warm-started ``learn(..., reset_num_timesteps=False)`` depends on besides data and reward, as
        tensor state for a checkpoint: networks, optimizer, minibatch generator and step counters."""
        counters = {
            "num_timesteps": int(self.num_timesteps),
            "n_updates": int(self._n_updates),
            "progress_remaining": float(self._current_progress_remaining),
        }
        return {
            "policy": self.policy.state_dict(),
            "optimizer": self.policy.optimizer.state_dict(),
            **self._extra_tensor_state(),
            **counters,
        }

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`training_state` output of a model with the same spaces and hyperparameters.

        :raises ValueError: if it comes from another device type (a CUDA generator state cannot seed a CPU one)
        """
        if state["rng"]["device_type"] != self._generator.device.type:
            raise ValueError(f"the OfflineDDQN state was saved on {state['rng']['device_type']}, not this device")
        self.policy.load_state_dict(state["policy"])
        self.policy.optimizer.load_state_dict(state["optimizer"])
        self._data = None  # its BCQ mask came from the behaviour network just replaced
        self._restore_extra_state(state)
        self.num_timesteps = int(state["num_timesteps"])
        self._n_updates = int(state["n_updates"])
        self._current_progress_remaining = float(state["progress_remaining"])

    def _excluded_save_params(self) -> list[str]:
        own = "buffer validation_buffer reward_fn _data _val_data _generator _online_params _target_params _trainable"
        return [*super()._excluded_save_params(), *own.split(), "_train_callback", "_env_stub"]
