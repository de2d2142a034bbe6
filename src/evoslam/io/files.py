"""Input files: checked before they are read, read line by line, numbers parsed strictly.

Every reader of user files goes through here, so that each failure is one
:class:`~evoslam.errors.InputError` naming the file (and line) — a missing,
unreadable or non-regular file (a folder, a FIFO that would block, ``/dev/zero``
that never ends), a byte that is not UTF-8, a gzip stream that is corrupt — and a
gzip stream cut short keeps the lines before the cut with an
:class:`~evoslam.errors.InputWarning`.
"""

from __future__ import annotations

import gzip
import io
import os
import re
import stat
import warnings
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path

from evoslam.errors import InputError, InputWarning

# a number as the formats write it: ASCII digits, no digit-group underscores (Python's float()
# also takes "1_80" and non-ASCII digits, which no log means as numbers)
_NUMBER = re.compile(
    r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:inf|infinity|nan)", re.ASCII | re.IGNORECASE
)


MAX_LINE = 64 * 2**20  # bytes in one line at most (a scan of a million readings is 10 MB)


def is_number(text: str) -> bool:
    """Whether ``text`` is a decimal number (or inf / nan) in plain ASCII."""
    return _NUMBER.fullmatch(text) is not None


def number(text: str) -> float:
    """``float(text)`` for the numbers :func:`is_number` accepts; ValueError otherwise."""
    if not is_number(text):
        raise ValueError(f"not a number: {text!r}")
    return float(text)


def all_numbers(fields: list[str]) -> bool:
    """Whether every field is a number (fast path for long rows of readings)."""
    joined = "".join(fields)
    if joined.isascii() and "_" not in joined:
        return True  # float() then rejects what remains wrong
    return all(is_number(f) for f in fields)


def regular_file(path: str | Path, what: str = "file") -> Path:
    """``path`` if it is a readable regular file; else an InputError saying what it is."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise InputError("file not found", p) from None
    except PermissionError:
        raise InputError("permission denied (cannot look into its folder)", p) from None
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror})", p) from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"is a directory, expected a {what}", p)
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"is not a regular file (a device, FIFO or socket), expected a {what}", p)
    if not os.access(p, os.R_OK):
        raise InputError("permission denied (not readable)", p)
    return p


def open_binary(path: str | Path, what: str = "file") -> io.BufferedReader:
    p = regular_file(path, what)
    try:
        return open(p, "rb")
    except OSError as exc:
        raise InputError(f"cannot be opened ({exc.strerror})", p) from None


def text_lines(
    path: str | Path, what: str = "file", strict: bool = False
) -> Iterator[tuple[int, str]]:
    """(line number, text) of a plain or gzip-compressed text file (by magic bytes, not by
    name); ``strict``: a byte that is not UTF-8 is an error naming its line (else it reads
    as U+FFFD). A gzip stream cut short ends the lines with an InputWarning."""
    p = Path(path)
    fh = open_binary(p, what)
    gz = fh.read(2) == b"\x1f\x8b"
    fh.seek(0)
    raw = gzip.GzipFile(fileobj=fh, mode="rb") if gz else fh
    lineno = 0
    try:
        with fh, raw:
            while True:
                line = raw.readline(MAX_LINE + 2)  # the line, its "\r\n", one byte more
                if not line:
                    break
                lineno += 1
                if len(line.rstrip(b"\r\n")) > MAX_LINE:
                    raise InputError(
                        f"line longer than {MAX_LINE // 2**20} MiB; expected a text file of lines",
                        p,
                        lineno,
                    )
                try:
                    yield lineno, line.decode("utf-8", errors="strict" if strict else "replace")
                except UnicodeDecodeError as exc:
                    raise InputError(f"byte {exc.start + 1} is not UTF-8 text", p, lineno) from None
    except EOFError:
        warnings.warn(
            InputWarning(
                f"{p}:{lineno}: the compressed data ends here (truncated "
                ".gz); the lines before are used"
            ),
            stacklevel=2,
        )
    except (gzip.BadGzipFile, zlib.error) as exc:
        where = f"after line {lineno}" if lineno else "before its first line"
        raise InputError(
            f"compressed data breaks {where} ({exc}); the .gz file is corrupt", p
        ) from None
    except OSError as exc:
        raise InputError(f"read failed ({exc.strerror or exc})", p, lineno or None) from None


def read_text(path: str | Path, what: str = "file") -> str:
    """The whole of a UTF-8 text file (plain or gzip), checked as :func:`text_lines`."""
    return "".join(text for _, text in text_lines(path, what, strict=True))


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    _atomic_write(path, (text,))


def atomic_write_lines(path: Path, lines: Iterable[str]) -> None:
    """Write ``lines``, each ended by a newline, as :func:`atomic_write_text` writes a
    text, made one by one (a long log's text is never held whole)."""
    _atomic_write(path, (f"{line}\n" for line in lines))


def _atomic_write(path: Path, chunks: Iterable[str]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.writelines(chunks)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
