"""The code's layout: what a reader of the command line and the online pipeline meets."""

from __future__ import annotations

import re
from pathlib import Path

LONG = 80  # lines: a function of the command line or the online pipeline longer reads as several


def test_no_function_of_the_commands_or_the_online_pipeline_is_over_80_lines():
    import ast

    src = Path(__file__).parents[1] / "src" / "evoslam"
    long = []
    for folder in ("cli", "online"):
        for f in sorted((src / folder).glob("*.py")):
            for n in ast.walk(ast.parse(f.read_text())):
                if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef):
                    lines = n.end_lineno - n.lineno + 1  # type: ignore[operator]
                    if lines > LONG:
                        long.append(f"{folder}/{f.name}:{n.lineno} {n.name} ({lines} lines)")
    assert not long, long


def test_every_file_design_names_exists():
    """The other direction: a file docs/design.md names exists, by its path (below
    ``src/evoslam/`` or the repository's root) or, named bare, somewhere in the package."""
    root = Path(__file__).parents[1]
    src = root / "src" / "evoslam"
    names = {f.name for f in src.rglob("*.py")}
    text = (root / "docs" / "design.md").read_text()
    stale = [
        name
        for name in sorted(set(re.findall(r"[\w/.]*\w\.py\b", text)))
        if not ((src / name).exists() or (root / name).exists())
        and ("/" in name or name not in names)
    ]
    assert not stale, f"docs/design.md names files that do not exist: {stale}"


def test_design_names_every_module_where_its_package_is_described():
    """docs/design.md is the map of the code: each module appears in it, by path or by name
    where its package is described (a row of the table of parts, or a section, that names
    the package: ``online/`` ... ``health.py``)."""
    root = Path(__file__).parents[1]
    blocks: list[str] = []  # each table row; each section's other lines together
    section: list[str] = []
    for line in (root / "docs" / "design.md").read_text().splitlines():
        if line.startswith("#"):
            blocks.append("\n".join(section))
            section = []
        elif line.startswith("|"):
            blocks.append(line)
        else:
            section.append(line)
    blocks.append("\n".join(section))
    src = root / "src" / "evoslam"
    missing = []
    for f in sorted(src.rglob("*.py")):
        rel = f.relative_to(src).as_posix()
        pkg = rel.rpartition("/")[0]
        named = any(
            rel in b or (f"`{f.name}`" in b and (not pkg or f"{pkg}/" in b)) for b in blocks
        )
        if f.name != "__init__.py" and not named:
            missing.append(rel)
    assert not missing, missing


WIDE = 9  # positional parameters: beyond, a call is a row of values nobody can read


def test_wide_signatures_take_their_settings_by_keyword():
    """Outside the compiled kernels (numba calls them positionally) and the commands
    (typer fills their options), no function takes more than nine positional parameters."""
    import ast

    src = Path(__file__).parents[1] / "src" / "evoslam"
    wide = []
    for f in sorted(src.rglob("*.py")):
        if f.relative_to(src).parts[0] == "cli":
            continue
        for n in ast.walk(ast.parse(f.read_text())):
            if not isinstance(n, ast.FunctionDef):
                continue
            if any("jit" in ast.unparse(d) for d in n.decorator_list):
                continue
            if len(n.args.posonlyargs) + len(n.args.args) > WIDE:
                wide.append(f"{f.relative_to(src)}:{n.lineno} {n.name}")
    assert not wide, wide


def test_only_the_loader_imports_the_names_of_earlier_versions():
    """Settings of earlier versions are read in one place (config/schema.py, through its
    migrations); every other module asks it, so an old name cannot leak into another."""
    import ast

    src = Path(__file__).parents[1] / "src" / "evoslam"
    importers = []
    for f in sorted(src.rglob("*.py")):
        for n in ast.walk(ast.parse(f.read_text())):
            names = (
                [n.module or ""] + [f"{n.module}.{a.name}" for a in n.names]
                if isinstance(n, ast.ImportFrom)
                else [a.name for a in n.names]
                if isinstance(n, ast.Import)
                else []
            )
            if any(m == "evoslam.config.legacy" for m in names):
                importers.append(str(f.relative_to(src)))
    assert importers == ["config/schema.py"], importers
