"""`sonojoint train`, `sonojoint models` and `sonojoint run --model REF` on recorded sessions."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
from pathlib import Path

import pytest

from sonojoint.cli import main

from .synthetic import write_clip
from .synthetic_trials import trial, write_session

PROBE = {"depth_mm": 40.0, "gain_pct": 50.0, "frequency_mhz": 7.5}
FAST = ["--max-points", "120"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str]:
    """One session of two trials (the first redone once), trained into a store."""
    folder = tmp_path_factory.mktemp("train")
    trials = [trial(0), trial(1)]
    session = write_session(folder / "s1", trials, settings=PROBE, mm_per_px=0.08, redone=(0,))
    store = folder / "store"
    report = folder / "train.json"
    argv = ["train", str(session), "--store", str(store), "--json", str(report), *FAST]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(argv) == 0
    return store, out.getvalue(), report.read_text()


def test_train_prints_both_protocols_and_stores_the_model(trained: tuple[Path, str, str]) -> None:
    store, out, _ = trained
    assert "2 complete trials from 1 session(s); skipped s1/trial1 (redone)" in out
    assert "mean +/- sd over 2 trials" in out  # the paper's table
    assert "calibrated on trial1-take2, the rest causally" in out
    assert re.search(r"^trial2 +test +315 ", out, re.MULTILINE)
    (saved,) = list((store / "models" / "p01").glob("*.sjmodel"))
    assert f"saved model {saved.stem} in {store}" in out


def test_train_json_has_the_table_the_stream_result_and_where_it_went(
    trained: tuple[Path, str, str],
) -> None:
    store, _, text = trained
    doc = json.loads(text)
    assert [t["name"] for t in doc["within_trial"]["trials"]] == ["trial1-take2", "trial2"]
    assert doc["n_calibrate"] == 1 and doc["refusal"] is None
    assert doc["stream"]["rmse_deg"] < 2.0 and doc["points_kept"] >= 50
    assert doc["saved_to"].startswith(str(store)) and doc["skipped"] == ["s1/trial1 (redone)"]


def test_models_lists_the_store(
    trained: tuple[Path, str, str], capsys: pytest.CaptureFixture[str]
) -> None:
    store = trained[0]
    assert main(["models", "--store", str(store)]) == 0
    out = capsys.readouterr().out
    assert "1 model(s) in" in out
    line = out.splitlines()[-1]
    assert "p01" in line and "7.5 MHz, 40 mm, 50 %" in line and "128x128 0.08 mm/px" in line
    assert main(["models", "--store", str(store), "--json"]) == 0
    (entry,) = json.loads(capsys.readouterr().out)["models"]
    assert entry["participant_id"] == "p01" and entry["probe"] == PROBE
    assert entry["geometry"]["mm_per_px_x"] == 0.08 and entry["problem"] is None
    assert main(["models", "--store", str(store), "--participant", "p02"]) == 0
    assert "no models for participant p02" in capsys.readouterr().out


def test_a_refused_model_exits_2_and_saves_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    session = write_session(tmp_path / "s", [trial(0)], settings=PROBE)
    store, report, out = tmp_path / "store", tmp_path / "r.json", tmp_path / "m.sjmodel"
    argv = ["train", str(session), "--store", str(store), "--max-rmse", "0.01", *FAST]
    assert main([*argv, "--json", str(report)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress summary
    assert err.startswith("sonojoint train: error: model refused, nothing saved: validation RMSE")
    assert not store.exists()
    doc = json.loads(report.read_text())
    assert doc["saved_to"] is None and "validation RMSE" in doc["refusal"]
    # The same with --out: no file.
    argv = ["train", str(session), "--out", str(out), "--min-points", "5000", *FAST]
    assert main(argv) == 2
    assert "only" in capsys.readouterr().err and not out.exists()


def test_train_out_writes_a_file_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = write_session(tmp_path / "s", [trial(0)], settings=PROBE)
    out = tmp_path / "m.sjmodel"
    assert main(["train", str(session), "--out", str(out), *FAST]) == 0
    assert out.is_file() and "first 4/5" in capsys.readouterr().out
    assert main(["train", str(session), "--out", str(out), *FAST]) == 2
    assert "exists (models are never overwritten)" in capsys.readouterr().err


def test_train_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", str(tmp_path)]) == 2
    assert "not a session folder" in capsys.readouterr().err
    session = write_session(tmp_path / "s", [trial(0)], settings=PROBE)
    other = write_session(tmp_path / "o", [trial(1)], participant="p02", settings=PROBE)
    assert main(["train", str(session), str(other)]) == 2
    assert "different participant ids" in capsys.readouterr().err
    assert main(["train", str(session), "--calibrate", "1"]) == 2
    assert "one trial" in capsys.readouterr().err
    deeper = write_session(tmp_path / "d", [trial(1)], settings={**PROBE, "depth_mm": 50.0})
    assert main(["train", str(session), str(deeper)]) == 2
    err = capsys.readouterr().err
    assert "different probe settings: s/trial1: {" in err and "'depth_mm': 50.0" in err


def test_run_refuses_a_stored_model_on_a_probe_set_up_otherwise(
    trained: tuple[Path, str, str], capsys: pytest.CaptureFixture[str]
) -> None:
    store = trained[0]
    argv = ["run", "--model", "p01/latest", "--store", str(store), "--source", "sim",
            "--seconds", "1", "--can", f"virtual:train-{os.getpid()}"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert (
        "does not match the live probe" in err and "frequency_mhz 7.5 (model) vs 10 (live)" in err
    )
    assert main(["run", "--model", "nope", "--store", str(store)]) == 2
    assert "no model 'nope'" in capsys.readouterr().err


def test_run_streams_with_a_stored_model_that_matches(
    trained: tuple[Path, str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A video replay's frames carry a default scale (0.1 mm/px), not the model's 0.08: a
    # scale the source does not know is not compared; the frame size still is.
    store = trained[0]
    model_id = next((store / "models" / "p01").glob("*.sjmodel")).stem
    later = trial(3)
    clip = write_clip(tmp_path, "live", list(later.images), later.t_s, later.angle_deg)
    argv = ["run", "--model", model_id, "--store", str(store), "--source", f"video:{clip}",
            "--seconds", "2", "--can", f"virtual:train-ok-{os.getpid()}"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "final state STOPPED" in out and "0 E2E failures" in out
    assert f"model {model_id}: {store / 'models' / 'p01' / model_id}.sjmodel" in out  # which file


def test_train_saves_a_model_on_the_common_scale_unless_told_otherwise(
    tmp_path: Path,
) -> None:
    from firmware_py.estimation.model_file import load_model
    from firmware_py.estimation.tracking import TrackerConfig

    session = write_session(tmp_path / "s", [trial(0)], settings=PROBE)
    out = tmp_path / "m.sjmodel"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["train", str(session), "--out", str(out), *FAST]) == 0
    model = load_model(out)
    assert model.tracker == TrackerConfig(max_corners=120)
    assert len(set(model.ridge.feature_std[~model.ridge.constant])) == 1  # one common scale
    # --no-common-scale: the paper's scaling, one scale per feature.
    paper = tmp_path / "paper.sjmodel"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["train", str(session), "--out", str(paper), "--no-common-scale", *FAST]) == 0
    per_feature = load_model(paper).ridge
    assert len(set(per_feature.feature_std[~per_feature.constant])) > 1
    report = (
        json.loads((tmp_path / "m.json").read_text()) if (tmp_path / "m.json").exists() else None
    )
    assert report is None or report["lambda"] == model.ridge.lam


def test_train_and_run_never_write_over_their_inputs_or_the_store(
    trained: tuple[Path, str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A --json or --out inside a session or the store, or onto the model, would destroy it."""
    store = trained[0]
    session = write_session(tmp_path / "s", [trial(0), trial(1)], settings=PROBE)
    before = (session / "session.json").read_bytes()
    for argv, says in (
        (["--json", str(session / "session.json")], "is inside the session"),
        (
            ["--json", str(store / "models" / "x.json"), "--store", str(store)],
            "inside the model store",
        ),
        (
            ["--out", str(tmp_path / "m.npz"), "--json", str(tmp_path / "m.npz")],
            "would overwrite --out",
        ),
    ):
        assert main(["train", str(session), *FAST, *argv]) == 2
        assert says in capsys.readouterr().err
    assert (session / "session.json").read_bytes() == before
    assert main(["train", str(session), str(tmp_path / "s" / ".." / "s"), *FAST]) == 2
    assert "given twice" in capsys.readouterr().err
    model = next((store / "models").rglob("*.sjmodel"))
    kept = model.read_bytes()
    can = f"virtual:over-{os.getpid()}"
    run = ["run", "--model", str(model), "--source", "sim", "--seconds", "1", "--can", can]
    assert main([*run, "--json", str(model)]) == 2
    assert "would overwrite the input" in capsys.readouterr().err
    assert model.read_bytes() == kept
    assert main(["run", "--model", "", "--store", str(store)]) == 2
    assert "an empty model reference" in capsys.readouterr().err


def test_models_refuses_a_store_that_is_a_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "store").write_text("not a store\n")
    assert main(["models", "--store", str(tmp_path / "store")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_train_names_a_lossy_trial_and_what_it_lost(tmp_path: Path) -> None:
    """Trial 2's goniometer went 0.6 s without a sample: train leaves it out, saying so."""
    trials = [trial(0), trial(1)]
    holes = {1: (2.0, 2.6)}
    session = write_session(tmp_path / "s1", trials, settings=PROBE, goniometer_holes=holes)
    report = tmp_path / "train.json"
    argv = ["train", str(session), "--store", str(tmp_path / "store"), "--json", str(report)]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main([*argv, *FAST]) == 0
    assert "1 complete trials from 1 session(s); skipped s1/trial2 (LOSSY:" in out.getvalue()
    (skipped,) = json.loads(report.read_text())["skipped"]
    assert "no goniometer samples for 0.60 s" in skipped and "SEQ gaps: 300" in skipped
