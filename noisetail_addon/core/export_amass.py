"""AMASS-style ``.npz`` export of a solve (numpy only, no bpy): ``solve --amass``, Blender's export.

AMASS stores SMPL-family motion in a Z-up world: ``poses`` (F, 3J) axis-angle with the root
orientation first, ``trans`` (F, 3) such that the pelvis is at ``J_0(betas) + trans``, ``betas``,
``gender``, ``mocap_framerate``. NoiseTail's core is Y-up, so the root rotation becomes
``C R_0`` and the translation ``C (J_0 + trans) - J_0`` (C = ``io.axes.CORE_TO_Z_UP``, the same
matrix as core -> Blender). ``up="y"`` writes the core convention unchanged instead.

Only solved frames are written; ``noisetail_frames`` gives their take frame indices.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io.axes import CORE_TO_Z_UP
from .rotations import axis_angle_to_matrix, matrix_to_axis_angle


def amass_arrays(motion, body=None, up: str = "z", gender: str = "neutral", *, pelvis_rest=None,
                 joint_names=None, body_name: str | None = None) -> dict:
    """The AMASS-style arrays. ``body`` gives the rest pelvis of ``motion.betas``, the joint names
    and the body's name; without it pass ``pelvis_rest`` (core axes) and ``joint_names``."""
    solved = motion.solved
    poses = np.array(motion.poses[solved], dtype=np.float64)
    trans = np.array(motion.trans[solved], dtype=np.float64)
    betas = np.asarray(motion.betas, dtype=np.float64)
    if body is not None:
        pelvis_rest = body.rest_joints(betas)[0, 0]
        joint_names = list(body.joint_names)
        body_name = body_name or body.name
    if pelvis_rest is None:
        raise ValueError("amass_arrays needs the body or the rest pelvis position")
    pelvis_rest = np.asarray(pelvis_rest, dtype=np.float64)
    if up == "z":
        poses[:, 0] = matrix_to_axis_angle(CORE_TO_Z_UP @ axis_angle_to_matrix(poses[:, 0]))
        trans = (pelvis_rest + trans) @ CORE_TO_Z_UP.T - pelvis_rest
    elif up != "y":
        raise ValueError(f"up must be 'z' (AMASS) or 'y' (NoiseTail core), got {up!r}")
    num_frames, num_joints = poses.shape[:2]
    return {
        "poses": poses.reshape(num_frames, num_joints * 3),
        "trans": trans,
        "betas": betas,
        "root_orient": poses[:, 0],
        "pose_body": poses[:, 1:22].reshape(num_frames, -1),
        "gender": np.array(gender),
        "mocap_framerate": np.array(float(getattr(motion, "fps", None) or motion.mocap_framerate)),
        "surface_model_type": np.array("smpl"),
        "joint_names": np.array(list(joint_names or [])),
        "noisetail_frames": np.asarray(motion.frames[solved], dtype=np.int64),
        "noisetail_up_axis": np.array(up),
        "noisetail_body": np.array(body_name or ""),
    }


def write_amass_npz(path, motion, body=None, up: str = "z", gender: str = "neutral", **kwargs) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **amass_arrays(motion, body, up=up, gender=gender, **kwargs))
    return path
