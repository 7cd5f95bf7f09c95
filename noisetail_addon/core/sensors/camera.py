"""Depth-sensor geometry: intrinsics, rigid transforms, projection and back-projection.

Conventions (one for every module in ``sensors``):

* Camera frame: OpenCV's - x right, y down, z forward (the viewing direction), metres.
* Pixels: ``u`` is the column, ``v`` the row, and a pixel's centre has integer coordinates
  (pixel (0, 0) covers [-0.5, 0.5]^2).
* Depth maps hold the z coordinate (not the range along the ray), as the Azure Kinect SDK
  reports it: ``P(p) = D(p) * K^-1 [u, v, 1]^T``. 0 (or NaN in float maps) means "no
  measurement" (saturated, out of range, invalidated).
* A sensor's pose is ``world_from_sensor``: ``x_world = R @ x_camera + t``; ``t`` is the
  sensor's optical centre in the world. The world is core's: metres, Y up.

Lens distortion is not modelled: the Azure Kinect SDK undistorts the depth camera's images on
request (``k4a_transformation``), and a real rig should feed undistorted frames here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rotations import axis_angle_to_matrix, matrix_to_axis_angle

# Azure Kinect depth-camera modes (resolution, nominal operating range in metres). The focal
# lengths are typical factory values of the NFOV modes; a real device reads its own.
AZURE_MODES = {
    "nfov_unbinned": {"width": 640, "height": 576, "fx": 504.0, "fy": 504.0, "range": (0.5, 3.86)},
    "nfov_binned": {"width": 320, "height": 288, "fx": 252.0, "fy": 252.0, "range": (0.5, 5.46)},
}


class SensorDataError(ValueError):
    """Malformed sensor input (frames, intrinsics, calibration, capture folder). The message
    names the field."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")

    def __reduce__(self):
        return SensorDataError, (self.field, self.problem)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one depth sensor (IR and depth share them: pixel-registered)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
                raise SensorDataError(f"intrinsics.{name}", f"must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise SensorDataError(f"intrinsics.{name}", f"must be a number, got {value!r}") from None
            if not np.isfinite(number):
                raise SensorDataError(f"intrinsics.{name}", f"must be finite, got {value!r}")
            object.__setattr__(self, name, number)
        if self.fx <= 0 or self.fy <= 0:
            raise SensorDataError("intrinsics.fx" if self.fx <= 0 else "intrinsics.fy",
                                  f"focal length must be positive, got {self.fx if self.fx <= 0 else self.fy!r}")

    @classmethod
    def azure(cls, mode: str = "nfov_unbinned") -> "Intrinsics":
        """Nominal intrinsics of an Azure Kinect depth mode (principal point at the centre)."""
        if mode not in AZURE_MODES:
            raise SensorDataError("mode", f"unknown Azure Kinect depth mode {mode!r}; known: {sorted(AZURE_MODES)}")
        spec = AZURE_MODES[mode]
        return cls(spec["width"], spec["height"], spec["fx"], spec["fy"],
                   (spec["width"] - 1) / 2.0, (spec["height"] - 1) / 2.0)

    @classmethod
    def from_dict(cls, data, field: str = "intrinsics") -> "Intrinsics":
        if not isinstance(data, dict):
            raise SensorDataError(field, f"must be an object with width, height, fx, fy, cx, cy; got {type(data).__name__}")
        missing = [key for key in ("width", "height", "fx", "fy", "cx", "cy") if key not in data]
        if missing:
            raise SensorDataError(field, f"missing {', '.join(missing)}")
        try:
            return cls(data["width"], data["height"], data["fx"], data["fy"], data["cx"], data["cy"])
        except SensorDataError as exc:
            raise SensorDataError(field + exc.field[len("intrinsics"):], exc.problem) from None

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy}

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the sensor's images."""
        return self.height, self.width

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points -> (..., 2) pixel coordinates (u, v). Points at or behind
        the camera give NaN."""
        points = np.asarray(points, dtype=np.float64)
        z = points[..., 2]
        safe = np.where(z > 1e-9, z, np.nan)
        return np.stack([self.fx * points[..., 0] / safe + self.cx,
                         self.fy * points[..., 1] / safe + self.cy], axis=-1)

    def backproject(self, u, v, depth) -> np.ndarray:
        """Pixel coordinates and z-depth -> (..., 3) camera-frame points."""
        u, v, depth = (np.asarray(a, dtype=np.float64) for a in (u, v, depth))
        return np.stack([(u - self.cx) / self.fx * depth, (v - self.cy) / self.fy * depth, depth], axis=-1)

    def pixel_rays(self, dtype=np.float32) -> np.ndarray:
        """(H, W, 3) unit viewing directions through every pixel centre."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        rays = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones(u.shape)], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return rays.astype(dtype)


@dataclass(frozen=True)
class RigidTransform:
    """``x_out = rotation @ x_in + translation`` (metres)."""

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self):
        rot = np.asarray(self.rotation, dtype=np.float64)
        trans = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if rot.shape != (3, 3):
            raise SensorDataError("rotation", f"must be 3x3, got shape {rot.shape}")
        if trans.shape != (3,):
            raise SensorDataError("translation", f"must have 3 entries, got shape {trans.shape}")
        if not (np.isfinite(rot).all() and np.isfinite(trans).all()):
            raise SensorDataError("rotation" if not np.isfinite(rot).all() else "translation", "must be finite")
        if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-4 or np.linalg.det(rot) < 0:
            raise SensorDataError("rotation", "must be a proper rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "rotation", rot)
        object.__setattr__(self, "translation", trans)

    @classmethod
    def identity(cls) -> "RigidTransform":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_rotvec(cls, rotvec, translation) -> "RigidTransform":
        return cls(axis_angle_to_matrix(np.asarray(rotvec, dtype=np.float64)), translation)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0)) -> "RigidTransform":
        """world_from_camera of a camera at ``eye`` looking at ``target`` (image y toward -up)."""
        eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, up)  # OpenCV: x right = forward x up (with y down)
        if np.linalg.norm(x) < 1e-9:
            raise SensorDataError("look_at", "viewing direction is parallel to up")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return cls(np.stack([x, y, z], axis=1), eye)

    @property
    def rotvec(self) -> np.ndarray:
        return matrix_to_axis_angle(self.rotation)

    @property
    def matrix(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.rotation
        out[:3, 3] = self.translation
        return out

    def apply(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64)
        return points @ self.rotation.T + self.translation

    def inverse(self) -> "RigidTransform":
        rot_t = self.rotation.T
        return RigidTransform(rot_t, -rot_t @ self.translation)

    def __matmul__(self, other: "RigidTransform") -> "RigidTransform":
        """(a @ b).apply(x) == a.apply(b.apply(x))."""
        return RigidTransform(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def to_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "translation": self.translation.tolist()}

    @classmethod
    def from_dict(cls, data, field: str) -> "RigidTransform":
        if not isinstance(data, dict) or "rotation" not in data or "translation" not in data:
            raise SensorDataError(field, "must be an object with 'rotation' (3x3) and 'translation' (3)")
        try:
            rot = np.asarray(data["rotation"], dtype=np.float64)
            trans = np.asarray(data["translation"], dtype=np.float64)
        except (TypeError, ValueError):
            raise SensorDataError(field, "rotation and translation must be numbers") from None
        try:
            return cls(rot, trans)
        except SensorDataError as exc:
            raise SensorDataError(f"{field}.{exc.field}", exc.problem) from None


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees of the rotation taking ``b`` to ``a``."""
    cos = (np.trace(np.asarray(a) @ np.asarray(b).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rigid_fit(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> RigidTransform:
    """Least-squares rigid transform with ``target ~ R @ source + t`` (Kabsch / Horn)."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mean_s = w @ source
    mean_t = w @ target
    cov = (target - mean_t).T @ ((source - mean_s) * w[:, None])
    u, _, vt = np.linalg.svd(cov)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ fix @ vt
    return RigidTransform(rot, mean_t - rot @ mean_s)
