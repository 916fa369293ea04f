"""A damaged model file, however damaged, is refused with `ModelFileError` (the CLI's one line).

A seeded fuzz over a real small model file: bits flipped, bytes overwritten and the file cut at
many positions, with extra weight on the zip's own structure (local headers, central
directory) and inside each member's deflate stream. Each load either gives the identical model
(a byte that matters to no reader, e.g. a timestamp) or raises `ModelFileError`; never any
other exception. Then files that are whole zips with a valid checksum but not a model
(members missing, of another type or shape, settings of the wrong type), which only a writer
other than `save_model` makes: refused on load, not deep in the tracker at run time.
"""

from __future__ import annotations

import dataclasses
import io
import json
import random
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_py.calibration.training import train
from firmware_py.estimation.model_file import (
    ModelFileError,
    SavedModel,
    _digest,
    load_model,
    read_header,
    save_model,
)
from sonojoint.cli import main

from .synthetic_trials import PERIOD_S, trial
from .test_training import CONFIG


@pytest.fixture(scope="module")
def model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("model") / "p01.sjmodel"
    save_model(path, train([trial(0)], config=CONFIG, period_s=PERIOD_S).accept())
    return path


def _as_plain(model: SavedModel) -> dict[str, Any]:
    """Everything a model holds, as plain values and arrays that `np.testing` compares."""
    out = {f.name: getattr(model, f.name) for f in dataclasses.fields(model)}
    out["keyframes"] = (model.keyframes.images, model.keyframes.points)
    out["ridge"] = model.ridge.to_arrays()
    for name in ("tracker", "filter", "field", "quality_reference"):
        value = out[name]
        out[name] = None if value is None else dataclasses.asdict(value)
    return out


def _outcome(load: Callable[[Path], Any], path: Path) -> Any:
    """What `load` gave: its result, or "refused" for the typed error (any other escapes)."""
    try:
        return load(path)
    except ModelFileError:
        return "refused"


def _member_spans(data: bytes) -> tuple[list[range], list[range]]:
    """Where each member's zip header and deflate stream lie, and the central directory."""
    headers, streams = [], []
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        for info in archive.infolist():
            start = info.header_offset
            name_len, extra_len = struct.unpack("<HH", data[start + 26 : start + 30])
            body = start + 30 + name_len + extra_len
            headers.append(range(start, body))
            streams.append(range(body, body + info.compress_size))
        directory = data.index(b"PK\x01\x02")
        headers.append(range(directory, len(data)))
    return headers, streams


def _damaged_copies(data: bytes, seed: int) -> list[tuple[str, bytes]]:
    """(what was done, the damaged bytes): about 700 damages, the same for a seed."""
    rng = random.Random(seed)
    headers, streams = _member_spans(data)
    structure = [p for span in headers for p in span]
    cases: list[tuple[str, bytes]] = []

    def flip(position: int, value: int) -> None:
        damaged = bytearray(data)
        damaged[position] = value
        was = data[position]
        cases.append((f"byte {position} = {value:#04x} (was {was:#04x})", bytes(damaged)))

    for position in rng.sample(structure, 250):  # zip headers and the central directory
        flip(position, rng.choice([data[position] ^ (1 << rng.randrange(8)), 0x00, 0xFF]))
    for stream in streams:  # inside every member's deflate stream
        for position in rng.sample(stream, min(len(stream), 12)):
            flip(position, data[position] ^ (1 << rng.randrange(8)))
        start = rng.randrange(stream.start, stream.stop)
        damaged = bytearray(data)
        damaged[start : start + 8] = bytes(rng.randrange(256) for _ in range(8))
        cases.append((f"8 random bytes at {start} (a deflate stream)", bytes(damaged[: len(data)])))
    for _ in range(150):  # anywhere
        position = rng.randrange(len(data))
        flip(position, data[position] ^ (1 << rng.randrange(8)))
    for length in [*sorted(rng.sample(range(len(data)), 60)), 0, 1, len(data) - 1]:
        cases.append((f"cut to {length} bytes", data[:length]))
    return cases


def test_every_damage_is_refused_with_the_typed_error_or_reads_the_same_model(
    model_file: Path, tmp_path: Path
) -> None:
    data = model_file.read_bytes()
    original, header = _as_plain(load_model(model_file)), read_header(model_file)
    damaged_path = tmp_path / "damaged.sjmodel"
    outcomes = {"refused": 0, "same": 0}
    failures = []
    for what, damaged in _damaged_copies(data, seed=20261213):
        damaged_path.write_bytes(damaged)
        try:
            loaded = _outcome(load_model, damaged_path)
            listed = _outcome(read_header, damaged_path)
        except Exception as err:  # what the audit found: a zlib.error traceback, and others
            failures.append(f"{what}: {type(err).__name__}: {err}")
            continue
        if loaded == "refused":
            outcomes["refused"] += 1
        else:
            np.testing.assert_equal(_as_plain(loaded), original, err_msg=what)
            outcomes["same"] += 1
        assert listed == "refused" or listed == header, what
    assert not failures, f"{len(failures)} damages escaped as other errors:\n" + "\n".join(
        failures[:10]
    )
    # Most damages reach the reader (the rest hit bytes no reader uses: times, attributes).
    assert outcomes["refused"] > 2 * outcomes["same"]


def _central_entry(data: bytes, name: str) -> int:
    """Offset of `name`'s entry in the central directory."""
    position = data.index(b"PK\x01\x02")
    while True:
        lengths = data[position + 28 : position + 34]
        name_len, extra_len, comment_len = struct.unpack("<HHH", lengths)
        if data[position + 46 : position + 46 + name_len] == name.encode():
            return position
        position += 46 + name_len + extra_len + comment_len


def _stream_start(data: bytes, name: str) -> int:
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        start: int = archive.getinfo(name).header_offset
    name_len, extra_len = struct.unpack("<HH", data[start + 26 : start + 30])
    return start + 30 + int(name_len) + int(extra_len)


def _patched(data: bytes, position: int, new: bytes) -> bytes:
    return data[:position] + new + data[position + len(new) :]


# Each as the audit's zlib.error was: found by the fuzz above, and each a traceback before.
CLI_DAMAGES: dict[str, Callable[[bytes], bytes]] = {
    # The deflate stream's block header: "invalid block type" (zlib.error).
    "deflate stream": lambda d: _patched(d, _stream_start(d, "keyframes.npy"), b"\xff"),
    # The central directory's compression method of a member: NotImplementedError.
    "compression method": lambda d: _patched(d, _central_entry(d, "kept.npy") + 10, b"\x63\x00"),
    # Its "encrypted" flag: RuntimeError (password required).
    "encryption flag": lambda d: _patched(d, _central_entry(d, "header.npy") + 8, b"\x01"),
    # The version needed to extract: NotImplementedError ("zip file version 17.3").
    "zip version": lambda d: _patched(d, _central_entry(d, "kept.npy") + 6, b"\xad"),
}


@pytest.mark.parametrize("damage", sorted(CLI_DAMAGES))
def test_run_and_models_say_what_is_wrong_in_one_line(
    damage: str, model_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = tmp_path / "store"
    damaged = store / "models" / "p01" / "20261213T220000Z-0badf11e.sjmodel"
    damaged.parent.mkdir(parents=True)
    damaged.write_bytes(CLI_DAMAGES[damage](model_file.read_bytes()))
    assert main(["run", "--model", str(damaged)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert err[0].startswith(f"sonojoint run: error: {damaged}: not a readable model file")
    assert main(["models", "--store", str(store)]) == 0  # listed, with the reason
    out = capsys.readouterr().out
    if damage in ("deflate stream", "compression method"):  # the header member is intact
        assert "unreadable" not in out
    else:
        assert "unreadable: " in out and "not a readable model file" in out


# -- whole zips, valid checksums, not models ------------------------------------------------


def _contents(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    header = json.loads(arrays.pop("header").tobytes())
    header.pop("sha256")
    return arrays, header


def _write(path: Path, arrays: dict[str, np.ndarray], header: dict[str, Any]) -> None:
    """As another writer would: every array and the header, with a checksum that holds."""
    header = {**header, "sha256": _digest(arrays, header)}
    members = {**arrays, "header": np.frombuffer(json.dumps(header).encode(), np.uint8)}
    with path.open("wb") as handle:
        np.savez(handle, **members)  # type: ignore[arg-type]


Edit = Callable[[dict[str, np.ndarray], dict[str, Any]], None]


def _drop(name: str) -> Edit:
    def edit(arrays: dict[str, np.ndarray], header: dict[str, Any]) -> None:
        del arrays[name]

    return edit


def _array(name: str, change: Callable[[np.ndarray], np.ndarray]) -> Edit:
    def edit(arrays: dict[str, np.ndarray], header: dict[str, Any]) -> None:
        arrays[name] = change(arrays[name])

    return edit


def _setting(*keys: str, value: object) -> Edit:
    def edit(arrays: dict[str, np.ndarray], header: dict[str, Any]) -> None:
        doc = header
        for key in keys[:-1]:
            doc = doc[key]
        doc[keys[-1]] = value

    return edit


CRAFTED: dict[str, tuple[Edit, str]] = {
    "no keyframes": (_drop("keyframes"), "no 'keyframes'"),
    "no kept": (_drop("kept"), "no 'kept'"),
    "no ridge weights": (_drop("ridge.weights_z"), "lack 'weights_z'"),
    "no relative reference for the field": (_drop("relative_reference"), "relative_reference"),
    "keyframes as float": (_array("keyframes", lambda a: a.astype(np.float64)), "keyframes"),
    "keyframes of one image": (_array("keyframes", lambda a: a[0]), "keyframes"),
    "kept as text": (_array("kept", lambda a: a.astype("<U5")), "kept"),
    "one point fewer kept": (_array("kept", lambda a: a[:-1]), "keyframe_points"),
    "points without y": (_array("keyframe_points", lambda a: a[..., :1]), "keyframe_points"),
    "reference one point short": (_array("relative_reference", lambda a: a[:-1]), "relative_"),
    "reference with NaN": (_array("relative_reference", lambda a: a * np.nan), "NaN"),
    "quality range one short": (_array("quality.feature_low", lambda a: a[:-1]), "quality"),
    "quality range as text": (_array("quality.feature_high", lambda a: a.astype("<U8")), "qual"),
    "ridge constant as text": (_array("ridge.constant", lambda a: a.astype("<U5")), "constant"),
    "ridge mean as complex": (_array("ridge.feature_mean", lambda a: a + 0j), "feature_mean"),
    "downdate weights one short": (
        _array("ridge.downdate_weights_z", lambda a: a[:-1]),
        "downdate",
    ),
    "an object array": (_array("ridge.lam", lambda a: np.array([None])), "not a readable"),
    "tracker setting as text": (_setting("tracker", "win_size_px", value="13"), "win_size_px"),
    "negative tracker setting": (_setting("tracker", "max_level", value=-1), "max_level"),
    "unknown tracker setting": (_setting("tracker", "speed", value=1), "no setting 'speed'"),
    "tracker not an object": (_setting("tracker", value=[1, 2]), "tracker is not an object"),
    "filter kind unknown": (_setting("filter", "kind", value="fancy"), "kind"),
    "field grid as float": (_setting("field", "grid_x", value=8.5), "grid_x"),
    "frame rate as text": (_setting("fs_hz", value="63"), "fs_hz"),
    "frame rate NaN": (_setting("fs_hz", value=float("nan")), "fs_hz"),
    "features unknown": (_setting("features", value="pixels"), "features"),
    "field features without a field": (
        lambda a, h: h.update(features="field", field=None),
        "field",
    ),
    "relative_features as text": (_setting("relative_features", value="yes"), "relative_"),
    "metadata a list": (_setting("metadata", value=[["participant_id", "p01"]]), "metadata"),
}


@pytest.fixture(scope="module")
def field_model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model with field features (its header has a `field` and needs the reference)."""
    path = tmp_path_factory.mktemp("model") / "field.sjmodel"
    config = dataclasses.replace(CONFIG, features="field")
    save_model(path, train([trial(0)], config=config, period_s=PERIOD_S).accept())
    return path


# Edits of what only a model with field features has (the others edit a point model's file,
# which has the downdate arrays that the field's has not).
FIELD_CASES = ("no relative reference for the field", "field grid as float")


@pytest.mark.parametrize("case", sorted(CRAFTED))
def test_a_zip_with_a_valid_checksum_that_is_no_model_is_refused_on_load(
    case: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    source = request.getfixturevalue("field_model_file" if case in FIELD_CASES else "model_file")
    arrays, header = _contents(source)
    load_model(source)  # before the edit, it loads
    edit, expected = CRAFTED[case]
    edit(arrays, header)
    path = tmp_path / "crafted.sjmodel"
    _write(path, arrays, header)
    with pytest.raises(ModelFileError, match=expected):
        load_model(path)


def test_a_member_that_is_not_an_array_is_refused(model_file: Path, tmp_path: Path) -> None:
    """np.load hands such a member over as bytes (no .npy header), which failed later."""
    path = tmp_path / "extra.sjmodel"
    path.write_bytes(model_file.read_bytes())
    with zipfile.ZipFile(path, "a") as archive:
        archive.writestr("notes.txt", "hand-added")
    with pytest.raises(ModelFileError, match=r"'notes\.txt' is not an array"):
        load_model(path)
    with zipfile.ZipFile(path, "w") as archive:  # the header itself raw bytes
        archive.writestr("header.npy", json.dumps({"format": "sonojoint-model"}))
    with pytest.raises(ModelFileError, match="not a readable model file"):
        read_header(path)


def test_a_size_that_the_data_cannot_hold_is_refused_before_numpy_allocates_it(
    model_file: Path, tmp_path: Path
) -> None:
    """An .npy header claiming a shape of 2^40 bytes, in a member that holds a few."""
    path = tmp_path / "huge.sjmodel"
    header = b"{'descr': '|u1', 'fortran_order': False, 'shape': (1099511627776,), }"
    npy = b"\x93NUMPY\x01\x00" + struct.pack("<H", 118) + header.ljust(117) + b"\n"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("header.npy", npy + b"\0" * 16)
    with pytest.raises(ModelFileError, match="not the size its header says"):
        read_header(path)
