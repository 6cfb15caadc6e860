"""Result tables that may be committed gzip-compressed: ``results.jsonl`` or ``results.jsonl.gz``.

Every reader goes through :func:`resolve_table`: a path names a table with or without ``.gz``; a plain file, when
both exist, is the newer (a resumed evaluation) and wins.
"""

from __future__ import annotations

import gzip
import io
import os
from pathlib import Path

GZ = ".gz"


def resolve_table(path: str | os.PathLike) -> Path:
    """The file that holds the table ``path`` names: ``path`` itself, else ``path.gz`` (or plain for a ``.gz``);
    a missing table resolves to ``path``, so the caller's error names what was asked for.
    """
    path = Path(path)
    plain = path.with_suffix("") if path.suffix == GZ else path
    for candidate in (plain, plain.with_name(plain.name + GZ)):
        if candidate.is_file():
            return candidate
    return path


def table_suffix(path: str | os.PathLike) -> str:
    """The table's own suffix, ``.gz`` left aside: ``".jsonl"`` for ``results.jsonl.gz``."""
    path = Path(path)
    return path.with_suffix("").suffix if path.suffix == GZ else path.suffix


def open_table(path: str | os.PathLike) -> io.TextIOBase:
    """Opens the table ``path`` names for reading text, decompressing a ``.gz`` (``FileNotFoundError`` if none)."""
    found = resolve_table(path)
    if not found.is_file():
        raise FileNotFoundError(f"no table {str(path)!r}, with or without {GZ!r}")
    return gzip.open(found, "rt", encoding="utf-8") if found.suffix == GZ else found.open(encoding="utf-8")


def read_table_text(path: str | os.PathLike) -> str:
    """The whole text of the table ``path`` names, decompressed."""
    with open_table(path) as f:
        return f.read()
