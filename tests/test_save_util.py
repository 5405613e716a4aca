"""Tests for the safe model-file format: spaces, JSON headers, archive round trips and hostile or damaged files."""

import hashlib
import io
import json
import os
import pickle
import shlex
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium import spaces

from sb3_batchirl.common.save_util import (
    FORMAT_VERSION,
    ModelFileError,
    load_archive,
    save_archive,
    space_from_dict,
    space_to_dict,
    to_jsonable,
)
from sb3_batchirl.version import __version__

HEADER = {"kind": "OfflineDDQN", "gamma": 0.99, "net_arch": [64, 64], "space": {"type": "Discrete", "n": 2}}


def _sample_tensors() -> dict[str, Any]:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.randn(5, 4)).pow(2).sum().backward()
    optimizer.step()
    extra = {
        "weights": torch.randn(3, 3, dtype=torch.float64),
        "counts": torch.arange(6, dtype=torch.int64).reshape(2, 3),
        "mask": torch.tensor([True, False]),
        "nested": {"scale": 2.5, "steps": 7, "history": [torch.ones(2), 3]},
    }
    return {"policy": net.state_dict(), "optimizer": optimizer.state_dict(), "extra": extra}


def _assert_same(a: Any, b: Any) -> None:
    """Equal to the bit: same tensor dtypes and values, same containers and numbers."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b)
        for key in a:
            _assert_same(a[key], b[key])
    elif isinstance(a, list | tuple):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


def _rewrite(src: Path, dst: Path, replace: dict[str, bytes] | None = None, header: dict | None = None) -> None:
    """Copy a valid archive into a consistent zip with some members swapped (zip CRCs are recomputed)."""
    with zipfile.ZipFile(src) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    members.update(replace or {})
    if header is not None:
        members["header.json"] = json.dumps(header).encode()
    with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def _member_data_span(path: Path, member: str) -> tuple[int, int]:
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(member)
    raw = path.read_bytes()
    # Local file header: 30 fixed bytes, then the name and extra field; lengths sit at offsets 26 and 28.
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len
    return start, start + info.compress_size


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, dict[str, Any]]:
    tensors = _sample_tensors()
    save_archive(tmp_path / "model", HEADER, tensors)
    return tmp_path / "model.zip", tensors


@pytest.mark.parametrize(
    "space",
    [
        spaces.Box(low=-np.inf, high=np.inf, shape=(3,), dtype=np.float32),
        spaces.Box(low=np.array([-1.0, -np.inf]), high=np.array([np.inf, 2.5]), dtype=np.float64),
        spaces.Box(low=np.float32(-0.1), high=np.float32(0.7), shape=(2, 2), dtype=np.float32),
        spaces.Box(low=0, high=255, shape=(4, 4, 3), dtype=np.uint8),
        spaces.Box(low=-1.0, high=1.0, shape=(), dtype=np.float32),
    ],
)
def test_box_round_trip(space: spaces.Box) -> None:
    d = space_to_dict(space)
    restored = space_from_dict(json.loads(json.dumps(d, allow_nan=False)))  # strict JSON, no Infinity
    assert restored == space
    assert restored.dtype == space.dtype
    assert np.array_equal(restored.low, space.low) and np.array_equal(restored.high, space.high)


@pytest.mark.parametrize("space", [spaces.Discrete(5), spaces.Discrete(3, start=-2), spaces.Discrete(7, start=4)])
def test_discrete_round_trip(space: spaces.Discrete) -> None:
    restored = space_from_dict(json.loads(json.dumps(space_to_dict(space))))
    assert restored == space and restored.start == space.start


def test_unsupported_spaces_are_rejected() -> None:
    with pytest.raises(ValueError, match="Box, Discrete"):
        space_to_dict(spaces.MultiDiscrete([2, 3]))
    with pytest.raises(ValueError, match="Box, Discrete"):
        space_from_dict({"type": "Dict"})
    with pytest.raises(ValueError, match="do not match"):
        space_from_dict({"type": "Box", "low": [0.0], "high": [1.0, 2.0], "shape": [2], "dtype": "float32"})


def test_to_jsonable_converts_numpy_tuples_and_paths() -> None:
    value = {
        "f": np.float32(1.5),
        "i": np.int64(3),
        "b": np.bool_(True),
        "a": np.array([[1, 2], [3, 4]], dtype=np.int32),
        "t": (1, Path("runs") / "x", np.float64(0.25)),
        "n": None,
    }
    out = to_jsonable(value)
    assert out == {"f": 1.5, "i": 3, "b": True, "a": [[1, 2], [3, 4]], "t": [1, "runs/x", 0.25], "n": None}
    assert type(out["f"]) is float and type(out["i"]) is int and type(out["b"]) is bool
    assert json.loads(json.dumps(out)) == out


def test_to_jsonable_names_the_key_path_of_rejected_values() -> None:
    with pytest.raises(TypeError, match=r"obj\['policy_kwargs'\]\['layers'\]\[1\].*function"):
        to_jsonable({"policy_kwargs": {"layers": [64, lambda x: x]}})
    with pytest.raises(TypeError, match=r"obj\['cls'\] is a type"):
        to_jsonable({"cls": torch.nn.ReLU})
    with pytest.raises(TypeError, match="non-string key"):
        to_jsonable({1: "a"})


def test_archive_round_trip_is_bit_exact(saved: tuple[Path, dict[str, Any]]) -> None:
    path, tensors = saved
    assert path.is_file() and sorted(p.name for p in path.parent.iterdir()) == ["model.zip"]  # no temp files left
    with zipfile.ZipFile(path) as archive:
        assert sorted(archive.namelist()) == ["extra.pth", "header.json", "optimizer.pth", "policy.pth"]
        assert all(info.compress_type == zipfile.ZIP_DEFLATED for info in archive.infolist())
    header, loaded = load_archive(path.with_suffix(""), device=torch.device("cpu"), expected_kind="OfflineDDQN")
    assert {k: header[k] for k in HEADER} == HEADER
    assert header["format"] == "sb3_batchirl" and header["format_version"] == FORMAT_VERSION == 2
    assert header["package_version"] == __version__ and sorted(header["tensor_sha256"]) == sorted(tensors)
    _assert_same(tensors, loaded)
    # A loaded header can be saved again (the format keys are ours and get rewritten), over the old file.
    save_archive(path, header, loaded)
    _assert_same(tensors, load_archive(path)[1])


def test_save_rejects_what_it_could_not_read_back(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match=r"tensors\['x'\]\['a'\].*torch.as_tensor"):
        save_archive(tmp_path / "m", {}, {"x": {"a": np.zeros(2)}})
    with pytest.raises(ValueError, match="invalid tensor entry name"):
        save_archive(tmp_path / "m", {}, {"../evil": {}})
    with pytest.raises(TypeError, match=r"header\['fn'\]"):
        save_archive(tmp_path / "m", {"fn": print}, {})
    assert list(tmp_path.iterdir()) == []


def test_missing_file_and_non_zip(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="no such model file"):
        load_archive(tmp_path / "absent.zip")
    with pytest.raises(ModelFileError, match="no such model file"):
        load_archive(tmp_path)
    text = tmp_path / "notes.zip"
    text.write_text("just some text, not a zip\n")
    with pytest.raises(ModelFileError, match="not a zip file"):
        load_archive(text)


def test_truncated_file(saved: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    path, _ = saved
    raw = path.read_bytes()
    for keep in (0, 1, 30, len(raw) // 3, len(raw) // 2, len(raw) - 22, len(raw) - 1):
        cut = tmp_path / f"cut_{keep}.zip"
        cut.write_bytes(raw[:keep])
        with pytest.raises(ModelFileError, match="truncated or corrupted") as info:
            load_archive(cut)
        assert str(cut) in str(info.value)


def test_bit_flip_inside_tensor_member(saved: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    path, _ = saved
    start, end = _member_data_span(path, "policy.pth")
    # Not the very last byte: its high bits can be deflate padding that no decoder reads.
    for pos in (start, start + (end - start) // 3, (start + end) // 2, end - 8):
        raw = bytearray(path.read_bytes())
        raw[pos] ^= 0x10
        flipped = tmp_path / f"flip_{pos}.zip"
        flipped.write_bytes(bytes(raw))
        with pytest.raises(ModelFileError, match="corrupted"):
            load_archive(flipped)


def test_bit_flip_anywhere_gives_model_file_error_or_the_same_data(
    saved: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    path, tensors = saved
    raw = path.read_bytes()
    positions = sorted({*range(0, len(raw), max(1, len(raw) // 150)), *range(len(raw) - 40, len(raw))})
    errors = 0
    for pos in positions:
        damaged = bytearray(raw)
        damaged[pos] ^= 0xFF
        flipped = tmp_path / "flipped.zip"
        flipped.write_bytes(bytes(damaged))
        try:
            _, loaded = load_archive(flipped)
        except ModelFileError:  # any other exception type fails the test
            errors += 1
            continue
        _assert_same(tensors, loaded)  # a flip in bytes nobody reads (e.g. a timestamp) must not change data
    assert errors > len(positions) // 2


def test_consistent_zip_with_altered_tensor_fails_the_sha256_check(saved: tuple[Path, dict[str, Any]]) -> None:
    path, _ = saved
    buffer = io.BytesIO()
    torch.save({"weight": torch.zeros(2)}, buffer)  # a perfectly loadable, but different, state
    _rewrite(path, path, replace={"policy.pth": buffer.getvalue()})
    with pytest.raises(ModelFileError, match=r"policy\.pth is corrupted \(sha256 mismatch\)"):
        load_archive(path)


@pytest.mark.parametrize(
    ("members", "message"),
    [
        ({"data": b"{}", "policy.pth": b"x"}, "foreign file"),  # shaped like an SB3 zip
        ({"header.json": json.dumps({"format": "stable_baselines3", "format_version": 1}).encode()}, "foreign"),
        ({"header.json": b"[1, 2, 3]"}, "foreign file"),
        ({"header.json": b"{not json"}, "header.json is corrupted"),
        ({"header.json": b"\xff\xfe\x00"}, "header.json is corrupted"),
    ],
)
def test_foreign_zip(tmp_path: Path, members: dict[str, bytes], message: str) -> None:
    path = tmp_path / "foreign.zip"
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    with pytest.raises(ModelFileError, match=message):
        load_archive(path)


def test_newer_format_version(saved: tuple[Path, dict[str, Any]]) -> None:
    path, _ = saved
    header, _ = load_archive(path)
    _rewrite(path, path, header={**header, "format_version": FORMAT_VERSION + 1})
    newer = rf"newer sb3_batchirl \(format v{FORMAT_VERSION + 1}.*upgrade the package"
    with pytest.raises(ModelFileError, match=newer):
        load_archive(path)


def test_wrong_expected_kind(saved: tuple[Path, dict[str, Any]]) -> None:
    path, _ = saved
    with pytest.raises(ModelFileError, match="'OfflineDDQN' model, not 'BatchIRL'"):
        load_archive(path, expected_kind="BatchIRL")


class _SystemPayload:
    """Unpickling this runs a shell command, the classic malicious-checkpoint trick."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


class _ExecPayload(_SystemPayload):
    def __reduce__(self) -> tuple[Any, ...]:
        return exec, (f"open({str(self.marker)!r}, 'w').close()",)


def _torch_bytes(obj: Any) -> bytes:
    buffer = io.BytesIO()
    torch.save({"weight": obj}, buffer)
    return buffer.getvalue()


@pytest.mark.parametrize("payload_cls", [_SystemPayload, _ExecPayload])
@pytest.mark.parametrize("encode", [_torch_bytes, lambda obj: pickle.dumps(obj, protocol=2)], ids=["torch", "pickle"])
def test_malicious_pth_never_runs(saved: tuple[Path, dict[str, Any]], tmp_path: Path, payload_cls, encode) -> None:
    path, _ = saved
    # Prove the payload is live: plain unpickling does create a (separate) marker.
    control = tmp_path / "control_marker"
    pickle.loads(pickle.dumps(payload_cls(control)))
    assert control.exists()

    marker = tmp_path / "pwned_marker"
    blob = encode(payload_cls(marker))
    header, _ = load_archive(path)
    header["tensor_sha256"]["policy"] = hashlib.sha256(blob).hexdigest()  # otherwise a valid, consistent archive
    _rewrite(path, path, replace={"policy.pth": blob}, header=header)
    with pytest.raises(ModelFileError, match=r"cannot load policy\.pth"):
        load_archive(path)
    assert not marker.exists()
