"""The files of a run directory and of the shared cache: JSON read with an error that names the file and the
fix, written atomically (the experience store's ``write_json_atomic``); an exclusive lock for a cache entry that
several runs may fill at once."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
from pathlib import Path

from dgacrl.data.experience import write_json_atomic

__all__ = ["cache_lock", "file_digest", "read_json", "write_json_atomic"]


def read_json(path: Path, fix: str) -> dict:
    """The JSON object in ``path``; a missing, unreadable or corrupt file raises ``ValueError`` naming it and
    ``fix`` (what the user can do about it)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path} is missing: {fix}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is corrupt ({err}): {fix}") from None


@contextlib.contextmanager
def cache_lock(root: Path):
    """Hold an exclusive lock on the cache entry ``root`` (``root.lock`` beside it) for the ``with`` block: a
    second run that needs the same entry waits, then finds it filled, instead of racing to write it."""
    root = Path(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    with open(root.with_name(root.name + ".lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


_DIGESTS: dict[tuple[str, float, int], str] = {}


def file_digest(path: Path) -> str:
    """SHA-1 of the file's bytes (remembered per path, mtime and size within a process): a cache key by
    content, the same whichever path names the file."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime, st.st_size)
    if key not in _DIGESTS:
        h = hashlib.sha1()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key]
