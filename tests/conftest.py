"""Shared fixtures: the benchmark logs beside the checkout, a CLI runner."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

# one numba thread per test worker: `make test` runs a worker per core, and numba's
# threads beside another busy process wait for each other (results do not depend on it)
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parent.parent


def data_dir() -> Path:
    return Path(os.environ.get("EVOSLAM_DATA", REPO.parent / "shared" / "datasets"))


@pytest.fixture(scope="session")
def datasets() -> Path:
    d = data_dir()
    if not (d / "intel.clf.gz").exists():
        pytest.skip(f"benchmark logs not found in {d} (set EVOSLAM_DATA)")
    return d


def evoslam(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run the CLI in a subprocess, as a user would."""
    return subprocess.run(
        [sys.executable, "-m", "evoslam.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        check=False,
    )


@pytest.fixture
def cli():
    return evoslam
