"""Atomic file output, shared by every package that writes files.

The data goes to a temporary file beside the target, is flushed to disk, then renamed over the
target: a reader never sees a half-written file, and a crash leaves the old file (or none).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, TypeVar

T = TypeVar("T")


def write_atomic(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write ``data`` (bytes, or text as UTF-8) to ``path`` atomically; parent directories are created.

    The file gets the usual permissions (``0666`` less the umask), not ``mkstemp``'s ``0600``.

    :return: the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode("utf-8") if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_json_lines(path: str | os.PathLike, parse: Callable[[Any], T], errors: tuple[type[Exception], ...] = (ValueError,)) -> list[T]:
    """Read a JSON Lines file, one ``parse(json.loads(line))`` per non-blank line.

    :param parse: builds one item from one decoded line; raises one of ``errors`` on a bad one.
    :raises ValueError: naming the file and line of the first bad line.
    """
    items = []
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            try:
                decoded = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{number}: not a JSON line ({exc}); a JSON Lines file holds one JSON value per line") from None
            try:
                items.append(parse(decoded))
            except errors as exc:
                raise ValueError(f"{path}:{number}: {exc}") from None
    return items
