"""Hostile files fed to ``BatchIRL.load``, ``DemonstrationBuffer.load`` and ``learn(resume_from=...)``.

Truncated, bit-flipped, foreign, too new, header-tampered and code-carrying files must each raise the documented
error (``ModelFileError`` for model files and checkpoints, ``DemonstrationFileError`` for demonstration files,
both ``ValueError`` subclasses, with a message) or load the very same data, and nothing in a file ever runs.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import pickle
import shlex
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3 import DQN

from sb3_batchirl import BatchIRL, DemonstrationBuffer, load_demonstrations
from sb3_batchirl.common.save_util import FORMAT_VERSION, ModelFileError
from sb3_batchirl.data.io import DemonstrationFileError
from sb3_batchirl.irl.checkpoint import CheckpointMismatchError, read_checkpoint, write_checkpoint

SMALL: dict[str, Any] = {
    "n_iterations": 1,
    "solver_steps": 20,
    "tril_kwargs": {"max_steps": 50, "eval_interval": 50},
    "estimator_kwargs": {"max_steps": 40, "eval_interval": 20},
}
OBS = np.random.default_rng(0).uniform([-1.2, -0.07], [0.6, 0.07], size=(32, 2)).astype(np.float32)
# HOSTILE_EXAMPLES=500 runs a longer hunt; the default keeps the file well under a minute.
HOSTILE = settings(
    max_examples=int(os.environ.get("HOSTILE_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A trained model's file, its checkpoint, a demonstration file and an SB3 DQN zip."""
    root = tmp_path_factory.mktemp("files")
    demos = load_demonstrations("MountainCar-v0", n_trajectories=3, seed=0)
    model = BatchIRL("MlpPolicy", demos, seed=0, device="cpu", **SMALL).learn()
    model.save(root / "model.zip")
    write_checkpoint(model, root / "checkpoint.zip", "iteration")  # as learn() writes it after the last iteration
    demos.save(root / "demos.npz")
    DQN("MlpPolicy", "CartPole-v1", buffer_size=100).save(root / "sb3_dqn.zip")
    return {"root": root, "model": model, "demos": demos}


def load_model(path: Path) -> BatchIRL:
    return BatchIRL.load(path, device="cpu")


def assert_same_model(got: BatchIRL, want: BatchIRL) -> None:
    assert [r.to_dict() for r in got.history] == [r.to_dict() for r in want.history]
    for a, b in ((got.policy, want.policy), (got.tril.network, want.tril.network)):
        state = b.state_dict()
        assert all(th.equal(v, state[k]) for k, v in a.state_dict().items())
    np.testing.assert_array_equal(got.predict(OBS)[0], want.predict(OBS)[0])


def assert_same_buffer(got: DemonstrationBuffer, want: DemonstrationBuffer) -> None:
    for key, value in want.flat().items():
        np.testing.assert_array_equal(got.flat()[key], value)
    np.testing.assert_array_equal(got.trajectory_ids, want.trajectory_ids)


def rewrite_zip(src: Path, dst: Path, replace: dict[str, bytes] | None = None, drop: tuple[str, ...] = ()) -> None:
    """Copy a zip with members swapped or dropped, as a consistent zip (fresh CRCs)."""
    with zipfile.ZipFile(src) as archive:
        members = {name: archive.read(name) for name in archive.namelist() if name not in drop}
    members.update(replace or {})
    with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def model_header(path: Path) -> dict[str, Any]:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("header.json"))


# ----- damaged files ---------------------------------------------------------------------------------
LOADERS: dict[str, tuple[str, Callable[[Path], Any], type[Exception], Callable[[Any, dict[str, Any]], None]]] = {
    "BatchIRL.load": ("model.zip", load_model, ModelFileError, lambda got, f: assert_same_model(got, f["model"])),
    "DemonstrationBuffer.load": (
        "demos.npz",
        DemonstrationBuffer.load,
        DemonstrationFileError,
        lambda got, f: assert_same_buffer(got, f["demos"]),
    ),
}


@pytest.mark.parametrize("loader", list(LOADERS))
def test_truncated_files_are_refused(loader: str, files: dict[str, Any], tmp_path: Path) -> None:
    name, load, error, _ = LOADERS[loader]
    raw = (files["root"] / name).read_bytes()
    cuts = sorted({0, 1, 4, 21, 22, 23, *range(0, len(raw), max(1, len(raw) // 40)), len(raw) - 22, len(raw) - 1})
    for keep in cuts:
        cut = tmp_path / f"cut{Path(name).suffix}"
        cut.write_bytes(raw[:keep])
        with pytest.raises(error) as info:  # any other exception type fails the test
            load(cut)
        assert str(cut) in str(info.value), info.value


@pytest.mark.parametrize("loader", list(LOADERS))
def test_bit_flips_are_refused_or_harmless(loader: str, files: dict[str, Any], tmp_path: Path) -> None:
    name, load, error, same = LOADERS[loader]
    raw = (files["root"] / name).read_bytes()
    positions = sorted({*range(0, len(raw), max(1, len(raw) // 120)), *range(len(raw) - 60, len(raw))})
    refused = 0
    for pos in positions:
        damaged = bytearray(raw)
        damaged[pos] ^= 0x41
        flipped = tmp_path / f"flipped{Path(name).suffix}"
        flipped.write_bytes(bytes(damaged))
        try:
            got = load(flipped)
        except error:
            refused += 1
            continue
        same(got, files)  # a flip in bytes nobody reads (a timestamp, a comment) must not change the data
    assert refused > len(positions) // 2


FOREIGN = ("sb3_dqn.zip", "demos.npz", "model.zip", "checkpoint.zip", "random.zip", "random.bin", "empty.zip")


@pytest.mark.parametrize("foreign", FOREIGN)
def test_foreign_files_are_refused(foreign: str, files: dict[str, Any], tmp_path: Path) -> None:
    rng = np.random.default_rng(len(foreign))
    path = files["root"] / foreign
    if foreign == "random.zip":
        path = tmp_path / foreign
        with zipfile.ZipFile(path, "w") as archive:
            for k in range(4):
                name = f"m{k}{rng.choice(['.pth', '.npy', '.json', ''])}"
                archive.writestr(name, rng.bytes(int(rng.integers(0, 300))))
    elif foreign in ("random.bin", "empty.zip"):
        path = tmp_path / foreign
        path.write_bytes(rng.bytes(2000) if foreign == "random.bin" else b"")
    if foreign != "model.zip":
        with pytest.raises(ModelFileError, match=r"foreign|not a zip|'BatchIRLCheckpoint' model, not 'BatchIRL'"):
            load_model(path)
    if foreign != "demos.npz":
        with pytest.raises(DemonstrationFileError, match=r"foreign|not an sb3_batchirl|not a readable"):
            DemonstrationBuffer.load(path)
    if foreign != "checkpoint.zip":
        with pytest.raises(ModelFileError):
            read_checkpoint(path)


def test_directory_and_missing_paths(files: dict[str, Any], tmp_path: Path) -> None:
    for path in (tmp_path, tmp_path / "missing.zip"):
        with pytest.raises(ModelFileError, match="no such model file"):
            load_model(path)
        with pytest.raises(DemonstrationFileError, match="does not exist"):
            DemonstrationBuffer.load(path)


def test_newer_format_versions_are_refused_with_a_message(files: dict[str, Any], tmp_path: Path) -> None:
    header = model_header(files["root"] / "model.zip")
    rewrite_zip(
        files["root"] / "model.zip",
        tmp_path / "newer.zip",
        {"header.json": json.dumps({**header, "format_version": FORMAT_VERSION + 1}).encode()},
    )
    with pytest.raises(ModelFileError, match=rf"newer sb3_batchirl \(format v{FORMAT_VERSION + 1}.*upgrade"):
        load_model(tmp_path / "newer.zip")
    header = model_header(files["root"] / "checkpoint.zip")
    rewrite_zip(
        files["root"] / "checkpoint.zip",
        tmp_path / "newer_ckpt.zip",
        {"header.json": json.dumps({**header, "checkpoint_version": 2}).encode()},
    )
    with pytest.raises(ModelFileError, match=r"checkpoint v2 is newer.*upgrade"):
        read_checkpoint(tmp_path / "newer_ckpt.zip")
    with np.load(files["root"] / "demos.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    demo_header = json.loads(arrays["header"].tobytes())
    arrays["header"] = np.frombuffer(json.dumps({**demo_header, "format_version": 2}).encode(), dtype=np.uint8)
    np.savez(tmp_path / "newer.npz", **arrays)
    with pytest.raises(DemonstrationFileError, match=r"newer than this sb3_batchirl reads.*upgrade"):
        DemonstrationBuffer.load(tmp_path / "newer.npz")


# ----- tampered headers (JSON: not covered by the tensor sha256s) ---------------------------------------------
_JSON_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**62), 2**62),
    st.floats(allow_infinity=False),
    st.text(max_size=8),
    st.lists(st.integers(-3, 3), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)
# Tamperings that hit the bugs reported in test_known_loader_bugs (in offline.py and save_util.py), left out here.
_KNOWN_BUG_PATHS = ("policy", "hyperparameters")


def _paths(node: Any, prefix: tuple[Any, ...] = (), depth: int = 3) -> list[tuple[Any, ...]]:
    """Every key path into a JSON tree, down to ``depth`` (long lists: their first two items only)."""
    if depth == 0 or not isinstance(node, dict | list):
        return []
    items = node.items() if isinstance(node, dict) else list(enumerate(node))[:2]
    return [path for key, value in items for path in [(*prefix, key), *_paths(value, (*prefix, key), depth - 1)]]


def _tamper(header: dict[str, Any], path: tuple[Any, ...], value: Any, delete: bool) -> dict[str, Any]:
    out = copy.deepcopy(header)
    node = out
    for key in path[:-1]:
        node = node[key]
    if delete and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return out


def _draw_tampered(data: Any, header: dict[str, Any], exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    paths = [p for p in _paths(header) if p[0] not in exclude]
    path = data.draw(st.sampled_from(paths), label="path")
    return _tamper(header, path, data.draw(_JSON_VALUES, label="value"), data.draw(st.booleans(), label="delete"))


@HOSTILE
@given(data=st.data())
def test_tampered_model_header_is_refused_or_loads(files: dict[str, Any], tmp_path: Path, data: Any) -> None:
    source = files["root"] / "model.zip"
    tampered = _draw_tampered(data, model_header(source), exclude=_KNOWN_BUG_PATHS)
    rewrite_zip(source, tmp_path / "tampered.zip", {"header.json": json.dumps(tampered).encode()})
    try:
        model = load_model(tmp_path / "tampered.zip")
    except ModelFileError as err:  # any other exception type fails the test
        assert str(tmp_path / "tampered.zip") in str(err)
        return
    assert all(th.equal(v, files["model"].policy.state_dict()[k]) for k, v in model.policy.state_dict().items())


@settings(
    max_examples=max(10, HOSTILE.max_examples // 2),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_tampered_checkpoint_is_refused_or_resumes(files: dict[str, Any], tmp_path: Path, data: Any) -> None:
    source = files["root"] / "checkpoint.zip"
    tampered = _draw_tampered(data, model_header(source))
    rewrite_zip(source, tmp_path / "tampered.zip", {"header.json": json.dumps(tampered).encode()})
    model = BatchIRL("MlpPolicy", files["demos"], seed=0, device="cpu", **SMALL)
    try:  # the callback ends the loop after one iteration, whatever budget the header claims
        model.learn(resume_from=tmp_path / "tampered.zip", callback=lambda *_: False)
    except (ModelFileError, CheckpointMismatchError) as err:  # documented; any other type fails the test
        assert str(err)


@HOSTILE
@given(data=st.data())
def test_tampered_demonstration_header_is_refused_or_loads(files: dict[str, Any], tmp_path: Path, data: Any) -> None:
    with np.load(files["root"] / "demos.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(arrays["header"].tobytes())
    tampered = _draw_tampered(data, header, exclude=("observation_space", "action_space"))  # see the known bugs
    arrays["header"] = np.frombuffer(json.dumps(tampered).encode(), dtype=np.uint8)
    np.savez(tmp_path / "tampered.npz", **arrays)
    try:
        got = DemonstrationBuffer.load(tmp_path / "tampered.npz")
    except DemonstrationFileError as err:
        assert str(err)
        return
    want = files["demos"].flat()
    for key in ("observations", "actions", "next_observations", "terminations", "truncations"):
        np.testing.assert_array_equal(got.flat()[key], want[key])  # metadata may change, transitions may not


def _tampered_model(files: dict[str, Any], tmp_path: Path, path: tuple[Any, ...], value: Any) -> Path:
    target = tmp_path / "tampered.zip"
    rewrite_zip(
        files["root"] / "model.zip",
        target,
        {"header.json": json.dumps(_tamper(model_header(files["root"] / "model.zip"), path, value, False)).encode()},
    )
    return target


def _tampered_demos(files: dict[str, Any], tmp_path: Path, path: tuple[Any, ...], value: Any) -> Path:
    with np.load(files["root"] / "demos.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = _tamper(json.loads(arrays["header"].tobytes()), path, value, False)
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "tampered.npz", **arrays)
    return tmp_path / "tampered.npz"


@pytest.mark.parametrize(
    ("loader", "path", "value"),
    [
        ("model", ("hyperparameters", "gamma"), "0.9"),  # fixed in OfflineLearnMixin.load
        ("model", ("hyperparameters", "no_such_option"), 1),
        ("model", ("policy",), 1),
        ("model", ("action_space", "n"), 2**70),  # fixed in save_util.space_from_dict
        ("demos", ("action_space", "n"), 2**70),
        ("demos", ("observation_space", "shape", 0), float("inf")),
        ("model", ("num_timesteps",), None),  # fixed in BatchIRL._restore_state
        ("model", ("tril",), None),  # likewise: a TRIL feature map without its TRIL model
    ],
)
def test_known_loader_bugs(files: dict[str, Any], tmp_path: Path, loader: str, path: tuple[Any, ...], value: Any):
    if loader == "model":
        with pytest.raises(ModelFileError):
            load_model(_tampered_model(files, tmp_path, path, value))
    else:
        with pytest.raises(DemonstrationFileError):
            DemonstrationBuffer.load(_tampered_demos(files, tmp_path, path, value))


# ----- files that would run code if unpickled --------------------------------------------------------------
class Payload:
    """Unpickling this runs a shell command that creates ``marker``: the classic malicious-checkpoint trick."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


def _torch_blob(marker: Path) -> bytes:
    buffer = io.BytesIO()
    th.save({"weight": Payload(marker)}, buffer)
    return buffer.getvalue()


def test_payload_is_live(tmp_path: Path) -> None:
    pickle.loads(pickle.dumps(Payload(tmp_path / "control")))  # proves the payload does run when unpickled
    assert (tmp_path / "control").exists()
    th.load(io.BytesIO(_torch_blob(tmp_path / "control2")), weights_only=False)
    assert (tmp_path / "control2").exists()


@pytest.mark.parametrize("member", ["policy", "tril", "iterate_1", "feature_map", "rng", "solver"])
@pytest.mark.parametrize("encode", ["torch", "pickle"])
def test_code_in_a_pth_entry_never_runs(member: str, encode: str, files: dict[str, Any], tmp_path: Path) -> None:
    source = files["root"] / ("checkpoint.zip" if member in ("rng", "solver") else "model.zip")
    marker = tmp_path / "pwned"
    blob = _torch_blob(marker) if encode == "torch" else pickle.dumps(Payload(marker), protocol=2)
    header = model_header(source)
    header["tensor_sha256"][member] = hashlib.sha256(blob).hexdigest()  # a consistent archive, the hash matches
    target = tmp_path / "evil.zip"
    rewrite_zip(source, target, {f"{member}.pth": blob, "header.json": json.dumps(header).encode()})
    with pytest.raises(ModelFileError, match=rf"cannot load {member}\.pth"):
        read_checkpoint(target) if source.name == "checkpoint.zip" else load_model(target)
    if source.name == "checkpoint.zip":
        with pytest.raises(ModelFileError, match=rf"cannot load {member}\.pth"):
            BatchIRL("MlpPolicy", files["demos"], seed=0, device="cpu", **SMALL).learn(resume_from=target)
    assert not marker.exists()


def test_code_in_an_npz_member_never_runs(files: dict[str, Any], tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    with np.load(files["root"] / "demos.npz") as npz:
        arrays: dict[str, Any] = {k: npz[k] for k in npz.files}
    arrays["actions"] = np.array([Payload(marker)], dtype=object)  # only loadable with allow_pickle=True
    target = tmp_path / "evil.npz"
    np.savez(target, allow_pickle=True, **arrays)
    with pytest.raises(DemonstrationFileError, match="not a readable demonstration file"):
        DemonstrationBuffer.load(target)
    with pytest.raises(DemonstrationFileError):
        BatchIRL("MlpPolicy", str(target), device="cpu")
    with pytest.raises(DemonstrationFileError):
        BatchIRL.load(files["root"] / "model.zip", buffer=str(target))
    assert not marker.exists()


def test_loading_never_unpickles(files: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("a load path reached pickle")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, refuse)
    real_torch_load, real_np_load = th.load, np.load

    def torch_load(*args: Any, weights_only: bool | None = None, **kwargs: Any) -> Any:
        assert weights_only is True, "torch.load without weights_only=True"
        return real_torch_load(*args, weights_only=True, **kwargs)

    def np_load(*args: Any, allow_pickle: bool = False, **kwargs: Any) -> Any:
        assert allow_pickle is False, "np.load with allow_pickle"
        return real_np_load(*args, allow_pickle=False, **kwargs)

    monkeypatch.setattr(th, "load", torch_load)
    monkeypatch.setattr(np, "load", np_load)
    assert_same_model(load_model(files["root"] / "model.zip"), files["model"])
    assert_same_buffer(DemonstrationBuffer.load(files["root"] / "demos.npz"), files["demos"])
    assert read_checkpoint(files["root"] / "checkpoint.zip").iterations_done == 1
