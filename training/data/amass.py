"""Read AMASS-style ``.npz`` motion (SMPL / SMPL+H / SMPL-X poses) onto our 24-joint body.

Keys: ``poses`` (F, 3J) axis-angle in the SMPL family's joint order (J = 24 SMPL, 52 SMPL+H,
55 SMPL-X; or ``root_orient`` (F, 3) + ``pose_body`` (F, 63)), ``trans`` (F, 3), ``betas``,
``mocap_framerate`` (or ``mocap_frame_rate``), ``gender``. AMASS is Z-up; we are Y-up.

Joints 0-21 (pelvis .. wrists) are the same joints in every SMPL-family model and are copied.
SMPL's joints 22/23 (``left_hand``/``right_hand``) are copied from a 24-joint SMPL pose; SMPL+H and
SMPL-X replace them by finger chains (their joint 22 is the first left index joint, or the jaw),
which have no SMPL equivalent - there the hands stay at rest and are listed in ``missing_joints``.

The poses are joint angles of the *subject's* body; we replay them on our mean body (betas = 0).
Translation: the subject's pelvis is at ``J0(betas) + trans`` (SMPL rotates about the rest
pelvis), which we scale by the ratio of leg lengths and give to our pelvis. ``J0`` and the leg
lengths need the subject's body model: pass ``source_body`` (a user's SMPL-family file, via
``load_body``); without one our own body stands in (exact for the vertical after the floor step,
and the horizontal offset is a constant shift of the whole clip).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from noisetail_addon.core.body import BodyModel
from noisetail_addon.core.rotations import (
    axis_angle_to_matrix, matrix_to_axis_angle, matrix_to_quaternion, quaternion_to_axis_angle,
)

from .retarget import FOOT_JOINTS, JOINT_INDEX, NUM_JOINTS, Retargeted, place_on_floor, rest_leg_length
from .skeleton import resample_linear, resample_quaternions, resample_times

BODY_JOINTS = 22  # pelvis .. right_wrist: shared by SMPL, SMPL+H and SMPL-X
SMPL_POSE_JOINTS = 24
HAND_JOINTS = ("left_hand", "right_hand")
# Rotation taking AMASS's Z-up world to our Y-up world (-90 degrees about X): (x, y, z) -> (x, z, -y).
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _framerate(data) -> float:
    for key in ("mocap_framerate", "mocap_frame_rate", "fps"):
        if key in data:
            return float(data[key])
    raise KeyError("no 'mocap_framerate' in the AMASS file")


def load_amass_arrays(path: str | Path) -> dict:
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    if "poses" in arrays:
        poses = arrays["poses"].reshape(len(arrays["poses"]), -1)
    elif "root_orient" in arrays and "pose_body" in arrays:
        poses = np.concatenate([arrays["root_orient"], arrays["pose_body"]], axis=1)
    else:
        raise KeyError(f"{path}: needs 'poses' or 'root_orient' + 'pose_body'")
    if poses.shape[1] % 3 or poses.shape[1] < 3 * BODY_JOINTS:
        raise ValueError(f"{path}: pose width {poses.shape[1]} is not 3 x (22 or more joints)")
    return {"poses": poses.astype(np.float64), "trans": arrays["trans"].astype(np.float64),
            "betas": np.asarray(arrays.get("betas", np.zeros(0)), dtype=np.float64).reshape(-1),
            "fps": _framerate(arrays), "gender": str(arrays.get("gender", "neutral"))}


def smpl_family_to_24(poses: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(F, 3J) SMPL-family axis-angle -> (F, 24, 3) on our joints, and the joints left at rest."""
    joints = poses.shape[1] // 3
    out = np.zeros((len(poses), NUM_JOINTS, 3))
    out[:, :BODY_JOINTS] = poses[:, :3 * BODY_JOINTS].reshape(-1, BODY_JOINTS, 3)
    if joints == SMPL_POSE_JOINTS:
        out[:, BODY_JOINTS:] = poses[:, 3 * BODY_JOINTS:3 * SMPL_POSE_JOINTS].reshape(-1, 2, 3)
        return out, []
    return out, list(HAND_JOINTS)


def read_amass(path: str | Path, body: BodyModel, source_body: BodyModel | None = None,
               fps: float | None = None, floor: bool = True) -> tuple[Retargeted, dict]:
    """AMASS file -> motion on ``body`` (mean shape), Y-up, optionally resampled to ``fps``.

    Returns the motion and the file's metadata (``gender``, ``source_fps``, subject ``betas``)."""
    arrays = load_amass_arrays(path)
    poses, missing = smpl_family_to_24(arrays["poses"])
    trans = arrays["trans"]
    rate = arrays["fps"]
    if fps is not None and abs(fps - rate) > 1e-9:
        times = resample_times(len(poses), rate, fps)
        poses = quaternion_to_axis_angle(resample_quaternions(matrix_to_quaternion(axis_angle_to_matrix(poses)), times))
        trans = resample_linear(trans, times)
        rate = fps

    ours = body.rest_joints(None)[0]
    if source_body is not None:
        betas = arrays["betas"][:source_body.num_betas]
        theirs = source_body.rest_joints(betas)[0]
        scale = rest_leg_length(ours) / rest_leg_length(theirs)
        pelvis_rest = theirs[0]
    else:
        scale, pelvis_rest = 1.0, ours[0]
    root = axis_angle_to_matrix(poses[:, 0])
    poses[:, 0] = matrix_to_axis_angle(Z_UP_TO_Y_UP @ root)
    pelvis = (pelvis_rest + trans) @ Z_UP_TO_Y_UP.T
    new_trans = scale * pelvis - ours[0]
    shift = gap = 0.0
    lifted = 0
    if floor:
        feet = body.forward(None, poses, new_trans).joints[:, [JOINT_INDEX[n] for n in FOOT_JOINTS]]
        poses, new_trans, shift, gap, lifted = place_on_floor(feet, rate, body, None, poses, new_trans)
    motion = Retargeted(poses=poses, trans=new_trans, fps=rate, missing_joints=missing,
                        floor_offset=shift, source_floor_gap=gap, toe_lifted_frames=lifted)
    meta = {"gender": arrays["gender"], "source_fps": arrays["fps"], "betas": arrays["betas"]}
    return motion, meta


def write_amass(path: str | Path, poses: np.ndarray, trans: np.ndarray, fps: float, body: BodyModel,
                hand_joints: int = 30, gender: str = "neutral") -> None:
    """Write our Y-up motion (F, 24, 3) as an AMASS-style SMPL+H file (Z-up, 52 joints, hands at
    rest) - the inverse of :func:`read_amass` without a source body. For tests and exports."""
    poses = np.array(poses, dtype=np.float64)
    root = axis_angle_to_matrix(poses[:, 0])
    poses[:, 0] = matrix_to_axis_angle(Z_UP_TO_Y_UP.T @ root)
    pelvis_rest = body.rest_joints(None)[0, 0]
    amass_trans = (pelvis_rest + trans) @ Z_UP_TO_Y_UP - pelvis_rest
    flat = np.concatenate([poses[:, :BODY_JOINTS].reshape(len(poses), -1), np.zeros((len(poses), 3 * hand_joints))], 1)
    np.savez(path, poses=flat, trans=amass_trans, betas=np.zeros(16), mocap_framerate=np.array(fps),
             gender=np.array(gender))
