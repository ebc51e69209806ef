"""Load SMPL-family model files without running arbitrary code and without chumpy.

The official SMPL / SMPL-H / SMPL-X `.pkl` files are Python-2 pickles of a dict whose values are
numpy arrays, scipy.sparse matrices and chumpy objects. A plain `pickle.load` would import and
call whatever globals the file names (a pickle can run `os.system`), and would need chumpy
installed. `safe_load_pickle` instead uses an unpickler whose `find_class` admits only:

- numpy array / dtype / scalar reconstruction (`numpy.core.multiarray._reconstruct`, `numpy.ndarray`,
  `numpy.dtype`, `numpy.core.multiarray.scalar`, and their `numpy._core` spellings);
- scipy.sparse csc / csr / coo matrices (captured as plain state, rebuilt explicitly);
- any class under `chumpy.` mapped to `ChumpyObject`, a stand-in that only stores the pickled
  state; a plain `chumpy.ch.Ch` keeps its value under the state key ``'x'``;
- a few inert helpers that pickles of plain data use: `copy_reg._reconstructor` (checked),
  `_codecs.encode` (latin-1 only, used by protocol-2 pickles written on Python 3), `set`,
  `frozenset`, `object` and `collections.OrderedDict`.

Anything else raises `UnsafePickleError` naming the refused global, before it is imported.
`safe_load_npz` reads `.npz` archives the same way: plain arrays through numpy without pickle,
object arrays through the restricted unpickler.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import re
import zipfile
from typing import Any

import numpy as np

try:  # numpy >= 2 moved the internals; numpy.core is a deprecated alias there
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray


class UnsafePickleError(ValueError):
    """A pickle asked for a global outside the allow-list (it was not imported or called)."""


class _ClosedClass(type):
    """Metaclass of the stand-ins: a pickle's BUILD opcode cannot set attributes on them."""

    def __setattr__(cls, name: str, value: Any) -> None:
        raise UnsafePickleError(f"refused to set attribute {name!r} on {cls.__name__}")


class _Guarded:
    """An allow-listed callable that a pickle can call but not modify (no __dict__, no setattr)."""

    __slots__ = ("_fn",)

    def __init__(self, fn) -> None:
        object.__setattr__(self, "_fn", fn)

    def __setattr__(self, name: str, value: Any) -> None:
        raise UnsafePickleError(f"refused to set attribute {name!r} on an allowed pickle helper")

    def __call__(self, *args: Any) -> Any:
        return self._fn(*args)


class ChumpyObject(metaclass=_ClosedClass):
    """Stand-in for a pickled chumpy object: keeps its class name and pickled state only.

    Attributes:
        chumpy_class: "module.Name" of the original chumpy class (e.g. "chumpy.ch.Ch").
        state: the pickled `__dict__` (a plain `Ch` stores its array under ``'x'``).
    """

    chumpy_class = "chumpy.?"

    def __new__(cls, *args: Any, **kwargs: Any) -> "ChumpyObject":
        obj = super().__new__(cls)
        obj.state = {}
        obj.args = args  # chumpy.Ch(x) called through REDUCE passes the value positionally
        return obj

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # state comes from __setstate__
        pass

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state = {**(state[0] or {}), **state[1]}  # (dict, slots) form
        if not isinstance(state, dict):
            state = {"_state": state}
        self.state = state

    @property
    def value(self) -> np.ndarray:
        """The stored array (the chumpy object's `x`), or ValueError if it has none."""
        if "x" in self.state:
            return to_numpy(self.state["x"])
        if self.args and not self.state:
            return to_numpy(self.args[0])
        raise ValueError(
            f"pickled {self.chumpy_class} object stores no value 'x' (it is a chumpy expression, "
            f"state keys: {sorted(self.state)}); re-save the model with plain arrays"
        )

    def __repr__(self) -> str:
        return f"ChumpyObject({self.chumpy_class}, keys={sorted(self.state)})"


_CHUMPY_CLASSES: dict[str, type] = {}


def _chumpy_stand_in(module: str, name: str) -> type:
    """One stand-in subclass per chumpy class name, so the original name is kept."""
    key = f"{module}.{name}"
    if key not in _CHUMPY_CLASSES:
        _CHUMPY_CLASSES[key] = _ClosedClass(f"Chumpy_{name}", (ChumpyObject,), {"chumpy_class": key})
    return _CHUMPY_CLASSES[key]


class SparseState(metaclass=_ClosedClass):
    """Pickled scipy.sparse matrix state, rebuilt as a scipy object by `to_numpy`'s caller."""

    def __new__(cls, *args: Any, **kwargs: Any) -> "SparseState":
        obj = super().__new__(cls)
        obj.state = {}
        return obj

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise UnsafePickleError(f"scipy.sparse matrix with unexpected pickled state {type(state).__name__}")
        self.state = state

    def build(self):
        import scipy.sparse as sp

        s = self.state
        shape = s.get("_shape", s.get("shape"))
        if shape is None:
            raise ValueError(f"pickled {self.format} matrix without a shape (keys {sorted(s)})")
        shape = tuple(int(n) for n in shape)
        try:
            if self.format == "coo":
                row = s["row"] if "row" in s else s["coords"][0]
                col = s["col"] if "col" in s else s["coords"][1]
                return sp.coo_matrix((np.asarray(s["data"]), (np.asarray(row), np.asarray(col))), shape=shape)
            cls = sp.csc_matrix if self.format == "csc" else sp.csr_matrix
            return cls((np.asarray(s["data"]), np.asarray(s["indices"]), np.asarray(s["indptr"])), shape=shape)
        except KeyError as e:
            raise ValueError(f"pickled {self.format} matrix lacks {e.args[0]!r} (keys {sorted(s)})") from None


_SPARSE_CLASSES: dict[str, type] = {
    fmt: _ClosedClass(f"Sparse_{fmt}", (SparseState,), {"format": fmt}) for fmt in ("csc", "csr", "coo")
}
_SPARSE_MODULE = re.compile(r"^scipy\.sparse(\.(_?(csc|csr|coo|compressed|base|_arrays|_matrix)))?$")
_SPARSE_NAME = re.compile(r"^(csc|csr|coo)_(matrix|array)$")


def _safe_reconstruct(subtype, shape, dtype):
    # numpy's _reconstruct would build any ndarray subclass; only plain arrays are allowed
    if subtype is not np.ndarray:
        raise UnsafePickleError(f"refused array subclass {subtype!r} in numpy _reconstruct")
    return _multiarray._reconstruct(subtype, shape, dtype)


def _safe_codecs_encode(obj, encoding="utf-8", errors="strict"):
    # protocol-2 pickles written by Python 3 spell bytes as _codecs.encode(str, 'latin1')
    if encoding not in ("latin1", "latin-1", "iso-8859-1") or not isinstance(obj, str):
        raise UnsafePickleError(f"refused _codecs.encode with encoding {encoding!r}")
    return obj.encode("latin1", errors)


def _safe_reconstructor(cls, base, state):
    # protocol 0/1 spelling of "make an instance of cls": only our stand-ins, on object
    if not (isinstance(cls, type) and issubclass(cls, (ChumpyObject, SparseState))) or base is not object:
        raise UnsafePickleError(f"refused copy_reg._reconstructor({cls!r}, {base!r})")
    return cls.__new__(cls)


_NUMPY_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray")
_reconstruct_g = _Guarded(_safe_reconstruct)
_scalar_g = _Guarded(_multiarray.scalar)
_reconstructor_g = _Guarded(_safe_reconstructor)
# the types here are immutable built-ins; our own functions are wrapped in _Guarded
_ALLOWED: dict[tuple[str, str], Any] = {
    **{(m, "_reconstruct"): _reconstruct_g for m in _NUMPY_MODULES},
    **{(m, "scalar"): _scalar_g for m in _NUMPY_MODULES},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("_codecs", "encode"): _Guarded(_safe_codecs_encode),
    ("copy_reg", "_reconstructor"): _reconstructor_g,
    ("copyreg", "_reconstructor"): _reconstructor_g,
    ("__builtin__", "set"): set,
    ("builtins", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
    ("builtins", "frozenset"): frozenset,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("collections", "OrderedDict"): collections.OrderedDict,
}


class SafeUnpickler(pickle.Unpickler):
    """`pickle.Unpickler` that resolves only allow-listed globals (see the module docstring)."""

    def find_class(self, module: str, name: str) -> Any:
        found = _ALLOWED.get((module, name))
        if found is not None:
            return found
        if (module == "chumpy" or module.startswith("chumpy.")) and name.isidentifier():
            return _chumpy_stand_in(module, name)
        if _SPARSE_MODULE.match(module) and _SPARSE_NAME.match(name):
            return _SPARSE_CLASSES[name[:3]]
        raise UnsafePickleError(
            f"refused to load global {module}.{name} from the pickle: only numpy arrays, "
            "scipy.sparse matrices and chumpy arrays are allowed in a body-model file"
        )


def _finish(obj: Any) -> Any:
    """Rebuild sparse matrices inside containers; chumpy stand-ins are left for the caller."""
    if isinstance(obj, SparseState):
        return obj.build()
    if isinstance(obj, dict):
        return type(obj)((k, _finish(v)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(_finish(v) for v in obj)
    if isinstance(obj, ChumpyObject):
        obj.state = {k: _finish(v) for k, v in obj.state.items()}
        obj.args = tuple(_finish(v) for v in obj.args)
    if isinstance(obj, np.ndarray) and obj.dtype == object:
        out = np.empty(obj.shape, dtype=object)
        for idx in np.ndindex(obj.shape):
            out[idx] = _finish(obj[idx])
        return out
    return obj


def safe_loads(data: bytes) -> Any:
    """Unpickle bytes with the allow-list (Python-2 strings decoded as latin-1)."""
    return _finish(SafeUnpickler(io.BytesIO(data), encoding="latin1").load())


def safe_load_pickle(path: str | os.PathLike) -> Any:
    """Load a pickle file (e.g. an official SMPL .pkl) with the allow-list.

    Returns the unpickled object with scipy.sparse matrices rebuilt and chumpy objects as
    `ChumpyObject` stand-ins (use `to_numpy` for their arrays).
    Raises:
        FileNotFoundError: no such file.
        UnsafePickleError: the file references a global outside the allow-list.
        ValueError: the file is not a readable pickle.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such model file: {path}")
    with open(path, "rb") as fh:
        try:
            return _finish(SafeUnpickler(fh, encoding="latin1").load())
        except UnsafePickleError as e:
            raise UnsafePickleError(f"{path}: {e}") from None
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError) as e:
            raise ValueError(f"{path} is not a readable model pickle: {type(e).__name__}: {e}") from None


def safe_load_npz(path: str | os.PathLike) -> dict[str, Any]:
    """Load every array of an `.npz` archive; object arrays go through the restricted unpickler.

    Returns: key -> ndarray (object arrays holding one item, e.g. a pickled sparse matrix,
    are returned as that item).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such model file: {path}")
    out: dict[str, Any] = {}
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise ValueError(f"{path} is not an .npz archive (not a zip file)") from None
    with archive:
        for member in archive.namelist():
            if not member.endswith(".npy"):
                continue
            key = member[: -len(".npy")]
            with archive.open(member) as fh:
                raw = fh.read()
            buf = io.BytesIO(raw)
            version = np.lib.format.read_magic(buf)
            if version == (1, 0):
                _, _, dtype = np.lib.format.read_array_header_1_0(buf)
            else:
                _, _, dtype = np.lib.format.read_array_header_2_0(buf)
            if dtype.hasobject:
                value = safe_loads(buf.read())
                if isinstance(value, np.ndarray) and value.dtype == object and value.size == 1:
                    value = value.reshape(()).item()
            else:
                value = np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
            out[key] = value
    return out


def to_numpy(value: Any) -> Any:
    """Chumpy stand-ins -> their ndarray; everything else unchanged."""
    if isinstance(value, ChumpyObject):
        return value.value
    return value


__all__ = [
    "ChumpyObject",
    "SafeUnpickler",
    "UnsafePickleError",
    "safe_load_npz",
    "safe_load_pickle",
    "safe_loads",
    "to_numpy",
]
