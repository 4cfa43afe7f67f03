"""dpsr fit (fixed poses) end to end on a tiny scene, through the real CLI (fixtures: tests/conftest.py)."""

import math

import numpy as np
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common.artifacts import open_artifact
from stages.common.datasets import read_tum_trajectory, write_tum_trajectory
from stages.common.frames import FrameOptions
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from tests.conftest import FIXED_POSE_FIT

runner = CliRunner()


def test_fit_lowers_the_loss_and_beats_the_mean_colour_on_held_out_frames(fit_scene, fixed_pose_fit):
    folder, _, _ = fit_scene
    fitted = fixed_pose_fit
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


def test_bad_input_exits_2_with_one_line(fit_scene, fixed_pose_fit, tmp_path):
    folder, depth, root = fit_scene
    fitted = fixed_pose_fit
    other = synth(SynthConfig(frames=6, width=48, height=36, distance=1.0, workers=1, seed=9), tmp_path / "other")
    cases = []
    # A depth artifact of other frames.
    cases.append(
        ["fit", str(other), "--poses", "gt", "--depth", str(depth), "-o", str(tmp_path / "a.h5"), *FIXED_POSE_FIT]
    )
    # Ground truth without a pose for some frames.
    stamps, poses = read_tum_trajectory(folder / "groundtruth.txt")
    partial = tmp_path / "partial"
    partial.mkdir()
    write_tum_trajectory(partial / "gt.txt", stamps[:5], poses[:5])
    cases.append(
        ["fit", str(folder), "--poses", str(partial / "gt.txt"), "-o", str(tmp_path / "b.h5"), *FIXED_POSE_FIT]
    )
    # A selection with no frame: a fit without held-out frames, rendered with --frames test.
    nohold = tmp_path / "nohold.h5"
    args = [a if a != "4" else "0" for a in FIXED_POSE_FIT]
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
