"""Read and write NOCS result pickles (one dict per image, see ``nocs_metrics.make_result_entry``).

Result pickles come from other projects (NOCS, SPD, DualPoseNet, GPV-Pose) and are untrusted:
they are read with a restricted unpickler that rebuilds only numpy arrays, numpy scalars and
dtypes, and the basic containers (dict, list, tuple, set, str, bytes, numbers). Anything else,
e.g. a pickle that names ``os.system``, raises :class:`UnsafePickleError` before it runs.
Python 2 pickles (as NOCS wrote them) are read with ``encoding="latin1"``.

Accepted inputs of :func:`load_results`: a single pickle holding a list of dicts (GPV-Pose's
``pred_result.pkl``), a single pickle holding one dict, or a directory of per-image pickles
(NOCS / SPD write ``results_*.pkl`` per image), read in sorted file-name order.
"""

from __future__ import annotations

import io
import os
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from gpv_pose_core.evaluation.nocs_metrics import ResultFormatError, normalize_result_entry
from gpv_pose_core.model.checkpoints import temporary_beside

__all__ = [
    "UnsafePickleError",
    "load_results",
    "read_pickle",
    "save_results",
]


class UnsafePickleError(ResultFormatError):
    """A pickle that asks for something other than numpy arrays and basic containers."""


# (module, name) pairs the unpickler may import. numpy 1.x wrote "numpy.core.*", numpy 2.x
# writes "numpy._core.*"; both are accepted and resolved through numpy's own modules.
_ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy._core.numeric", "_frombuffer"),
        ("_codecs", "encode"),  # bytes inside protocol-2 pickles
        ("collections", "OrderedDict"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "slice"),
        ("builtins", "complex"),
        ("builtins", "bytearray"),
    }
)


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only :data:`_ALLOWED_GLOBALS` (and numpy dtype classes)."""

    def find_class(self, module: str, name: str) -> Any:
        canonical = module
        if module == "numpy.core" or module.startswith("numpy.core."):
            canonical = "numpy._core" + module[len("numpy.core"):]
        elif module == "__builtin__":  # Python 2
            canonical = "builtins"
        if (canonical, name) in _ALLOWED_GLOBALS or _is_numpy_dtype_class(canonical, name):
            return super().find_class(canonical, name)
        raise UnsafePickleError(
            f"refusing to load {module}.{name} from a result pickle: only numpy arrays and "
            "basic containers are allowed; re-save the results as plain dicts of numpy arrays"
        )


def _is_numpy_dtype_class(module: str, name: str) -> bool:
    # numpy >= 1.25 pickles some dtypes by their class, e.g. numpy.dtypes.Float32DType.
    return module == "numpy.dtypes" and name.endswith("DType") and name.isidentifier()


def read_pickle(path: str | Path) -> Any:
    """Load one pickle with the restricted unpickler.

    Raises:
        ResultFormatError: the file does not exist or is not a readable pickle.
        UnsafePickleError: the pickle names a global outside the allowed set.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ResultFormatError(f"cannot read result pickle {path}: {err}") from None
    try:
        return _RestrictedUnpickler(io.BytesIO(data), encoding="latin1").load()
    except UnsafePickleError as err:
        raise UnsafePickleError(f"{path}: {err}") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
            ImportError, IndexError, KeyError) as err:
        raise ResultFormatError(f"{path} is not a valid result pickle: {err}") from None


def _as_entries(obj: Any, source: Path) -> list[dict[str, Any]]:
    if isinstance(obj, Mapping):
        items: Sequence[Any] = [obj]
    elif isinstance(obj, list | tuple):
        items = obj
    else:
        raise ResultFormatError(
            f"{source} holds a {type(obj).__name__}; expected a list of NOCS result dicts or "
            "one such dict"
        )
    entries = []
    for k, item in enumerate(items):
        try:
            entries.append(normalize_result_entry(_str_keys(item)))
        except ResultFormatError as err:
            raise ResultFormatError(f"{source}, entry {k}: {err}") from None
    return entries


def _str_keys(item: Any) -> Any:
    # Python 2 pickles may carry bytes keys.
    if isinstance(item, Mapping):
        return {k.decode("latin1") if isinstance(k, bytes) else k: v for k, v in item.items()}
    return item


def load_results(path: str | Path) -> list[dict[str, Any]]:
    """Load NOCS results from a pickle file or a directory of per-image pickles.

    Args:
        path: a ``.pkl`` file (a list of dicts, or one dict), or a directory whose ``*.pkl``
            files each hold one image's dict (or a list), read in sorted name order.

    Returns:
        list of validated result dicts (numpy arrays; see ``normalize_result_entry``).

    Raises:
        ResultFormatError: missing path, empty directory, or content not in the NOCS format.
        UnsafePickleError: a pickle that would import something outside numpy / basic types.
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".pkl" and p.is_file())
        if not files:
            raise ResultFormatError(f"no *.pkl result files in directory {path}")
        entries: list[dict[str, Any]] = []
        for file in files:
            entries.extend(_as_entries(read_pickle(file), file))
        return entries
    if not path.exists():
        raise ResultFormatError(f"result file {path} does not exist")
    return _as_entries(read_pickle(path), path)


def save_results(path: str | Path, results: Sequence[Mapping[str, Any]]) -> Path:
    """Write results as one pickle of a list of dicts (protocol 4), atomically.

    Each entry is validated first (``normalize_result_entry``); the file holds the entries as
    given (numpy arrays and basic types only, so :func:`load_results` can read it back).

    Returns:
        the path written.
    """
    path = Path(path)
    for k, entry in enumerate(results):
        try:
            normalize_result_entry(entry)
        except ResultFormatError as err:
            raise ResultFormatError(f"cannot save results: entry {k}: {err}") from None
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = temporary_beside(path)
    try:
        with os.fdopen(fd, "wb") as handle:
            pickle.dump([dict(entry) for entry in results], handle, protocol=4)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path
