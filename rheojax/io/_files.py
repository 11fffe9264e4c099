"""Reading the text files a user names (scenario, experiment and data files), with
one-line errors for what is not a readable text file."""

from __future__ import annotations

from pathlib import Path

__all__ = ["read_text"]


def read_text(path: Path, what: str, error: type[Exception]) -> str:
    """The UTF-8 text of ``path``; ``error`` (naming the file) if it is missing, a
    directory, unreadable or not text."""
    if not path.exists():
        raise error(f"{what} file {path} does not exist")
    if path.is_dir():
        raise error(f"{what} file {path} is a directory, not a file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise error(f"{what} file {path} cannot be read: {e.strerror or e}") from None
    if b"\x00" in data[:8192]:
        raise error(f"{what} file {path} is a binary file, not text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise error(f"{what} file {path} line {line}: not UTF-8 text (byte 0x{data[e.start]:02x})") from None
