"""`sonojoint calibrate`: refused argument combinations end in one line and exit code 2."""

from __future__ import annotations

import pytest

from sonojoint import cli
from sonojoint.commands.calibrate import options_from


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--speed", "10"], "--speed runs simulated devices"),
        (["--sim", "--speed", "0"], "--speed must be > 0"),
        (["--sim", "--trials", "0"], "--trials must be >= 1"),
        (["--sim", "--cycles", "3"], "--cycles must be >= 4"),
        (["--sim", "--sim-height", "10"], "--sim-height must be >= 64"),
        (["--sim", "--participant", "../etc"], "--participant '../etc': use 1-64 letters"),
        (["--sim", "--rest", "-1"], "--rest must be >= 0 s"),
    ],
)
def test_bad_arguments_are_refused_in_one_line(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["calibrate", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sonojoint calibrate: error: ")
    assert message in err
    assert err.count("\n") == 1


def test_help_explains_the_steps_and_options(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["calibrate", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for text in ("devices, probe placement, goniometer zero", "--speed X", "--participant ID",
                 "--store DIR", "--trials N", "--cycles C"):  # fmt: skip
        assert text in " ".join(out.split())


def test_record_and_calibrate_take_the_same_spellings_of_rest_and_countdown() -> None:
    parser = cli.build_parser()
    for rest, countdown in (("--rest", "--countdown"), ("--rest-s", "--countdown-s")):
        calibrate = parser.parse_args(["calibrate", "--sim", rest, "2.5", countdown, "0.5"])
        options = options_from(calibrate)
        assert (options.rest_s, options.countdown_s) == (2.5, 0.5)
        record = parser.parse_args(["record", "out", "--sim", rest, "2.5", countdown, "0.5"])
        assert (record.rest_s, record.countdown_s) == (2.5, 0.5)


def test_lam_reaches_the_wizard_options_and_defaults_to_cross_validation() -> None:
    parser = cli.build_parser()
    assert options_from(parser.parse_args(["calibrate", "--sim"])).lam == "auto"
    assert options_from(parser.parse_args(["calibrate", "--sim", "--lam", "300"])).lam == 300.0
