"""The COLMAP baseline end to end on a synthetic walk, and dpsr evaluate around it."""

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.artifacts import create_artifact, open_artifact, read_header
from stages.common.datasets import load_ground_truth, write_transforms_json, write_tum_trajectory
from stages.common.frames import FrameOptions, load_frames
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from stages.track.run import TrackConfig, run

runner = CliRunner()


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    root = tmp_path_factory.mktemp("colmap")
    scene = synth(SynthConfig(frames=30, width=160, height=120, distance=6.0, workers=1, seed=11), root / "scene")
    track = run(TrackConfig(method="colmap", frames=FrameOptions()), scene, root / "run" / "colmap.h5")
    return scene, track


def test_colmap_registers_the_walk_accurately(walk):
    scene, track = walk
    frames = load_frames(scene)
    with open_artifact(track, "track", frames=frames) as (f, header):
        registered = f["poses/registered"][()]
        assert f["poses/c2w"].shape == (30, 4, 4)
        assert f["track"].attrs["method"] == "colmap" and f["track"].attrs["intrinsics_known"]
        assert f["track"].attrs["wall_s"] > 0 and "Feature extraction" in f["track/log"][()].decode()
    assert registered.mean() >= 0.9
    assert (track.parent / "colmap.h5.colmap.log").is_file()
    assert header.config["method"] == "colmap"
    result = runner.invoke(
        app, ["-q", "evaluate", "--gt", str(scene), "--poses", str(track), "-o", str(track.parent / "report")]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((track.parent / "report" / "metrics.json").read_text())
    r = metrics["methods"][0]["results"]
    assert r["n_matched"] >= 27 and r["ate_percent_of_path"] < 1.0
    assert (track.parent / "report" / "trajectory.png").stat().st_size > 1000


def test_evaluate_against_colmap_reuses_the_artifact_and_writes_the_report(walk, tmp_path):
    scene, track = walk
    gt = load_ground_truth(scene)
    # A method under test: ground truth with noise, as a TUM file matched by timestamp.
    rng = np.random.default_rng(0)
    noisy = gt.c2w.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.01, (len(noisy), 3))
    traj = tmp_path / "estimate.txt"
    write_tum_trajectory(traj, gt.timestamps, noisy)
    before = track.stat().st_mtime_ns
    out = tmp_path / "report"
    result = runner.invoke(
        app,
        [
            "-q",
            "evaluate",
            "--gt",
            str(scene),
            "--poses",
            str(traj),
            "--against",
            "colmap",
            "--colmap",
            str(track),
            "-o",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    assert track.stat().st_mtime_ns == before
    metrics = json.loads((out / "metrics.json").read_text())
    names = [m["method_name"] for m in metrics["methods"]]
    assert names == ["estimate (estimate.txt)", "COLMAP baseline"]
    assert metrics["methods"][0]["results"]["ate"] < 0.02
    assert len(metrics["methods"][0]["per_frame"]["poses"]["ate"]) == 30
    report = (out / "report.md").read_text()
    assert "| COLMAP baseline |" in report and "x100" in report


def test_depth_artifact_is_scored(walk, tmp_path):
    scene, _ = walk
    frames = load_frames(scene)
    gt = load_ground_truth(scene)
    inv = np.stack([0.5 / gt.depth_m(k) for k in range(len(gt))]).astype(np.float16)
    path = tmp_path / "depth.h5"
    with create_artifact(path, "depth", {"model": "oracle"}, frames=frames) as f:
        f.create_dataset("depth/inv_depth", data=inv)
        f["depth"].attrs["model"] = "oracle"
    result = runner.invoke(app, ["-q", "evaluate", "--gt", str(scene), "--depth", str(path), "-o", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    r = json.loads((tmp_path / "r" / "metrics.json").read_text())["methods"][0]["results"]
    assert r["depth_sequence_abs_rel"] < 0.01 and r["depth_median_abs_rel"] < 0.01
    assert "## Depth (sequence scaling)" in (tmp_path / "r" / "report.md").read_text()


def assert_input_error(result, fragment):
    assert result.exit_code == 2, result.output
    assert fragment in result.output and "Traceback" not in result.output


def test_bad_inputs(walk, tmp_path):
    scene, track = walk
    assert_input_error(runner.invoke(app, ["evaluate", "--poses", str(track), "-o", str(tmp_path / "r")]), "needs --gt")
    other = synth(
        SynthConfig(frames=4, width=32, height=24, distance=1.0, workers=1, seed=2, scene="rooms"), tmp_path / "other"
    )
    renamed = tmp_path / "renamed.json"
    gt_other = load_ground_truth(other)
    write_transforms_json(renamed, [f"other_{k}.png" for k in range(4)], gt_other.c2w, gt_other.calibration)
    assert_input_error(
        runner.invoke(app, ["evaluate", "--gt", str(renamed), "--poses", str(track), "-o", str(tmp_path / "r")]),
        "has no pose for any",
    )
    # A COLMAP artifact from other frames than the method under test.
    stranger = tmp_path / "stranger.h5"
    with create_artifact(stranger, "track", {}, frames=load_frames(other)) as f:
        f["poses/c2w"] = np.tile(np.eye(4), (4, 1, 1))
        f["poses/registered"] = np.ones(4, bool)
    result = runner.invoke(
        app,
        [
            "evaluate",
            "--gt",
            str(scene),
            "--poses",
            str(track),
            "--against",
            "colmap",
            "--colmap",
            str(stranger),
            "-o",
            str(tmp_path / "r"),
        ],
    )
    assert_input_error(result, "was computed from other frames")
    assert_input_error(
        runner.invoke(app, ["evaluate", "--gt", str(scene), "-o", str(tmp_path / "r")]), "nothing to evaluate"
    )
    assert_input_error(
        runner.invoke(
            app, ["evaluate", "--gt", str(scene), "--poses", str(track), "--align", "affine", "-o", str(tmp_path / "r")]
        ),
        "--align",
    )
    assert_input_error(
        runner.invoke(app, ["track", str(scene), "-o", str(tmp_path / "t.h5"), "--method", "magic"]),
        "--method must be one of",
    )
    assert not (tmp_path / "t.h5").exists()
    assert read_header(track).stage == "track"


def test_against_colmap_runs_the_track_stage_when_no_artifact_is_found(walk, tmp_path):
    scene, _ = walk
    gt = load_ground_truth(scene)
    traj = tmp_path / "gt.txt"
    write_tum_trajectory(traj, gt.timestamps, gt.c2w)
    out = tmp_path / "report"
    result = runner.invoke(
        app,
        [
            "-q",
            "evaluate",
            "--gt",
            str(scene),
            "--poses",
            str(traj),
            "--against",
            "colmap",
            "--frames",
            str(scene),
            "-o",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    assert read_header(out / "colmap.h5").stage == "track"
    methods = json.loads((out / "metrics.json").read_text())["methods"]
    assert methods[0]["results"]["ate"] < 1e-6 and methods[1]["results"]["registered_share"] >= 0.9


def test_the_colmap_baseline_runs_without_importing_torch(walk, tmp_path):
    # The CLI's parsing, the artifact I/O and the COLMAP path need no torch: its import costs seconds a command.
    scene, _ = walk
    out = tmp_path / "colmap.h5"
    script = (
        "import sys\n"
        "from dpsr_cli.main import app\n"
        f"try:\n    app(['-q', 'track', {str(scene)!r}, '--method', 'colmap', '-o', {str(out)!r}])\n"
        "except SystemExit as e:\n    assert e.code in (0, None), e.code\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert out.is_file()
