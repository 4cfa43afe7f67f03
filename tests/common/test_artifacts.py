from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages import __version__
from stages.common.artifacts import (
    FrameReader,
    InputRef,
    create_artifact,
    describe,
    file_sha256,
    open_artifact,
    read_array,
    read_header,
)
from stages.common.errors import ArtifactError, DpsrInputError
from stages.common.frames import load_frames
from tests.conftest import write_images


@dataclass
class ToyConfig:
    size: tuple[int, int] = (32, 24)
    root: Path = Path("frames")
    names: list[str] = field(default_factory=lambda: ["a", "b"])


@pytest.fixture
def frames(tmp_path):
    write_images(tmp_path / "frames", 4)
    return load_frames(tmp_path / "frames", fov=60)


def write_toy(path: Path, frames, stage: str = "depth", schema_version: int = 1, inputs=()) -> Path:
    with create_artifact(path, stage, ToyConfig(), frames=frames, inputs=inputs, schema_version=schema_version) as f:
        d = f.create_dataset("depth/inv_depth", data=np.ones((len(frames), 3, 4), np.float16))
        d.attrs["units"] = "1/m"
    return path


def test_round_trip_records_provenance(tmp_path, frames):
    other = tmp_path / "in.bin"
    other.write_bytes(b"abc")
    path = write_toy(tmp_path / "depth.h5", frames, inputs=[InputRef.of(other, "file")])
    header = read_header(path)
    assert header.stage == "depth" and header.schema_version == 1 and header.dpsr_version == __version__
    assert header.config == {"size": [32, 24], "root": "frames", "names": ["a", "b"]}
    assert header.inputs == [{"path": str(other), "sha256": file_sha256(other), "stage": "file"}]
    assert header.frames_fingerprint == frames.fingerprint
    assert header.frame_names == frames.names
    with open_artifact(path, "depth", frames=frames) as (f, _):
        assert np.allclose(f["frames/intrinsics"][()], frames.intrinsics.as_array())
        assert f["frames/intrinsics"].attrs["width"] == 32
        assert read_array(f, "depth/inv_depth").shape == (4, 3, 4)
    # An artifact used as an input is recorded with its own stage.
    assert InputRef.of(path).stage == "depth"


def test_describe_lists_datasets(tmp_path, frames):
    info = describe(write_toy(tmp_path / "d.h5", frames))
    names = {d["name"]: d for d in info["datasets"]}
    assert names["depth/inv_depth"]["shape"] == [4, 3, 4]
    assert names["depth/inv_depth"]["attrs"]["units"] == "1/m"
    assert info["n_frames"] == 4


def test_interrupted_write_leaves_nothing(tmp_path, frames):
    path = tmp_path / "depth.h5"
    with pytest.raises(RuntimeError):
        with create_artifact(path, "depth", ToyConfig(), frames=frames) as f:
            f.create_dataset("x", data=np.zeros(3))
            raise RuntimeError("killed")
    assert not path.exists()
    assert not (tmp_path / "depth.h5.tmp").exists()


def test_interrupted_rewrite_keeps_the_old_file(tmp_path, frames):
    path = write_toy(tmp_path / "depth.h5", frames)
    before = file_sha256(path)
    with pytest.raises(KeyboardInterrupt):
        with create_artifact(path, "depth", ToyConfig(), frames=frames):
            raise KeyboardInterrupt
    assert file_sha256(path) == before


def test_corrupt_and_truncated_files_give_one_line(tmp_path, frames):
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"\x00not hdf5 at all" * 100)
    with pytest.raises(ArtifactError, match="not a readable HDF5 file"):
        read_header(garbage)
    path = write_toy(tmp_path / "trunc.h5", frames)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(ArtifactError, match="truncated or corrupt"):
        read_header(path)


def test_plain_hdf5_is_not_an_artifact(tmp_path):
    path = tmp_path / "plain.h5"
    with h5py.File(path, "w") as f:
        f["x"] = np.zeros(2)
    with pytest.raises(ArtifactError, match="not a dpsr artifact"):
        read_header(path)


def test_wrong_stage_and_newer_schema_are_refused(tmp_path, frames):
    path = write_toy(tmp_path / "track.h5", frames, stage="track")
    with pytest.raises(ArtifactError, match=r"track.h5 is a 'track' artifact; expected 'depth'"):
        with open_artifact(path, "depth"):
            pass
    newer = write_toy(tmp_path / "new.h5", frames, schema_version=3)
    with pytest.raises(ArtifactError, match=r"schema 3 is newer than this dpsr \(2\)"):
        with open_artifact(newer, "depth", schema_version=2):
            pass


def test_mismatched_frames_are_named(tmp_path, frames):
    path = write_toy(tmp_path / "depth.h5", frames)
    write_images(tmp_path / "fewer", 3)
    fewer = load_frames(tmp_path / "fewer", fov=60)
    with pytest.raises(ArtifactError, match=r"depth.h5 was computed from 4 frames of .*frames; .*fewer has 3"):
        with open_artifact(path, "depth", frames=fewer):
            pass
    write_images(tmp_path / "changed", 4, seed=9)
    changed = load_frames(tmp_path / "changed", fov=60)
    with pytest.raises(ArtifactError, match="contents differ"):
        with open_artifact(path, "depth", frames=changed):
            pass


def test_nan_datasets_are_refused(tmp_path, frames):
    with create_artifact(tmp_path / "n.h5", "depth", ToyConfig(), frames=frames) as f:
        f["bad"] = np.array([1.0, np.nan])
    with open_artifact(tmp_path / "n.h5") as (f, _):
        with pytest.raises(DpsrInputError, match="NaN"):
            read_array(f, "bad")
        with pytest.raises(ArtifactError, match="no dataset 'missing'"):
            read_array(f, "missing")


def test_frame_reader_reads_frames_as_float32_keeps_a_few_and_refuses_nan(tmp_path, frames):
    stack = np.random.default_rng(0).random((40, 5, 6)).astype(np.float16)
    with create_artifact(tmp_path / "s.h5", "depth", ToyConfig(), frames=frames) as f:
        f.create_dataset("stack", data=stack, chunks=(1, 5, 6), compression="gzip")
        stack[33, 2, 1] = np.inf
        f["bad"] = stack
    with open_artifact(tmp_path / "s.h5") as (f, _):
        reader = FrameReader(f, "stack", keep=3)
        assert len(reader) == 40 and reader.shape == (40, 5, 6)
        for k in [0, 1, 2, 3, 39, 0, 17]:
            frame = reader[k]
            assert frame.dtype == np.float32 and np.array_equal(frame, stack[k].astype(np.float32))
            assert not frame.flags.writeable
        assert len(reader._cache) == 3
        blanked = FrameReader(f, "stack", blank=np.arange(40) % 2 == 1)
        assert np.array_equal(blanked[2], stack[2].astype(np.float32)) and not blanked[3].any()
        with pytest.raises(DpsrInputError, match="'bad' holds NaN or inf"):
            FrameReader(f, "bad")
        with pytest.raises(ArtifactError, match="no dataset 'missing'"):
            FrameReader(f, "missing")


def test_cli_info_prints_an_artifact_and_refuses_a_corrupt_one(tmp_path, frames):
    path = write_toy(tmp_path / "depth.h5", frames)
    runner = CliRunner()
    result = runner.invoke(app, ["info", str(path)])
    assert result.exit_code == 0, result.output
    assert "stage depth" in result.output and "depth/inv_depth" in result.output and "(4, 3, 4)" in result.output
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"junk")
    result = runner.invoke(app, ["info", str(bad)])
    assert result.exit_code == 2
    assert "not a readable HDF5 file" in result.output
    assert "Traceback" not in result.output
