"""Low-cost ToF capture (the paper's supplement, "System Details"): K hardware-synchronised depth
sensors -> marker estimates per sensor -> one fused, unstructured cloud, the model's input.

* ``extract``   - markers from one sensor's (IR, depth, intrinsics) frame: threshold, connected
                  components, sub-pixel centres, contour depth samples, MAD rejection.
* ``calibrate`` - extrinsics from a one-marker wand (pairwise rigid initialisation, sparse
                  bundle adjustment), gravity and floor from three markers in a Γ; JSON file.
* ``fuse``      - all sensors' markers of a frame clustered at 1 cm, with per-point confidence;
                  ``SensorRig`` for live use, ``fused_take`` for a ``MarkerTake``.
* ``capture``   - the capture folder format (frames as .npz) and extracted-marker files.
* ``simulate``  - a simulated rig with the failure modes of real ToF marker capture.
* ``evaluate``  - scores against a simulation's ground truth (calibration, clouds, noise
                  statistics in the terms of the training corruption).
* ``source``    - ``SensorFrames``, the interface a device driver fills (``CaptureFrames`` plays a
                  capture folder), ``record_frames``, and the chain as a live stream source
                  (``ToFSource``) or NTLC sender (``send_frames``); it imports ``core.stream``, so
                  it is not imported here.

bpy-free: numpy and scipy only. See ``docs/sensors.md``.
"""

from .calibrate import CalibrationOptions, SensorCalibration, calibrate_sensors, gamma_frame
from .camera import Intrinsics, RigidTransform, SensorDataError
from .capture import Capture, CaptureWriter, extract_sequence, load_markers, open_capture, save_markers
from .extract import ExtractOptions, MarkerExtractor, MarkerObservations, extract_markers
from .fuse import FusedFrame, FusionOptions, SensorRig, fuse_frame, fuse_points, fused_take

__all__ = [
    "CalibrationOptions", "SensorCalibration", "calibrate_sensors", "gamma_frame",
    "Intrinsics", "RigidTransform", "SensorDataError",
    "Capture", "CaptureWriter", "extract_sequence", "load_markers", "open_capture", "save_markers",
    "ExtractOptions", "MarkerExtractor", "MarkerObservations", "extract_markers",
    "FusedFrame", "FusionOptions", "SensorRig", "fuse_frame", "fuse_points", "fused_take",
]
