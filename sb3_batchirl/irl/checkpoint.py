"""Checkpoints of a :class:`~sb3_batchirl.irl.batch_irl.BatchIRL` run, read back by ``learn(resume_from=path)``.

A checkpoint is a safe archive (JSON header plus tensor state, :mod:`sb3_batchirl.common.save_util`; nothing is
unpickled) of kind ``"BatchIRLCheckpoint"``. ``BatchIRL`` replaces it atomically (temp file, fsync, rename) after
the TRIL warm start and after every IRL iteration, so a run killed at any moment, ``kill -9`` included, leaves the
last complete checkpoint and loses at most the step in progress.

It holds the model's :class:`~sb3_batchirl.irl.run_state.BatchIRLRunState` (``model.run_state``) as far as the
rest of the run reads it: the TRIL network, the history and the solver policy of every iterate, ``mu_E``, the
estimator's training state (DSFN's online and target networks, optimizer and minibatch generator; nothing for
LSTD-mu), the MDP solver's policy, optimizer, generator and step counters, the budget and counters, and the
global torch, numpy and Python RNG states. Resuming therefore gives bit-identical weights and history (timing
fields aside) to the run that was never interrupted. The demonstrations and the configuration are *not* stored:
the resuming model is built from the same ones, and a fingerprint of the train/validation split plus the
configuration are checked, raising :class:`CheckpointMismatchError` on any difference.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import random
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeGuard

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_batchirl.base_class import encode_policy_kwargs
from sb3_batchirl.common.save_util import ModelFileError, load_archive, save_archive, space_to_dict
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.irl.data_cues import AUTO_RULES
from sb3_batchirl.irl.records import IRLIteration
from sb3_batchirl.tril.tril import TRIL

if TYPE_CHECKING:
    from sb3_batchirl.irl.batch_irl import BatchIRL

__all__ = [
    "ADDED_SETTINGS",
    "CHECKPOINT_KIND",
    "Checkpoint",
    "CheckpointMismatchError",
    "CheckpointWriter",
    "guard",
    "read_checkpoint",
    "write_checkpoint",
]

CHECKPOINT_KIND = "BatchIRLCheckpoint"
CHECKPOINT_VERSION = 1
STAGES = ("tril", "iteration")  # after the TRIL warm start; after an IRL iteration (0 = TRIL's evaluation)
_UNCHECKED = ("verbose", "tensorboard_log")  # settings that do not change the result
#: Constructor settings added after checkpoints and model files were first written, with the value every earlier run
#: had: a checkpoint whose configuration lacks one was made with that value, so it still resumes, and a model file
#: that lacks one loads with it (``BatchIRL.settings_before_saved``).
ADDED_SETTINGS: dict[str, Any] = {"reward_tail": "clip"}


class CheckpointMismatchError(ValueError):
    """The checkpoint was written by a run with other data, configuration, budget or device than the resuming one."""


def data_fingerprint(*buffers: DemonstrationBuffer) -> str:
    """sha256 over the transitions, trajectory ids and ends of ``buffers`` (the train/validation split)."""
    digest = hashlib.sha256()
    for buf in buffers:
        flat = buf.flat()
        arrays = [flat[key] for key in sorted(flat)] + [buf.trajectory_ids, buf.traj_ends]
        for arr in arrays:
            arr = np.ascontiguousarray(arr)
            digest.update(f"{arr.dtype.str}{arr.shape}".encode())  # shape and dtype too: bytes alone are ambiguous
            digest.update(arr.tobytes())
    return digest.hexdigest()


def _plain(value: Any) -> Any:
    """A JSON-able description of a configuration value, for comparison only (classes by qualified name)."""
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)  # an object without a stable description never matches: refused rather than guessed


def run_config(
    hyperparameters: dict[str, Any],
    policy: str,
    policy_kwargs: dict[str, Any] | None,
    device: th.device,
    observation_space: spaces.Space,
    action_space: spaces.Space,
) -> dict[str, Any]:
    """What must be equal between the interrupted and the resuming model (as JSON data).

    :param hyperparameters: the model's constructor arguments (the ones that cannot change the result are left out)
    :param policy: the policy's name
    :param policy_kwargs: the policy's keyword arguments
    :param device: the model's device (only its type counts)
    :param observation_space: the model's observation space
    :param action_space: the model's action space
    """
    hyper = {k: v for k, v in hyperparameters.items() if k not in _UNCHECKED}
    try:
        encoded: Any = encode_policy_kwargs(policy_kwargs)
    except (TypeError, ValueError):
        encoded = policy_kwargs
    config = {
        **hyper,
        "auto_rules": AUTO_RULES,
        "policy": policy,
        "policy_kwargs": encoded,
        "device": device.type,
        "observation_space": space_to_dict(observation_space),
        "action_space": space_to_dict(action_space),
    }
    return json.loads(json.dumps(_plain(config)))  # the form it has after a round trip through the header


def _rng_state() -> tuple[dict[str, Any], dict[str, Any]]:
    """The global RNGs as (header part, tensor part): torch (CPU, and CUDA once initialised), numpy, Python."""
    version, words, gauss = random.getstate()
    state: Any = np.random.get_state()  # legacy tuple: ("MT19937", keys, pos, has_gauss, cached)
    kind, keys, pos, has_gauss, cached = state
    header = {"python": [version, list(words), gauss], "numpy": [kind, int(pos), int(has_gauss), float(cached)]}
    cuda = th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else []
    return header, {"torch": th.get_rng_state(), "cuda": list(cuda), "numpy_keys": th.as_tensor(keys.astype(np.int64))}


def _set_rng_state(header: dict[str, Any], tensors: dict[str, Any]) -> None:
    version, words, gauss = header["python"]
    random.setstate((int(version), tuple(int(w) for w in words), gauss))
    kind, pos, has_gauss, cached = header["numpy"]
    np.random.set_state((kind, tensors["numpy_keys"].numpy().astype(np.uint32), pos, has_gauss, cached))
    th.set_rng_state(tensors["torch"].cpu())
    if tensors["cuda"] and th.cuda.is_available() and th.cuda.device_count() == len(tensors["cuda"]):
        th.cuda.set_rng_state_all([state.cpu() for state in tensors["cuda"]])


def write_checkpoint(model: BatchIRL, path: str | os.PathLike[str], stage: str, stopped: bool = False) -> None:
    """Atomically replace ``path`` with the state of ``model``'s run.

    :param model: a BatchIRL inside (or after) ``learn``: its ``run_state`` and ``num_timesteps`` are written
    :param path: the checkpoint file (".zip" is added when it has no suffix)
    :param stage: ``"tril"`` right after the warm start, ``"iteration"`` after a recorded iteration
    :param stopped: a stopping rule or callback ended the loop after this iteration
    """
    run = model.run_state
    assert run.tril is not None and run.budget is not None and run.total_timesteps is not None and stage in STAGES
    tril_header, tril_tensors = run.tril.archive_parts()
    rng_header, rng_tensors = _rng_state()
    header = {
        "kind": CHECKPOINT_KIND,
        "checkpoint_version": CHECKPOINT_VERSION,
        "stage": stage,
        "stopped": bool(stopped),
        "config": run.config,
        "fingerprint": run.fingerprint,
        "budget": int(run.budget),
        "total_timesteps": int(run.total_timesteps),
        "num_timesteps": int(model.num_timesteps),
        "history": [row.to_dict() for row in run.history],
        "tril": tril_header,
        "rng": rng_header,
    }
    tensors: dict[str, Any] = {"tril": tril_tensors, "rng": rng_tensors}
    tensors.update({f"iterate_{i + 1}": state for i, state in enumerate(run.iterate_states)})
    if stage == "iteration":
        assert run.mu_expert is not None and run.solver is not None and run.estimator is not None
        tensors["mu_expert"] = {"mu": th.from_numpy(np.array(run.mu_expert))}
        tensors["solver"] = run.solver.training_state()
        estimator_state = run.estimator.training_state()
        if estimator_state:  # LSTD-mu is closed form: nothing carries over, and no entry is written
            tensors["estimator"] = estimator_state
    save_archive(path, header, tensors)


@contextmanager
def bad_file_errors(source: str, problem: str) -> Iterator[None]:
    """Re-raise whatever a misfit of a file's content raises as ``ModelFileError`` naming ``source``.

    Sha256-checked entries and the JSON header can still be crafted: state that does not fit is a bad file.
    """
    try:
        yield
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError, OverflowError, IndexError, AttributeError) as err:
        raise ModelFileError(f"{source}: {problem} ({type(err).__name__}: {err})") from err


class CheckpointWriter:
    """Writes the checkpoints of one ``learn`` call and remembers which step the newest holds.

    :param path: the checkpoint file; None writes nothing
    :param seeded: whether the run has a seed; an unseeded one draws a new data split each time, so its
        checkpoints cannot be resumed (warned about)
    """

    def __init__(self, path: str | os.PathLike[str] | None, seeded: bool) -> None:
        self.path = path
        self.last: str | None = None
        if path is not None and not seeded:
            warnings.warn(
                "BatchIRL without a seed draws a new data split each run: its checkpoints cannot be resumed; "
                "pass seed=...",
                stacklevel=3,
            )

    def write(self, model: BatchIRL, stage: str, stopped: bool = False) -> None:
        """:func:`write_checkpoint` to :attr:`path` (nothing when it is None)."""
        if self.path is None:
            return
        write_checkpoint(model, self.path, stage, stopped)
        self.last = "the TRIL warm start" if stage == "tril" else f"iteration {len(model.run_state.history) - 1}"

    def note(self) -> str:
        """Where the last good checkpoint is, for an error message ("" when none is written)."""
        if self.path is None:
            return ""
        if self.last is None:
            return "; no checkpoint was written in this call"
        return f"; the last good checkpoint (after {self.last}) is kept at {self.path}"


@contextmanager
def guard(iteration: int, component: str, writer: CheckpointWriter) -> Iterator[None]:
    """Re-raise a ``FloatingPointError`` (a NaN/inf loss or estimate) naming the iteration, the component and
    the last good checkpoint, which stays as it was: it is only replaced after a step succeeds."""
    try:
        yield
    except FloatingPointError as err:
        detail = str(err).removeprefix(f"{component}: ")  # TRIL and OfflineDDQN name themselves already
        raise FloatingPointError(f"BatchIRL iteration {iteration}, {component}: {detail}{writer.note()}") from err


def _is_int(value: Any, minimum: int = 0) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool) and minimum <= value < 2**62


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _valid_row(row: Any, i: int, dim: int) -> bool:
    """Whether ``row`` is a well-formed ``history[i]`` with ``mu`` of ``dim`` features (``weights`` may be in a basis
    of their own, the discriminator's: their width is checked against it by the model file)."""
    fields = {f.name: f for f in dataclasses.fields(IRLIteration)}
    missing = dataclasses.MISSING
    required = {n for n, f in fields.items() if f.default is missing and f.default_factory is missing}
    if not (isinstance(row, dict) and required <= set(row) <= set(fields)):
        return False
    if i == 0 and row.get("weights") is not None:
        return False
    widths = [dim] if i == 0 else [dim, len(row["weights"]) if isinstance(row.get("weights"), list) else 0]
    vectors = [row["mu"]] if i == 0 else [row["mu"], row.get("weights")]
    if not all(isinstance(v, list) and len(v) == n > 0 and all(map(_is_number, v)) for v, n in zip(vectors, widths)):
        return False
    numbers = [row[k] for k in ("distance", "val_accuracy")] + [row.get("seconds", 0.0)]
    margin_ok = row.get("margin") is None or _is_number(row.get("margin"))
    counters = [row["iteration"] == i, row.get("estimator_steps", 0), row.get("solver_steps", 0)]
    return (
        all(map(_is_number, numbers))
        and margin_ok
        and _is_int(row["iteration"])
        and all(map(_is_int, counters[1:]))
        and counters[0]
        and isinstance(row["policy"], str)
        and isinstance(row.get("qp_status"), str | None)
        and isinstance(row.get("extra", {}), dict)
    )


def parse_history(rows: Any) -> list[IRLIteration]:
    """A saved ``history`` as records, after checking every field (a file is input, not trusted state).

    :raises ValueError: naming the first bad row
    """
    if not isinstance(rows, list):
        raise ValueError(f"history must be a list, got {type(rows).__name__}")
    dim = len(rows[0]["mu"]) if rows and isinstance(rows[0], dict) and isinstance(rows[0].get("mu"), list) else 0
    for i, row in enumerate(rows):
        if not _valid_row(row, i, dim):
            raise ValueError(f"history[{i}] is not a valid IRL iteration record: {str(row)[:200]}")
    return [IRLIteration.from_dict(row) for row in rows]


def _valid_rng_header(rng: Any) -> bool:
    """Whether ``rng`` has the shape :func:`_rng_state` writes (Python's and numpy's Mersenne Twister states)."""
    if not isinstance(rng, dict) or not isinstance(rng.get("python"), list) or not isinstance(rng.get("numpy"), list):
        return False
    python, numpy_ = rng["python"], rng["numpy"]
    if len(python) != 3 or not isinstance(python[1], list) or len(python[1]) != 625 or len(numpy_) != 4:
        return False
    python_ok = _is_int(python[0]) and all(_is_int(w) and w < 2**32 for w in python[1])
    python_ok = python_ok and (python[2] is None or _is_number(python[2]))
    return python_ok and numpy_[0] == "MT19937" and _is_int(numpy_[1]) and _is_int(numpy_[2]) and _is_number(numpy_[3])


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint read back (and checked) by :func:`read_checkpoint`.

    :param path: where it was read from
    :param header: its JSON header
    :param tensors: its tensor entries (on the CPU)
    :param history: the history rows it holds
    """

    path: str
    header: dict[str, Any]
    tensors: dict[str, Any]
    history: list[IRLIteration]

    @property
    def stage(self) -> str:
        """``"tril"`` (only the warm start is done) or ``"iteration"``."""
        return str(self.header["stage"])

    @property
    def iterations_done(self) -> int:
        """IRL iterations (``i >= 1``) finished and stored."""
        return max(len(self.history) - 1, 0)

    @property
    def finished(self) -> bool:
        """The run ended (budget spent, a stopping rule or a callback): resuming only selects the best iterate."""
        return self.header["stopped"] or self.header["num_timesteps"] >= self.header["total_timesteps"]

    def check_budget(self, total_timesteps: int | None) -> int:
        """The interrupted call's ``total_timesteps`` (refusing another value; None takes the stored one).

        Also deletes the temp files that a writer killed before its rename left next to the checkpoint.
        """
        if total_timesteps is not None and int(total_timesteps) != self.header["budget"]:
            raise CheckpointMismatchError(
                f"{self.path}: the interrupted learn() had total_timesteps={self.header['budget']}, not "
                f"{total_timesteps}; pass that value or None to resume it"
            )
        path = Path(self.path)
        for stale in path.parent.glob(f".{path.name}.*.tmp"):
            stale.unlink(missing_ok=True)
        return int(self.header["budget"])

    def check_model(self, model: BatchIRL) -> None:
        """Refuse a resuming model whose configuration, device or train/validation data differ."""
        saved = {**ADDED_SETTINGS, "auto_rules": 1, **self.header["config"]}
        # A run resumes under the rules of "auto" it began with (a checkpoint without them: the first rules).
        current = {**(model.run_state.config or {}), "auto_rules": saved["auto_rules"]}
        model.run_state.config = current
        diff = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
        if diff:
            details = "; ".join(f"{k}: checkpoint {saved.get(k)!r}, model {current.get(k)!r}" for k in diff[:5])
            raise CheckpointMismatchError(f"{self.path}: written with another configuration ({details})")
        if self.header["fingerprint"] != model.run_state.fingerprint:
            raise CheckpointMismatchError(
                f"{self.path}: written for other demonstrations or another train/validation split; build the model "
                "from the same buffer, n_trajectories and seed (an unseeded run draws a new split and cannot resume)"
            )

    def restore_run(self, model: BatchIRL) -> None:
        """Put the run-level state into ``model.run_state``: TRIL, history and iterates."""
        run = model.run_state
        with bad_file_errors(self.path, "its state does not fit this model"):
            run.tril = TRIL.from_archive_parts(self.header["tril"], self.tensors["tril"], model.device, self.path)
            run.history = list(self.history)
            run.iterate_states = [self.tensors[f"iterate_{i}"] for i in range(1, len(run.history))]
            run.forget_run()

    def restore_components(self, model: BatchIRL) -> None:
        """After ``model`` rebuilt its estimator and solver: their state, ``mu_E``, then the global RNGs."""
        run = model.run_state
        with bad_file_errors(self.path, "its state does not fit this model"):
            if self.stage == "iteration":
                assert run.solver is not None and run.estimator is not None  # rebuilt by the model first
                mu_expert = self.tensors["mu_expert"]["mu"].numpy()
                if mu_expert.shape != (len(self.history[0].mu),):
                    raise ValueError(
                        f"mu_expert has shape {mu_expert.shape}, the history's mu {len(self.history[0].mu)}"
                    )
                run.mu_expert = mu_expert
                run.solver.load_training_state(self.tensors["solver"])
                run.estimator.load_training_state(self.tensors.get("estimator", {}))
            _set_rng_state(self.header["rng"], self.tensors["rng"])


def _check_header(header: dict[str, Any], tensors: dict[str, Any]) -> list[IRLIteration]:
    """Raise ``ValueError`` unless the header has every field, of the right type, and the entries it names."""
    history = parse_history(header.get("history"))
    stage = header.get("stage")
    counters = all(_is_int(header.get(k)) for k in ("budget", "total_timesteps", "num_timesteps"))
    kinds = isinstance(header.get("config"), dict) and isinstance(header.get("fingerprint"), str)
    kinds = kinds and isinstance(header.get("stopped"), bool) and isinstance(header.get("tril"), dict)
    rng_ok = _valid_rng_header(header.get("rng"))
    needed = ["tril", "rng", *(f"iterate_{i}" for i in range(1, len(history)))]
    needed += ["solver", "mu_expert"] if stage == "iteration" else []
    missing = [name for name in needed if name not in tensors]
    if stage not in STAGES or (stage == "iteration" and not history) or not (counters and kinds and rng_ok) or missing:
        raise ValueError(f"bad or missing header fields (stage {stage!r}), or missing entries {missing}")
    return history


def read_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Read and validate a checkpoint written by :func:`write_checkpoint`; never runs code from the file.

    :raises ModelFileError: missing, truncated, corrupted, foreign (a model file is not a checkpoint), too new,
        or internally inconsistent
    """
    header, tensors = load_archive(path, device="cpu", expected_kind=CHECKPOINT_KIND)
    found = Path(path) if Path(path).exists() else Path(f"{path}.zip")
    version = header.get("checkpoint_version")
    if not _is_int(version, 1):
        raise ModelFileError(f"{found}: corrupted checkpoint header (checkpoint_version {version!r})")
    if version > CHECKPOINT_VERSION:
        raise ModelFileError(f"{found}: checkpoint v{version} is newer than this sb3_batchirl reads; upgrade it")
    try:
        history = _check_header(header, tensors)
    except ValueError as err:
        raise ModelFileError(f"{found}: inconsistent BatchIRL checkpoint ({err})") from err
    return Checkpoint(str(found), header, tensors, history)
