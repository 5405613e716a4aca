"""Safe model files: a zip holding ``header.json`` plus one ``<name>.pth`` tensor state per entry.

Nothing read back goes through pickle: the header is JSON and tensors are loaded with ``weights_only=True``,
so opening a file, even a hostile one, never runs code from it. Every failure to read a file is a
``ModelFileError`` that names the path, the problem and the fix.
"""

import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from sb3_batchirl.version import __version__

FORMAT_NAME = "sb3_batchirl"
FORMAT_VERSION = 2  # 2: a BatchIRL file describes its feature map (header "feature_map"); 1 is still read
HEADER_MEMBER = "header.json"
# Member names become file names inside the zip, so keep them to a plain, path-free alphabet.
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_MAX_HEADER_BYTES = 16 * 2**20  # a header is small; refuse to inflate a huge (possibly hostile) one
_SUPPORTED_SPACES = "Box, Discrete"


class ModelFileError(ValueError):
    """The model file is missing, truncated, corrupted, foreign, or from a newer format version."""


def _encode_bound(value: Any) -> Any:
    # JSON has no infinity (Python's json writes a non-standard Infinity); strings work with any JSON reader.
    if isinstance(value, list):
        return [_encode_bound(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return str(value)  # "inf", "-inf" or "nan"
    return value


def _decode_bound(value: Any) -> Any:
    if isinstance(value, list):
        return [_decode_bound(v) for v in value]
    if value in ("inf", "-inf", "nan"):
        return float(value)
    if not isinstance(value, int | float):  # bool is an int, which bool-dtype boxes need
        raise TypeError(f"invalid Box bound element {value!r}")
    return value


def space_to_dict(space: spaces.Space) -> dict[str, Any]:
    """
    Describe a space as plain JSON data.

    :param space: a ``spaces.Box`` or ``spaces.Discrete``
    :return: a dict that ``space_from_dict`` turns back into an equal space
    """
    if isinstance(space, spaces.Box):
        return {
            "type": "Box",
            "low": _encode_bound(space.low.tolist()),
            "high": _encode_bound(space.high.tolist()),
            "shape": list(space.shape),
            "dtype": str(space.dtype),
        }
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start), "dtype": str(space.dtype)}
    raise ValueError(f"cannot describe {type(space).__name__} spaces; supported spaces: {_SUPPORTED_SPACES}")


def space_from_dict(d: dict[str, Any]) -> spaces.Space:
    """
    Rebuild a space described by ``space_to_dict``.

    :param d: the description
    :return: the space
    """
    kind = d.get("type") if isinstance(d, dict) else None
    try:
        if kind == "Box":
            dtype = np.dtype(d["dtype"])
            if dtype.kind not in "biuf":
                raise ValueError(f"non-numeric dtype {dtype}")
            shape = tuple(int(n) for n in d["shape"])
            low = np.asarray(_decode_bound(d["low"]), dtype=dtype)
            high = np.asarray(_decode_bound(d["high"]), dtype=dtype)
            if low.shape != shape or high.shape != shape:
                raise ValueError(f"bounds of shape {low.shape} / {high.shape} do not match shape {shape}")
            return spaces.Box(low=low, high=high, shape=shape, dtype=dtype)
        if kind == "Discrete":
            return spaces.Discrete(int(d["n"]), start=int(d["start"]), dtype=d.get("dtype", "int64"))
    except OverflowError as err:  # int() of inf, or a size numpy cannot hold (e.g. n = 2**70)
        raise ValueError(f"invalid {kind} space description {d!r}: a size or bound is out of range ({err})") from err
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"invalid {kind} space description {d!r}: {err}") from err
    raise ValueError(f"unknown space type {kind!r}; supported spaces: {_SUPPORTED_SPACES}")


def to_jsonable(obj: Any, *, key_path: str = "obj") -> Any:
    """
    Convert numpy scalars/arrays, tuples and paths to plain JSON types, recursively.

    :param obj: the value to convert
    :param key_path: where ``obj`` sits, used in error messages
    :return: an equal value made of dict, list, str, int, float, bool and None
    :raises TypeError: naming the key path of the first value with no JSON form (a class, function, ...)
    """
    # numpy first: np.float64 and np.str_ subclass float and str, but tolist() gives the plain values.
    if isinstance(obj, np.generic | np.ndarray):
        return to_jsonable(obj.tolist(), key_path=key_path)
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, list | tuple):
        return [to_jsonable(v, key_path=f"{key_path}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            # json.dumps would silently turn an int key into a string, so the value would not round trip.
            if not isinstance(key, str):
                raise TypeError(f"{key_path} has a non-string key {key!r}; JSON headers need string keys")
            out[str(key)] = to_jsonable(value, key_path=f"{key_path}[{key!r}]")
        return out
    raise TypeError(f"{key_path} is a {type(obj).__name__} ({obj!r:.80}), which has no JSON form")


def _check_tensor_state(obj: Any, key_path: str) -> None:
    # Only what torch.load(weights_only=True) accepts, so a file we write is always one we can read.
    if obj is None or type(obj) in (torch.Tensor, torch.nn.Parameter, torch.dtype, torch.device, bool, int, float, str):
        return
    if type(obj) in (list, tuple, torch.Size):
        for i, value in enumerate(obj):
            _check_tensor_state(value, f"{key_path}[{i}]")
        return
    if type(obj) in (dict, OrderedDict):
        for key, value in obj.items():
            if type(key) not in (str, int, float, bool):
                raise TypeError(f"{key_path} has a key of type {type(key).__name__}; use str or int keys")
            _check_tensor_state(value, f"{key_path}[{key!r}]")
        return
    hint = "; convert it with torch.as_tensor" if isinstance(obj, np.ndarray | np.generic) else ""
    raise TypeError(f"{key_path} is a {type(obj).__name__}, which cannot be stored as tensor state{hint}")


def save_archive(path: str | os.PathLike[str], header: dict[str, Any], tensors: dict[str, dict[str, Any]]) -> None:
    """
    Write a model file atomically: readers see the old file or the complete new one, never a partial one.

    :param path: where to write; ".zip" is appended when it has no suffix, and missing folders are created
    :param header: JSON-able metadata (see ``to_jsonable``); callers set ``kind``. The keys format,
        format_version, package_version and tensor_sha256 are ours and overwritten, so a loaded header saves again
    :param tensors: member name -> state dict (or nested dict/list of tensors and numbers)
    """
    path = Path(path)
    path = Path(f"{path}.zip") if path.suffix == "" else path  # as SB3 does
    blobs: dict[str, bytes] = {}
    for name, state in tensors.items():
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise ValueError(f"invalid tensor entry name {name!r}: use letters, digits, '_', '.', '-'")
        _check_tensor_state(state, f"tensors[{name!r}]")
        buffer = io.BytesIO()
        torch.save(state, buffer)
        blobs[name] = buffer.getvalue()
    full_header = to_jsonable(dict(header), key_path="header")
    full_header.update(
        format=FORMAT_NAME,
        format_version=FORMAT_VERSION,
        package_version=__version__,
        tensor_sha256={name: hashlib.sha256(blob).hexdigest() for name, blob in blobs.items()},
    )
    header_bytes = json.dumps(full_header, indent=2).encode("utf-8")

    path.parent.mkdir(parents=True, exist_ok=True)
    # The temp file must be in the target folder: os.replace is only atomic within one file system.
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as file:
            with zipfile.ZipFile(file, "w", compression=zipfile.ZIP_DEFLATED) as archive:
                archive.writestr(HEADER_MEMBER, header_bytes)
                for name, blob in blobs.items():
                    archive.writestr(f"{name}.pth", blob)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(tmp_name, 0o644)  # mkstemp makes owner-only files; model files are meant to be shared
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def _read_member(archive: zipfile.ZipFile, member: str, path: Path, limit: int | None = None) -> bytes:
    try:
        info = archive.getinfo(member)
        if limit is not None and info.file_size > limit:
            raise ValueError(f"{member} claims {info.file_size} bytes, more than the {limit} allowed")
        return archive.read(info)
    except KeyError as err:
        raise ModelFileError(
            f"{path}: member {member} is missing; the file is incomplete or corrupted, save it again"
        ) from err
    except Exception as err:  # zipfile surfaces damage as many types (BadZipFile, zlib.error, EOFError, ...)
        raise ModelFileError(
            f"{path}: {member} is truncated or corrupted ({type(err).__name__}: {err}); save it again"
        ) from err


def _read_header(archive: zipfile.ZipFile, path: Path) -> dict[str, Any]:
    if HEADER_MEMBER not in archive.namelist():
        raise ModelFileError(
            f"{path}: foreign file (a zip without {HEADER_MEMBER}); not an sb3_batchirl model, or a damaged one"
        )
    try:
        header = json.loads(_read_member(archive, HEADER_MEMBER, path, _MAX_HEADER_BYTES).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{path}: {HEADER_MEMBER} is corrupted ({err}); save the model again") from err
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise ModelFileError(f"{path}: foreign file (format is not {FORMAT_NAME!r}); it is not an sb3_batchirl model")
    version = header.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ModelFileError(f"{path}: corrupted header (format_version {version!r}); save the model again")
    if version > FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: written by a newer sb3_batchirl (format v{version}, this is {__version__} reading up to "
            f"v{FORMAT_VERSION}); upgrade the package"
        )
    hashes = header.get("tensor_sha256")
    # JSON object keys are always strings; the name check stops "../x" style member names.
    if not isinstance(hashes, dict) or not all(_NAME_RE.match(k) and isinstance(v, str) for k, v in hashes.items()):
        raise ModelFileError(f"{path}: corrupted header (bad tensor_sha256 table); save the model again")
    return header


def load_archive(
    path: str | os.PathLike[str], device: torch.device | str = "cpu", expected_kind: str | None = None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    Read and validate a model file written by ``save_archive``; never runs code from the file.

    :param path: the file; "<path>.zip" is tried when ``path`` itself does not exist
    :param device: where to put the loaded tensors
    :param expected_kind: if given, the header's ``kind`` must equal it
    :return: (header, tensors) with tensors mapping each entry name to its loaded state
    :raises ModelFileError: the file is missing, truncated, corrupted, foreign, of the wrong kind, or too new
    """
    path = Path(path)
    if not path.exists() and Path(f"{path}.zip").exists():
        path = Path(f"{path}.zip")
    if not path.is_file():
        raise ModelFileError(
            f"{path}: no such model file (or not a regular file); check the path (saving adds .zip if no suffix)"
        )
    try:
        file = path.open("rb")
    except OSError as err:
        raise ModelFileError(f"{path}: cannot be opened ({err}); check its permissions") from err
    with file:
        try:
            archive = zipfile.ZipFile(file)
        except Exception as err:  # BadZipFile, or odder types (OSError, ValueError) from a mangled directory
            raise ModelFileError(f"{path}: not a zip file, or truncated or corrupted ({err}); save it again") from err
        with archive:
            return _load_members(archive, path, device, expected_kind)


def _load_members(
    archive: zipfile.ZipFile, path: Path, device: torch.device | str, expected_kind: str | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Validate the header, then check and load each tensor member (the file is open and a zip)."""
    header = _read_header(archive, path)
    if expected_kind is not None and header.get("kind") != expected_kind:
        raise ModelFileError(
            f"{path}: holds a {header.get('kind')!r} model, not {expected_kind!r}; load it with that class"
        )
    tensors = {}
    for name, expected_hash in header["tensor_sha256"].items():
        blob = _read_member(archive, f"{name}.pth", path)
        if hashlib.sha256(blob).hexdigest() != expected_hash:
            raise ModelFileError(f"{path}: {name}.pth is corrupted (sha256 mismatch); save the model again")
        try:
            tensors[name] = torch.load(io.BytesIO(blob), map_location=device, weights_only=True)
        except Exception as err:  # includes the UnpicklingError raised for disallowed (code-running) globals
            raise ModelFileError(
                f"{path}: cannot load {name}.pth onto {device} ({type(err).__name__}: {err}); if the device is "
                "unavailable pass device='cpu', otherwise the file is unsafe or damaged"
            ) from err
    return header, tensors
