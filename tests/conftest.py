import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The shared data folder (../shared from the repo root); tests that need it skip without it."""
    if not (SHARED / "data").is_dir():
        pytest.skip(f"shared data not found at {SHARED} (only on development machines)")
    return SHARED


@pytest.fixture(scope="session")
def c3d_01_01(shared_dir) -> Path:
    path = shared_dir / "data" / "c3d" / "01_01.c3d"
    if not path.exists():
        pytest.skip(f"{path} not present")
    return path
