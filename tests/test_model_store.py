"""The model store: saving keeps earlier models; every bad input gets its own clear error."""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_py.calibration.model_store import (
    SUFFIX,
    LiveProbe,
    ModelMismatchError,
    ModelStore,
    ModelStoreError,
    check_live,
    default_store_root,
)
from firmware_py.calibration.training import train
from firmware_py.estimation.model_file import ModelFileError, SavedModel, _digest
from hal.types import Frame
from sonojoint.cli import main

from .killed_writer import ATOMIC_WRITE, killed_mid_write
from .synthetic_trials import PERIOD_S, SIZE, trial
from .test_training import CONFIG

PROBE = {"depth_mm": 40.0, "gain_pct": 50.0, "frequency_mhz": 7.5, "power_db": 0.0}
GEOMETRY = {"height_px": SIZE, "width_px": SIZE, "mm_per_px_x": 0.08, "mm_per_px_y": 0.08}


def metadata(participant: str = "p01") -> dict[str, Any]:
    return {
        "participant_id": participant,
        "probe": dict(PROBE),
        "geometry": {**GEOMETRY, "roi": None},
        "sessions": [{"path": "/data/s1", "trials": [0, 1]}],
    }


@pytest.fixture(scope="module")
def model() -> SavedModel:
    return train([trial(0)], config=CONFIG, period_s=PERIOD_S).accept()


class Ticks:
    """A clock one second later at every call, so that saves in a test have distinct times."""

    def __init__(self) -> None:
        self.now = datetime(2026, 12, 13, 22, 0, 0, tzinfo=UTC)

    def __call__(self) -> datetime:
        self.now += timedelta(seconds=1)
        return self.now


def store(root: Path) -> ModelStore:
    return ModelStore(root, clock=Ticks())


def live(**changes: Any) -> LiveProbe:
    settings = {**PROBE, **changes.pop("settings", {})}
    pixels = np.zeros((changes.pop("height", SIZE), changes.pop("width", SIZE)), np.uint8)
    frame = Frame(0, 0.0, 0, pixels, changes.pop("mm_x", 0.08), 0.08, settings)
    return LiveProbe.from_frame(frame, changes.pop("roi", None))


def test_save_names_the_file_by_time_and_checksum_and_lists_it(
    model: SavedModel, tmp_path: Path
) -> None:
    entry = store(tmp_path).save(model, metadata())
    assert entry.path.parent == tmp_path / "models" / "p01"
    assert entry.path.name.startswith("20261213T220001Z-") and entry.path.suffix == ".sjmodel"
    assert entry.id == entry.path.stem and entry.problem is None
    assert entry.participant_id == "p01" and entry.created_utc == "2026-12-13T22:00:01.000000Z"
    assert entry.probe == PROBE and entry.geometry["width_px"] == SIZE
    assert entry.points == int(model.kept.sum())
    assert entry.rmse_deg == pytest.approx(model.metadata["training"]["stream"]["rmse_deg"])
    assert entry.metadata["sessions"] == [{"path": "/data/s1", "trials": [0, 1]}]
    assert entry.metadata["software_version"] and entry.metadata["store_version"] == 1
    assert [e.id for e in ModelStore(tmp_path).list()] == [entry.id]
    assert not [p for p in entry.path.parent.iterdir() if p.name.startswith(".")]


def test_saving_again_keeps_the_earlier_models(model: SavedModel, tmp_path: Path) -> None:
    models = store(tmp_path)
    first = models.save(model, metadata())
    before = first.path.read_bytes()
    second = models.save(model, metadata())
    other = models.save(model, metadata("p02"))
    assert len({first.path, second.path, other.path}) == 3
    assert first.path.read_bytes() == before  # untouched
    assert [e.id for e in models.list()] == [first.id, second.id, other.id]  # oldest first
    assert [e.id for e in models.list("p01")] == [first.id, second.id]
    with pytest.raises(ModelStoreError, match="not a valid id"):
        models.list("*")  # a participant id, never a pattern
    # Every one of them still loads, by id, by a unique start of an id, by path, or as latest.
    assert models.load(first.id).metadata["created_utc"] == first.created_utc
    assert models.load("20261213T220003").metadata["participant_id"] == "p02"  # unique start
    assert models.resolve(str(second.path)) == second.path
    assert models.resolve("p01/latest") == second.path


def test_saving_without_hard_links_still_never_overwrites(
    model: SavedModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_links(src: object, dst: object) -> None:
        raise PermissionError(1, "Operation not permitted")  # as on FAT or some shares

    monkeypatch.setattr("os.link", no_links)
    models = store(tmp_path)
    first, second = models.save(model, metadata()), models.save(model, metadata())
    assert first.path != second.path and [e.problem for e in models.list()] == [None, None]
    assert not [p for p in first.path.parent.iterdir() if p.name.startswith(".")]


def test_load_checks_the_live_probe(model: SavedModel, tmp_path: Path) -> None:
    models = store(tmp_path)
    entry = models.save(model, metadata())
    loaded = models.load(entry.id, live())
    np.testing.assert_array_equal(loaded.kept, model.kept)
    # Settings read back through the wire's thousandths agree within the tolerance.
    models.load(entry.id, live(settings={"depth_mm": 40.00001}, mm_x=0.0800001))


def test_other_probe_settings_are_refused_naming_each(model: SavedModel, tmp_path: Path) -> None:
    models = store(tmp_path)
    entry = models.save(model, metadata())
    with pytest.raises(ModelMismatchError) as err:
        models.load(entry.id, live(settings={"depth_mm": 50.0, "gain_pct": 70.0}))
    message = str(err.value)
    assert "depth_mm 40 (model) vs 50 (live)" in message
    assert "gain_pct 50 (model) vs 70 (live)" in message
    assert "frequency_mhz" not in message and "\n" not in message


def test_other_geometry_is_refused(model: SavedModel, tmp_path: Path) -> None:
    models = store(tmp_path)
    entry = models.save(model, metadata())
    with pytest.raises(ModelMismatchError, match=r"width_px 128 \(model\) vs 256 \(live\)"):
        models.load(entry.id, live(width=256))
    with pytest.raises(ModelMismatchError, match=r"mm_per_px_x 0.08 \(model\) vs 0.1 \(live\)"):
        models.load(entry.id, live(mm_x=0.1))
    with pytest.raises(ModelMismatchError, match="roi None"):
        models.load(entry.id, live(roi={"x": 0, "y": 0, "width": SIZE, "height": SIZE}))


def test_a_source_that_does_not_know_its_scale_is_checked_on_the_rest(
    model: SavedModel, tmp_path: Path
) -> None:
    models = store(tmp_path)
    entry = models.save(model, metadata())
    frame = Frame(0, 0.0, 0, np.zeros((SIZE, SIZE), np.uint8), 0.1, 0.1, {})  # video default
    models.load(entry.id, LiveProbe.from_frame(frame, scale_known=False))
    small = Frame(0, 0.0, 0, np.zeros((SIZE, 64), np.uint8), 0.1, 0.1, {})
    with pytest.raises(ModelMismatchError, match="width_px"):
        models.load(entry.id, LiveProbe.from_frame(small, scale_known=False))


def test_a_model_without_store_metadata_is_checked_on_its_frame_size(model: SavedModel) -> None:
    bare = SavedModel(**{**model.__dict__, "metadata": {}})
    check_live(bare, live(settings={"depth_mm": 99.0}, mm_x=0.3))  # nothing recorded to compare
    with pytest.raises(ModelMismatchError, match="height_px"):
        check_live(bare, live(height=64))


def _header(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as archive:
        return dict(json.loads(archive["header"].tobytes().decode()))


def _rewrite(path: Path, **arrays: np.ndarray) -> None:
    with np.load(path, allow_pickle=False) as archive:
        contents = {name: archive[name] for name in archive.files}
    contents.update(arrays)
    with path.open("wb") as handle:
        np.savez(handle, **contents)


def test_a_corrupted_model_is_refused(model: SavedModel, tmp_path: Path) -> None:
    models = store(tmp_path)
    entry = models.save(model, metadata())
    with np.load(entry.path) as archive:
        kept = archive["kept"].copy()
    kept[0] = not kept[0]
    _rewrite(entry.path, kept=kept)
    with pytest.raises(ModelFileError, match="checksum mismatch"):
        models.load(entry.id)


def test_a_truncated_model_is_refused_and_listed_with_its_problem(
    model: SavedModel, tmp_path: Path
) -> None:
    models = store(tmp_path)
    entry = models.save(model, metadata())
    data = entry.path.read_bytes()
    entry.path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="not a readable model file"):
        models.load(entry.id)
    (listed,) = models.list()
    assert listed.id == entry.id and listed.problem and "not a readable" in listed.problem


def test_a_newer_format_version_is_refused(model: SavedModel, tmp_path: Path) -> None:
    models = store(tmp_path)
    entry = models.save(model, metadata())
    header = _header(entry.path)
    header["version"] = 99
    _rewrite(entry.path, header=np.frombuffer(json.dumps(header).encode(), np.uint8))
    with pytest.raises(ModelFileError, match="version 99 is newer"):
        models.load(entry.id)
    assert "version 99" in (models.list()[0].problem or "")


def test_unknown_references_and_an_empty_store(model: SavedModel, tmp_path: Path) -> None:
    models = store(tmp_path)
    with pytest.raises(ModelStoreError, match=r"no model 'anything': the model store at .* has no"):
        models.load("anything")
    for path in ("/no/such/model", "./model", "~/model"):  # a path is never taken for an id
        with pytest.raises(ModelStoreError, match=f"^{path}: no such model file$"):
            models.load(path)
    assert models.list() == []
    first = models.save(model, metadata())
    second = models.save(model, metadata())
    with pytest.raises(ModelStoreError, match="no model 'nope'"):
        models.load("nope")
    with pytest.raises(ModelStoreError, match="names 2 models"):
        models.load("2026")
    with pytest.raises(ModelStoreError, match="no readable model of participant 'p9'"):
        models.load("p9/latest")
    with pytest.raises(ModelStoreError, match="no such model file"):
        models.load(str(tmp_path / "elsewhere" / "m.sjmodel"))
    assert {first.id, second.id} == {e.id for e in models.list()}


def test_bad_metadata_is_refused_before_anything_is_written(
    model: SavedModel, tmp_path: Path
) -> None:
    models = store(tmp_path)
    with pytest.raises(ModelStoreError, match=r"participant id '\.\./x'"):
        models.save(model, metadata("../x"))
    incomplete = metadata()
    del incomplete["geometry"]["mm_per_px_y"]
    with pytest.raises(ModelStoreError, match="missing: mm_per_px_y"):
        models.save(model, incomplete)
    wrong = metadata()
    wrong["geometry"]["width_px"] = 512
    with pytest.raises(ModelStoreError, match="512x128 px but the model's frames are 128x128"):
        models.save(model, wrong)
    assert not (tmp_path / "models").exists() or not list((tmp_path / "models").rglob("*"))


def test_default_root_follows_sonojoint_home(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("SONOJOINT_HOME", str(tmp_path))
    assert default_store_root() == tmp_path and ModelStore().root == tmp_path
    monkeypatch.delenv("SONOJOINT_HOME")
    assert default_store_root() == Path.home() / ".local" / "share" / "sonojoint"


def test_a_save_killed_mid_write_leaves_a_temporary_the_next_save_removes(
    model: SavedModel, tmp_path: Path
) -> None:
    models = store(tmp_path)
    folder = models.models_dir / "p01"
    folder.mkdir(parents=True)
    # What ModelStore.save writes first: a hidden model beside the final names (as any
    # hal.atomic_file write of it; the kill lands before its rename).
    _, left = killed_mid_write(ATOMIC_WRITE, str(folder / f"new{SUFFIX}"))
    assert Path(left).exists() and models.list() == []  # hidden: never listed
    entry = models.save(model, metadata())
    assert sorted(p.name for p in folder.iterdir()) == [entry.path.name]


@pytest.mark.parametrize(
    ("key", "value", "reason"),
    [
        ("probe", ["depth_mm", 40.0], "metadata probe is not an object"),
        ("probe", {**PROBE, "depth_mm": "40"}, "probe setting depth_mm is '40'"),
        ("geometry", {**GEOMETRY, "mm_per_px_x": "0.08"}, "geometry mm_per_px_x is '0.08'"),
        ("geometry", {**GEOMETRY, "width_px": 12.5}, "geometry width_px is 12.5"),
        ("geometry", {**GEOMETRY, "roi": [0, 0, 8, 8]}, "geometry roi is [0, 0, 8, 8]"),
        ("training", {"stream": [1.5]}, "metadata training stream is not an object"),
        ("participant_id", 7, "metadata participant_id is 7"),
    ],
)
def test_store_metadata_of_the_wrong_type_is_the_models_problem_not_a_traceback(
    key: str,
    value: object,
    reason: str,
    model: SavedModel,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A header edited (or written by another tool) with a valid checksum: `models` listed it
    by formatting a probe setting as a number, `run` compared it, each with Python's error."""
    models = store(tmp_path)
    entry = models.save(model, metadata())
    with np.load(entry.path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files if name != "header"}
    header = _header(entry.path)
    del header["sha256"]
    header["metadata"][key] = value
    header["sha256"] = _digest(arrays, header)
    _rewrite(entry.path, header=np.frombuffer(json.dumps(header).encode(), np.uint8))
    (listed,) = models.list()
    assert listed.problem is not None and reason in listed.problem
    with pytest.raises(ModelFileError, match=re.escape(reason)):
        models.load(entry.id)
    assert main(["models", "--store", str(tmp_path)]) == 0
    assert f"unreadable: {entry.path}: {reason}" in capsys.readouterr().out
    assert main(["run", "--model", entry.id, "--store", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"sonojoint run: error: {entry.path}: {reason}")


def test_a_header_nested_past_the_stack_is_a_corrupted_header(
    model: SavedModel, tmp_path: Path
) -> None:
    models = store(tmp_path)
    entry = models.save(model, metadata())
    _rewrite(entry.path, header=np.frombuffer(b"[" * 100_000, np.uint8))
    with pytest.raises(ModelFileError, match="corrupted header"):
        models.load(entry.id)
