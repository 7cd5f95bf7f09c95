"""What both pose priors share (``prior.GaussianPosePrior`` and ``vae_prior.VAEPosePrior``): the
shipped priors' folder, the prior's joints, the error type and the checked file reader.

The dependency runs one way: ``prior_common`` <- ``vae_prior`` <- ``prior`` (whose
``load_pose_prior`` picks either kind by the file's ``format`` field). ``prior`` re-exports these
names, so ``from .prior import BODY_JOINTS`` and the like keep working.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ASSET_PRIORS = Path(__file__).resolve().parents[2] / "assets" / "priors"
BODY_JOINTS = np.arange(1, 22)  # SMPL joints 1..21: everything but the root and the two hands


class PosePriorError(ValueError):
    pass


def read_prior_arrays(path: Path, expected_format: str, kind: str) -> dict:
    """Every array of a prior file, checked to be of ``expected_format`` (errors name the file)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError) as exc:
        raise PosePriorError(f"{path}: cannot read pose prior ({exc})") from exc
    if str(arrays.get("format", "")) != expected_format:
        raise PosePriorError(f"{path}: not a NoiseTail {kind} (format {arrays.get('format')!s})")
    return arrays


def prior_file_format(path: str | Path) -> str:
    """The ``format`` string of a prior file ("" when it has none)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return str(data["format"]) if "format" in data.files else ""
    except (OSError, ValueError) as exc:
        raise PosePriorError(f"{path}: cannot read pose prior ({exc})") from exc
