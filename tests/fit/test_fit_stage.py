"""dpsr fit (fixed poses) and dpsr render end to end on a tiny scene, through the real CLI."""

import math

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.artifacts import open_artifact
from stages.common.datasets import read_tum_trajectory, write_tum_trajectory
from stages.common.frames import FrameOptions
from stages.depth.run import DepthConfig
from stages.depth.run import run as depth_run
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth

runner = CliRunner()
FAST = [
    "--iters",
    "200",
    "--rays",
    "512",
    "--samples",
    "32",
    "--surface-samples",
    "8",
    "--final-res",
    "48",
    "--holdout",
    "4",
    "--device",
    "cpu",
]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    folder = synth(
        SynthConfig(frames=8, width=48, height=36, distance=1.0, exposure_drift=0.0, workers=1, seed=5), root / "scene"
    )
    depth = depth_run(DepthConfig(frames=FrameOptions()), folder, root / "depth.h5")
    return folder, depth, root


@pytest.fixture(scope="module")
def fitted(scene):
    folder, depth, root = scene
    out = root / "fit.h5"
    result = runner.invoke(
        app, ["-q", "fit", str(folder), "--poses", "gt", "--depth", str(depth), "-o", str(out), *FAST]
    )
    assert result.exit_code == 0, result.output
    return out


def test_fit_lowers_the_loss_and_beats_the_mean_colour_on_held_out_frames(scene, fitted):
    folder, _, _ = scene
    with open_artifact(fitted, "fit") as (f, header):
        photometric = f["fields/000/log/photometric"][()]
        test = f["fit/test"][()]
        psnr = f["fit/test_psnr"][()]
        assert f["poses/c2w"].shape == (8, 4, 4)
        assert f["fit/depth_alignment"].shape == (8, 2)
        assert f["fields/000"].attrs["resolution"] == 48
    assert header.inputs[0]["stage"] == "ground-truth" and header.inputs[1]["stage"] == "depth"
    assert test.tolist() == [True, False, False, False, True, False, False, False]
    assert photometric[-5:].mean() < 0.5 * photometric[:2].mean()
    frames = FrameOptions().load(folder)
    train_mean = np.mean([frames.read_float(i).reshape(-1, 3).mean(0) for i in np.nonzero(~test)[0]], 0)
    for k, i in enumerate(np.nonzero(test)[0]):
        image = frames.read_float(int(i))
        mean_psnr = -10 * math.log10(float(((image - train_mean) ** 2).mean()))
        assert psnr[k] > mean_psnr + 3.0, (psnr[k], mean_psnr)


def test_render_round_trips_and_evaluates(scene, fitted, tmp_path):
    folder, _, _ = scene
    out = tmp_path / "renders"
    result = runner.invoke(
        app, ["-q", "render", str(fitted), "-o", str(out), "--video", str(tmp_path / "v.mp4"), "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output
    with open_artifact(out / "render.h5", "render") as (f, header):
        names = [n.decode() for n in f["render/names"][()]]
        rgb, depth = f["render/rgb"][()], f["render/depth"][()]
        assert f["render/acc"].shape == (2, 36, 48) and f["render/c2w"].shape == (2, 4, 4)
        assert depth.dtype == np.float16 and rgb.dtype == np.uint8
    assert header.inputs[0]["stage"] == "fit"
    assert len(names) == 2 and rgb.shape == (2, 36, 48, 3)
    png = cv2.imread(str(out / "rgb" / f"{names[0].rsplit('.', 1)[0]}.png"))[..., ::-1]
    assert np.array_equal(png, rgb[0])
    assert (out / "depth" / f"{names[1].rsplit('.', 1)[0]}.png").is_file()
    assert (tmp_path / "v.mp4").stat().st_size > 0
    report = tmp_path / "report"
    result = runner.invoke(
        app, ["-q", "evaluate", "--render", str(out / "render.h5"), "--gt", str(folder), "-o", str(report)]
    )
    assert result.exit_code == 0, result.output
    import json

    views = [m for m in json.loads((report / "metrics.json").read_text())["methods"] if "psnr" in m["results"]][0]
    frames = FrameOptions().load(folder)
    expected = np.mean(
        [
            -10 * math.log10(float(((rgb[k] / 255.0 - frames.read_float(frames.names.index(n))) ** 2).mean()))
            for k, n in enumerate(names)
        ]
    )
    assert views["results"]["psnr"] == pytest.approx(expected, abs=1e-3)


def test_render_of_arbitrary_poses_and_sizes(scene, fitted, tmp_path):
    with h5py.File(fitted) as f:
        c2w = f["poses/c2w"][()]
    path = tmp_path / "path.txt"
    write_tum_trajectory(path, np.arange(3) * 0.1, c2w[:3])
    out = tmp_path / "r"
    result = runner.invoke(
        app, ["-q", "render", str(fitted), "-o", str(out), "--poses", str(path), "--size", "24x18", "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output
    with h5py.File(out / "render.h5") as f:
        assert f["render/rgb"].shape == (3, 18, 24, 3)
        assert np.allclose(f["render/c2w"][()], read_tum_trajectory(path)[1])


def test_bad_input_exits_2_with_one_line(scene, fitted, tmp_path):
    folder, depth, root = scene
    other = synth(SynthConfig(frames=6, width=48, height=36, distance=1.0, workers=1, seed=9), tmp_path / "other")
    cases = []
    # A depth artifact of other frames.
    cases.append(["fit", str(other), "--poses", "gt", "--depth", str(depth), "-o", str(tmp_path / "a.h5"), *FAST])
    # Ground truth without a pose for some frames.
    stamps, poses = read_tum_trajectory(folder / "groundtruth.txt")
    partial = tmp_path / "partial"
    partial.mkdir()
    write_tum_trajectory(partial / "gt.txt", stamps[:5], poses[:5])
    cases.append(["fit", str(folder), "--poses", str(partial / "gt.txt"), "-o", str(tmp_path / "b.h5"), *FAST])
    # A selection with no frame: a fit without held-out frames, rendered with --frames test.
    nohold = tmp_path / "nohold.h5"
    args = [a if a != "4" else "0" for a in FAST]
    args[args.index("--iters") + 1] = "2"
    assert runner.invoke(app, ["-q", "fit", str(folder), "--poses", "gt", "-o", str(nohold), *args]).exit_code == 0
    cases.append(["render", str(nohold), "-o", str(tmp_path / "r"), "--frames", "test"])
    # A rendering compared with frames of other names.
    out = tmp_path / "renders"
    assert runner.invoke(app, ["-q", "render", str(fitted), "-o", str(out), "--device", "cpu"]).exit_code == 0
    cases.append(["evaluate", "--render", str(out / "render.h5"), "--gt", str(other), "-o", str(tmp_path / "rep")])
    # Not a fit artifact.
    cases.append(["render", str(depth), "-o", str(tmp_path / "r2")])
    for args in cases:
        result = runner.invoke(app, ["-q", *args])
        assert result.exit_code == 2, (args, result.output)
        lines = [line for line in result.output.strip().splitlines() if line]
        assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    assert not (tmp_path / "a.h5").exists() and not (tmp_path / "b.h5").exists()
