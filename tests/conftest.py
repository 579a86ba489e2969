"""Shared fixtures: the third-party data folder and the glTF validator."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (see its PROVENANCE.md); skips when absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"third-party test data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def gltf_validator():
    """A function ``check(*paths)`` that fails the test unless the Khronos validator
    reports 0 errors and 0 warnings for every file. make test installs the validator,
    so it is a hard failure, not a skip, when it is missing."""
    from avatars import validation

    if not validation.available():
        pytest.fail("the Khronos glTF validator is not installed: run make test "
                    "(it runs npm ci in tools/gltf-validator)")

    def check(*paths):
        reports = validation.validate(*paths)
        bad = [r for r in reports if not r.ok]
        assert not bad, "\n".join(r.summary() for r in bad)
        return reports

    return check
