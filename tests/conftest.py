"""Shared test fixtures. Tests that need ../shared skip with a reason when it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
MOCAP_DEV = SHARED / "mocap" / "dev"


def shared_clip(name: str) -> Path:
    """Path of a clip in ../shared/mocap/dev, or skip the test when it is not there."""
    path = MOCAP_DEV / name
    if not path.is_file():
        pytest.skip(f"needs ../shared/mocap/dev/{name} beside the repository (not in a bare clone)")
    return path


@pytest.fixture
def mocap_dev() -> Path:
    if not MOCAP_DEV.is_dir():
        pytest.skip("needs ../shared/mocap/dev beside the repository (not in a bare clone)")
    return MOCAP_DEV
