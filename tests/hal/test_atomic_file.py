"""A file replaced whole or not at all (hal/atomic_file.py)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from hal.atomic_file import replaced_atomically, write_text_atomically


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "result.json"
    target.write_text("old\n")
    with pytest.raises(OSError, match="disk full"), replaced_atomically(target) as temporary:
        temporary.write_text("half a new")
        raise OSError("disk full")
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_the_new_content_arrives_with_the_umask_mode_and_the_target_suffix(
    tmp_path: Path,
) -> None:
    target = tmp_path / "made" / "figure.png"  # the folder is made
    previous = os.umask(0o027)
    try:
        with replaced_atomically(target) as temporary:
            assert temporary.suffix == ".png" and temporary.parent == target.parent
            temporary.write_bytes(b"png")
    finally:
        os.umask(previous)
    assert target.read_bytes() == b"png"
    assert target.stat().st_mode & 0o777 == 0o640


def test_through_a_symbolic_link_the_file_it_names_is_replaced(tmp_path: Path) -> None:
    real = tmp_path / "real.json"
    real.write_text("old\n")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_text_atomically(link, "new\n")
    assert link.is_symlink() and real.read_text() == "new\n"
