"""Files replaced whole or not at all: a write that fails (disk full, a size limit, Ctrl-C)
leaves the previous file as it was, never a cut-off one under its name.

The new content goes to a hidden temporary file in the target's own folder (a rename is atomic
only within one file system), which is flushed to disk, given the mode a new file gets under the
umask (mkstemp makes it 0600, and a model is read by the firmware's service user too), and then
renamed over the target; the folder is flushed too, so that the rename survives a power cut.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def replaced_atomically(target: Path) -> Iterator[Path]:
    """A temporary path to write, renamed over `target` when the block ends without error.

    The temporary name ends in `target`'s suffix, so that writers that pick a format by the
    extension (matplotlib's savefig) pick the target's. Its folder is made if need be; a
    symbolic link stays, and the file it points to is the one replaced.
    """
    target = target.resolve()  # through a symbolic link: the file it names is replaced
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(
        prefix=f".{target.name}.", suffix=target.suffix or ".tmp", dir=target.parent
    )
    os.close(fd)
    temporary = Path(name)
    try:
        yield temporary
        os.chmod(temporary, 0o666 & ~_umask())
        with temporary.open("rb") as handle:
            os.fsync(handle.fileno())
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    fsync_folder(target.parent)


def write_text_atomically(target: Path, text: str) -> None:
    """`target` holds `text`, or (on any failure) what it held before."""
    with replaced_atomically(target) as temporary:
        temporary.write_text(text)


def fsync_folder(path: Path) -> None:
    """Flush a folder's entries (a rename, a new file) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask (reading it means setting it: put it straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
