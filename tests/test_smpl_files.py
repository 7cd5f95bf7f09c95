"""Official SMPL-family model files: restricted unpickling and reduction to the SMPL 24-joint tree.

The real model files are licence-restricted, so each test writes a tiny synthetic file in the same
layout: a Python-2-style pickle of a dict whose ``v_template``/``shapedirs`` are ``chumpy.ch.Ch``
objects and whose ``J_regressor`` is a pickled ``scipy.sparse.csc_matrix`` (or an ``.npz``).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import pickle
import struct
import sys
import types

import numpy as np
import pytest
import scipy.sparse

from noisetail_addon.core.body import BodyModel, SMPL_JOINT_NAMES, SMPL_PARENTS
from noisetail_addon.core.body.safe_pickle import UnsafePickleError, load_pickle
from noisetail_addon.core.body.smpl_files import BodyFileError, load_smpl_family

NUM_VERTS = 60
ROOT_PARENT_UINT32 = 2**32 - 1  # how the official kintree_table marks the root's parent


def _hand_parents(wrist: int, first_joint: int) -> list[int]:
    """Five fingers (index, middle, pinky, ring, thumb) of three joints each, chained from the wrist."""
    parents = []
    for finger in range(5):
        base = first_joint + 3 * finger
        parents += [wrist, base, base + 1]
    return parents


SMPL_TREE = list(SMPL_PARENTS)
SMPLH_TREE = SMPL_TREE[:22] + _hand_parents(20, 22) + _hand_parents(21, 37)
SMPLX_TREE = SMPL_TREE[:22] + [15, 15, 15] + _hand_parents(20, 25) + _hand_parents(21, 40)  # jaw, eyes


# -- fake chumpy classes: pickle emits the globals ``chumpy.ch Ch`` / ``chumpy.reordering Select``

class FakeCh:
    def __init__(self, x):
        self.x = np.asarray(x, dtype=np.float64)
        self._dirty_vars = {"x"}  # real Ch state holds a set, pickled as __builtin__.set
        self._itr = None


class FakeSelect:
    def __init__(self, a, idxs, preferred_shape):
        self.a, self.idxs, self.preferred_shape = a, idxs, preferred_shape


class FakeAdd:
    def __init__(self, a, b):
        self.a, self.b = a, b


FakeCh.__module__, FakeCh.__qualname__, FakeCh.__name__ = "chumpy.ch", "Ch", "Ch"
FakeAdd.__module__, FakeAdd.__qualname__, FakeAdd.__name__ = "chumpy.ch_ops", "add", "add"
FakeSelect.__module__, FakeSelect.__qualname__, FakeSelect.__name__ = "chumpy.reordering", "Select", "Select"


@contextlib.contextmanager
def _fake_chumpy_importable():
    """Lets pickle find the fake classes while writing; removed again before any file is read."""
    modules = {"chumpy": types.ModuleType("chumpy"), "chumpy.ch": types.ModuleType("chumpy.ch"),
               "chumpy.reordering": types.ModuleType("chumpy.reordering"),
               "chumpy.ch_ops": types.ModuleType("chumpy.ch_ops")}
    modules["chumpy.ch"].Ch = FakeCh
    modules["chumpy.ch_ops"].add = FakeAdd
    modules["chumpy.reordering"].Select = FakeSelect
    sys.modules.update(modules)
    try:
        yield
    finally:
        for name in modules:
            del sys.modules[name]


class _Py2StylePickler(pickle._Pickler):
    """Writes ``bytes`` as Python 2 ``str`` (BINSTRING), as in the official files, so array data
    needs ``encoding="latin1"`` to load (Python 3 would instead name ``_codecs.encode``)."""

    dispatch = pickle._Pickler.dispatch.copy()

    def _save_as_py2_str(self, obj: bytes) -> None:
        if len(obj) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(obj)]) + obj)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(obj)) + obj)
        self.memoize(obj)

    dispatch[bytes] = _save_as_py2_str


def _write_py2_pickle(path, obj, protocol: int = 2) -> None:
    buffer = io.BytesIO()
    with _fake_chumpy_importable():
        _Py2StylePickler(buffer, protocol).dump(obj)
    # Python-2-era scipy kept csc_matrix in scipy.sparse.csc (GLOBAL opcodes are plain text).
    path.write_bytes(buffer.getvalue().replace(b"scipy.sparse._csc\n", b"scipy.sparse.csc\n"))


def _posedirs_tags(num_joints: int) -> np.ndarray:
    """posedirs whose column for (joint j, entry k) holds 100 j + k, to follow columns around."""
    tags = np.array([100 * joint + k for joint in range(1, num_joints) for k in range(9)], dtype=np.float64)
    return np.broadcast_to(tags, (NUM_VERTS, 3, tags.size)).copy()


def _model_fields(tree: list[int], num_shape_dirs: int = 10, seed: int = 0) -> dict:
    """Fields of an official model file (dense arrays) for a kinematic tree."""
    rng = np.random.default_rng(seed)
    num_joints = len(tree)
    regressor = rng.random((num_joints, NUM_VERTS)) * (rng.random((num_joints, NUM_VERTS)) < 0.2)
    regressor[:, 0] += 1e-3  # every row non-empty
    regressor /= regressor.sum(axis=1, keepdims=True)
    v_template = rng.normal(size=(NUM_VERTS, 3))
    return {
        "v_template": v_template,
        "f": rng.integers(0, NUM_VERTS, size=(2 * NUM_VERTS, 3)).astype(np.uint32),
        "shapedirs": rng.normal(size=(NUM_VERTS, 3, num_shape_dirs)) * 0.01,
        "posedirs": _posedirs_tags(num_joints),
        "J_regressor": regressor,
        "weights": rng.dirichlet(np.ones(num_joints), size=NUM_VERTS),
        "kintree_table": np.array([[ROOT_PARENT_UINT32 if p < 0 else p for p in tree], range(num_joints)],
                                  dtype=np.int64),
        "J": regressor @ v_template,
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def _as_official_pickle_contents(fields: dict) -> dict:
    contents = dict(fields)
    contents["v_template"] = FakeCh(fields["v_template"])
    contents["shapedirs"] = FakeCh(fields["shapedirs"])
    contents["J_regressor"] = scipy.sparse.csc_matrix(fields["J_regressor"])
    contents["pose_training_info"] = {"samples": np.int64(7), "rate": np.float64(0.5)}  # numpy scalars
    return contents


FAMILIES = {  # name: (tree, source index of left_hand, right_hand, shape directions in the file)
    "smpl": (SMPL_TREE, 22, 23, 10),
    "smplh": (SMPLH_TREE, 22, 37, 16),
    "smplx": (SMPLX_TREE, 25, 40, 20),  # v1.0 layout: 10 shape + 10 expression directions
}


def _expected_weights(name: str, weights: np.ndarray) -> np.ndarray:
    """Hand-written folding: fingers into the hand joint, jaw and eyes into the head."""
    expected = weights[:, :24].copy()
    if name == "smplh":
        expected[:, 22] = weights[:, 22:37].sum(axis=1)
        expected[:, 23] = weights[:, 37:52].sum(axis=1)
    elif name == "smplx":
        expected[:, 15] += weights[:, 22:25].sum(axis=1)
        expected[:, 22] = weights[:, 25:40].sum(axis=1)
        expected[:, 23] = weights[:, 40:55].sum(axis=1)
    return expected


def _check_reduced(body: dict, name: str, fields: dict, left_hand: int, right_hand: int) -> None:
    kept = list(range(22)) + [left_hand, right_hand]
    assert body["model_name"] == name
    assert body["joint_names"] == list(SMPL_JOINT_NAMES)
    assert body["parents"].dtype == np.int32 and tuple(body["parents"]) == SMPL_PARENTS
    np.testing.assert_allclose(body["v_template"], fields["v_template"], rtol=1e-6)
    assert body["v_template"].dtype == np.float32 and body["faces"].dtype == np.int32
    np.testing.assert_array_equal(body["faces"], fields["f"])
    assert body["J_regressor"].shape == (24, NUM_VERTS) and body["J_regressor"].dtype == np.float32
    np.testing.assert_allclose(body["J_regressor"], fields["J_regressor"][kept], rtol=1e-6)
    np.testing.assert_allclose(body["weights"], _expected_weights(name, fields["weights"]), rtol=1e-5)
    np.testing.assert_allclose(body["weights"].sum(axis=1), 1.0, atol=1e-5)
    assert body["posedirs"].shape == (NUM_VERTS, 3, 9 * 23)
    for reduced_joint, source_joint in enumerate(kept[1:], start=1):
        columns = body["posedirs"][0, 0, 9 * (reduced_joint - 1):9 * reduced_joint]
        np.testing.assert_array_equal(columns, 100 * source_joint + np.arange(9))
    BodyModel.from_arrays(body, name)  # the lead's loader accepts the result


def test_chumpy_is_not_installed():
    assert importlib.util.find_spec("chumpy") is None


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("protocol", [1, 2])  # 1 pickles via copy_reg._reconstructor, 2 via NEWOBJ
def test_official_pickle_reduces_to_smpl_tree(tmp_path, name, protocol):
    tree, left_hand, right_hand, num_shape_dirs = FAMILIES[name]
    fields = _model_fields(tree, num_shape_dirs)
    path = tmp_path / f"{name}.pkl"
    _write_py2_pickle(path, _as_official_pickle_contents(fields), protocol)
    assert b"chumpy.ch\nCh\n" in path.read_bytes() and b"scipy.sparse.csc\ncsc_matrix\n" in path.read_bytes()

    body = load_smpl_family(path)

    _check_reduced(body, name, fields, left_hand, right_hand)
    assert "chumpy" not in sys.modules
    assert load_pickle(path)["pose_training_info"] == {"samples": 7, "rate": 0.5}
    expected_betas = 10 if name == "smplx" else num_shape_dirs
    np.testing.assert_allclose(body["shapedirs"], fields["shapedirs"][..., :expected_betas], rtol=1e-5)


@pytest.mark.parametrize("name", FAMILIES)
def test_official_npz_reduces_to_smpl_tree(tmp_path, name):
    tree, left_hand, right_hand, num_shape_dirs = FAMILIES[name]
    fields = _model_fields(tree, num_shape_dirs, seed=1)
    fields["kintree_table"][0, 0] = -1  # re-saved files may mark the root with -1
    fields["gender"] = np.array("neutral")
    path = tmp_path / f"{name}.npz"
    np.savez(path, **fields)

    body = load_smpl_family(path)

    _check_reduced(body, name, fields, left_hand, right_hand)
    assert body["gender"] == "neutral"


def test_num_betas_keeps_leading_shape_directions(tmp_path):
    fields = _model_fields(SMPLX_TREE, num_shape_dirs=20)
    path = tmp_path / "smplx.npz"
    np.savez(path, **fields)
    assert load_smpl_family(path, num_betas=4)["shapedirs"].shape == (NUM_VERTS, 3, 4)
    with pytest.raises(BodyFileError, match="shapedirs"):
        load_smpl_family(path, num_betas=11)  # directions 10..19 are expressions


def test_modern_scipy_pickle_and_chumpy_select_load(tmp_path):
    """scipy.sparse._csc names (current scipy) and a chumpy Select node evaluate to arrays."""
    fields = _model_fields(SMPL_TREE)
    contents = _as_official_pickle_contents(fields)
    posedirs = fields["posedirs"]
    contents["posedirs"] = FakeSelect(FakeCh(posedirs.ravel()), np.arange(posedirs.size), posedirs.shape)
    path = tmp_path / "smpl.pkl"
    with _fake_chumpy_importable():
        path.write_bytes(pickle.dumps(contents, protocol=4))

    loaded = load_pickle(path)

    assert isinstance(loaded["J_regressor"], np.ndarray)
    np.testing.assert_array_equal(loaded["J_regressor"], fields["J_regressor"])
    np.testing.assert_array_equal(loaded["posedirs"], posedirs)
    assert loaded["bs_style"] == "lbs"


def test_os_system_via_reduce_is_refused_and_not_run(tmp_path):
    marker = tmp_path / "pwned"

    class RunsCommand:
        def __reduce__(self):
            return (os.system, (f"echo pwned > {marker}",))

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": RunsCommand()}, protocol=2))

    with pytest.raises(UnsafePickleError) as refused:
        load_smpl_family(path)
    # pickle records os.system under the module that defines it (posix on Linux, nt on Windows).
    assert f"{os.system.__module__}.system" in str(refused.value) and str(path) in str(refused.value)
    assert not marker.exists()


def test_handwritten_os_system_global_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.")
    with pytest.raises(UnsafePickleError, match=r"'os\.system'"):
        load_pickle(path)
    assert not marker.exists()


@pytest.mark.parametrize("protocol, refused_name", [(4, "builtins.eval"), (2, "__builtin__.eval")])
def test_eval_is_refused(tmp_path, protocol, refused_name):
    marker = tmp_path / "pwned"

    class Evaluates:
        def __reduce__(self):
            return (eval, (f"open({str(marker)!r}, 'w')",))

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps([Evaluates()], protocol=protocol))
    with pytest.raises(UnsafePickleError, match=refused_name.replace(".", r"\.")):
        load_pickle(path)
    assert not marker.exists()


def test_copyreg_reconstructor_refuses_real_classes(tmp_path):
    """An allowed helper must not become a way to build an arbitrary (allowed) class."""
    path = tmp_path / "evil.pkl"
    # copy_reg._reconstructor(numpy.ndarray, object, None)
    path.write_bytes(b"ccopy_reg\n_reconstructor\n(cnumpy\nndarray\nc__builtin__\nobject\nNtR.")
    with pytest.raises(UnsafePickleError, match="_reconstructor"):
        load_pickle(path)


@pytest.mark.parametrize("missing", ["weights", "kintree_table", "J_regressor", "v_template"])
def test_missing_field_is_named(tmp_path, missing):
    contents = _as_official_pickle_contents(_model_fields(SMPL_TREE))
    del contents[missing]
    path = tmp_path / "incomplete.pkl"
    _write_py2_pickle(path, contents)
    with pytest.raises(BodyFileError, match=f"'{missing}'") as error:
        load_smpl_family(path)
    assert str(path) in str(error.value)


def test_unsupported_joint_count_and_bad_tree(tmp_path):
    fields = _model_fields(SMPL_TREE[:16])  # 16 joints, e.g. MANO-sized
    np.savez(tmp_path / "small.npz", **fields)
    with pytest.raises(BodyFileError, match="kintree_table.*16 joints"):
        load_smpl_family(tmp_path / "small.npz")

    shuffled = _model_fields(SMPLH_TREE)
    shuffled["kintree_table"][0, 22] = 19  # left_index1 hanging off the right elbow
    np.savez(tmp_path / "shuffled.npz", **shuffled)
    with pytest.raises(BodyFileError, match="does not match the SMPL body tree"):
        load_smpl_family(tmp_path / "shuffled.npz")


def test_wrong_shape_is_named(tmp_path):
    fields = _model_fields(SMPL_TREE)
    fields["weights"] = fields["weights"][:, :20]
    np.savez(tmp_path / "bad.npz", **fields)
    with pytest.raises(BodyFileError, match=r"'weights' has shape \(60, 20\), expected \(60, 24\)"):
        load_smpl_family(tmp_path / "bad.npz")


def test_unevaluable_chumpy_expression_is_named(tmp_path):
    """A chumpy op other than Ch/Select would need chumpy's maths: the field is reported, not guessed."""
    fields = _model_fields(SMPL_TREE)
    contents = _as_official_pickle_contents(fields)
    contents["v_template"] = FakeAdd(FakeCh(fields["v_template"]), FakeCh(fields["v_template"]))
    path = tmp_path / "expression.pkl"
    _write_py2_pickle(path, contents)
    with pytest.raises(BodyFileError, match="'v_template' is a chumpy.ch_ops.add expression"):
        load_smpl_family(path)
