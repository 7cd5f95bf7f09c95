"""A simulator of the paper's capture rig: K time-of-flight depth sensors (Azure Kinect-like)
around a capture volume, rendering 16-bit active-IR images and z-depth maps of retro-reflective
markers on a moving body, of a one-marker calibration wand and of the three floor markers of
the gravity Γ. It exists so that extraction, calibration and fusion run and are measured
without hardware, with the failure modes that make low-cost marker capture noisy:

* Depth noise growing with distance and falling with the returned signal
  (``sigma = (noise_base + noise_quad * r^2) * sqrt(reference_amplitude / amplitude)``),
  plus a small per-sensor systematic error (offset and scale), as the Azure Kinect's
  specification allows.
* Mixed pixels. A pixel on a body silhouette sees the body and what lies behind it: it reads
  the amplitude-weighted mean of the two ranges (flying pixels, ``flying_fraction`` of the
  silhouette, random coverage). A pixel in a marker's bloom measures the phase of the sum of
  the bloom's and the surface's returns (phasors at ``modulation_hz``, unwrapped next to the
  stronger one): close to the marker where the bloom dominates, biased where it fades; and a
  share ``contour_flying`` of the bloom pixels where it neither dominates nor fades reads the
  amplitude-weighted mean instead (phase unwrapping settling between the two returns): flying
  pixels in the markers' contours, worst for a marker seen against a far background.
* Saturation: where a marker saturates the IR image the depth is invalid (0), as on the
  device; around it the marker's bloom (an exponential halo, ``halo_px``) dominates the return
  and carries the marker's depth - only approximately: stray light in the optics gives each
  marker, in each sensor and frame, a range error of std ``halo_bias``.
* Markers missed at grazing angles: the return falls smoothly to nothing as the angle between
  the skin normal and the sensor grows from ``grazing_deg[0]`` to ``grazing_deg[1]``.
* Occlusion by the body, approximated by capsules between joints (``BODY_CAPSULES``); the same
  capsules are rendered into the depth and IR images.
* Multipath ghosts: floor reflections (a marker mirrored through the floor: the sensor sees
  its virtual image, at the mirror position) and specular glints on the body or the room.
* Random drop-outs (a marker hidden by clothing or, for the wand, by the operator).

Geometry: core's world (metres, Y up); the floor is y = 0; the room is a box of walls beyond
the sensors' range. The Γ lies on the floor with its corner at the origin, its short edge
along +X and its long edge along +Z, so that the calibrated world frame equals the simulator's
(``calibrate.gamma_frame``). Motion: ``walk`` (procedural: walking a circle with arm swings
and reaches) or an AMASS-style ``.npz`` (``poses``, ``trans``, optional ``betas`` and
``mocap_framerate``/``fps`` - a solved take or a corpus clip prepared by ``training.data``),
moved to the volume centre, on the free body with a marker layout (``cmu41``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..rotations import axis_angle_to_matrix, matrix_to_axis_angle
from .camera import AZURE_MODES, Intrinsics, RigidTransform, SensorDataError

SPEED_OF_LIGHT = 299_792_458.0
IR_SATURATION = 65535.0

# Body occluders: (name, endpoint A, endpoint B, radius). An endpoint is a joint or a weighted
# sum of joints {name: weight}. Radii are a little inside the free body's surface, so markers
# (on the skin plus their stand-off) sit outside their own limb.
BODY_CAPSULES = (
    ("head", "head", {"head": 1.8, "neck": -0.8}, 0.08),
    ("neck", "neck", "head", 0.05),
    ("torso", "pelvis", "spine3", 0.095),
    ("torso_left", {"pelvis": 0.5, "left_hip": 0.5}, {"spine3": 0.5, "left_shoulder": 0.5}, 0.085),
    ("torso_right", {"pelvis": 0.5, "right_hip": 0.5}, {"spine3": 0.5, "right_shoulder": 0.5}, 0.085),
    ("shoulder_left", "left_collar", "left_shoulder", 0.055),
    ("shoulder_right", "right_collar", "right_shoulder", 0.055),
    ("thigh_left", "left_hip", "left_knee", 0.065),
    ("thigh_right", "right_hip", "right_knee", 0.065),
    ("shin_left", "left_knee", "left_ankle", 0.045),
    ("shin_right", "right_knee", "right_ankle", 0.045),
    ("foot_left", "left_ankle", "left_foot", 0.035),
    ("foot_right", "right_ankle", "right_foot", 0.035),
    ("upper_arm_left", "left_shoulder", "left_elbow", 0.042),
    ("upper_arm_right", "right_shoulder", "right_elbow", 0.042),
    ("forearm_left", "left_elbow", "left_wrist", 0.032),
    ("forearm_right", "right_elbow", "right_wrist", 0.032),
    ("hand_left", "left_wrist", "left_hand", 0.03),
    ("hand_right", "right_wrist", "right_hand", 0.03),
)

# The Γ of floor markers (metres): corner at the origin, short edge along +X, long along +Z.
GAMMA_SHORT = 0.40
GAMMA_LONG = 0.60


@dataclass
class SimConfig:
    """Everything the simulator draws from; the defaults model three Azure Kinects (NFOV
    unbinned) on tripods around a 2 m wide volume."""

    sensors: int = 3
    mode: str = "nfov_unbinned"
    fps: float = 30.0
    seconds: float = 3.0                 # the take
    motion: str = "walk"                 # 'walk' or an AMASS-style .npz (load_motion_file)
    recentre: bool = True                # a file's path is moved to the volume centre
    layout: str = "cmu41"
    body: str = ""                       # '' = the free body
    subject_shape_sigma: float = 0.5     # betas ~ N(0, sigma^2) for the walk
    rig_radius: float = 2.6              # m, sensors on a circle around the volume centre
    rig_height: float = 1.9              # m
    rig_arc_deg: float = 360.0           # sensors spread evenly over this arc
    rig_jitter: float = 0.15             # m, random displacement of each tripod
    target_height: float = 0.95          # m, where the sensors look
    volume_centre: tuple = (0.2, 0.0, 0.3)
    walk_radius: float = 0.7             # m, the walk's circle around the volume centre
    marker_radius: float = 0.007         # m (14 mm markers)
    halo_px: float = 0.7                 # bloom decay length, pixels
    marker_gain: float = 64.0 * IR_SATURATION  # peak IR = gain * reflectivity / range^2
    illumination: float = 5000.0         # surface IR = illumination * albedo * cos / range^2
    modulation_hz: float = 200e6
    noise_base: float = 0.001            # m
    noise_quad: float = 0.0015           # m per m^2
    reference_amplitude: float = 400.0   # IR counts at which the noise model holds as written
    ir_noise: float = 0.02               # relative IR noise (plus 4 counts)
    halo_bias: float = 0.004             # m, std of the error of the range a marker's bloom carries
    depth_bias: float = 0.003            # m, std of each sensor's systematic offset
    depth_scale: float = 0.001           # std of each sensor's systematic scale error
    grazing_deg: tuple = (60.0, 85.0)    # return fades from 1 to 0 between these angles
    occlusion_margin: float = 0.03       # m, the last stretch of a line of sight not tested
    flying_fraction: float = 0.7         # silhouette pixels that mix body and background
    contour_flying: float = 0.3          # bloom pixels whose range settles between marker and surface
    ghost_rate: float = 0.5              # multipath ghosts per sensor and frame (Poisson)
    mirror_share: float = 0.6            # of them floor reflections; the rest glints
    dropout: float = 0.02                # random marker drop-outs per sensor and frame
    wand_seconds: float = 20.0
    wand_fps: float = 10.0               # the wand capture is recorded decimated
    wand_dropout: float = 0.05           # the operator hiding the wand
    floor_frames: int = 10

    def __post_init__(self):
        if not isinstance(self.sensors, (int, np.integer)) or self.sensors < 2:
            raise SensorDataError("sensors", f"need at least 2 sensors, got {self.sensors!r}")
        if self.mode not in AZURE_MODES:
            raise SensorDataError("mode", f"unknown mode {self.mode!r}; known: {sorted(AZURE_MODES)}")
        for name in ("fps", "wand_fps", "marker_radius"):
            if not getattr(self, name) > 0:
                raise SensorDataError(name, f"must be positive, got {getattr(self, name)!r}")
        for name in ("seconds", "wand_seconds"):
            if not getattr(self, name) >= 0:
                raise SensorDataError(name, f"must be non-negative, got {getattr(self, name)!r}")

    @property
    def range_limits(self) -> tuple[float, float]:
        return AZURE_MODES[self.mode]["range"]


@dataclass
class SimSensor:
    name: str
    intrinsics: Intrinsics
    world_from_sensor: RigidTransform
    depth_bias: float = 0.0
    depth_scale: float = 0.0


@dataclass
class Emitter:
    """Bright blobs to render in one sensor's frame (arrays of E)."""

    camera: np.ndarray      # (E, 3) centre, camera frame
    radius: np.ndarray      # (E,) m
    peak: np.ndarray        # (E,) IR counts before saturation
    range: np.ndarray       # (E,) m, measured range of the return (near surface)


def make_rig(config: SimConfig, rng: np.random.Generator) -> list[SimSensor]:
    """K sensors on a circle, each looking at the volume centre at ``target_height``."""
    intrinsics = Intrinsics.azure(config.mode)
    centre = np.asarray(config.volume_centre, dtype=np.float64)
    k = config.sensors
    arc = np.radians(config.rig_arc_deg)
    full = abs(config.rig_arc_deg - 360.0) < 1e-9
    angles = (np.arange(k) * arc / (k if full else max(k - 1, 1))) - (0 if full else arc / 2)
    angles = angles + rng.uniform(-0.1, 0.1, k)
    rig = []
    for i, angle in enumerate(angles):
        eye = centre + np.array([config.rig_radius * np.sin(angle), 0.0, config.rig_radius * np.cos(angle)])
        eye[1] = config.rig_height
        eye = eye + rng.normal(0.0, config.rig_jitter / np.sqrt(3), 3) * np.array([1.0, 0.5, 1.0])
        target = centre + np.array([0.0, config.target_height, 0.0]) + rng.normal(0, 0.1, 3) * np.array([1, 0.3, 1])
        pose = RigidTransform.look_at(eye, target)
        roll = RigidTransform.from_rotvec([0.0, 0.0, rng.normal(0.0, 0.03)], np.zeros(3))
        pose = pose @ roll
        rig.append(SimSensor(f"sensor{i}", intrinsics, pose,
                             float(rng.normal(0.0, config.depth_bias)), float(rng.normal(0.0, config.depth_scale))))
    return rig


# --- geometry -------------------------------------------------------------------------------

def capsule_points(joints: np.ndarray, joint_names) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, C, 3) endpoints A, B and (C,) radii of ``BODY_CAPSULES`` for (F, J, 3) joints."""
    index = {name: i for i, name in enumerate(joint_names)}

    def endpoint(spec):
        if isinstance(spec, str):
            return joints[:, index[spec]]
        return sum(weight * joints[:, index[name]] for name, weight in spec.items())

    a = np.stack([endpoint(c[1]) for c in BODY_CAPSULES], axis=1)
    b = np.stack([endpoint(c[2]) for c in BODY_CAPSULES], axis=1)
    return a, b, np.array([c[3] for c in BODY_CAPSULES])


def segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Distance between segments [p0, p1] and [q0, q1], broadcast over leading axes."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i", d1, d1)
    e = np.einsum("...i,...i", d2, d2)
    f = np.einsum("...i,...i", d2, r)
    c = np.einsum("...i,...i", d1, r)
    b = np.einsum("...i,...i", d1, d2)
    denom = a * e - b * b
    safe_a = np.maximum(a, 1e-12)
    safe_e = np.maximum(e, 1e-12)
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.maximum(denom, 1e-12), 0.0, 1.0), 0.0)
    t = (b * s + f) / safe_e
    s = np.where(t < 0.0, np.clip(-c / safe_a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / safe_a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    diff = (p0 + d1 * s[..., None]) - (q0 + d2 * t[..., None])
    return np.linalg.norm(diff, axis=-1)


def ray_capsule(rays: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """Ranges along unit rays from the origin to a capsule (inf where missed). rays (N, 3)."""
    ba = b - a
    oa = -a
    baba = ba @ ba
    bard = rays @ ba
    baoa = ba @ oa
    rdoa = rays @ oa
    oaoa = oa @ oa
    qa = baba - bard * bard
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa * baoa - radius * radius * baba
    h = qb * qb - qa * qc
    hit = h >= 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-qb - np.sqrt(np.where(hit, h, 0.0))) / np.where(np.abs(qa) > 1e-12, qa, 1e-12)
        y = baoa + t * bard
        body = hit & (y > 0.0) & (y < baba)
        # End caps: the sphere at the end the cylinder hit lies beyond.
        oc = np.where((y <= 0.0)[:, None], oa, -b)
        cb = np.einsum("ij,ij->i", rays, oc)
        cc = np.einsum("ij,ij->i", oc, oc) - radius * radius
        ch = cb * cb - cc
        cap = hit & ~body & (ch > 0.0)
        t_cap = -cb - np.sqrt(np.where(cap, ch, 0.0))
    out = np.full(len(rays), np.inf)
    out[body] = t[body]
    out[cap] = t_cap[cap]
    out[out <= 0.0] = np.inf
    return out


def grazing_factor(cos_angle: np.ndarray, grazing_deg) -> np.ndarray:
    lo, hi = np.cos(np.radians(grazing_deg[0])), np.cos(np.radians(grazing_deg[1]))
    x = np.clip((cos_angle - hi) / (lo - hi), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def line_of_sight(eye: np.ndarray, points: np.ndarray, cap_a: np.ndarray, cap_b: np.ndarray,
                  cap_r: np.ndarray, margin: float) -> np.ndarray:
    """(M,) True where no capsule blocks the segment from ``eye`` to each point (its last
    ``margin`` metres excluded)."""
    if len(cap_r) == 0 or len(points) == 0:
        return np.ones(len(points), dtype=bool)
    direction = points - eye
    length = np.linalg.norm(direction, axis=-1, keepdims=True)
    end = eye + direction * np.clip((length - margin) / np.maximum(length, 1e-9), 0.0, 1.0)
    dist = segment_distance(eye[None, None], end[:, None], cap_a[None], cap_b[None])
    return ~(dist < cap_r[None]).any(axis=1)


# --- rendering ------------------------------------------------------------------------------

class SensorRenderer:
    """Renders one sensor's IR image and depth map (Azure conventions: uint16 IR counts,
    uint16 z-depth in mm, 0 = invalid)."""

    NOISE_BANK = 2

    def __init__(self, sensor: SimSensor, config: SimConfig, rng: np.random.Generator):
        self.sensor = sensor
        self.config = config
        self.rng = rng
        intr = sensor.intrinsics
        self.shape = intr.shape
        self.rays = intr.pixel_rays(np.float64).reshape(-1, 3)
        self.rays_z = self.rays[:, 2].astype(np.float32)
        self.camera_from_world = sensor.world_from_sensor.inverse()
        self.wavelength = SPEED_OF_LIGHT / (4.0 * np.pi * config.modulation_hz)  # m per radian
        rays_world = self.rays @ sensor.world_from_sensor.rotation.T
        eye = sensor.world_from_sensor.translation
        # The room: floor y = 0 (albedo 0.35), walls of a 9 m box and a 3 m ceiling (0.5).
        best = np.full(len(self.rays), np.inf)
        albedo = np.zeros(len(self.rays))
        cosine = np.ones(len(self.rays))
        planes = [((0, 1, 0), 0.0, 0.35), ((0, -1, 0), -3.0, 0.5), ((1, 0, 0), -4.5, 0.5), ((-1, 0, 0), -4.5, 0.5),
                  ((0, 0, 1), -4.5, 0.5), ((0, 0, -1), -4.5, 0.5)]
        for normal, offset, alb in planes:
            normal = np.asarray(normal, dtype=np.float64)
            denom = rays_world @ normal
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (offset - eye @ normal) / denom
            ok = (denom < -1e-9) & (t > 0) & (t < best)
            best[ok] = t[ok]
            albedo[ok] = alb
            cosine[ok] = -denom[ok]
        self.background_range = best
        self.background_amp = config.illumination * albedo * cosine / np.maximum(best, 0.1) ** 2
        size = self.shape[0] * self.shape[1]
        self.noise = rng.standard_normal(self.NOISE_BANK * size + 1024).astype(np.float32)

    def _noise(self, size: int) -> np.ndarray:
        start = int(self.rng.integers(0, len(self.noise) - size))
        return self.noise[start:start + size]

    def _mix(self, a1, r1, a2, r2):
        """Range measured for two returns (amplitude, range): the phase of their phasor sum,
        unwrapped next to the stronger one."""
        lam = self.wavelength
        dominant = np.where(a1 >= a2, r1, r2)
        phase = np.angle(a1 * np.exp(1j * (r1 - dominant) / lam) + a2 * np.exp(1j * (r2 - dominant) / lam))
        return dominant + phase * lam

    def render(self, emitters: Emitter | None, capsules: tuple | None) -> tuple[np.ndarray, np.ndarray]:
        config = self.config
        height, width = self.shape
        intr = self.sensor.intrinsics
        rng_range = self.background_range.copy()
        amp = self.background_amp.copy()

        # Body capsules, each ray-cast inside its projected bounding box.
        body_box = None
        if capsules is not None:
            cam_a, cam_b, radii = capsules
            body = np.zeros(height * width, dtype=bool)
            for a, b, r in zip(cam_a, cam_b, radii):
                if min(a[2], b[2]) < 0.15:
                    continue
                uv = intr.project(np.stack([a, b]))
                pad = intr.fx * r / min(a[2], b[2]) + 2
                u0, v0 = np.floor(uv.min(axis=0) - pad).astype(int)
                u1, v1 = np.ceil(uv.max(axis=0) + pad).astype(int)
                u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width - 1), min(v1, height - 1)
                if u1 < u0 or v1 < v0:
                    continue
                ids = (np.arange(v0, v1 + 1)[:, None] * width + np.arange(u0, u1 + 1)[None]).reshape(-1)
                t = ray_capsule(self.rays[ids], a, b, r)
                closer = t < rng_range[ids]
                ids, t = ids[closer], t[closer]
                rng_range[ids] = t
                amp[ids] = config.illumination * 0.6 * 0.8 / t ** 2
                body[ids] = True
                box = (u0, v0, u1, v1)
                body_box = box if body_box is None else (min(body_box[0], u0), min(body_box[1], v0),
                                                         max(body_box[2], u1), max(body_box[3], v1))
            if body_box is not None:
                # Flying pixels: silhouette pixels see both the body and what lies behind it.
                u0, v0, u1, v1 = body_box
                u0, v0, u1, v1 = max(u0 - 1, 0), max(v0 - 1, 0), min(u1 + 1, width - 1), min(v1 + 1, height - 1)
                block = body.reshape(height, width)[v0:v1 + 1, u0:u1 + 1]
                edge = np.zeros_like(block)
                edge[:, 1:] |= block[:, 1:] != block[:, :-1]
                edge[:, :-1] |= block[:, 1:] != block[:, :-1]
                edge[1:] |= block[1:] != block[:-1]
                edge[:-1] |= block[1:] != block[:-1]
                edge &= block
                rr, cc = np.nonzero(edge)
                ids = (rr + v0) * width + (cc + u0)
                ids = ids[self.rng.random(len(ids)) < config.flying_fraction]
                cover = self.rng.uniform(0.15, 0.85, len(ids))
                bg_r, bg_a = self.background_range[ids], self.background_amp[ids]
                # The classic mixed pixel: the amplitude-weighted mean of the two ranges.
                fg = amp[ids] * cover
                bg = bg_a * (1 - cover)
                rng_range[ids] = (fg * rng_range[ids] + bg * bg_r) / np.maximum(fg + bg, 1e-9)
                amp[ids] = amp[ids] * cover + bg_a * (1 - cover)

        # Markers (and ghosts): saturated discs with an exponential bloom that carries their range.
        if emitters is not None and len(emitters.peak):
            uv = intr.project(emitters.camera)
            radius_px = intr.fx * emitters.radius / emitters.camera[:, 2]
            reach = radius_px + config.halo_px * np.log(np.maximum(emitters.peak, 2.0) / 2.0)
            half = int(min(np.ceil(reach.max()) + 1, 24))
            offs = np.arange(-half, half + 1)
            cu = np.rint(uv[:, 0]).astype(int)
            cv = np.rint(uv[:, 1]).astype(int)
            pu = cu[:, None, None] + offs[None, None, :]
            pv = cv[:, None, None] + offs[None, :, None]
            du = pu - uv[:, 0, None, None]
            dv = pv - uv[:, 1, None, None]
            dist = np.sqrt(du * du + dv * dv)
            a_m = emitters.peak[:, None, None] * np.exp(-np.maximum(dist - radius_px[:, None, None], 0.0) / config.halo_px)
            inside = (pu >= 0) & (pu < width) & (pv >= 0) & (pv < height) & (a_m > 2.0)
            shape = a_m.shape
            ids = (np.broadcast_to(pv, shape) * width + np.broadcast_to(pu, shape))[inside]
            weights = a_m[inside]
            ranges = np.broadcast_to(emitters.range[:, None, None], shape)[inside]
            uniq, inv = np.unique(ids, return_inverse=True)
            a_sum = np.bincount(inv, weights)
            r_mean = np.bincount(inv, weights * ranges) / a_sum
            mixed = self._mix(a_sum, r_mean, amp[uniq], rng_range[uniq])
            if config.contour_flying > 0:
                # Where the bloom is strong but not overwhelming, the multi-frequency phase
                # unwrapping sometimes settles between the two returns: flying pixels around
                # markers, the outliers the paper's MAD test removes.
                share = a_sum / (a_sum + amp[uniq])
                fly = (share > 0.3) & (share < 0.97) & (self.rng.random(len(uniq)) < config.contour_flying)
                linear = share * r_mean + (1.0 - share) * rng_range[uniq]
                mixed = np.where(fly, linear, mixed)
            rng_range[uniq] = mixed
            amp[uniq] = amp[uniq] + a_sum

        # Sensor response: systematic error, noise, saturation, range limits, quantisation
        # (float32 over the whole image: this is most of the cost).
        size = height * width
        rng32 = rng_range.astype(np.float32)
        amp32 = amp.astype(np.float32)
        scale = np.sqrt(np.float32(config.reference_amplitude) / np.maximum(amp32, np.float32(1.0)))
        np.clip(scale, np.float32(0.3), np.float32(3.0), out=scale)
        scale *= np.float32(config.noise_base) + np.float32(config.noise_quad) * rng32 * rng32
        measured = rng32 * np.float32(1.0 + self.sensor.depth_scale) + np.float32(self.sensor.depth_bias)
        measured += scale * self._noise(size)
        ir = amp32 * (np.float32(1.0) + np.float32(config.ir_noise) * self._noise(size))
        ir += np.float32(4.0) * self._noise(size)
        low, high = config.range_limits
        invalid = (ir >= IR_SATURATION) | (amp32 < 15.0) | (measured < low) | (measured > high) | ~np.isfinite(measured)
        depth = measured * self.rays_z
        depth *= np.float32(1000.0)
        depth[invalid] = 0.0
        np.clip(ir, 0, IR_SATURATION, out=ir)
        return (np.rint(ir).astype(np.uint16).reshape(height, width),
                np.rint(depth).astype(np.uint16).reshape(height, width))


# --- motion ---------------------------------------------------------------------------------

def _rot(axis: str, angle) -> np.ndarray:
    angle = np.asarray(angle, dtype=np.float64)
    vec = np.zeros(angle.shape + (3,))
    vec[..., "xyz".index(axis)] = angle
    return axis_angle_to_matrix(vec)


def walk_motion(num_frames: int, fps: float, centre, radius: float, num_joints: int, joint_names,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(poses (F, J, 3) axis-angle, trans (F, 3)): walking a circle with arm swings, and every
    few seconds a two-second reach overhead."""
    t = np.arange(num_frames) / fps
    speed = 0.8
    omega = speed / radius
    phi0 = rng.uniform(0, 2 * np.pi)
    phi = phi0 + omega * t
    gait = 2 * np.pi * 0.9 * t
    index = {name: i for i, name in enumerate(joint_names)}
    rot = np.broadcast_to(np.eye(3), (num_frames, num_joints, 3, 3)).copy()
    rot[:, index["pelvis"]] = _rot("y", phi + np.pi / 2) @ _rot("x", 0.05 * np.ones_like(t))
    swing = np.sin(gait)
    rot[:, index["left_hip"]] = _rot("x", -0.45 * swing)
    rot[:, index["right_hip"]] = _rot("x", 0.45 * swing)
    rot[:, index["left_knee"]] = _rot("x", 0.1 + 0.6 * np.maximum(0.0, np.sin(gait + np.pi / 3)))
    rot[:, index["right_knee"]] = _rot("x", 0.1 + 0.6 * np.maximum(0.0, np.sin(gait + np.pi + np.pi / 3)))
    rot[:, index["spine2"]] = _rot("y", 0.12 * swing)
    rot[:, index["head"]] = _rot("x", 0.1 * np.sin(0.5 * gait))
    # Reaches: a smooth bump 0 -> 1 -> 0 over 2 s, every 5 s.
    cycle = np.mod(t + rng.uniform(0, 5), 5.0)
    reach = np.where(cycle < 2.0, np.sin(np.pi * cycle / 2.0) ** 2, 0.0)
    lower = -1.25 + 2.3 * reach
    rot[:, index["left_shoulder"]] = _rot("x", 0.35 * swing * (1 - reach)) @ _rot("z", lower)
    rot[:, index["right_shoulder"]] = _rot("x", -0.35 * swing * (1 - reach)) @ _rot("z", -lower)
    rot[:, index["left_elbow"]] = _rot("y", -0.35 - 0.2 * (1 + swing) * (1 - reach))
    rot[:, index["right_elbow"]] = _rot("y", 0.35 + 0.2 * (1 - swing) * (1 - reach))
    centre = np.asarray(centre, dtype=np.float64)
    trans = np.stack([centre[0] + radius * np.sin(phi), -0.03 + 0.015 * np.cos(2 * gait),
                      centre[2] + radius * np.cos(phi)], axis=1)
    return matrix_to_axis_angle(rot), trans


def load_motion_file(path, num_frames: int, fps: float, num_joints: int, recentre=None):
    """(poses, trans, betas or None) from an AMASS-style .npz (``poses``, ``trans``, optional
    ``betas``, ``mocap_framerate`` or ``fps``: a solved take, a clip prepared by
    ``python -m training.data prepare``), nearest frames at ``fps``. ``recentre`` (x, z): the
    horizontal centre of the path's bounding box is moved there."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError) as exc:
        raise SensorDataError("motion", f"{path}: cannot read as .npz ({exc})") from None
    for key in ("poses", "trans"):
        if key not in arrays:
            raise SensorDataError(f"motion.{key}", f"{path} has no '{key}' array (need poses (F, J, 3) and trans (F, 3))")
    poses = np.asarray(arrays["poses"], dtype=np.float64)
    poses = poses.reshape(len(poses), -1, 3)[:, :num_joints]
    trans = np.asarray(arrays["trans"], dtype=np.float64)
    if poses.shape[1] != num_joints or trans.shape != (len(poses), 3):
        raise SensorDataError("motion.poses", f"{path}: poses {poses.shape} / trans {trans.shape} do not fit a {num_joints}-joint body")
    rate = float(arrays.get("mocap_framerate", arrays.get("fps", fps)))
    source = np.minimum(np.rint(np.arange(num_frames) * rate / fps).astype(int), len(poses) - 1)
    betas = arrays.get("betas")
    trans = trans[source]
    if recentre is not None and len(trans):
        middle = 0.5 * (trans.min(axis=0) + trans.max(axis=0))
        trans = trans + np.array([recentre[0] - middle[0], 0.0, recentre[1] - middle[2]])
    return poses[source], trans, None if betas is None else np.asarray(betas, dtype=np.float64).reshape(-1)


@dataclass
class BodyTrajectory:
    markers: np.ndarray     # (F, M, 3)
    normals: np.ndarray     # (F, M, 3)
    joints: np.ndarray      # (F, J, 3)
    labels: list
    joint_names: list


def body_trajectory(config: SimConfig, num_frames: int, rng: np.random.Generator) -> BodyTrajectory:
    from ..body import load_body
    from ..layouts import LayoutLandmarks, load_layout

    if num_frames < 1:
        raise SensorDataError("seconds", f"the take needs at least one frame, got {num_frames}")
    body = load_body(config.body or None)
    layout = load_layout(config.layout, body)
    landmarks = LayoutLandmarks(body, layout)
    betas = rng.normal(0.0, config.subject_shape_sigma, body.num_betas)
    if config.motion == "walk":
        poses, trans = walk_motion(num_frames, config.fps, config.volume_centre, config.walk_radius,
                                   body.num_joints, body.joint_names, rng)
    else:
        centre = config.volume_centre
        poses, trans, file_betas = load_motion_file(config.motion, num_frames, config.fps, body.num_joints,
                                                    (centre[0], centre[2]) if config.recentre else None)
        betas = np.zeros(body.num_betas)  # the file's subject (or the mean body it was retargeted to)
        if file_betas is not None:
            betas[:min(len(file_betas), body.num_betas)] = file_betas[:body.num_betas]
    markers, normals, joints = [], [], []
    for start in range(0, num_frames, 256):
        stop = min(start + 256, num_frames)
        result = landmarks.compute(betas[None], poses[start:stop], trans[start:stop])
        markers.append(result.markers)
        normals.append(result.normals)
        joints.append(result.body.joints)
    markers, normals, joints = np.concatenate(markers), np.concatenate(normals), np.concatenate(joints)
    if config.motion == "walk":
        # The procedural gait does not plant its feet: lift each frame so that no marker is
        # below its own radius above the floor.
        lift = np.maximum(0.0, config.marker_radius + 0.005 - markers[..., 1].min(axis=1))
        markers[..., 1] += lift[:, None]
        joints[..., 1] += lift[:, None]
    return BodyTrajectory(markers, normals, joints, list(layout.landmark_labels[:layout.num_markers]),
                          list(body.joint_names))


def wand_path(config: SimConfig, num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """(F, 3) a wand tip waved through the volume: random sums of slow sinusoids."""
    t = np.arange(num_frames) / config.wand_fps
    centre = np.asarray(config.volume_centre, dtype=np.float64)
    out = np.zeros((num_frames, 3))
    spans = (1.0, 0.75, 1.0)
    mids = (centre[0], 1.1, centre[2])
    for axis in range(3):
        freqs = rng.uniform(0.03, 0.25, 3)
        phases = rng.uniform(0, 2 * np.pi, 3)
        wave = sum(np.sin(2 * np.pi * f * t + p) for f, p in zip(freqs, phases)) / 3.0
        out[:, axis] = mids[axis] + spans[axis] * np.clip(wave * 1.6, -1.0, 1.0)
    return out


def gamma_markers(marker_radius: float) -> dict[str, np.ndarray]:
    """World positions of the Γ's marker centres (resting on the floor)."""
    lift = np.array([0.0, marker_radius, 0.0])
    return {"corner": lift.copy(), "short": np.array([GAMMA_SHORT, 0.0, 0.0]) + lift,
            "long": np.array([0.0, 0.0, GAMMA_LONG]) + lift}


# --- the capture ----------------------------------------------------------------------------

@dataclass
class FrameTruth:
    """What one synchronised frame contained (for evaluation, never read by the pipeline)."""

    points: np.ndarray              # (M, 3) world marker centres
    rendered: np.ndarray            # (K, M) bool, drawn into that sensor's images (may still be faint)
    peak: np.ndarray                # (K, M) IR peak of the drawn marker (0 where not drawn)
    ghosts: np.ndarray              # (G, 3) world positions where the ghosts' returns put them
    ghost_sensor: np.ndarray        # (G,) int
    ghost_kind: np.ndarray          # (G,) int: 0 floor reflection, 1 glint


@dataclass
class Simulator:
    config: SimConfig
    seed: int = 0
    rig: list = field(default_factory=list)

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        if not self.rig:
            self.rig = make_rig(self.config, self.rng)
        self.renderers = [SensorRenderer(sensor, self.config, self.rng) for sensor in self.rig]

    @property
    def intrinsics(self) -> list[Intrinsics]:
        return [sensor.intrinsics for sensor in self.rig]

    def _visible(self, k: int, points: np.ndarray, normals, capsules_world,
                 dropout: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(drawn mask, peak IR) of points in sensor k."""
        config = self.config
        sensor = self.rig[k]
        eye = sensor.world_from_sensor.translation
        cam = self.renderers[k].camera_from_world.apply(points)
        uv = sensor.intrinsics.project(cam)
        in_view = (cam[:, 2] > 0.2) & (uv[:, 0] > -2) & (uv[:, 0] < sensor.intrinsics.width + 1) \
            & (uv[:, 1] > -2) & (uv[:, 1] < sensor.intrinsics.height + 1)
        to_eye = eye - points
        dist = np.linalg.norm(to_eye, axis=1)
        factor = np.ones(len(points))
        if normals is not None:
            factor = grazing_factor(np.einsum("ij,ij->i", normals, to_eye) / dist, config.grazing_deg)
        clear = np.ones(len(points), dtype=bool)
        if capsules_world is not None:
            clear = line_of_sight(eye, points, *capsules_world, margin=config.occlusion_margin)
        dropout = config.dropout if dropout is None else dropout
        drawn = in_view & clear & (factor > 0) & (self.rng.random(len(points)) >= dropout)
        reflectivity = self.rng.uniform(0.7, 1.3, len(points))
        peak = np.where(drawn, config.marker_gain * reflectivity * factor / np.maximum(dist, 0.1) ** 2, 0.0)
        return drawn, peak

    def frame(self, points: np.ndarray, normals=None, joints=None, joint_names=None, *,
              ghosts: bool = True, dropout: float | None = None):
        """Render one synchronised frame of every sensor: (ir (K, H, W), depth (K, H, W), truth)."""
        config = self.config
        caps_world = None
        if joints is not None:
            a, b, r = capsule_points(joints[None], joint_names)
            caps_world = (a[0], b[0], r)
        irs, depths, drawn_all, peaks = [], [], [], []
        ghost_pos, ghost_sensor, ghost_kind = [], [], []
        for k, renderer in enumerate(self.renderers):
            drawn, peak = self._visible(k, points, normals, caps_world, dropout)
            cam = renderer.camera_from_world.apply(points[drawn])
            radius = np.full(len(cam), config.marker_radius)
            stray = self.rng.normal(0.0, config.halo_bias, len(cam)) if config.halo_bias > 0 else 0.0
            emit_cam, emit_r, emit_peak = [cam], [radius], [peak[drawn]]
            emit_range = [np.linalg.norm(cam, axis=1) - radius + stray]
            if ghosts and config.ghost_rate > 0:
                for pos, kind, amp in self._ghosts(k, points[drawn], caps_world):
                    gcam = renderer.camera_from_world.apply(pos[None])
                    guv = renderer.sensor.intrinsics.project(gcam)[0]
                    if not (gcam[0, 2] > 0.2 and 0 <= guv[0] < renderer.shape[1] and 0 <= guv[1] < renderer.shape[0]):
                        continue
                    rad = config.marker_radius * self.rng.uniform(0.4, 1.0)
                    emit_cam.append(gcam)
                    emit_r.append(np.array([rad]))
                    emit_peak.append(np.array([amp]))
                    emit_range.append(np.linalg.norm(gcam, axis=1) - (rad if kind == 0 else 0.0))
                    ghost_pos.append(pos)
                    ghost_sensor.append(k)
                    ghost_kind.append(kind)
            emitters = Emitter(np.concatenate(emit_cam), np.concatenate(emit_r), np.concatenate(emit_peak),
                               np.concatenate(emit_range))
            caps_cam = None
            if caps_world is not None:
                inv = renderer.camera_from_world
                caps_cam = (inv.apply(caps_world[0]), inv.apply(caps_world[1]), caps_world[2])
            ir, depth = renderer.render(emitters, caps_cam)
            irs.append(ir)
            depths.append(depth)
            drawn_all.append(drawn)
            peaks.append(peak)
        truth = FrameTruth(points, np.stack(drawn_all), np.stack(peaks),
                           np.array(ghost_pos).reshape(-1, 3), np.array(ghost_sensor, dtype=np.int64),
                           np.array(ghost_kind, dtype=np.int64))
        return np.stack(irs), np.stack(depths), truth

    def _ghosts(self, k: int, drawn_points: np.ndarray, caps_world):
        """Multipath ghosts for sensor k: (world position of the return, kind, peak IR)."""
        config = self.config
        count = self.rng.poisson(config.ghost_rate)
        eye = self.rig[k].world_from_sensor.translation
        out = []
        for _ in range(count):
            if self.rng.random() < config.mirror_share and len(drawn_points):
                real = drawn_points[self.rng.integers(len(drawn_points))]
                virtual = real * np.array([1.0, -1.0, 1.0])
                dist = np.linalg.norm(virtual - eye)
                amp = config.marker_gain * 10 ** self.rng.uniform(-1.3, -0.2) / dist ** 2
                out.append((virtual, 0, amp))
            else:
                # A glint: on a body capsule facing the sensor, or on the floor.
                if caps_world is not None and self.rng.random() < 0.6:
                    c = self.rng.integers(len(caps_world[2]))
                    s = self.rng.random()
                    axis_point = caps_world[0][c] * (1 - s) + caps_world[1][c] * s
                    towards = eye - axis_point
                    towards /= np.linalg.norm(towards)
                    pos = axis_point + towards * caps_world[2][c]
                else:
                    centre = np.asarray(config.volume_centre, dtype=np.float64)
                    pos = centre + np.array([self.rng.uniform(-1.5, 1.5), 0.0, self.rng.uniform(-1.5, 1.5)])
                dist = np.linalg.norm(pos - eye)
                amp = config.marker_gain * 10 ** self.rng.uniform(-1.0, 0.0) / dist ** 2
                out.append((pos, 1, amp))
        return out

    # Sequences -----------------------------------------------------------------------------

    def take(self, num_frames: int | None = None):
        """Generator of (ir, depth, truth) for the take, plus ``self.trajectory``."""
        config = self.config
        frames = int(round(config.seconds * config.fps)) if num_frames is None else num_frames
        self.trajectory = body_trajectory(config, frames, self.rng)
        traj = self.trajectory
        for i in range(frames):
            yield self.frame(traj.markers[i], traj.normals[i], traj.joints[i], traj.joint_names)

    def wand(self, num_frames: int | None = None):
        config = self.config
        frames = int(round(config.wand_seconds * config.wand_fps)) if num_frames is None else num_frames
        path = wand_path(config, frames, self.rng)
        self.wand_positions = path
        for i in range(frames):
            yield self.frame(path[i:i + 1], dropout=config.wand_dropout)

    def floor(self, num_frames: int | None = None):
        config = self.config
        frames = config.floor_frames if num_frames is None else num_frames
        gamma = gamma_markers(config.marker_radius)
        points = np.stack([gamma["corner"], gamma["short"], gamma["long"]])
        up = np.tile(np.array([0.0, 1.0, 0.0]), (3, 1))
        for _ in range(frames):
            yield self.frame(points, up, ghosts=False, dropout=0.0)


def config_dict(config: SimConfig) -> dict:
    out = asdict(config)
    out["volume_centre"] = list(config.volume_centre)
    out["grazing_deg"] = list(config.grazing_deg)
    return out


# --- writing a simulated capture -----------------------------------------------------------

def _stack_truth(prefix: str, truths: list[FrameTruth]) -> dict:
    out = {f"{prefix}_points": np.stack([t.points for t in truths]) if truths else np.zeros((0, 0, 3)),
           f"{prefix}_rendered": np.stack([t.rendered for t in truths]) if truths else np.zeros((0, 0, 0), bool),
           f"{prefix}_peak": np.stack([t.peak for t in truths]) if truths else np.zeros((0, 0, 0))}
    frame = [np.full(len(t.ghosts), i, dtype=np.int64) for i, t in enumerate(truths)]
    out[f"{prefix}_ghost_frame"] = np.concatenate(frame) if frame else np.zeros(0, dtype=np.int64)
    out[f"{prefix}_ghost_sensor"] = np.concatenate([t.ghost_sensor for t in truths]) if truths else np.zeros(0, np.int64)
    out[f"{prefix}_ghost_kind"] = np.concatenate([t.ghost_kind for t in truths]) if truths else np.zeros(0, np.int64)
    out[f"{prefix}_ghost_points"] = np.concatenate([t.ghosts for t in truths]).reshape(-1, 3) if truths else np.zeros((0, 3))
    return out


def _time_us(index: int, fps: float, num_sensors: int) -> np.ndarray:
    # Hardware sync: one clock; subordinate depth cameras fire 160 us apart (Azure Kinect's
    # recommended offset, so the lasers do not interfere).
    return np.rint(index / fps * 1e6).astype(np.int64) + 160 * np.arange(num_sensors, dtype=np.int64)


def simulate_capture(out_dir, config: SimConfig | None = None, seed: int = 0, wand: bool = True,
                     floor: bool = True, progress=None) -> dict:
    """Write a simulated capture folder (``capture.py`` format) and its ``truth.npz``; returns
    a summary."""
    import json
    import time

    from .capture import CaptureWriter

    config = config or SimConfig()
    sim = Simulator(config, seed)
    writer = CaptureWriter(out_dir, [s.name for s in sim.rig], sim.intrinsics, 0.001, config.marker_radius,
                           source=f"noisetail simulator (seed {seed})")
    truth = {"names": np.array([s.name for s in sim.rig]),
             "world_from_sensor": np.stack([s.world_from_sensor.matrix for s in sim.rig]),
             "depth_bias": np.array([s.depth_bias for s in sim.rig]),
             "depth_scale": np.array([s.depth_scale for s in sim.rig]),
             "config": json.dumps(config_dict(config)), "seed": seed}
    summary = {"sensors": config.sensors, "seed": seed, "sequences": {}}
    sequences = [("take", sim.take, config.fps)]
    if wand:
        sequences.append(("wand", sim.wand, config.wand_fps))
    if floor:
        sequences.append(("floor", sim.floor, config.fps))
    for name, generator, fps in sequences:
        truths = []
        start = time.perf_counter()
        for i, (ir, depth, frame_truth) in enumerate(generator()):
            writer.add(name, fps, ir, depth, _time_us(i, fps, config.sensors))
            truths.append(frame_truth)
            if progress is not None:
                progress(name, i)
        truth.update(_stack_truth(name, truths))
        summary["sequences"][name] = {"frames": len(truths), "seconds": time.perf_counter() - start}
        if name == "take":
            truth["take_labels"] = np.array(sim.trajectory.labels)
            truth["take_joints"] = sim.trajectory.joints
    if floor:
        gamma = gamma_markers(config.marker_radius)
        truth["gamma"] = np.stack([gamma["corner"], gamma["short"], gamma["long"]])
    writer.close()
    np.savez_compressed(Path(out_dir) / "truth.npz", **truth)
    return summary
