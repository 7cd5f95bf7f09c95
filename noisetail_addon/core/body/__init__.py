"""Body models: SMPL-format LBS (a user's SMPL/SMPL+H/SMPL-X file or the free default body)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .model import (  # noqa: F401  (re-exported API)
    BODY_FILE_FORMAT, SMPL_JOINT_NAMES, SMPL_PARENTS, BodyFileError, BodyModel, BodyOutput,
    vertex_normals,
)

ASSET_BODIES = Path(__file__).resolve().parents[2] / "assets" / "bodies"
DEFAULT_BODY_NAME = "anny24"


def default_body_path() -> Path:
    return ASSET_BODIES / f"{DEFAULT_BODY_NAME}.npz"


def resolve_body_path(path_or_name: str | Path | None) -> Path:
    """A file path, the name of a shipped body (e.g. ``anny24``), or None for the default."""
    if path_or_name is None or str(path_or_name) == "":
        return default_body_path()
    path = Path(path_or_name).expanduser()
    if path.exists():
        return path
    shipped = ASSET_BODIES / f"{path_or_name}.npz"
    if shipped.exists():
        return shipped
    raise BodyFileError(f"body file not found: {path} (and no shipped body named '{path_or_name}')")


def load_body(path_or_name: str | Path | None = None, num_betas: int | None = None) -> BodyModel:
    """Load NoiseTail's ``.npz`` body or a user's official SMPL / SMPL+H / SMPL-X ``.npz``/``.pkl``.

    SMPL-family files are reduced to the SMPL 24-joint tree (see ``smpl_files``)."""
    path = resolve_body_path(path_or_name)
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {key: data[key] for key in data.files}
        except (OSError, ValueError) as exc:
            raise BodyFileError(f"{path}: cannot read as .npz ({exc})") from exc
        if "format" in arrays:
            if str(arrays["format"]) != BODY_FILE_FORMAT:
                raise BodyFileError(f"{path}: field 'format' is {arrays['format']!s}, expected {BODY_FILE_FORMAT}")
            if num_betas is not None:
                arrays = _truncate_betas(arrays, num_betas)
            return BodyModel.from_arrays(arrays, str(path))
    elif path.suffix.lower() != ".pkl":
        raise BodyFileError(f"{path}: unsupported body file type '{path.suffix}' (use .npz or .pkl)")
    from .smpl_files import load_smpl_family

    arrays = load_smpl_family(path, num_betas=num_betas)
    return BodyModel.from_arrays(arrays, str(path))


def _truncate_betas(arrays: dict, num_betas: int) -> dict:
    arrays = dict(arrays)
    arrays["shapedirs"] = arrays["shapedirs"][..., :num_betas]
    if "jointdirs" in arrays:
        arrays["jointdirs"] = arrays["jointdirs"][..., :num_betas]
    return arrays
