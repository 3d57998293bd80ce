"""Atomic files and all-or-nothing checkpoints: a crash or Ctrl-C never leaves a half-written
dataset, policy or report, nor a directory whose files come from two iterations."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from cegil_gym.errors import CheckpointError

CHECKPOINT = "checkpoint.json"
"""The commit record of a checkpoint: its fields and the SHA-256 of every file it holds."""


@contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[IO[bytes]]:
    """Open a temporary file next to ``path`` for binary writing; move it onto ``path`` on success.

    A crash mid-write leaves the previous file intact, so checkpoints are never half written.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):  # a Ctrl-C just after the replace
            os.unlink(tmp)
        raise


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON, atomically."""
    with atomic_write(path) as fh:
        fh.write(json.dumps(payload, indent=2).encode())


def stage(directory: Path, name: str, write: Callable[[Path], None]) -> str:
    """Write file ``name`` of the next checkpoint whole, under a staging name beside it.

    :param write: writes the file at the path it is given (``Dataset.save``).
    :return: the file's SHA-256, for :func:`commit`.
    """
    write(_staged(directory, name))
    return _sha256(_staged(directory, name))


def commit(directory: Path, digests: dict[str, str], record: dict[str, Any]) -> None:
    """Make the staged files a checkpoint, all or nothing: record them, then move them in place.

    :data:`CHECKPOINT` (written atomically: the commit) holds ``record`` and the SHA-256 of
    each staged file; then each staged file replaces its name. A kill before the commit leaves
    the previous checkpoint as it was (its files are only replaced after it); a kill after it
    leaves staged files that :func:`load_checkpoint` moves into place.

    :param digests: SHA-256 per file name, from :func:`stage`.
    :param record: what the checkpoint says besides its files (the iteration, the status).
    """
    write_json(directory / CHECKPOINT, {**record, "files": digests})
    for name in digests:
        os.replace(_staged(directory, name), directory / name)


def require_checkpoint(directory: Path) -> None:
    """Check that ``directory`` holds a committed checkpoint, the one a resume goes on from.

    :raises CheckpointError: it holds none (no finished iteration, or no run at all).
    """
    if not (directory / CHECKPOINT).exists():
        raise CheckpointError(
            f"{directory} is not a finished run directory: it holds no finished iteration "
            f"(no {CHECKPOINT}), so nothing to resume: start a new run instead"
        )


def load_checkpoint(directory: Path) -> dict[str, Any]:
    """The last committed checkpoint's record, after checking each of its files' SHA-256.

    Files that a kill after the commit left staged are moved into place first. A checkpoint
    from before the record held hashes (no ``"files"``) is returned unchecked, so that older
    runs still resume.

    :raises CheckpointError: no checkpoint (:func:`require_checkpoint`), or a file that is
        missing or differs from the one the record names (changed after the checkpoint, or
        from another iteration).
    """
    require_checkpoint(directory)
    record = json.loads((directory / CHECKPOINT).read_text())
    for name, digest in record.get("files", {}).items():
        path, staged = directory / name, _staged(directory, name)
        if staged.exists():
            if _sha256(staged) == digest:
                os.replace(staged, path)  # committed, not yet moved into place
            else:
                staged.unlink()  # a later save that never committed
        if not path.exists() or _sha256(path) != digest:
            recorded = f"{directory / CHECKPOINT} records (SHA-256 {digest[:12]}...)"
            problem = (
                f"{path}, which {recorded}, is missing"
                if not path.exists()
                else f"{path} differs from the file {recorded}"
            )
            raise CheckpointError(
                f"{problem}: it was changed after that checkpoint, so the directory may hold "
                "files of two iterations; restore the file or start a new run"
            )
    return record


def _staged(directory: Path, name: str) -> Path:
    return directory / f".{name}.staged"


def _sha256(path: Path) -> str:
    with path.open("rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()
