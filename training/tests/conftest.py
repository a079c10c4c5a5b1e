"""Shared fixtures: where the read-only frames live (../shared beside the repository, or $ASCORE_SHARED)."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_root() -> Path:
    return Path(os.environ.get("ASCORE_SHARED", REPO_ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def redkitchen() -> Path:
    root = shared_root() / "data" / "7scenes-redkitchen"
    if not (root / "frames").is_dir():
        pytest.fail(f"{root}: shared RedKitchen frames not found (set ASCORE_SHARED)")
    return root


@pytest.fixture(scope="session")
def stairs() -> Path:
    root = shared_root() / "data" / "7scenes-stairs-layout"
    if not root.is_dir():
        pytest.fail(f"{root}: shared 7-Scenes layout sample not found (set ASCORE_SHARED)")
    return root


@pytest.fixture(autouse=True)
def _seeded():
    torch.manual_seed(0)
    np.random.seed(0)
    yield
