"""A clip writer killed mid-write (kill -9) leaves hidden temporaries in OUTDIR: the next
export into that folder removes them and writes its clips; one still being written is a
reason to refuse, never removed."""

from __future__ import annotations

from pathlib import Path

import pytest

from hal.atomic_file import parse_temporary
from sonojoint.cli import main

from .killed_writer import Writer, killed_mid_write
from .synthetic_trials import trial, write_session

# The real clip writer (both files under hidden names until both are complete), its frames
# coming from a source that stops after five: it prints what OUTDIR then holds and waits.
CLIP_WRITE = """
import sys
from pathlib import Path
import numpy as np
from sonojoint.clip_files import write_clip
outdir = Path(sys.argv[1])

def frames():
    for k in range(5):
        yield np.full((32, 32), 40 * k, np.uint8)
    print(" ".join(sorted(p.name for p in outdir.iterdir())), flush=True)
    sys.stdin.read()

write_clip(outdir / "trial1.mkv", "FFV1", 50.0, frames(), ["frame"], [[0]])
"""


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_session(tmp_path_factory.mktemp("s") / "s", [trial(0, n_cycles=2)])


def test_export_removes_what_a_killed_export_left_and_writes_its_clips(
    session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    outdir = tmp_path / "clips"
    outdir.mkdir()
    pid, listing = killed_mid_write(CLIP_WRITE, str(outdir))
    left = [parse_temporary(outdir / name) for name in listing.split()]
    assert sorted(t.target_name for t in left if t is not None and t.pid == pid) == [
        "trial1.csv",
        "trial1.mkv",
    ]
    assert all((outdir / name).exists() for name in listing.split())
    assert main(["export", str(session), str(outdir)]) == 0, capsys.readouterr().err
    assert sorted(p.name for p in outdir.iterdir()) == ["trial1.csv", "trial1.mkv"]


def test_export_refuses_a_folder_that_another_run_is_writing_into(
    session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    outdir = tmp_path / "clips"
    outdir.mkdir()
    with Writer(CLIP_WRITE, str(outdir)) as writer:
        assert main(["export", str(session), str(outdir)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "a clip is being written there" in err[0], err
        assert f"by process {writer.pid}" in err[0]
        assert sorted(p.name for p in outdir.iterdir()) == writer.line.split()
