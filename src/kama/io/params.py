"""Body-model parameter export (pose, shape, scale, translation, ...) to .json or .npz, atomically.

`params` is a dict whose values are arrays (numpy, torch, python numbers or nested lists of
numbers), strings, or nested dicts of the same. JSON stores each array as
``{"shape": [...], "dtype": "float32", "data": [...]}`` (data flat, C order) so that shapes and
dtypes survive; NPZ stores arrays as they are, nested keys joined with "/", strings as 0-d
unicode arrays. Non-finite values are refused: a NaN parameter is a bug upstream, not data.
"""

from __future__ import annotations

import json
import math
import os
import pathlib

import numpy as np

from kama.io.atomic import atomic_path, read_npz

PARAMS_FORMAT = "kama-params"
PARAMS_VERSION = 1
PARAM_FILE_FORMATS = (".json", ".npz")
_NPZ_VERSION_KEY = "__kama_params_version__"
_DTYPES = ("bool", "int32", "int64", "float16", "float32", "float64", "uint8", "int16", "uint16", "uint32")


def save_params(path: str | os.PathLike, params: dict) -> pathlib.Path:
    """Write `params` to `path` (.json or .npz); on any error no file is left behind."""
    path = pathlib.Path(path)
    ext = path.suffix.lower()
    if ext not in PARAM_FILE_FORMATS:
        raise ValueError(f"{path}: unsupported parameter file type {ext!r}; use one of {', '.join(PARAM_FILE_FORMATS)}")
    if not isinstance(params, dict):
        raise TypeError(f"{path}: params must be a dict, got {type(params).__name__}")
    flat = _flatten(params, "", str(path))  # validates everything before a byte is written
    with atomic_path(path) as tmp:
        if ext == ".json":
            doc = {"format": PARAMS_FORMAT, "version": PARAMS_VERSION, "params": _to_json(params)}
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(doc, f, allow_nan=False)
                f.write("\n")
        else:
            flat[_NPZ_VERSION_KEY] = np.array(PARAMS_VERSION)
            with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to our temp name
                np.savez(f, **flat)
    return path


def load_params(path: str | os.PathLike) -> dict:
    """Read a file written by save_params: arrays come back as numpy arrays of their saved shape
    and dtype, strings as str, nested dicts as nested dicts."""
    path = pathlib.Path(path)
    ext = path.suffix.lower()
    if ext not in PARAM_FILE_FORMATS:
        raise ValueError(f"{path}: unsupported parameter file type {ext!r}; use one of {', '.join(PARAM_FILE_FORMATS)}")
    if not path.is_file():
        raise FileNotFoundError(f"parameter file not found: {path}")
    if ext == ".json":
        try:
            with open(path, encoding="utf-8") as f:
                doc = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: not a valid JSON file ({e})") from None
        if not isinstance(doc, dict) or doc.get("format") != PARAMS_FORMAT or "params" not in doc:
            raise ValueError(f"{path}: not a kama parameter file (expected {{'format': {PARAMS_FORMAT!r}, 'params': ...}})")
        if doc.get("version") != PARAMS_VERSION:
            raise ValueError(f"{path}: parameter file version {doc.get('version')!r} is not supported")
        return _from_json(doc["params"], "", str(path))
    flat = read_npz(path)
    if _NPZ_VERSION_KEY not in flat:
        raise ValueError(f"{path}: not a kama parameter file (no {_NPZ_VERSION_KEY!r} entry)")
    flat.pop(_NPZ_VERSION_KEY)
    out: dict = {}
    for key, value in flat.items():
        node = out
        parts = key.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = str(value) if value.dtype.kind == "U" and value.ndim == 0 else value
    return out


def _as_array(value, key: str, where: str) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    try:
        a = np.asarray(value)
    except (ValueError, TypeError):
        raise ValueError(f"{where}: parameter {key!r} is not a regular array") from None
    if a.dtype.kind not in "biuf":
        raise TypeError(f"{where}: parameter {key!r} has unsupported type {type(value).__name__} (dtype {a.dtype})")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{where}: parameter {key!r} contains NaN or inf")
    return a


def _check_key(k, prefix: str, where: str) -> str:
    if not isinstance(k, str) or not k or "/" in k or k == _NPZ_VERSION_KEY:
        raise ValueError(f"{where}: bad parameter name {prefix + str(k)!r} (non-empty strings without '/')")
    return prefix + k


def _flatten(params: dict, prefix: str, where: str) -> dict:
    flat = {}
    for k, v in params.items():
        key = _check_key(k, prefix, where)
        if isinstance(v, dict):
            flat.update(_flatten(v, key + "/", where))
        elif isinstance(v, str):
            flat[key] = np.array(v)
        else:
            flat[key] = _as_array(v, key, where)
    return flat


def _to_json(params: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in params.items():
        if isinstance(v, dict):
            out[k] = _to_json(v, prefix + k + "/")
        elif isinstance(v, str):
            out[k] = v
        else:
            a = _as_array(v, prefix + k, "")
            out[k] = {"shape": list(a.shape), "dtype": a.dtype.name, "data": a.reshape(-1).tolist()}
    return out


def _from_json(node: dict, prefix: str, where: str) -> dict:
    if not isinstance(node, dict):
        raise ValueError(f"{where}: parameters under {prefix or 'the top level'!r} must be an object")
    out = {}
    for k, v in node.items():
        key = prefix + k
        if isinstance(v, str):
            out[k] = v
        elif isinstance(v, dict) and set(v) == {"shape", "dtype", "data"}:
            if v["dtype"] not in _DTYPES:
                raise ValueError(f"{where}: parameter {key!r} has unsupported dtype {v['dtype']!r}")
            shape = tuple(v["shape"])
            try:
                a = np.asarray(v["data"], dtype=v["dtype"]).reshape(shape)
            except (ValueError, TypeError) as e:
                raise ValueError(f"{where}: parameter {key!r} does not match its shape {list(shape)} ({e})") from None
            if math.prod(shape) != a.size:
                raise ValueError(f"{where}: parameter {key!r} does not match its shape {list(shape)}")
            out[k] = a
        elif isinstance(v, dict):
            out[k] = _from_json(v, key + "/", where)
        else:
            raise ValueError(f"{where}: parameter {key!r} is neither an array record, a string nor a group")
    return out
