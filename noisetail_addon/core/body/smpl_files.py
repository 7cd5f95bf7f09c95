"""Read a user's official SMPL / SMPL+H / SMPL-X model file into NoiseTail's body arrays.

Every family is reduced to the SMPL 24-joint tree: the 22 body joints (pelvis .. right_wrist)
are shared by all three, and SMPL's ``left_hand``/``right_hand`` are taken from the first index
finger joint of SMPL+H / SMPL-X. Every dropped joint (other finger joints, jaw, eyes) gives its
skinning weight to the nearest kept ancestor, except that finger joints go to their hand, so the
fingers move rigidly with ``left_hand``/``right_hand`` as in SMPL.

The official files are Y up, metres, facing +Z, in T-pose: the same as NoiseTail, so no axis
change is applied. ``.pkl`` files are read with the restricted unpickler in ``safe_pickle``.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .model import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyFileError
from .safe_pickle import PickleContentError, UnsafePickleError, load_pickle

# The first 22 joints, pelvis .. right_wrist, are the same in SMPL, SMPL+H and SMPL-X.
BODY_JOINT_COUNT = 22
LEFT_WRIST, RIGHT_WRIST = 20, 21
LEFT_HAND, RIGHT_HAND = 22, 23  # SMPL indices, also the reduced model's
POSEDIRS_PER_JOINT = 9  # (R - I) of one joint, flattened row-major

# Joint order of the official files (as in the smplx package's joint_names.py):
# SMPL+H: 22 left_index1 .. 36 left_thumb3, 37 right_index1 .. 51 right_thumb3.
SMPLH_LEFT_INDEX1, SMPLH_RIGHT_INDEX1 = 22, 37
# SMPL-X: 22 jaw, 23 left_eye_smplhf, 24 right_eye_smplhf, 25 left_index1 .., 40 right_index1 ..
SMPLX_LEFT_INDEX1, SMPLX_RIGHT_INDEX1 = 25, 40

# SMPL-X files append expression directions to shapedirs. Files with fewer than 300 directions
# (v1.0: 10 shape + 10 expression) have 10 shape directions; newer ones 300 (then expressions).
SMPLX_SHAPE_SPACE = 300
SMPLX_SMALL_SHAPE_SPACE = 10
SMPLX_DEFAULT_BETAS = 10  # the smplx package's default

_FILE_FIELDS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "gender")


@dataclass(frozen=True)
class _Family:
    model_name: str
    left_hand_source: int  # the joint that becomes SMPL's left_hand
    right_hand_source: int

    @property
    def kept_joints(self) -> tuple[int, ...]:
        """Source joint index of each SMPL joint, in SMPL order."""
        return (*range(BODY_JOINT_COUNT), self.left_hand_source, self.right_hand_source)


_FAMILIES_BY_JOINT_COUNT = {
    24: _Family("smpl", LEFT_HAND, RIGHT_HAND),
    52: _Family("smplh", SMPLH_LEFT_INDEX1, SMPLH_RIGHT_INDEX1),
    55: _Family("smplx", SMPLX_LEFT_INDEX1, SMPLX_RIGHT_INDEX1),
}


def load_smpl_family(path: str | Path, num_betas: int | None = None) -> dict:
    """Arrays in NoiseTail's body layout from an official SMPL / SMPL+H / SMPL-X ``.pkl``/``.npz``.

    ``num_betas`` keeps the first shape directions (default: all of them; 10 for SMPL-X, whose
    shapedirs also carry expressions). Raises ``BodyFileError`` naming the file and the field.
    """
    path = Path(path)
    fields = _read_fields(path)
    source = str(path)

    v_template = _field(fields, "v_template", source, ndim=2)
    num_verts = v_template.shape[0]
    _expect_shape(v_template, (num_verts, 3), "v_template", source)
    faces = _field(fields, "f", source, ndim=2)
    _expect_shape(faces, (faces.shape[0], 3), "f", source)
    if faces.dtype.kind not in "iu" or faces.size == 0 or faces.min() < 0 or faces.max() >= num_verts:
        raise BodyFileError(f"{source}: field 'f' must hold integer vertex ids in [0, {num_verts})")

    parents = _parents_from_kintree(_field(fields, "kintree_table", source, ndim=2), source)
    num_joints = parents.shape[0]
    family = _FAMILIES_BY_JOINT_COUNT.get(num_joints)
    if family is None:
        raise BodyFileError(
            f"{source}: field 'kintree_table' has {num_joints} joints; expected 24 (SMPL), "
            "52 (SMPL+H) or 55 (SMPL-X)"
        )
    kept = np.array(family.kept_joints)
    _check_reduced_tree(parents, kept, source)

    regressor = _field(fields, "J_regressor", source, ndim=2)
    _expect_shape(regressor, (num_joints, num_verts), "J_regressor", source)
    weights = _field(fields, "weights", source, ndim=2)
    _expect_shape(weights, (num_verts, num_joints), "weights", source)
    shapedirs = _field(fields, "shapedirs", source, ndim=3)
    _expect_shape(shapedirs, (num_verts, 3, shapedirs.shape[2]), "shapedirs", source)

    body = {
        "v_template": v_template.astype(np.float32),
        "faces": faces.astype(np.int32),
        "shapedirs": _shape_directions(shapedirs, family, num_betas, source).astype(np.float32),
        "J_regressor": regressor[kept].astype(np.float32),
        "weights": _fold_weights(weights, parents, kept).astype(np.float32),
        "parents": np.array(SMPL_PARENTS, dtype=np.int32),
        "joint_names": list(SMPL_JOINT_NAMES),
        "model_name": family.model_name,
    }
    if "posedirs" in fields:
        posedirs = _field(fields, "posedirs", source, ndim=3)
        _expect_shape(posedirs, (num_verts, 3, POSEDIRS_PER_JOINT * (num_joints - 1)), "posedirs", source)
        body["posedirs"] = _kept_posedirs(posedirs, kept).astype(np.float32)
    if fields.get("gender") is not None:
        body["gender"] = _as_text(fields["gender"])
    return body


def _read_fields(path: Path) -> dict:
    """The fields this reader uses, as stored in the file (pickled sparse/chumpy already plain)."""
    if not path.exists():
        raise BodyFileError(f"{path}: file not found")
    suffix = path.suffix.lower()
    if suffix == ".pkl":
        try:
            contents = load_pickle(path)
        except UnsafePickleError:
            raise  # a refused global is a security finding, not a malformed field
        except PickleContentError as exc:
            raise BodyFileError(str(exc)) from exc
        except (pickle.UnpicklingError, OSError, EOFError, ValueError, TypeError, AttributeError,
                IndexError, KeyError) as exc:
            raise BodyFileError(f"{path}: cannot read as an SMPL-family pickle ({exc!r})") from exc
        if not isinstance(contents, dict):
            raise BodyFileError(f"{path}: expected a pickled dict of model fields, got {type(contents).__name__}")
        return {key: contents[key] for key in _FILE_FIELDS if key in contents}
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as npz:
                return {key: npz[key] for key in _FILE_FIELDS if key in npz.files}
        except (OSError, ValueError) as exc:  # ValueError also for a field stored as a pickled object
            raise BodyFileError(f"{path}: cannot read as an SMPL-family .npz ({exc})") from exc
    raise BodyFileError(f"{path}: unsupported model file type '{path.suffix}' (use .pkl or .npz)")


def _field(fields: dict, name: str, source: str, ndim: int) -> np.ndarray:
    if fields.get(name) is None:
        raise BodyFileError(f"{source}: missing field '{name}'")
    value = fields[name]
    if isinstance(value, dict) and "chumpy_class" in value:
        raise BodyFileError(
            f"{source}: field '{name}' is a {value['chumpy_class']} expression that cannot be "
            "evaluated without chumpy; re-save the model with plain arrays"
        )
    array = np.asarray(value)
    if array.dtype.kind not in "biuf" or array.ndim != ndim:
        raise BodyFileError(f"{source}: field '{name}' must be a {ndim}-D numeric array, got {array.dtype} {array.shape}")
    return array


def _expect_shape(array: np.ndarray, shape: tuple[int, ...], name: str, source: str) -> None:
    if array.shape != shape:
        raise BodyFileError(f"{source}: field '{name}' has shape {array.shape}, expected {shape}")


def _parents_from_kintree(kintree: np.ndarray, source: str) -> np.ndarray:
    """``parents[j]`` (-1 for the root) from the official ``kintree_table``: (parent, joint) columns."""
    if kintree.shape[0] != 2 or kintree.dtype.kind not in "iu":
        raise BodyFileError(f"{source}: field 'kintree_table' must be a (2, J) integer table, got {kintree.shape}")
    parent_ids, joint_ids = kintree.astype(np.int64)
    num_joints = joint_ids.size
    if sorted(joint_ids.tolist()) != list(range(num_joints)):
        raise BodyFileError(f"{source}: field 'kintree_table' row 1 must list each joint 0..{num_joints - 1} once")
    parents = np.empty(num_joints, dtype=np.int64)
    # The root's parent is stored as an out-of-range id (uint32 max, or -1 in some re-saved files).
    parents[joint_ids] = np.where((parent_ids < 0) | (parent_ids >= num_joints), -1, parent_ids)
    if parents[0] != -1 or np.count_nonzero(parents < 0) != 1:
        raise BodyFileError(f"{source}: field 'kintree_table' must have joint 0 as its only root")
    for joint in range(num_joints):
        ancestor, depth = joint, 0
        while ancestor != -1:
            ancestor, depth = int(parents[ancestor]), depth + 1
            if depth > num_joints:
                raise BodyFileError(f"{source}: field 'kintree_table' has a cycle through joint {joint}")
    return parents


def _check_reduced_tree(parents: np.ndarray, kept: np.ndarray, source: str) -> None:
    """The kept joints must form the SMPL tree; a mismatch means another joint order."""
    reduced_index = {int(joint): index for index, joint in enumerate(kept)}
    reduced_parents = tuple(reduced_index.get(int(parents[joint]), -2) if joint else -1 for joint in kept)
    if reduced_parents != SMPL_PARENTS:
        raise BodyFileError(
            f"{source}: field 'kintree_table' does not match the SMPL body tree for {parents.size} joints"
        )


def _fold_weights(weights: np.ndarray, parents: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """Reduced (V, 24) weights: each dropped joint's column added to the joint that inherits it."""
    reduced_index = {int(joint): index for index, joint in enumerate(kept)}
    # Fingers hang off the wrist in SMPL+H/X but move with SMPL's hand joint.
    wrist_to_hand = {LEFT_WRIST: LEFT_HAND, RIGHT_WRIST: RIGHT_HAND}
    folded = weights[:, kept].astype(np.float64)
    for joint in range(parents.size):
        if joint in reduced_index:
            continue
        ancestor = int(parents[joint])
        while ancestor not in reduced_index:  # ends: the tree is acyclic and its root is kept
            ancestor = int(parents[ancestor])
        folded[:, wrist_to_hand.get(ancestor, reduced_index[ancestor])] += weights[:, joint]
    return folded


def _kept_posedirs(posedirs: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """Pose correctives of the kept non-root joints, in SMPL order (9 columns per joint)."""
    columns = [np.arange(POSEDIRS_PER_JOINT) + POSEDIRS_PER_JOINT * (joint - 1) for joint in kept[1:]]
    return posedirs[:, :, np.concatenate(columns)]


def _shape_directions(shapedirs: np.ndarray, family: _Family, num_betas: int | None, source: str) -> np.ndarray:
    available = shapedirs.shape[2]
    if family.model_name == "smplx":
        available = SMPLX_SHAPE_SPACE if available >= SMPLX_SHAPE_SPACE else SMPLX_SMALL_SHAPE_SPACE
        if num_betas is None:
            num_betas = SMPLX_DEFAULT_BETAS
    if num_betas is None:
        num_betas = available
    if not 1 <= num_betas <= available:
        raise BodyFileError(f"{source}: field 'shapedirs' has {available} shape directions; cannot keep {num_betas}")
    return shapedirs[:, :, :num_betas]


def _as_text(value: object) -> str:
    value = np.asarray(value).reshape(-1)[0] if isinstance(value, np.ndarray) else value
    return value.decode("latin1") if isinstance(value, bytes) else str(value)
