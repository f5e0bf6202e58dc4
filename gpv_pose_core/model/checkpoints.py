"""Saving and loading GPV-Pose weights.

Two formats are read, told apart by their first bytes (not by the file name):

- ours: safetensors (``.safetensors``) with string metadata: ``format`` =
  ``"gpv-pose-checkpoint"``, ``format_version``, ``categories`` (JSON list of ``{"id", "name"}``),
  ``mean_sizes_m`` (JSON ``(6, 3)`` metres), ``dtype`` (``"float32"`` or ``"float16"``) and every
  caller key (e.g. ``trained_on``, anything free-form) JSON-encoded. Tensors are the
  ``state_dict`` of :class:`gpv_pose_core.model.network.GPVNet` (keys ``posenet.*``), stored in
  fp32 or,
  with ``half=True``, floating tensors in fp16 (loaded back as fp32);
- the authors' PyTorch ``.pth`` state dicts (a zip or legacy pickle of ``{"posenet.*": tensor}``,
  possibly wrapped as ``{"state_dict": ...}`` and/or with a ``module.`` prefix from
  DataParallel), read with ``torch.load(..., weights_only=True)`` only: no code in a file runs.

Every problem with a file (missing, empty, truncated, corrupt, foreign keys, wrong shapes,
non-finite values, a newer format) raises :class:`CheckpointError` naming the file, what is
wrong and what to do.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import secrets
import struct
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from gpv_pose_core.categories import CATEGORIES, mean_sizes_m

if TYPE_CHECKING:
    from torch import nn

    from gpv_pose_core.model.network import GPVNet

__all__ = [
    "CheckpointError",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "RESERVED_METADATA_KEYS",
    "DEFAULT_CHECKPOINT_NAME",
    "save_checkpoint",
    "load_state_dict",
    "load_network",
    "read_metadata",
    "head_width_of",
    "temporary_beside",
    "default_checkpoint_path",
    "PACKAGED_MODELS",
    "packaged_model_path",
    "packaged_name",
    "resolve_checkpoint",
]

FORMAT_NAME = "gpv-pose-checkpoint"
FORMAT_VERSION = 1
DEFAULT_CHECKPOINT_NAME = "gpv_pose_default.safetensors"
#: The packaged models by name: ``default`` (1028 points, the design) and ``fast`` (256 points,
#: for CPUs that cannot hold the frame rate at 1028). Files in ``gpv_pose_core/model/weights/``.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
PACKAGED_MODELS: dict[str, str] = {
    "default": DEFAULT_CHECKPOINT_NAME,
    "fast": "gpv_pose_fast.safetensors",
}
#: Metadata keys ``save_checkpoint`` writes itself; a caller's metadata may not set them.
RESERVED_METADATA_KEYS = ("format", "format_version", "categories", "mean_sizes_m", "dtype")
_WRAPPER_KEYS = ("state_dict", "model_state_dict", "model")
_MAX_LISTED = 5
_HINT = (
    "pass a checkpoint written by gpv_pose_core.model.checkpoints.save_checkpoint "
    "(gpv-pose train) "
    "or one of the authors' GPV-Pose .pth state dicts"
)


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read or does not hold GPV-Pose weights."""


def packaged_model_path(name: str = "default") -> Path:
    """Where the packaged model ``name`` (a key of :data:`PACKAGED_MODELS`) lives; may not exist.

    Raises:
        CheckpointError: an unknown name.
    """
    if name not in PACKAGED_MODELS:
        raise CheckpointError(
            f"no packaged model is called {name!r}; the names are "
            f"{', '.join(PACKAGED_MODELS)} (or pass a checkpoint file path)"
        )
    return WEIGHTS_DIR / PACKAGED_MODELS[name]


def default_checkpoint_path() -> Path:
    """Where the packaged ``default`` model lives (``model/weights/``); may not exist."""
    return packaged_model_path("default")


def packaged_name(spec: str | os.PathLike[str] | None) -> str | None:
    """The packaged model that ``spec`` names (``"default"`` for None or ""), or None when
    ``spec`` is a file path (a ``Path`` is always a file; a string only when it is not a name
    of :data:`PACKAGED_MODELS`)."""
    if spec is None or spec == "":
        return "default"
    if isinstance(spec, str) and spec in PACKAGED_MODELS:
        return spec
    return None


def resolve_checkpoint(spec: str | os.PathLike[str] | None) -> Path:
    """The checkpoint file that ``spec`` names.

    Args:
        spec: None or "" (the packaged ``default`` model), a name of :data:`PACKAGED_MODELS`
            given as a string (``"fast"``), or a file path (a name that is also a file in the
            working folder is still the packaged model: write ``./fast`` for the file).

    Returns:
        The path; a packaged model's file exists, a given path is returned as given (loading
        says whether it can be read).

    Raises:
        CheckpointError: a packaged model that this install does not hold.
    """
    name = packaged_name(spec)
    if spec is None or name is not None:
        name = name or "default"
        path = packaged_model_path(name)
        if not path.is_file():
            raise CheckpointError(
                f"the packaged model {name!r} is not in this install (looked for {path}); "
                "pass a checkpoint path: one written by `gpv-pose train` or the authors' "
                "GPV-Pose .pth"
            )
        return path
    return Path(spec)


def _listed(items: list[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED])
    more = len(items) - _MAX_LISTED
    return shown + (f" and {more} more" if more > 0 else "")


def _json_value(key: str, value: Any) -> str:
    try:
        return json.dumps(value)
    except (TypeError, ValueError) as err:
        raise CheckpointError(
            f"checkpoint metadata {key!r} is not JSON-serialisable ({err}): pass str, numbers, "
            "lists or dicts"
        ) from None


_FP16_MAX = float(torch.finfo(torch.float16).max)


def save_checkpoint(
    path: str | os.PathLike[str],
    network: nn.Module,
    metadata: Mapping[str, Any] | None = None,
    half: bool = False,
) -> Path:
    """Write ``network.state_dict()`` as a safetensors checkpoint with metadata.

    Args:
        path: output file (conventionally ``*.safetensors``); parent folders are created and
            the file is written atomically (temporary file + rename).
        network: a ``GPVNet`` (or any module with the same state dict).
        metadata: free-form JSON-serialisable values, e.g. ``{"trained_on": "CAMERA25 train",
            "epochs": 150}``; the reserved keys ``format``, ``format_version``, ``categories``,
            ``mean_sizes_m`` and ``dtype`` are written by this function.
        half: store floating tensors as fp16 (about half the size; a tensor with values beyond
            fp16's range stays fp32); they load back as fp32.

    Returns:
        The path written.
    """
    from safetensors.torch import save_file

    path = Path(path)
    meta: dict[str, str] = {}
    for key, value in (metadata or {}).items():
        if key in RESERVED_METADATA_KEYS:
            raise CheckpointError(
                f"checkpoint metadata key {key!r} is reserved "
                f"({', '.join(RESERVED_METADATA_KEYS)}); choose another name"
            )
        meta[str(key)] = _json_value(str(key), value)
    meta["format"] = FORMAT_NAME
    meta["format_version"] = str(FORMAT_VERSION)
    meta["categories"] = json.dumps([{"id": c.id, "name": c.name} for c in CATEGORIES])
    meta["mean_sizes_m"] = json.dumps(mean_sizes_m().astype(float).round(6).tolist())
    meta["dtype"] = "float16" if half else "float32"

    tensors: dict[str, Tensor] = {}
    for key, value in network.state_dict().items():
        tensor = value.detach().to("cpu")
        if tensor.is_floating_point():
            # fp16 only where every value fits it (BatchNorm running variances can exceed
            # 65504 and would become inf); such tensors stay fp32.
            fits = tensor.numel() == 0 or bool(tensor.abs().max() <= _FP16_MAX)
            tensor = tensor.to(torch.float16 if half and fits else torch.float32)
        tensors[key] = tensor.contiguous().clone()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = temporary_beside(path)
    mode = os.fstat(fd).st_mode & 0o777  # 0666 less the umask
    os.close(fd)
    try:
        save_file(tensors, tmp_name, metadata=meta)
        os.chmod(tmp_name, mode)  # safetensors writes its file with mode 0600
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def _check_file(path: Path) -> bytes:
    """First bytes of an existing, non-empty regular file."""
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist: check the path; {_HINT}")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is not a regular file (a directory?)")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(
            f"checkpoint {path} is empty (0 bytes): the download or copy did not finish; "
            "fetch it again"
        )
    with path.open("rb") as handle:
        return handle.read(16)


def _safetensors_header(path: Path) -> dict[str, Any] | None:
    """Parsed safetensors header, or None if the file does not start like one."""
    size = path.stat().st_size
    with path.open("rb") as handle:
        head = handle.read(8)
        if len(head) < 8:
            return None
        (header_len,) = struct.unpack("<Q", head)
        first = handle.read(1)
        if first != b"{":
            return None
        if header_len > size - 8:
            raise CheckpointError(
                f"checkpoint {path} is truncated: its safetensors header needs {header_len} bytes "
                f"but the file has only {size} bytes; copy or download it again"
            )
        raw = first + handle.read(header_len - 1)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(
            f"checkpoint {path} is corrupt: its safetensors header is not valid JSON ({err})"
        ) from None
    if not isinstance(header, dict):
        raise CheckpointError(f"checkpoint {path} is corrupt: its safetensors header is no dict")
    data_len = size - 8 - header_len
    ends = [
        entry["data_offsets"][1]
        for key, entry in header.items()
        if key != "__metadata__" and isinstance(entry, dict) and "data_offsets" in entry
    ]
    if ends and max(ends) > data_len:
        raise CheckpointError(
            f"checkpoint {path} is truncated: its tensors need {max(ends)} bytes of data but only "
            f"{data_len} are there; copy or download it again"
        )
    return header


def _kind(path: Path) -> str:
    head = _check_file(path)
    if head.startswith(b"PK\x03\x04"):
        return "torch"
    # safetensors first: its first byte is the low byte of the header length, which is 0x80
    # (a pickle's first byte) whenever that length is 128 modulo 256.
    try:
        if _safetensors_header(path) is not None:
            return "safetensors"
    except CheckpointError:
        if head[:1] != b"\x80":
            raise
    if head[:1] == b"\x80":
        return "torch"
    raise CheckpointError(
        f"checkpoint {path} is neither a safetensors file nor a PyTorch .pth file (unknown first "
        f"bytes {head[:8]!r}); {_HINT}"
    )


def _decode_metadata(path: Path, raw: Mapping[str, str]) -> dict[str, Any]:
    decoded: dict[str, Any] = {}
    for key, value in raw.items():
        if key in ("format", "dtype"):
            decoded[key] = value
            continue
        try:
            decoded[key] = json.loads(value)
        except json.JSONDecodeError:
            decoded[key] = value
    if decoded.get("format") != FORMAT_NAME:
        raise CheckpointError(
            f"checkpoint {path} is a safetensors file but not a gpv-pose checkpoint (metadata "
            f"format={decoded.get('format')!r}); {_HINT}"
        )
    version = decoded.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise CheckpointError(f"checkpoint {path} has a bad format_version {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {version}, newer than this gpv-pose reads "
            f"({FORMAT_VERSION}): upgrade gpv-pose"
        )
    return decoded


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata of a checkpoint, without loading its tensors.

    Ours: the decoded metadata (``format``, ``format_version``, ``categories``,
    ``mean_sizes_m``, ``dtype`` and the caller's keys). An authors' ``.pth``:
    ``{"format": "pytorch-state-dict"}`` (such files carry no metadata).
    """
    path = Path(path)
    if _kind(path) == "torch":
        return {"format": "pytorch-state-dict"}
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as handle:
            raw = handle.metadata() or {}
    except Exception as err:  # noqa: BLE001 - the library raises several types
        raise CheckpointError(f"checkpoint {path} is corrupt: cannot read it ({err})") from None
    return _decode_metadata(path, raw)


def _read_safetensors(path: Path) -> dict[str, Tensor]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as handle:
            _decode_metadata(path, handle.metadata() or {})
            return {key: handle.get_tensor(key) for key in handle.keys()}  # noqa: SIM118
    except CheckpointError:
        raise
    except Exception as err:  # noqa: BLE001 - the library raises several types
        raise CheckpointError(
            f"checkpoint {path} is corrupt: cannot read its tensors ({err}); copy or download "
            "it again"
        ) from None


def _refusal_reason(err: Exception) -> str:
    """The informative line of torch's weights_only refusal (it names the offending global)."""
    lines = [re.sub(r"\x1b\[[0-9;]*m", "", line).strip() for line in str(err).splitlines()]
    lines = [line for line in lines if line]
    for line in lines:
        if "Unsupported" in line or "GLOBAL" in line:
            return line
    return lines[0] if lines else type(err).__name__


def _read_torch(path: Path) -> dict[str, Tensor]:
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"checkpoint {path} holds more than tensors and plain containers, so it was not "
            f"loaded (torch.load weights_only=True refused it: {_refusal_reason(err)}); "
            "re-save just the state dict: torch.save(model.state_dict(), path)"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as err:
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated: torch.load failed ({err}); copy or "
            "download it again"
        ) from None
    for _ in range(2):
        if isinstance(obj, Mapping):
            inner = next(
                (obj[k] for k in _WRAPPER_KEYS if k in obj and isinstance(obj[k], Mapping)), None
            )
            if inner is not None:
                obj = inner
    if not isinstance(obj, Mapping):
        raise CheckpointError(
            f"checkpoint {path} holds a {type(obj).__name__}, not a state dict; {_HINT}"
        )
    not_tensors = [str(k) for k, v in obj.items() if not isinstance(v, Tensor)]
    if not_tensors:
        raise CheckpointError(
            f"checkpoint {path} is not a plain state dict: entries {_listed(not_tensors)} are not "
            f"tensors; {_HINT}"
        )
    state = {str(k): v for k, v in obj.items()}
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}
    return state


def _validate(path: Path, state: dict[str, Tensor], reference: Mapping[str, Tensor]) -> None:
    expected = set(reference)
    present = set(state)
    if not present & expected:
        sample = _listed(sorted(present)) if present else "none"
        raise CheckpointError(
            f"checkpoint {path} is not a GPV-Pose model: none of its {len(present)} keys "
            f"(e.g. {sample}) is a GPVNet key (posenet.*); {_HINT}"
        )
    missing = sorted(expected - present)
    unexpected = sorted(present - expected)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys ({_listed(missing)})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys ({_listed(unexpected)})")
        raise CheckpointError(
            f"checkpoint {path} does not match GPVNet: {' and '.join(parts)}; it is from another "
            f"version or model; {_HINT}"
        )
    wrong = [
        f"{k} is {tuple(state[k].shape)}, expected {tuple(reference[k].shape)}"
        for k in sorted(expected)
        if tuple(state[k].shape) != tuple(reference[k].shape)
    ]
    if wrong:
        raise CheckpointError(
            f"checkpoint {path} has {len(wrong)} tensors of the wrong shape: {_listed(wrong)}; "
            f"it is from a different network configuration; {_HINT}"
        )
    kinds = [
        f"{k} is {state[k].dtype}, expected {reference[k].dtype}"
        for k in sorted(expected)
        if state[k].is_floating_point() != reference[k].is_floating_point()
    ]
    if kinds:
        raise CheckpointError(f"checkpoint {path} has tensors of the wrong type: {_listed(kinds)}")
    bad = [
        k
        for k in sorted(expected)
        if state[k].is_floating_point() and not bool(torch.isfinite(state[k]).all())
    ]
    if bad:
        raise CheckpointError(
            f"checkpoint {path} has non-finite (NaN or inf) values in {len(bad)} tensors "
            f"({_listed(bad)}): the training diverged or the file is damaged; use an earlier or "
            "another checkpoint"
        )


def load_state_dict(
    path: str | os.PathLike[str], reference: Mapping[str, Tensor]
) -> dict[str, Tensor]:
    """Read and validate a checkpoint against a reference state dict.

    Args:
        path: ours (safetensors) or the authors' ``.pth``.
        reference: the state dict it must match (keys, shapes, floating vs integer), e.g.
            ``GPVNet().state_dict()``.

    Returns:
        ``{key: tensor}`` on the CPU, floating tensors in the reference's dtype (fp16 -> fp32).

    Raises:
        CheckpointError: for every unreadable or mismatching file.
    """
    path = Path(path)
    return _checked(path, _read_state(path), reference)


def _read_state(path: Path) -> dict[str, Tensor]:
    return _read_torch(path) if _kind(path) == "torch" else _read_safetensors(path)


def _checked(
    path: Path, state: dict[str, Tensor], reference: Mapping[str, Tensor]
) -> dict[str, Tensor]:
    _validate(path, state, reference)
    return {k: v.to(reference[k].dtype) for k, v in state.items()}


def head_width_of(state: Mapping[str, Tensor], path: str | os.PathLike[str] = "state dict") -> int:
    """The pose heads' hidden width a ``GPVNet`` state dict was saved with (the authors' 1024
    unless the heads were pruned, ``gpv_pose_core.model.pruning``); ``path`` names it in errors.

    Raises:
        CheckpointError: the three heads differ, or a width is not a multiple of 32.
    """
    from gpv_pose_core.model.network import HEAD_WIDTH, HEAD_WIDTH_STEP

    widths = {
        head: int(state[key].shape[0])
        for head in ("rot_green", "rot_red", "ts")
        if (key := f"posenet.{head}.conv1.weight") in state and state[key].dim() >= 1
    }
    if not widths:
        return HEAD_WIDTH  # _validate names the missing keys
    if len(set(widths.values())) > 1 or any(
            w < HEAD_WIDTH_STEP or w % HEAD_WIDTH_STEP for w in widths.values()):
        listed = ", ".join(f"{head} {width}" for head, width in widths.items())
        raise CheckpointError(
            f"checkpoint {path} has pose heads of unusable hidden widths ({listed}): the three "
            f"must be equal and a multiple of {HEAD_WIDTH_STEP}; {_HINT}"
        )
    return next(iter(widths.values()))


def checkpoint_head_width(path: str | os.PathLike[str]) -> int:
    """The pose heads' hidden width of the network a checkpoint file holds, read without
    building a network (so without drawing from torch's random state).

    Raises:
        CheckpointError: the file cannot be read, or its heads' widths are unusable.
    """
    path = Path(path)
    return head_width_of(_read_state(path), path)


def load_network(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> GPVNet:
    """Build a :class:`~gpv_pose_core.model.network.GPVNet`, load a checkpoint strictly, eval mode.

    Args:
        path: ours (safetensors, fp32 or fp16) or the authors' ``.pth`` state dict.
        device: where the network goes (``"cpu"``, ``"cuda"``, a ``torch.device``).

    Raises:
        CheckpointError: the file cannot be read or does not match the network.
    """
    from gpv_pose_core.model.network import GPVNet

    path = Path(path)
    raw = _read_state(path)
    network = GPVNet(head_width_of(raw, path))
    network.load_state_dict(_checked(path, raw, network.state_dict()), strict=True)
    return network.to(torch.device(device)).eval()


def temporary_beside(path: Path) -> tuple[int, str]:
    """A new file beside ``path`` for an atomic write, opened for writing: ``(fd, name)``. Made
    with mode 0666 less the umask, as a plain ``open`` makes files (``tempfile.mkstemp``'s 0600
    would keep a trained model from other users, e.g. a node's account)."""
    while True:
        name = str(path.parent / f"{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), name
        except FileExistsError:
            continue
