"""A file replaced whole or not at all (hal/atomic_file.py)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from hal.atomic_file import (
    MARK,
    STALE_AGE_S,
    host_tag,
    parse_temporary,
    remove_stale_temporaries,
    replaced_atomically,
    write_text_atomically,
)

from ..killed_writer import ATOMIC_WRITE, Writer, killed_mid_write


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


# -- what a kill -9 leaves behind ------------------------------------------------------------


def test_a_killed_writers_temporary_says_whose_it_is_and_the_next_write_removes_it(
    tmp_path: Path,
) -> None:
    target = tmp_path / "result.json"
    target.write_text("old\n")
    other = tmp_path / "other.json"
    pid, left = killed_mid_write(ATOMIC_WRITE, str(target))
    _, left_by_other = killed_mid_write(ATOMIC_WRITE, str(other))
    temporary = parse_temporary(Path(left))
    assert temporary is not None and Path(left).exists()
    whose = (temporary.target_name, temporary.pid, temporary.host)
    assert whose == ("result.json", pid, host_tag())
    assert target.read_text() == "old\n"  # the kill cost the new content, not the old
    write_text_atomically(target, "new\n")
    assert target.read_text() == "new\n" and not Path(left).exists()
    # Only the target's own: another file's temporary waits for that file's next write.
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["result.json", Path(left_by_other).name]
    )
    assert remove_stale_temporaries(tmp_path) == [Path(left_by_other)]


def test_a_live_writers_temporary_is_never_removed(tmp_path: Path) -> None:
    target = tmp_path / "result.json"
    with Writer(ATOMIC_WRITE, str(target)) as writer:
        write_text_atomically(target, "mine\n")  # a second writer of the same file meanwhile
        assert Path(writer.line).exists() and remove_stale_temporaries(tmp_path) == []
    assert remove_stale_temporaries(tmp_path) == [Path(writer.line)]  # once it is gone
    assert target.read_text() == "mine\n"


def test_a_temporary_of_another_host_goes_only_when_a_day_old(tmp_path: Path) -> None:
    """Its process id means nothing here (another machine or container on a shared folder)."""
    elsewhere = tmp_path / f".model.sjmodel{MARK}0badc0de-1-abcdefgh.sjmodel"
    elsewhere.write_bytes(b"half")
    not_ours = [tmp_path / ".model.sjmodel.k2j3h4g5.sjmodel", tmp_path / ".notes"]
    for path in not_ours:
        path.write_bytes(b"someone else's")
    assert remove_stale_temporaries(tmp_path) == []
    day_ago_s = time.time() - STALE_AGE_S - 60
    for path in [elsewhere, *not_ours]:
        os.utime(path, (day_ago_s, day_ago_s))
    assert remove_stale_temporaries(tmp_path) == [elsewhere]
    assert all(path.exists() for path in not_ours)  # not named by the rule: never touched
