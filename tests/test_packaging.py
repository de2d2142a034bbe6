"""What a user installs: ranges in pyproject.toml, exact pins only in requirements.lock, and
an optional extra that says how to get it when it is missing."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parent.parent


def _requirements() -> list[Requirement]:
    """Every dependency of pyproject.toml, its extras' too, less evoslam's own extras."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    texts = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        texts += extra
    return [r for r in map(Requirement, texts) if canonicalize_name(r.name) != "evoslam"]


def _lock() -> dict[str, str]:
    pins = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"requirements.lock: {line!r} is not NAME==VERSION"
            pins[canonicalize_name(name)] = version
    return pins


def test_pyproject_has_ranges_not_pins():
    reqs = _requirements()
    assert len(reqs) > 10
    pinned = [str(r) for r in reqs if any(s.operator in ("==", "===") for s in r.specifier)]
    assert not pinned, f"exact pins belong in requirements.lock, not pyproject.toml: {pinned}"
    open_ended = [str(r) for r in reqs if not any(s.operator == ">=" for s in r.specifier)]
    assert not open_ended, f"dependencies without a lower bound: {open_ended}"


def test_every_dependency_is_locked_within_its_range():
    pins = _lock()
    for r in _requirements():
        name = canonicalize_name(r.name)
        assert name in pins, f"{r.name} is in pyproject.toml but not in requirements.lock"
        assert r.specifier.contains(pins[name], prereleases=True), (
            f"requirements.lock has {r.name}=={pins[name]}, outside pyproject's {r.specifier}"
        )


def test_missing_dask_extra_names_the_install(tmp_path):
    """Without ``distributed`` (a plain install), ``--scheduler`` says what to install."""
    exp = tmp_path / "exp.toml"
    exp.write_text(
        'name = "x"\nruns = 1\n[base]\nworld = "room"\npipeline = "path"\nmethod = "odometry"\n'
    )
    code = (
        "import sys; sys.modules['distributed'] = None  # as if not installed\n"
        "from evoslam.cli import main; main()"
    )
    db = tmp_path / "x.db"
    r = subprocess.run(
        [sys.executable, "-c", code, "experiment", str(exp), "--db", str(db), "--scheduler", "x"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "pip install 'evoslam[dask]'" in r.stderr
