"""A fuzz campaign of the command line: mutated logs, trajectories, relations, maps, configs
and flag values, each run through the real CLI (in this process, as ``evoslam`` would run).

Every case must end in exit 0 or in exit 2 with one ``error:`` line — no traceback, no exit
status other than 0/2, no hang (each case has a time limit) — and a results folder must hold
either its old results (after an error) or whole new ones (after a run), with no hidden
leftovers beside it. A mutation that makes its input wrong by construction (a NaN, inf,
``1_80`` or non-ASCII digit in a parsed field, a field count that lies, a corrupt gzip
stream, scans out of time order for the path pipeline …) and still ends in exit 0 is a
*silent acceptance*; they are counted per kind.

    python benchmarks/fuzz.py --cases 2000 --seed 1

prints a table of outcomes per mutation kind and the cases that failed (to re-run one,
``--only N``). ``tests/test_fuzz.py`` runs it at a size that fits in CI.
"""

from __future__ import annotations

import argparse
import contextlib
import gzip
import io
import os
import re
import shutil
import signal
import sys
import tempfile
import traceback
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("NUMBA_NUM_THREADS", "1")  # before numba is imported
from evoslam.io.files import is_number

BEAMS = 61
SCANS = 60
TIME_LIMIT = 60  # seconds per case
ODD_NUMBERS = [
    "nan",
    "inf",
    "-inf",
    "1e300",
    "-1e300",
    "1000000",
    "-1",
    "0",
    "1_80",
    "\u0661\u0662",
    "\uff11",
    "abc",
    "",
    "0x10",
    "1e",
    "--1",
    "1.2.3",
    "+.5",
]
# odd values that no setting may take (TOML literals)
BAD_TOML = ["nan", "inf", "-inf", '"abc"', "1979-05-27T07:32:00", "[]", "{}", "true"]
ODD_TOML = ["-1", "0", "1e300", "-1e300", "1e-300", "2", "100000000", '""', "1.5"]
FLAGS = [
    "--resolution",
    "--max-range",
    "--seed",
    "--generations",
    "--population",
    "--p-mutation",
    "--p-crossover",
    "--q",
    "--segment-length",
    "--epsilon",
    "--n-mutation",
    "--threads",
    "--max-evaluations",
]


@dataclass
class Case:
    number: int
    kind: str
    argv: list[str]
    wrong: bool  # the input is wrong by construction: exit 0 is a silent acceptance
    out: Path | None = None  # the results folder the command writes


@dataclass
class Outcome:
    case: Case
    status: str  # ok, error, warned (accepted, wrong, with a warning), silent, crash, hang,
    # bad-exit, loss
    detail: str = ""


@dataclass
class Report:
    outcomes: list[Outcome] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status in ("crash", "hang", "bad-exit", "loss")]

    def table(self) -> str:
        kinds = sorted({o.case.kind for o in self.outcomes})
        cols = ["ok", "error", "warned", "silent", "crash", "hang", "bad-exit", "loss"]
        rows = ["| kind | cases | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
        for k in kinds:
            c = Counter(o.status for o in self.outcomes if o.case.kind == k)
            rows.append(
                f"| {k} | {sum(c.values())} | " + " | ".join(str(c[s]) for s in cols) + " |"
            )
        c = Counter(o.status for o in self.outcomes)
        rows.append(f"| all | {len(self.outcomes)} | " + " | ".join(str(c[s]) for s in cols) + " |")
        return "\n".join(rows)


# ---------------------------------------------------------------------------- base inputs


def _flaser(t: float, x: float) -> str:
    """A scan in a 3 m wide corridor with an end wall at x = 12 m, robot at (x, 0)."""
    a = np.linspace(-np.pi / 2, np.pi / 2, BEAMS)
    with np.errstate(divide="ignore"):
        side = np.where(np.abs(np.sin(a)) > 1e-9, 1.5 / np.abs(np.sin(a)), np.inf)
        end = np.where(np.cos(a) > 1e-9, (12.0 - x) / np.cos(a), np.inf)
    r = np.minimum(np.minimum(side, end), 8.0)
    ranges = " ".join(f"{v:.3f}" for v in r)
    pose = f"{x:.3f} 0.000 0.000"
    return f"FLASER {BEAMS} {ranges} {pose} {pose} {t:.3f} host {t:.3f}\n"


def base_inputs(d: Path) -> dict[str, Path]:
    """A small valid log, its truth, relations, a map and a config, in ``d``."""
    from evoslam.io.mapfile import MapImage, write_map

    d.mkdir(parents=True, exist_ok=True)
    times = 1.0 + 0.2 * np.arange(SCANS)
    xs = 0.15 * np.arange(SCANS)
    lines = ["# a corridor\n"]
    for t, x in zip(times, xs, strict=True):
        lines.append(f"ODOM {x:.3f} 0.000 0.000 0.5 0 0 {t - 0.05:.3f} host {t:.3f}\n")
        lines.append(_flaser(float(t), float(x)))
    (d / "log.clf").write_text("".join(lines))
    (d / "truth.tum").write_text(
        "".join(f"{t:.3f} {x:.3f} 0 0 0 0 0 1\n" for t, x in zip(times, xs, strict=True))
    )
    (d / "rel.relations").write_text(
        "".join(f"{times[i]:.3f} {times[i + 1]:.3f} 0.15 0 0 0 0 0\n" for i in range(SCANS - 1))
    )
    grid = np.zeros((80, 240), np.uint8)
    write_map(d / "map.yaml", MapImage(grid, 0.05, np.array([-1.0, -2.0])))
    (d / "config.toml").write_text("[grid]\nresolution = 0.05\n[ga]\ngenerations = 2\n")
    return {
        k: d / n
        for k, n in (
            ("log", "log.clf"),
            ("tum", "truth.tum"),
            ("rel", "rel.relations"),
            ("yaml", "map.yaml"),
            ("toml", "config.toml"),
        )
    }


# ----------------------------------------------------------------------------- mutations


def _numeric_fields(fields: list[str]) -> list[int]:
    """The fields of a line that its reader parses as numbers."""
    if not fields or fields[0].startswith("#"):
        return []
    if fields[0] == "FLASER":
        n = int(fields[1])
        return list(range(1, 9 + n))  # count, ranges, pose, odom, timestamp
    if fields[0] == "ODOM":
        return [1, 2, 3, 7]
    return list(range(len(fields)))  # TUM, relations: all


def mutate_text(
    text: str, rng: np.random.Generator, kind: str, fmt: str = "log"
) -> tuple[str | bytes, bool]:
    """A mutation of a line-based file (``fmt``: log, tum or rel): the new content and
    whether it is wrong."""
    lines = text.splitlines(keepends=True)
    data = [i for i, ln in enumerate(lines) if _numeric_fields(ln.split())]
    i = int(rng.choice(data))
    fields = lines[i].split()
    nums = _numeric_fields(fields)
    if kind == "number":
        j = int(rng.choice(nums))
        odd = str(rng.choice(ODD_NUMBERS))
        before = fields[j]
        fields[j] = odd
        if odd == "":
            del fields[j]
        lines[i] = " ".join(fields) + "\n"
        legal = odd in ("0", "-1", "1000000", "+.5") and not (
            fields[0] == "FLASER" and j == 1
        )  # a plausible value may be right
        if fields[0] == "FLASER" and 2 <= j < 2 + BEAMS:
            legal = odd in ("0", "+.5")  # a reading: 0 or a plausible range
        if fmt == "tum":  # t x y z qx qy qz qw
            legal = odd in ("0", "-1", "+.5", "1000000") and j < 4  # a time or a position
            if 4 <= j <= 7 and len(fields) == 8 and is_number(odd):  # a unit quaternion still
                with contextlib.suppress(ValueError):
                    q = np.array([float(f) for f in fields[4:8]])
                    legal = abs(float(np.linalg.norm(q)) - 1.0) < 1e-6
        elif fmt == "rel":  # t1 t2 x y z roll pitch yaw: planar, moves below 1e4 m
            legal = odd in ("0", "-1", "+.5") and j in (0, 1, 2, 3, 7)
        if is_number(odd) and is_number(before):  # the same number written otherwise
            legal = legal or float(odd) == float(before)
        return "".join(lines), not legal
    if kind == "fields":
        j = int(rng.integers(0, len(fields)))
        op = rng.integers(0, 2)
        if op == 0:
            del fields[j]
        else:
            fields.insert(j, fields[j])
        lines[i] = " ".join(fields) + "\n"
        return "".join(lines), True
    if kind == "cut-line":
        cut = int(rng.integers(1, max(2, len(lines[i]) - 1)))
        lines[i] = lines[i][:cut] + "\n"
        kept = lines[i].split()
        # wrong when a field is lost or a parsed one is cut (not the unparsed tail)
        wrong = len(kept) != len(fields) or any(kept[j] != fields[j] for j in nums if j < len(kept))
        return "".join(lines), wrong
    if kind == "garbage":  # bytes that are not text, inside a field that is parsed
        junk = bytes(rng.integers(128, 256, int(rng.integers(1, 12)), dtype=np.uint8))
        j = int(rng.choice(nums))
        fields[j] = fields[j][:1].encode() + junk + fields[j][1:].encode()  # type: ignore
        raw = [ln.encode() for ln in lines]
        raw[i] = b" ".join(f if isinstance(f, bytes) else f.encode() for f in fields) + b"\n"
        return b"".join(raw), True
    if kind == "shuffle":
        body = [lines[k] for k in data]
        order = rng.permutation(len(body))
        if np.all(order == np.arange(len(body))):
            order = order[::-1]
        return "".join(body[k] for k in order), True
    if kind == "empty":
        return "", True
    if kind == "only-comments":
        return "# nothing\n# here\n", True
    if kind == "truncated-end":  # a partial last line: the lines before are used
        return text[: len(text) - int(rng.integers(2, 40))], False
    if kind == "crlf":
        return text.replace("\n", "\r\n"), False
    if kind in ("gzip-cut", "gzip-corrupt"):
        blob = gzip.compress(text.encode())
        if kind == "gzip-cut":  # the lines before the cut are used
            return blob[: int(rng.integers(20, len(blob) - 10))], False
        k = int(rng.integers(12, len(blob) - 8))
        return blob[:k] + bytes([blob[k] ^ 0xFF]) + blob[k + 1 :], True
    raise ValueError(kind)


TEXT_KINDS = (
    ["number"] * 6
    + ["fields"] * 2
    + [
        "cut-line",
        "garbage",
        "shuffle",
        "empty",
        "only-comments",
        "truncated-end",
        "crlf",
        "gzip-cut",
        "gzip-corrupt",
    ]
)


def _config_keys() -> list[tuple[str, str, bool]]:
    """(section, key, numeric) of every setting."""
    from evoslam.config import RunConfig

    out = []
    for sec, f in RunConfig.model_fields.items():
        sub = getattr(f.annotation, "model_fields", None)
        if sub is None:
            continue
        for k, g in sub.items():
            numeric = (
                g.annotation in (int, float)
                or "float" in str(g.annotation)
                or "int" in str(g.annotation)
            )
            out.append((sec, k, numeric))
    return out


# --------------------------------------------------------------------------------- cases


def make_cases(n: int, seed: int, d: Path) -> list[Case]:
    rng = np.random.default_rng(seed)
    base = base_inputs(d / "base")
    keys = _config_keys()
    cases: list[Case] = []
    for k in range(n):
        c = d / f"c{k}"
        c.mkdir()
        out = c / "R"
        roll = rng.random()
        if roll < 0.55:  # a mutated file
            which = str(rng.choice(["log", "log", "log", "tum", "rel"]))
            kind = str(rng.choice(TEXT_KINDS))
            content, wrong = mutate_text(base[which].read_text(), rng, kind, which)
            name = base[which].name
            p = c / name
            (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
            if which == "log":
                cmd = str(rng.choice(["info", "path", "online", "eval", "ga"]))
                if cmd == "info":
                    argv = ["info", str(p)]
                    wrong = wrong and kind != "shuffle"  # info reports the order
                elif cmd == "eval":
                    argv = ["eval", str(p), "--relations", str(base["rel"])]
                elif cmd == "path":  # odometry poses keep their stamps: order is no error
                    argv = [
                        "run",
                        str(p),
                        "--pipeline",
                        "path",
                        "--method",
                        "odometry",
                        "--out",
                        str(out),
                    ]
                    wrong = wrong and kind != "shuffle"
                elif cmd == "ga":  # the chromosome follows the scans' order: shuffled is wrong
                    argv = [
                        "run",
                        str(p),
                        "--pipeline",
                        "path",
                        "--method",
                        "ga",
                        "--generations",
                        "2",
                        "--segment-length",
                        "1",
                        "--out",
                        str(out),
                    ]
                else:
                    argv = ["run", str(p), "--method", "odometry", "--out", str(out)]
                    wrong = wrong and kind != "shuffle"  # online skips scans back in time
            elif which == "tum":
                argv = ["eval", str(base["log"]), "--truth", str(p)]
                wrong = wrong and kind not in ("shuffle",)  # TUM rows are sorted by time
            else:
                argv = ["eval", str(base["log"]), "--relations", str(p)]
                wrong = wrong and kind != "shuffle"  # relations are independent rows
            cases.append(Case(k, f"{which}:{kind}", argv, wrong, out if "--out" in argv else None))
        elif roll < 0.75:  # a config with one odd setting
            sec, key, numeric = keys[int(rng.integers(len(keys)))]
            bad = rng.random() < 0.5
            value = str(rng.choice(BAD_TOML if bad else ODD_TOML))
            wrong = bad and (numeric or value in ("nan", "inf", "-inf"))
            if value in ('"abc"', "true", "[]", "{}") and not numeric:
                wrong = False  # may be a legal string / bool / list setting
            p = c / "config.toml"
            p.write_text(f"[{sec}]\n{key} = {value}\n")
            pipeline = "online" if sec in ("online", "faults") else "path"
            argv = [
                "run",
                str(base["log"]),
                "--config",
                str(p),
                "--pipeline",
                pipeline,
                "--out",
                str(out),
            ]
            if sec not in ("online", "faults", "log", "grid"):
                argv += ["--method", str(rng.choice(["ga", "hom", "rmhc", "lbgaom"]))]
            cases.append(Case(k, "config", argv, wrong, out))
        elif roll < 0.88:  # an odd flag value
            flag = str(rng.choice(FLAGS))
            value = str(rng.choice(ODD_NUMBERS[:12]))
            wrong = value in ("nan", "inf", "-inf", "1_80", "\u0661\u0662", "\uff11", "abc")
            argv = [
                "run",
                str(base["log"]),
                "--pipeline",
                "path",
                "--method",
                "ga",
                "--generations",
                "2",
                flag,
                value,
                "--out",
                str(out),
            ]
            cases.append(Case(k, "flag", argv, wrong, out))
        else:  # a mutated map YAML
            p = c / "map.yaml"
            shutil.copy(base["yaml"].with_suffix(".pgm"), c / "map.pgm")
            text = base["yaml"].read_text().splitlines()
            j = int(rng.integers(len(text)))
            key = text[j].split(":")[0]
            value = str(
                rng.choice(
                    ["abc", "0", "-0.05", ".nan", ".inf", "zero", "maybe", "[1, 2]", "~", "7"]
                )
            )
            text[j] = f"{key}: {value}"
            p.write_text("\n".join(text) + "\n")
            argv = [
                "run",
                str(base["log"]),
                "--pipeline",
                "path",
                "--method",
                "odometry",
                "--truth-map",
                str(p),
                "--out",
                str(out),
            ]
            legal = {
                "resolution": {"7"},
                "free_thresh": {"0"},
                "occupied_thresh": {"0"},
                "negate": {"0"},
                "origin": {"[1, 2]"},
            }
            wrong = key != "mode" and value not in legal.get(key, set())
            cases.append(Case(k, "map-yaml", argv, wrong, out))
    return cases


# ------------------------------------------------------------------------------- running


class _HangError(BaseException):  # not caught by the code under test
    pass


def _alarm(signum: int, frame: object) -> None:
    raise _HangError


def _seed_old_results(out: Path) -> None:
    """An earlier run's results in the folder the case writes (to check they survive)."""
    from evoslam.results import MARK

    out.mkdir()
    (out / MARK).write_text("elsewhere 1\n")
    (out / "metrics.json").write_text('{"old": true}\n')


def _crash_detail(text: str) -> str:
    """The error line and the traceback file it names (the CLI writes one for a bug)."""
    m = re.search(r"\(traceback: (.+)\)", text)
    if m and Path(m.group(1)).exists():
        return text[-500:] + Path(m.group(1)).read_text()[-1500:]
    return text[-1500:]


def run_case(case: Case, cli_main: Callable[[], None]) -> Outcome:
    if case.out is not None:
        _seed_old_results(case.out)
    err, std = io.StringIO(), io.StringIO()
    argv = sys.argv
    sys.argv = ["evoslam", *case.argv]
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(TIME_LIMIT)
    code: int | str | None = 0
    try:
        with (
            contextlib.redirect_stderr(err),
            contextlib.redirect_stdout(std),
            warnings.catch_warnings(),
        ):
            cli_main()
    except SystemExit as exc:
        code = exc.code
    except _HangError:
        return Outcome(case, "hang", f"over {TIME_LIMIT} s")
    except BaseException as exc:  # what the CLI let escape: a crash
        return Outcome(case, "crash", "".join(traceback.format_exception(exc))[-1500:])
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
        sys.argv = argv
    text = err.getvalue()
    code = 0 if code is None else code
    if code == 3 and "internal error" in text:  # the CLI caught a bug: a crash all the same
        return Outcome(case, "crash", _crash_detail(text))
    if code not in (0, 2):
        return Outcome(case, "bad-exit", f"exit {code}: {text[-500:]}")
    if "Traceback" in text:
        return Outcome(case, "crash", text[-1500:])
    if code == 2 and "error:" not in text and "Error:" not in text:
        return Outcome(case, "bad-exit", f"exit 2 without an error line: {text[-300:]}")
    if case.out is not None:
        leftovers = [p.name for p in case.out.parent.iterdir() if p.name.startswith(".R.")]
        metrics = case.out / "metrics.json"
        if leftovers:
            return Outcome(case, "loss", f"leftovers {leftovers}")
        if not metrics.exists():
            return Outcome(case, "loss", "the results folder is gone or incomplete")
        old = '"old": true' in metrics.read_text()
        if code == 2 and not old:
            return Outcome(case, "loss", "an error, and the old results were replaced")
        if code == 0 and (old or not (case.out / "trajectory.tum").exists()):
            return Outcome(case, "loss", "a run, and no new results")
    if code == 0 and case.wrong:
        warned = "warning:" in text
        return Outcome(case, "warned" if warned else "silent", text[-300:])
    return Outcome(
        case,
        "ok" if code == 0 else "error",
        (text.strip().splitlines()[-1:] and text.strip().splitlines()[-1][:200]) or "",
    )


def campaign(n: int, seed: int, work: Path | None = None, only: set[int] | None = None) -> Report:
    """``n`` cases from ``seed``, run one after the other (in a temporary folder unless
    ``work`` is given)."""
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from evoslam.cli import main

    report = Report()
    with tempfile.TemporaryDirectory(prefix="evoslam-fuzz-") as tmp:
        d = Path(work) if work is not None else Path(tmp)
        cwd = os.getcwd()
        os.chdir(d) if d.exists() else (d.mkdir(parents=True), os.chdir(d))
        try:
            for case in make_cases(n, seed, d):
                if only is None or case.number in only:
                    report.outcomes.append(run_case(case, main))
        finally:
            os.chdir(cwd)
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=600)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", type=int, nargs="*", help="case numbers to run")
    ap.add_argument("--work", type=Path, help="keep the cases' files here")
    a = ap.parse_args()
    rep = campaign(a.cases, a.seed, a.work, set(a.only) if a.only else None)
    print(rep.table())
    for o in rep.failures + [o for o in rep.outcomes if o.status == "silent"]:
        print(
            f"\n## case {o.case.number} ({o.case.kind}): {o.status}\n"
            f"evoslam {' '.join(o.case.argv)}\n{o.detail}"
        )
    bad = len(rep.failures) + rep.count("silent")
    print(
        f"\n{len(rep.outcomes)} cases: {bad} crashes, hangs, bad exits or losses; "
        f"{rep.count('silent')} silent acceptances"
    )
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
