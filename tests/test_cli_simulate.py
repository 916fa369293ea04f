"""`sonojoint simulate`: never mixes two runs in one OUTDIR, never leaves a partial trial."""

from __future__ import annotations

import csv
import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import pytest

from hal.types import GreyImage
from sonojoint.cli import main
from sonojoint.simulation import SimRecording

SMALL = ["--size", "64", "--cycles", "1"]  # one trial is 252 frames of 64 x 64: well under 1 s


def _listing(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], captured.err
    assert captured.out == "", "work was done before the arguments were checked"
    return err[0]


@pytest.mark.parametrize(
    "earlier",
    [
        # the audit's case: `--trials 1 --seed 2` over a 3-trial run would keep trial2 and trial3
        [f"trial{k}.{ext}" for k in (1, 2, 3) for ext in ("avi", "csv")],
        ["trial3.csv"],  # not a file this run would write, still from another session
        [".trial1.partial.avi"],  # left by a run that was killed
    ],
)
def test_refuses_an_outdir_with_earlier_trials(
    earlier: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for name in earlier:
        (tmp_path / name).write_bytes(f"old {name}".encode())
    assert main(["simulate", str(tmp_path), "--trials", "1", "--seed", "2", *SMALL]) == 2
    line = _one_error_line(capsys)
    assert f"OUTDIR {tmp_path}: holds clip files from an earlier run" in line, line
    assert _listing(tmp_path) == set(earlier)
    for name in earlier:
        assert (tmp_path / name).read_bytes() == f"old {name}".encode()


@pytest.mark.parametrize("new", [False, True])
def test_a_new_or_empty_outdir_works(
    new: bool, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    outdir = tmp_path / "a" / "b" if new else tmp_path
    if not new:
        (outdir / "notes.txt").write_text("not a trial\n")  # other files are left alone
    assert main(["simulate", str(outdir), "--trials", "2", *SMALL]) == 0
    trials = {f"trial{k}.{ext}" for k in (1, 2) for ext in ("avi", "csv")}
    assert _listing(outdir) == trials | (set() if new else {"notes.txt"})
    with (outdir / "trial2.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    video = cv2.VideoCapture(str(outdir / "trial2.avi"))
    try:
        assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == len(rows) > 0
        assert int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 64
    finally:
        video.release()
    assert "wrote" in capsys.readouterr().out


class _ReachedError(Exception):
    """The simulation was started: the arguments were accepted."""


@pytest.mark.parametrize(("size", "accepted"), [(63, False), (2048, True), (2049, False)])
def test_the_size_is_bounded(
    size: int,
    accepted: bool,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    def reached(*args: object) -> None:
        raise _ReachedError

    monkeypatch.setattr("sonojoint.commands.simulate.simulated_session", reached)
    outdir = tmp_path / "out"
    argv = ["simulate", str(outdir), "--size", str(size)]
    if accepted:
        with pytest.raises(_ReachedError):
            main(argv)
        return
    assert main(argv) == 2
    assert _one_error_line(capsys).endswith(f"--size must be 64..2048 px, got {size}")
    assert not outdir.exists()


def _watch_frames(
    monkeypatch: pytest.MonkeyPatch, outdir: Path, stop_in: str | None = None
) -> list[tuple[str, set[str]]]:
    """Record OUTDIR's listing at every frame written; raise Ctrl-C in trial `stop_in`."""
    seen: list[tuple[str, set[str]]] = []
    frames = SimRecording.frames

    def watched(self: SimRecording) -> Iterator[GreyImage]:
        for i, frame in enumerate(frames(self)):
            seen.append((self.name, _listing(outdir)))
            if self.name == stop_in and i == 5:
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(SimRecording, "frames", watched)
    return seen


def test_a_trial_has_its_final_names_only_once_complete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = _watch_frames(monkeypatch, tmp_path)
    assert main(["simulate", str(tmp_path), "--trials", "2", *SMALL]) == 0
    assert {name for name, _ in seen} == {"trial1", "trial2"}
    for name, listing in seen:
        assert f"{name}.avi" not in listing and f"{name}.csv" not in listing, listing
    last_of_trial2 = [listing for name, listing in seen if name == "trial2"][-1]
    hidden = last_of_trial2 - {"trial1.avi", "trial1.csv"}  # hal.atomic_file's two temporaries
    assert len(hidden) == 2 and all(n.startswith((".trial2.avi.", ".trial2.csv.")) for n in hidden)


def test_an_interrupted_run_leaves_only_complete_trials(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _watch_frames(monkeypatch, tmp_path, stop_in="trial2")
    assert main(["simulate", str(tmp_path), "--trials", "3", *SMALL]) == 130
    assert _listing(tmp_path) == {"trial1.avi", "trial1.csv"}


def test_interrupted_between_the_renames_leaves_no_csv_without_its_video(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    replace = os.replace

    def interrupted_at_the_video(source: Path, target: Path) -> None:
        if Path(target).suffix == ".avi":
            raise KeyboardInterrupt
        replace(source, target)

    monkeypatch.setattr(os, "replace", interrupted_at_the_video)
    assert main(["simulate", str(tmp_path), "--trials", "1", *SMALL]) == 130
    assert _listing(tmp_path) == set()
