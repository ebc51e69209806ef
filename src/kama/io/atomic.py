"""Atomic file writes (a file appears complete or not at all), the safe NPZ reader, and the one
limit on how much memory reading an input file may take.

The limit (`max_input_bytes`, default 2 GiB, environment variable KAMA_MAX_INPUT_BYTES, or a
`max_bytes` argument) bounds what an input *declares* before any of it is read: a file's size,
the sizes of an NPZ archive's members once decompressed, and each array's shape times its item
size. A 4 MB archive that would expand to 4 GB is refused up front with a ResourceLimitError,
instead of being decompressed.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import pathlib
import re
import tempfile
import zipfile
import zlib

import numpy as np

from kama.errors import InputError, ResourceLimitError

MAX_INPUT_BYTES_ENV = "KAMA_MAX_INPUT_BYTES"
DEFAULT_MAX_INPUT_BYTES = 2 * 1024**3
_SUFFIX = {"": 1, "k": 1024, "m": 1024**2, "g": 1024**3, "t": 1024**4}


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside `path`; on success it is renamed onto `path`.

    On any exception the temporary file is removed and `path` is left untouched.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix + ".part", dir=path.parent)
    os.close(fd)
    # mkstemp makes the file private (0600); give it the mode a plain open() would
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield pathlib.Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------------------------
# The input size limit.


def max_input_bytes(max_bytes: int | None = None) -> int:
    """The limit in bytes: `max_bytes` if given, else $KAMA_MAX_INPUT_BYTES (an integer with an
    optional K/M/G/T suffix, powers of 1024: "8G"), else 2 GiB."""
    if max_bytes is not None:
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, (int, np.integer)) or max_bytes <= 0:
            raise InputError(f"max_bytes must be a positive integer, got {max_bytes!r}")
        return int(max_bytes)
    text = os.environ.get(MAX_INPUT_BYTES_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_INPUT_BYTES
    m = re.fullmatch(r"(\d+)\s*([kmgt]?)(i?b)?", text.lower())
    if not m or int(m.group(1)) == 0:
        raise InputError(
            f"{MAX_INPUT_BYTES_ENV}={text!r} is not a positive size in bytes (e.g. 4294967296 or 4G)"
        )
    return int(m.group(1)) * _SUFFIX[m.group(2)]


def format_bytes(n: int) -> str:
    """1536 -> '1.5 KiB'."""
    for unit, size in (("TiB", 1024**4), ("GiB", 1024**3), ("MiB", 1024**2), ("KiB", 1024)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n} bytes"


def limit_error(what: str, needed: int, limit: int) -> ResourceLimitError:
    """The error for an input whose declared size (`needed` bytes) exceeds `limit`; `what`
    names it ("x.npz: array 'a' (shape (10, 3), float64)")."""
    return ResourceLimitError(
        f"{what} needs {format_bytes(needed)}, over the input limit of {format_bytes(limit)}; "
        f"if the file is genuine, raise the limit with {MAX_INPUT_BYTES_ENV} (e.g. "
        f"{MAX_INPUT_BYTES_ENV}=8G) or the max_bytes argument"
    )


def checked_input_file(path, what: str) -> os.stat_result:
    """The stat of an input file, after the checks with clear messages: FileNotFoundError
    ("<what> file not found"), InputError for a loop of symbolic links or another unreadable
    path, a directory, or an empty file. `what` names the kind ("image", "video")."""
    p = pathlib.Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} file not found: {p}") from None
    except OSError as exc:
        why = "a loop of symbolic links" if exc.errno == errno.ELOOP else (exc.strerror or str(exc))
        raise InputError(f"cannot open {what} {p}: {why}") from None
    if p.is_dir():
        raise InputError(f"expected {'an' if what[:1] in 'aeiou' else 'a'} {what} file but {p} is a directory")
    if st.st_size == 0:
        raise InputError(f"{what} file is empty (0 bytes): {p}")
    return st


def check_file_size(path, limit: int, what: str = "file") -> int:
    """The size of `path` in bytes; ResourceLimitError when it exceeds `limit`."""
    try:
        size = os.stat(path).st_size
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    if size > limit:
        raise limit_error(f"{path}: the {what}", size, limit)
    return size


def array_nbytes(shape, dtype: np.dtype, min_itemsize: int = 1) -> int:
    """Bytes an array of `shape` and `dtype` takes, each item counted at least `min_itemsize`
    (exact integers: a hostile shape cannot overflow)."""
    count = math.prod(int(n) for n in shape)
    return count * max(int(dtype.itemsize), min_itemsize)


# ---------------------------------------------------------------------------------------------
# NPZ archives.


def npz_members(
    archive: zipfile.ZipFile, path, limit: int, skip_other: bool = False
) -> list[tuple[str, zipfile.ZipInfo, tuple, np.dtype]]:
    """(key, member, shape, dtype) of every array of an open NPZ archive, from the members' .npy
    headers, after checking the declared sizes against `limit`: the members' decompressed sizes
    together, and every array's shape x item size (at least 8 bytes an item, the float64 that
    numeric data becomes) together.

    Raises InputError for a member that is not a .npy array (unless `skip_other`: then it is
    left out), ResourceLimitError over the limit.
    """
    infos = [i for i in archive.infolist() if not (skip_other and not i.filename.endswith(".npy"))]
    expanded = sum(i.file_size for i in infos)
    if expanded > limit:
        raise limit_error(f"{path}: the archive's {len(infos)} member(s), decompressed,", expanded, limit)
    out, total = [], 0
    for info in infos:
        name = info.filename
        if not name.endswith(".npy"):
            raise InputError(f"{path}: member {name!r} is not a .npy array; not an NPZ file")
        with archive.open(info) as fh:
            try:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            except (ValueError, EOFError, OSError) as e:
                raise InputError(f"{path}: member {name!r} is not a readable .npy array ({e})") from None
        total += array_nbytes(shape, dtype, min_itemsize=8)
        if total > limit:
            raise limit_error(f"{path}: array {name[:-4]!r} (shape {tuple(shape)}, {dtype}), with those before it,",
                              total, limit)
        out.append((name[:-4], info, tuple(shape), dtype))
    return out


_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, zlib.error, NotImplementedError,
               RuntimeError)


def read_npz(path, max_bytes: int | None = None) -> dict:
    """All arrays of an .npz file, read without pickles (a data file must never run code).

    Every declared size is checked against the input limit (`max_input_bytes(max_bytes)`)
    before anything is decompressed. Raises InputError naming the file when it is not a readable
    NPZ archive or holds object (pickled) arrays, ResourceLimitError when it is over the limit.
    """
    limit = max_input_bytes(max_bytes)
    check_file_size(path, limit, "NPZ file")
    try:
        archive = zipfile.ZipFile(path)
    except _ZIP_ERRORS as e:
        raise InputError(f"{path}: not a valid NPZ file ({e})") from None
    out = {}
    with archive:
        try:
            for key, info, shape, dtype in npz_members(archive, path, limit):
                if dtype.hasobject:
                    raise InputError(
                        f"{path}: unreadable NPZ file: array {key!r} holds Python objects (a pickle), which kama "
                        "does not read from data files; save plain numeric or string arrays"
                    )
                with archive.open(info) as fh:
                    out[key] = np.lib.format.read_array(fh, allow_pickle=False)
        except InputError:
            raise
        except _ZIP_ERRORS as e:
            raise InputError(f"{path}: not a valid NPZ file ({e})") from None
        except ValueError as e:
            raise InputError(f"{path}: unreadable NPZ file ({e})") from None
    return out


#: parsed JSON takes several times its file size in memory, so a JSON file may use this
#: fraction of the input limit
JSON_SIZE_FRACTION = 16


def read_json_object(path: pathlib.Path, limit: int) -> dict:
    """A JSON file's top-level object, size-checked first; every failure an InputError."""
    check_file_size(path, limit // JSON_SIZE_FRACTION, f"JSON file (JSON may use 1/{JSON_SIZE_FRACTION} of the limit)")
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not a valid JSON file ({e})") from None
    except RecursionError:
        raise InputError(f"{path}: not a usable JSON file (nested too deeply)") from None
    except ValueError as e:  # e.g. an integer with more digits than Python converts
        raise InputError(f"{path}: not a usable JSON file ({e})") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: the top level must be a JSON object, got {type(doc).__name__}")
    return doc

