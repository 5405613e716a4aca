"""The GPU path without a GPU: every tensor of a run lives on the model's device, none on a hard-coded ``"cpu"``.

The models are built on ``cpu:0``, a device that computes on the CPU but that no hard-coded ``"cpu"`` (nor
torch's default device) equals. A torch-function mode follows every tensor: a factory or transfer places it on
the model's device only when given that device (or one read off a tensor already there), and every other op puts
its result where its inputs are. It records what would fail on an accelerator: an op mixing tensors of the two
devices (a host 0-d scalar excepted, as CUDA allows), ``numpy()`` of a device tensor, and a generator of one
device drawing numbers for the other. A tensor on the host stays legal wherever the model's device is never
involved (the checks of a host-side computation, a loss read back with ``float``).
"""

from __future__ import annotations

import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

from sb3_batchirl import BatchIRL, DemonstrationBuffer, load_demonstrations
from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN

MODEL = th.device("cpu", 0)
_TAG = "_on_model_device"
# Copies and indexing work across devices on CUDA (indices may live on the host); the last is a query.
_TRANSFERS_ANY_WAY = {
    "copy_",
    "__setitem__",
    "__getitem__",
    "index_put_",
    "__set__",
    "_has_compatible_shallow_copy_type",
}


def _on_model(tensor: th.Tensor) -> bool:
    return bool(getattr(tensor, _TAG, False))


def _is_model_device(device: Any) -> bool:
    if isinstance(device, th.Tensor):
        return _on_model(device)
    if isinstance(device, (str, th.device, int)):
        dev = th.device(device) if not isinstance(device, int) else th.device("cuda", device)
        return dev.type == MODEL.type and dev.index == MODEL.index
    return False


def _requested_device(name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> tuple[bool, bool]:
    """(whether the call names a target device, whether that target is the model's)."""
    if "device" in kwargs and kwargs["device"] is not None:
        return True, _is_model_device(kwargs["device"])
    if name == "cpu":
        return True, False
    if name == "to":
        for arg in args[1:]:
            if isinstance(arg, (str, th.device, th.Tensor)):
                return True, _is_model_device(arg)
    return False, False


class _Generator(th.Generator):
    """A generator that remembers the device it was made for."""

    on_model: bool

    def __new__(cls, device: Any = "cpu") -> _Generator:
        generator = super().__new__(cls, device=device)
        generator.on_model = _is_model_device(device)
        return generator


class DeviceTracker(TorchFunctionMode):
    """Follows which tensors live on the model's device (``MODEL``) and records what an accelerator would refuse."""

    def __init__(self) -> None:
        super().__init__()
        self.violations: list[str] = []

    def _violation(self, what: str) -> None:
        frames = [f for f in traceback.extract_stack() if "sb3_batchirl" in f.filename and "/tests/" not in f.filename]
        where = f"{Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else "outside the library"
        self.violations.append(f"{what} at {where}")

    def __torch_function__(self, func: Callable[..., Any], types: Any, args: tuple = (), kwargs: Any = None) -> Any:
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        prop = getattr(getattr(func, "__self__", None), "__name__", None)
        if name == "__get__" and prop == "device":
            return MODEL if _on_model(args[0]) else th.device("cpu")
        tensors = [t for t in tree_flatten((args, kwargs))[0] if isinstance(t, th.Tensor)]
        on_model = [t for t in tensors if _on_model(t)]
        if name in ("numpy", "__array__") and on_model:
            self._violation(f"{name}() of a tensor on the model's device (needs .cpu() first)")
        generator = kwargs.get("generator")
        named, to_model = _requested_device(name, args, kwargs)
        if isinstance(generator, _Generator) and generator.on_model != (to_model if named else bool(on_model)):
            self._violation(f"{name}() draws with a generator of the other device")
        host = [t for t in tensors if not _on_model(t) and t.dim() > 0]
        if on_model and host and not named and name not in _TRANSFERS_ANY_WAY:
            self._violation(f"{name}() mixes the model's device with host tensors {[tuple(t.shape) for t in host]}")
        out = func(*args, **kwargs)
        if named and out is args[0] and _on_model(out) != to_model:
            out = out.view(out.shape)  # a no-op move on the CPU: a new tensor, as the real copy would be
        if name == "__set__" and prop == "data":  # Module.to moves a parameter by replacing its data
            setattr(args[0], _TAG, _on_model(args[1]))
            return out
        if name in ("copy_", "__setitem__"):
            return out
        mark = to_model if named else bool(on_model)
        for result in tree_flatten(out)[0]:
            if isinstance(result, th.Tensor):
                setattr(result, _TAG, mark)
        return out


def _parameter_new(cls: type, data: th.Tensor | None = None, requires_grad: bool = True) -> th.nn.Parameter:
    # A Parameter is made in C++ around its data (deepcopy makes one so): it lives where its data does.
    parameter = _PARAMETER_NEW(cls, data, requires_grad)
    setattr(parameter, _TAG, data is not None and _on_model(data))
    return parameter


_PARAMETER_NEW = th.nn.Parameter.__new__


@contextmanager
def tracked_devices(monkeypatch: pytest.MonkeyPatch) -> Iterator[DeviceTracker]:
    """Track devices inside the block, with every ``th.Generator`` made there remembering its device."""
    monkeypatch.setattr(th, "Generator", _Generator)
    monkeypatch.setattr(th.nn.Parameter, "__new__", staticmethod(_parameter_new))
    with DeviceTracker() as tracker:
        yield tracker


TINY: dict[str, Any] = {
    "n_iterations": 2,
    "solver_steps": 40,
    "tril_kwargs": {"max_steps": 60, "eval_interval": 30},
    "estimator_kwargs": {"max_steps": 60, "eval_interval": 30},
    "solver_kwargs": {"behaviour_steps": 20},
}


@pytest.fixture(scope="module")
def demos() -> DemonstrationBuffer:
    return load_demonstrations("CartPole-v1", n_trajectories=4, seed=0)


def test_the_tracker_catches_what_an_accelerator_refuses(monkeypatch: pytest.MonkeyPatch) -> None:
    with tracked_devices(monkeypatch) as tracker:
        x = th.zeros(3, device=MODEL)
        _ = x + th.ones(3, device="cpu")  # a hard-coded "cpu"
        _ = x * th.ones(3)  # torch's default device
        _ = x.numpy()
        _ = th.randint(3, (2,), generator=th.Generator(), device=x.device)  # a host generator, device numbers
        ok = (x + 1.0) * th.tensor(2.0)  # a host 0-d scalar is fine, as on CUDA
        _ = ok.cpu().numpy(), th.ones(3, device=x.device) + x, float(x.sum())
    assert len(tracker.violations) == 4, tracker.violations
    assert [v.split("(")[0] for v in tracker.violations] == ["add", "mul", "numpy", "randint"]


@pytest.mark.slow
def test_batch_irl_keeps_every_tensor_on_the_model_device(
    demos: DemonstrationBuffer, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    with tracked_devices(monkeypatch) as tracker:
        model = BatchIRL("MlpPolicy", demos, seed=0, device=MODEL, checkpoint_path=tmp_path / "run.ckpt", **TINY)
        model.learn()
        obs = demos.flat()["observations"][:5]
        model.predict(obs, deterministic=True)
        model.learned_reward(obs, np.zeros(5, dtype=np.int64))
        model.save(tmp_path / "model.zip")
        BatchIRL.load(tmp_path / "model.zip", device=MODEL).predict(obs)
    assert model.device == MODEL
    assert not tracker.violations, "\n".join(sorted(set(tracker.violations)))


@pytest.mark.parametrize("behaviour", ["bcq", "cql"])
def test_offline_ddqn_with_validation_keeps_every_tensor_on_the_model_device(
    demos: DemonstrationBuffer, behaviour: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    train, val = demos.split()
    with tracked_devices(monkeypatch) as tracker:
        model = OfflineDDQN(
            "MlpPolicy", train, validation_buffer=val, behaviour=behaviour, behaviour_steps=20, seed=0, device=MODEL
        )
        model.learn(60, log_interval=30)
        model.q_values(val.flat()["observations"][:3])
        model.allowed_actions(val.flat()["observations"][:3])
    assert not tracker.violations, "\n".join(sorted(set(tracker.violations)))
