"""The files of a :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` model: what a checkpoint must match, what a model
file adds to the offline base class's (:mod:`sb3_batchirl.irl.model_file`), and how it is read back."""

from __future__ import annotations

from typing import Any, ClassVar

from sb3_batchirl.base_class import OfflineLearnMixin
from sb3_batchirl.common.save_util import ModelFileError
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.irl import checkpoint as ckpt
from sb3_batchirl.irl import contrast as ctr
from sb3_batchirl.irl.model_file import (
    BATCHIRL_FILE_VERSION,
    model_file_header,
    model_file_tensors,
    restore_model_file,
)
from sb3_batchirl.irl.run_state import BatchIRLRunState

__all__ = ["BatchIRLFiles"]


class BatchIRLFiles(OfflineLearnMixin):
    """Checkpoint config, model-file header and tensors, and restore for
    :class:`~sb3_batchirl.irl.batch_irl.BatchIRL`: the offline base class with BatchIRL's own file parts."""

    run_state: BatchIRLRunState
    buffer: DemonstrationBuffer | None
    reward_transform: dict[str, Any] | None
    contrast: Any
    contrast_kwargs: dict[str, Any]
    features: str
    _file_version: int
    settings_before_saved: ClassVar[dict[str, Any]] = ckpt.ADDED_SETTINGS  # files before v4 knew only the clip

    def _run_config(self) -> dict[str, Any]:
        """What a model resuming this run from a checkpoint must match."""
        return ckpt.run_config(
            self._hyperparameters(),
            self._policy_name(),
            self.policy_kwargs,
            self.device,
            self.observation_space,
            self.action_space,
        )

    def _hyperparameters(self) -> dict[str, Any]:
        names = (
            "n_trajectories",
            "validation_fraction",
            "gamma",
            "n_iterations",
            "epsilon",
            "delta",
            "accuracy_change_tol",
            "weight_method",
            "contrast",
            "contrast_kwargs",
            "reward_cap_quantile",
            "reward_sign",
            "reward_tail",
            "estimator",
            "features",
            "solver_steps",
            "tril_kwargs",
            "estimator_kwargs",
            "solver_kwargs",
            "tensorboard_log",
            "verbose",
            "seed",
        )
        hyper = {name: getattr(self, name) for name in names}
        hyper["contrast"] = ctr.contrast_names(self.contrast)  # a user policy is saved by name only
        return hyper

    def _extra_header(self) -> dict[str, Any]:
        return model_file_header(
            self.run_state, None if self.buffer is None else self.buffer.env_id, self.reward_transform
        )

    def _extra_tensor_state(self) -> dict[str, Any]:
        return model_file_tensors(self.run_state)

    def _restore_state(self, header: dict[str, Any], tensors: dict[str, Any], path: Any) -> None:
        with ckpt.bad_file_errors(str(path), "inconsistent BatchIRL file"):  # crafted JSON: a bad file, not a crash
            version = header.get("batchirl_version", 1)
            if not isinstance(version, int) or isinstance(version, bool) or version > BATCHIRL_FILE_VERSION:
                raise ModelFileError(
                    f"{path}: BatchIRL file v{version!r} is newer than this sb3_batchirl reads; upgrade"
                )
            if "contrast" not in header["hyperparameters"]:  # v1 files were trained by the paper's loop
                self.contrast, self.contrast_kwargs = None, {}
            super()._restore_state(header, tensors, path)
            restore_model_file(self, header, tensors, str(path))
            self._file_version = version
