"""The option types the commands share: a bad value is a usage error in one line, exit code 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from sonojoint.cli import main

# Enough of each command's arguments to reach the option under test.
BEFORE = {
    "evaluate": ["x.mp4", "y.mp4", "--calibrate", "1"],
    "run": ["--model", "m"],
    "train": ["session"],
    "record": ["out"],
    "calibrate": [],
    "devices": [],
    "probe-check": [],
    "simulate": ["out"],
}


def _usage_error(command: str, option: str, value: str, capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main([command, *BEFORE[command], f"{option}={value}"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # no usage block before it
    assert lines[0].startswith(f"sonojoint {command}: error: argument {option}: "), lines[0]
    assert lines[0].endswith(f"(see sonojoint {command} --help)")
    return lines[0]


@pytest.mark.parametrize("command", ["evaluate", "run"])
@pytest.mark.parametrize(
    ("text", "says"),
    [("1,2,3", "expected X,Y,W,H"), ("a,b,c,d", "expected X,Y,W,H"), ("0,0,0,5", "W and H > 0")],
)
def test_a_bad_roi(command: str, text: str, says: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert says in _usage_error(command, "--roi", text, capsys)


@pytest.mark.parametrize("command", ["run", "record", "calibrate", "devices", "probe-check"])
@pytest.mark.parametrize(
    ("text", "says"), [("zz", "expected a hex USB id"), ("12345", "4 hex digits")]
)
def test_a_bad_usb_id(
    command: str, text: str, says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert says in _usage_error(command, "--vid", text, capsys)


@pytest.mark.parametrize("command", ["evaluate", "train", "calibrate"])
@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("abc", "a number or 'auto'"),
        ("0", "a finite number > 0, got '0'"),
        ("inf", "a finite number > 0, got 'inf'"),
        ("1e400", "a finite number > 0, got '1e400'"),
        ("nan", "a finite number > 0, got 'nan'"),
    ],
)
def test_a_bad_lambda(
    command: str, text: str, says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert says in _usage_error(command, "--lam", text, capsys)


@pytest.mark.parametrize(
    ("command", "option", "text", "says"),
    [
        ("run", "--seconds", "-1", "must be > 0"),
        ("run", "--seconds", "nan", "must be > 0"),
        ("run", "--sim-cycles", "0", "must be >= 1"),
        ("run", "--sim-trial", "-1", "must be >= 0"),
        ("probe-check", "--seconds", "0", "must be > 0"),
        ("evaluate", "--max-points", "0", "must be >= 1"),
        ("evaluate", "--period-s", "0", "must be > 0"),
        ("evaluate", "--cutoff-hz", "x", "expected a number"),
        ("train", "--max-points", "1.5", "expected a whole number"),
        ("calibrate", "--max-points", "-3", "must be >= 1"),
        ("record", "--period-s", "-4", "must be > 0"),
        ("simulate", "--seed", "-1", "must be >= 0"),
        ("simulate", "--trials", "0", "must be >= 1"),
        ("run", "--node", "0", "must be >= 1"),
        ("run", "--exo-node", "128", "a CANopen node ID is 1..127"),
        ("calibrate", "--node", "200", "a CANopen node ID is 1..127"),
    ],
)
def test_a_number_out_of_its_range(
    command: str, option: str, text: str, says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert says in _usage_error(command, option, text, capsys)


@pytest.mark.parametrize("command", ["demo", "simulate", "evaluate"])
def test_an_unknown_option_names_its_command_in_one_line(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([command, *BEFORE.get(command, []), "--bogus"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (
        f"sonojoint {command}: error: unrecognized arguments: --bogus "
        f"(see sonojoint {command} --help)\n"
    )


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["record", "out", "--sim", "--speed", "inf"], "--speed: must be > 0 and finite"),
        (["record", "out", "--sim", "--rest", "nan"], "must be >= 0 and finite, got 'nan'"),
        (["probe-check", "--sim", "--timeout", "inf"], "--timeout: must be > 0 and finite"),
        (["probe-check", "--sim", "--sim-fault", "bogus"], "invalid choice: 'bogus'"),
    ],
)
def test_values_the_devices_cannot_take_are_usage_errors(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err, err


def test_a_simulated_probe_too_large_for_the_driver_is_refused_up_front(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "s"
    assert main(["record", str(out), "--sim", "--size", "1024"]) == 2
    assert "--size must be 32..800 px, got 1024" in capsys.readouterr().err
    assert not out.exists()
