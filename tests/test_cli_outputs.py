"""Output paths that cannot be written end in one line and exit code 2, before any work."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sonojoint.cli import main

from .synthetic import moving_clip


@pytest.fixture()
def a_file(tmp_path: Path) -> Path:
    path = tmp_path / "a_file"
    path.write_text("not a folder\n")
    return path


def _error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], captured.err
    assert captured.out == "", "work was done before the output was checked"
    return err[0]


@pytest.mark.parametrize(
    ("option", "inside_the_file", "expected"),
    [
        (
            "--json",
            True,
            r"--json .*/a_file/r\.json: its folder .*/a_file exists and is not a folder$",
        ),
        ("--save-model", True, r"--save-model .*/a_file/r\.json: its folder .*/a_file exists"),
        ("--report", False, r"--report .*/a_file: exists and is not a folder"),
    ],
)
def test_evaluate_checks_its_outputs_first(
    option: str,
    inside_the_file: bool,
    expected: str,
    a_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    clips = [
        moving_clip(tmp_path, "c0", n=40, t0_s=0.0),
        moving_clip(tmp_path, "c1", n=20, t0_s=40 / 63),
    ]
    target = a_file / "r.json" if inside_the_file else a_file
    argv = ["evaluate", *map(str, clips), "--calibrate", "1", option, str(target)]
    line = _error_line(capsys, argv)
    assert re.search(expected, line), line


def test_a_folder_is_not_an_output_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = _error_line(capsys, ["run", "--model", "x", "--json", str(tmp_path)])
    assert line.endswith(f"--json {tmp_path}: is a folder, not a file")


def test_simulate_into_a_file(a_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = _error_line(capsys, ["simulate", str(a_file), "--trials", "1", "--cycles", "1"])
    assert line.endswith(f"OUTDIR {a_file}: exists and is not a folder")


def test_simulate_below_a_file(a_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = _error_line(capsys, ["simulate", str(a_file / "sub"), "--trials", "1"])
    assert line.endswith(f"OUTDIR {a_file / 'sub'}: is below the file {a_file}")


def test_train_checks_the_store_before_reading_sessions(
    a_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    line = _error_line(capsys, ["train", str(tmp_path / "no_session"), "--store", str(a_file)])
    assert line.endswith(f"the model store {a_file}: exists and is not a folder")
    line = _error_line(
        capsys, ["train", str(tmp_path / "no_session"), "--json", str(a_file / "t.json")]
    )
    assert f"--json {a_file / 't.json'}: its folder" in line
