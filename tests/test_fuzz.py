"""The fuzz campaign of ``benchmarks/fuzz.py`` at a size that fits in CI: mutated logs,
trajectories, relations, maps, configs and flag values through the real CLI. None may
crash, hang, exit with another status than 0/2, or lose results; none that is wrong by
construction may be accepted without a word."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _fuzz():
    spec = importlib.util.spec_from_file_location("fuzz", REPO / "benchmarks" / "fuzz.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fuzz"] = mod
    spec.loader.exec_module(mod)
    return mod


SHARDS = 4
CASES = 600  # in all, over the shards (different seeds: no case twice)


@pytest.mark.parametrize("shard", range(SHARDS))
def test_fuzz_campaign(tmp_path, shard):
    rep = _fuzz().campaign(CASES // SHARDS, 100 + shard, tmp_path)
    assert len(rep.outcomes) == CASES // SHARDS
    bad = [
        f"case {o.case.number} ({o.case.kind}) {o.status}: evoslam {' '.join(o.case.argv)}"
        f"\n{o.detail}"
        for o in rep.failures
    ]
    assert not bad, "\n\n".join(bad)
    silent = [o for o in rep.outcomes if o.status == "silent"]
    assert not silent, "\n".join(f"{o.case.kind}: {' '.join(o.case.argv)}" for o in silent)
    assert rep.count("error") > len(rep.outcomes) // 3  # the mutations do reach the checks


def test_the_campaign_sees_a_crash(tmp_path, monkeypatch):
    """The oracle can fail: a reader that raises a plain exception is a crash."""
    fz = _fuzz()
    import evoslam.io.trajectory as tr

    def broken(path):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(tr, "read_tum", broken)
    import tempfile

    import evoslam.cli as cli

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # its traceback file goes here

    case = fz.Case(
        0, "tum", ["eval", str(tmp_path / "x.tum"), "--truth", str(tmp_path / "x.tum")], wrong=False
    )
    (tmp_path / "x.tum").write_text("1 0 0 0 0 0 0 1\n")
    out = fz.run_case(case, cli.main)
    assert out.status == "crash" and "ZeroDivisionError" in out.detail
    assert len(list(tmp_path.glob("evoslam-crash-*.txt"))) == 1
