"""Files replaced whole or not at all: a write that fails (disk full, a size limit, Ctrl-C)
leaves the previous file as it was, never a cut-off one under its name.

The new content goes to a hidden temporary file in the target's own folder (a rename is atomic
only within one file system), which is flushed to disk, given the mode a new file gets under the
umask (mkstemp makes it 0600, and a model is read by the firmware's service user too), and then
renamed over the target; the folder is flushed too, so that the rename survives a power cut.

A kill -9 (or a power cut) between the write and the rename leaves the temporary behind. So
every temporary is named by one rule (`temporary_prefix`), which says whose it is:

    .<target name>.sjtmp-<host>-<pid>-<random><target suffix>

`<host>` tags the host, boot and process-id namespace of the writer, `<pid>` is its process
id. A temporary is stale, and `remove_stale_temporaries` removes it, only when that is certain:
its writer ran here (same tag) and that process is gone, or nothing has touched the file for
`STALE_AGE_S` (a writer elsewhere, on a shared folder, whose process cannot be asked). A live
writer's temporary is never removed. Writing a target again removes its own stale temporaries;
the session reader and the clip and model store writers clean their folders likewise.
"""

from __future__ import annotations

import hashlib
import os
import re
import socket
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from functools import cache
from pathlib import Path

MARK = ".sjtmp-"
# A day untouched: no write of ours pauses that long (model files, clips and JSON are written
# in one go, in seconds to minutes), and a temporary of a writer on another host cannot be
# judged by its process id.
STALE_AGE_S = 24 * 3600.0
_NAME = re.compile(
    r"\.(?P<target>.+)" + re.escape(MARK) + r"(?P<host>[0-9a-f]{8})-(?P<pid>[0-9]+)-[^.]+"
)


@dataclass(frozen=True)
class Temporary:
    """A temporary file of this rule, and what its name says."""

    path: Path
    target_name: str  # the name of the file it was to replace (in the same folder)
    host: str
    pid: int


@cache
def host_tag() -> str:
    """8 hex digits naming this host, boot and process-id namespace: where a process id in a
    temporary's name can be checked (another container sharing the folder has its own pids)."""
    parts = [socket.gethostname()]
    with suppress(OSError):
        parts.append(Path("/proc/sys/kernel/random/boot_id").read_text().strip())
    with suppress(OSError):
        parts.append(str(os.stat("/proc/self/ns/pid").st_ino))
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:8]


def temporary_prefix(target_name: str) -> str:
    """The start of this process's temporaries for a file named `target_name`."""
    return f".{target_name}{MARK}{host_tag()}-{os.getpid()}-"


def new_temporary(target: Path) -> Path:
    """A new empty temporary file beside `target`, named by the rule (its suffix is the
    target's, so that writers that pick a format by the extension pick the target's)."""
    fd, name = tempfile.mkstemp(
        prefix=temporary_prefix(target.name), suffix=target.suffix or ".tmp", dir=target.parent
    )
    os.close(fd)
    return Path(name)


def parse_temporary(path: Path) -> Temporary | None:
    """What a temporary's name says; None for a file not named by the rule."""
    found = _NAME.fullmatch(path.name.removesuffix(path.suffix))
    if found is None:
        return None
    return Temporary(path, found["target"], found["host"], int(found["pid"]))


def is_stale(temporary: Temporary, now_s: float | None = None) -> bool:
    """True only when its writer is certainly gone (see the module docstring)."""
    here = temporary.host == host_tag()
    if here and temporary.pid == os.getpid():
        return False  # this process's own, being written
    if here and not _alive(temporary.pid):
        return True
    try:
        modified_s = temporary.path.lstat().st_mtime
    except FileNotFoundError:
        return False  # renamed or removed meanwhile: nothing to do
    return (time.time() if now_s is None else now_s) - modified_s >= STALE_AGE_S


def remove_stale_temporaries(folder: Path, target_name: str | None = None) -> list[Path]:
    """Remove the stale temporaries in `folder` (only those of `target_name`, if given);
    returns them. Best effort: one that cannot be removed (a read-only folder) stays, and a
    folder that cannot be listed is left as it is."""
    removed: list[Path] = []
    prefix = f".{target_name}{MARK}" if target_name is not None else "."
    try:
        names = [n for n in os.listdir(folder) if n.startswith(prefix) and MARK in n]
    except OSError:
        return removed
    for name in names:
        temporary = parse_temporary(folder / name)
        if temporary is None or (target_name is not None and temporary.target_name != target_name):
            continue
        if is_stale(temporary):
            with suppress(OSError):
                temporary.path.unlink()
                removed.append(temporary.path)
    return removed


def _alive(pid: int) -> bool:
    """Whether a process of this id exists here (it may not be the writer: a reused id keeps
    its temporary until `STALE_AGE_S`, never the other way round)."""
    if pid <= 0:
        return True  # not a process id a writer can have had: never judged dead by it
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    except OverflowError:
        return False  # beyond any process id: no process has it
    return True


@contextmanager
def replaced_atomically(target: Path) -> Iterator[Path]:
    """A temporary path to write, renamed over `target` when the block ends without error.

    The temporary name ends in `target`'s suffix, so that writers that pick a format by the
    extension (matplotlib's savefig) pick the target's. Its folder is made if need be; a
    symbolic link stays, and the file it points to is the one replaced. Stale temporaries of
    earlier writes of `target` (a killed writer's) are removed first.
    """
    target = target.resolve()  # through a symbolic link: the file it names is replaced
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target.parent, target.name)
    temporary = new_temporary(target)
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
