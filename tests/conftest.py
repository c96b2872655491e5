"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The read-only ``shared/`` folder beside the checkout (skip the test if absent)."""
    if not SHARED.is_dir():
        pytest.skip("../shared is not available")
    return SHARED


def _tmpfs(path: Path, size: str) -> bool:
    import subprocess

    path.mkdir(exist_ok=True)
    try:
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
            capture_output=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return False
    return r.returncode == 0


@pytest.fixture
def full_fs(tmp_path: Path):
    """A 16 KiB filesystem with about 4 KiB free, for disk-full tests (needs the right to
    mount a tmpfs, as root; else the test is skipped)."""
    import subprocess

    mnt = tmp_path / "full"
    if not _tmpfs(mnt, "16k"):
        pytest.skip("cannot mount a tmpfs here")
    try:
        (mnt / "filler").write_bytes(b"\0" * 12 * 1024)
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=10)
