"""The code's layout: what a reader of the command line and the online pipeline meets."""

from __future__ import annotations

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
