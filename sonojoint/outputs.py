"""Output paths from the command line, checked before the work that fills them.

A run can take minutes. It must not end in a traceback, or lose its result, because `--json`
points into a folder that cannot be made: a command checks its outputs first, and a bad one
ends in one line and exit code 2 before any work is done. The checks create nothing (a run
refused later, for bad input or a refused model, leaves no empty folders behind); the writers
make the folders when they write, each file replaced whole or not at all (hal.atomic_file),
and a write that fails even so (a full disk) is one line too (`writing`).
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

from hal.errors import InputError, OutputError


def check_output_folder(path: Path, what: str) -> Path:
    """`path` is a writable folder, or one that can be made; else one line says why not."""
    problem = _folder_problem(path)
    if problem is not None:
        raise InputError(f"{what} {path}: {problem}")
    return path


def check_output_file(path: Path, what: str) -> Path:
    """A file can be written at `path` (its folder made if need be); else one line says why."""
    if path.is_dir():
        raise InputError(f"{what} {path}: is a folder, not a file")
    if path.exists() and not path.is_file():  # a device, a FIFO: replacing it is no output
        raise InputError(f"{what} {path}: exists and is not a regular file")
    problem = _folder_problem(path.parent)
    if problem is not None:
        raise InputError(f"{what} {path}: its folder {path.parent} {problem}")
    return path


def _folder_problem(path: Path) -> str | None:
    path = path.absolute()
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir():
        return "exists and is not a folder" if existing == path else f"is below the file {existing}"
    try:  # the one sure test: permission bits miss read-only and special file systems
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as err:
        if existing == path:
            return f"is not writable ({err.strerror})"
        return f"cannot be made in {existing} ({err.strerror})"
    return None


def check_apart(outputs: Mapping[str, Path | None], inputs: Sequence[Path]) -> None:
    """No output file is an input file or another output (the paths as they resolve)."""
    taken = {path.resolve(): f"the input {path}" for path in inputs if path.exists()}
    for what, path in outputs.items():
        if path is None:
            continue
        where = path.resolve()
        if where in taken:
            raise InputError(f"{what} {path}: would overwrite {taken[where]}")
        taken[where] = what


def check_not_inside(path: Path | None, what: str, folder: Path, folder_what: str) -> None:
    """`path` does not lie in `folder` (a session, the model store): it would corrupt it."""
    if path is None:
        return
    inside, where = path.resolve(), folder.resolve()
    if inside == where or where in inside.parents:
        raise InputError(f"{what} {path}: is inside {folder_what} {folder}")


def check_each_once(paths: Sequence[Path], what: str) -> None:
    """Each input once: the same clip or session twice would test a model on its calibration."""
    seen: dict[Path, Path] = {}
    for path in paths:
        where = path.resolve()
        if where in seen:
            raise InputError(f"{what} {path}: the same as {seen[where]}, given twice")
        seen[where] = path


@contextmanager
def writing(path: Path, what: str) -> Iterator[None]:
    """A write of `path` that fails (disk full, a file size limit) ends in one line."""
    try:
        yield
    except OSError as err:
        raise OutputError(f"{what} {path}: could not be written ({err.strerror or err})") from None
