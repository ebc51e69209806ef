"""The restricted unpickler: refuses code-running globals, loads numpy / scipy.sparse / chumpy data."""

from __future__ import annotations

import collections
import os
import pickle
import struct
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from kama.bodies.safe_pickle import (
    ChumpyObject,
    UnsafePickleError,
    safe_load_npz,
    safe_load_pickle,
    safe_loads,
    to_numpy,
)

sys.path.insert(0, os.path.dirname(__file__))
import smpl_synthetic as synth  # noqa: E402


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_os_system_refused_and_not_run(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as fh:
        pickle.dump({"v_template": np.zeros((2, 3)), "f": _Exploit(marker)}, fh, protocol=2)
    with pytest.raises(UnsafePickleError, match=r"(posix|os)\.system"):
        safe_load_pickle(path)
    assert not marker.exists()
    # the same file does run code through the standard unpickler (so the test is meaningful)
    with open(path, "rb") as fh:
        pickle.load(fh)
    assert marker.exists()


@pytest.mark.parametrize(
    "payload,refused",
    [
        (b"c__builtin__\neval\n(S'1+1'\ntR.", "__builtin__.eval"),  # Python-2 spelling
        (b"cbuiltins\neval\n(S'1+1'\ntR.", "builtins.eval"),
        (b"cbuiltins\ngetattr\n(cbuiltins\nobject\nS'__subclasses__'\ntR.", "builtins.getattr"),
        (b"csubprocess\nPopen\n((S'true'\nltR.", "subprocess.Popen"),
        (b"cnumpy\nload\n(S'x.npy'\ntR.", "numpy.load"),
        (b"cchumpy.ch\nCh\n(ccopy_reg\n_reconstructor\n(cos\nsystem\ntR.", "os.system"),
    ],
)
def test_other_globals_refused(payload, refused):
    with pytest.raises(UnsafePickleError, match=refused.replace(".", r"\.")):
        safe_loads(payload)
    assert issubclass(UnsafePickleError, ValueError)


def test_allowed_helpers_are_checked():
    # numpy's _reconstruct must not build arbitrary classes
    with pytest.raises(UnsafePickleError, match="array subclass"):
        safe_loads(b"cnumpy.core.multiarray\n_reconstruct\n(cchumpy.ch\nCh\n(I0\ntS'b'\ntR.")
    with pytest.raises(UnsafePickleError, match="encoding 'rot13'"):
        safe_loads(b"c_codecs\nencode\n(Vabc\nVrot13\ntR.")
    with pytest.raises(UnsafePickleError, match="_reconstructor"):
        safe_loads(b"ccopy_reg\n_reconstructor\n(cbuiltins\nset\ncbuiltins\nobject\nNtR.")


def test_allowed_helpers_cannot_be_modified():
    # BUILD with slot state would setattr on whatever is on the stack: here an allowed helper
    with pytest.raises(UnsafePickleError, match="refused to set attribute '_fn'"):
        safe_loads(b"c_codecs\nencode\n(N(dS'_fn'\nI1\nstb.")
    with pytest.raises((UnsafePickleError, TypeError)):
        safe_loads(b"cchumpy.ch\nCh\n(N(dS'value'\nI1\nstb.")
    from kama.bodies.safe_pickle import _chumpy_stand_in

    assert isinstance(_chumpy_stand_in("chumpy.ch", "Ch").value, property)  # still intact


def _python2_float_array_pickle(values: np.ndarray) -> bytes:
    """A protocol-2 pickle of a float64 vector as Python 2 + numpy 1.x wrote it (byte strings
    as SHORT_BINSTRING, numpy.core module path)."""
    data = values.astype("<f8").tobytes()
    return (
        b"\x80\x02cnumpy.core.multiarray\n_reconstruct\nq\x00cnumpy\nndarray\nq\x01K\x00\x85U\x01b\x87R"
        + b"(K\x01K" + bytes([len(values)]) + b"\x85cnumpy\ndtype\nU\x02f8K\x00K\x01\x87R"
        + b"(K\x03U\x01<NNNJ" + struct.pack("<i", -1) + b"J" + struct.pack("<i", -1) + b"K\x00tb"
        + b"\x89U" + bytes([len(data)]) + data + b"tb."
    )


def test_python2_numpy_pickle():
    values = np.array([1.5, -2.25, 1e-300, 7.0])
    out = safe_loads(_python2_float_array_pickle(values))
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    np.testing.assert_array_equal(out, values)


@pytest.mark.parametrize("protocol", [0, 1, 2, 4])
def test_round_trip_of_model_like_data(tmp_path, protocol):
    rng = np.random.default_rng(protocol)
    dense = rng.normal(size=(5, 7)) * (rng.random((5, 7)) < 0.3)
    arrays = {
        "v_template": rng.normal(size=(4, 3)),
        "f": rng.integers(0, 4, size=(2, 3)).astype(np.uint32),
        "kintree_table": np.array([[2**32 - 1, 0], [0, 1]], dtype=np.int64),
        "flags": np.array([True, False]),
    }
    data = dict(arrays)
    data["shapedirs"] = synth._FakeCh(rng.normal(size=(4, 3, 2)))
    data["csc"] = sp.csc_matrix(dense)
    data["csr"] = sp.csr_matrix(dense)
    data["coo"] = sp.coo_matrix(dense)
    data["scalar"] = np.float64(3.25)
    data["meta"] = collections.OrderedDict(bs_style="lbs", names={"a", "b"}, frozen=frozenset([1]))
    path = tmp_path / f"p{protocol}.pkl"
    with synth._fake_chumpy_modules(), open(path, "wb") as fh:
        pickle.dump(data, fh, protocol=protocol)
    out = safe_load_pickle(path)
    for k, v in arrays.items():
        assert out[k].dtype == v.dtype
        np.testing.assert_array_equal(out[k], v)
    assert isinstance(out["shapedirs"], ChumpyObject)
    assert out["shapedirs"].chumpy_class == "chumpy.ch.Ch"
    np.testing.assert_array_equal(to_numpy(out["shapedirs"]), data["shapedirs"].x)
    for k in ("csc", "csr", "coo"):
        assert sp.issparse(out[k]) and out[k].format == k
        np.testing.assert_array_equal(out[k].toarray(), dense)
    assert out["scalar"] == 3.25
    assert out["meta"] == data["meta"]
    assert "chumpy" not in sys.modules


def test_chumpy_expression_without_value_is_a_clear_error():
    obj = safe_loads(b"cchumpy.reordering\nSelect\n)\x81}(Va\nI3\nub.")
    assert obj.chumpy_class == "chumpy.reordering.Select"
    with pytest.raises(ValueError, match="stores no value 'x'"):
        obj.value


def test_npz_object_arrays_go_through_the_allow_list(tmp_path):
    dense = np.eye(3)
    good = tmp_path / "good.npz"
    np.savez(good, J_regressor=np.array(sp.csc_matrix(dense), dtype=object), v=np.arange(3.0))
    out = safe_load_npz(good)
    assert sp.issparse(out["J_regressor"])
    np.testing.assert_array_equal(out["J_regressor"].toarray(), dense)
    np.testing.assert_array_equal(out["v"], np.arange(3.0))
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.npz"
    np.savez(evil, x=np.array([_Exploit(marker)], dtype=object))
    with pytest.raises(UnsafePickleError, match="system"):
        safe_load_npz(evil)
    assert not marker.exists()


def test_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pkl"):
        safe_load_pickle(tmp_path / "missing.pkl")
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        safe_load_npz(tmp_path / "missing.npz")
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"this is not a pickle")
    with pytest.raises(ValueError, match="not a readable model pickle"):
        safe_load_pickle(junk)
    with pytest.raises(ValueError, match="not an .npz archive"):
        safe_load_npz(junk)
