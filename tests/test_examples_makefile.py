"""examples/Makefile: a tiny scene through the whole pipeline with the fast preset, re-run only as needed."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from stages.synth.run import SynthConfig
from stages.synth.run import run as synth
from tests.conftest import write_images

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_example_makefile_runs_a_tiny_scene_and_reruns_only_what_changed(tmp_path):
    scene = synth(SynthConfig(frames=12, width=160, height=120, distance=2.4, workers=1, seed=3), tmp_path / "scene")
    out = tmp_path / "out"
    make = [
        "make",
        "--no-print-directory",
        "-C",
        str(EXAMPLES),
        f"SCENE={scene}",
        f"OUT={out}",
        f"DPSR={sys.executable} -m dpsr_cli.main",
        "PRESET=fast",
        "FIT_SIZE=48x36",
        "DEVICE=cpu",
    ]
    result = subprocess.run(make, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    methods = {
        m["method_name"]: m["results"] for m in json.loads((out / "report" / "metrics.json").read_text())["methods"]
    }
    fit = next(r for name, r in methods.items() if name.startswith("fit:incremental"))
    assert fit["ate"] is not None and "COLMAP baseline" in methods
    track = next(r for name, r in methods.items() if name.startswith("track:fba"))  # beside the fit it seeded
    assert track["ate"] is not None and track["n_frames"] == fit["n_frames"]
    assert methods["views (test)"]["psnr"] > 10
    assert {"depth: geometric", "depth: fit refined"} <= set(methods)
    assert (out / "path.mp4").stat().st_size > 0 and (out / "track.txt").exists()
    assert (out / "export" / "colmap" / "sparse" / "0" / "images.bin").is_file()
    assert (out / "export" / "nerfstudio" / "transforms.json").is_file()

    # Nothing changed: nothing to do.
    assert subprocess.run([*make, "-q", "report"]).returncode == 0
    # A touched frame makes depth out of date, and everything after it.
    frame = sorted((scene / "images").iterdir())[3]
    os.utime(frame)
    plan = subprocess.run([*make, "-n", "report"], capture_output=True, text=True).stdout
    for stage in ("depth", "track", "fit", "render", "evaluate"):
        assert f"dpsr_cli.main {stage} " in plan or f"dpsr_cli.main -q {stage} " in plan, (stage, plan)
    # Depth alone brought up to date: track and the rest remain to do, depth does not.
    assert subprocess.run([*make, str(out / "depth.h5")], capture_output=True).returncode == 0
    plan = subprocess.run([*make, "-n", "report"], capture_output=True, text=True).stdout
    assert "dpsr_cli.main depth " not in plan and f"dpsr_cli.main track {scene} --depth" in plan


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_example_makefile_on_footage_without_ground_truth(tmp_path):
    """A user's own frames: the report scores the held-out views against them, and COLMAP is not run for it."""
    footage = tmp_path / "footage"
    write_images(footage, 4)
    make = ["make", "--no-print-directory", "-C", str(EXAMPLES), f"SCENE={footage}", f"OUT={tmp_path / 'out'}"]
    plan = subprocess.run([*make, "DPSR=dpsr", "-n", "report"], capture_output=True, text=True, check=True).stdout
    evaluate = next(line for line in plan.splitlines() if " evaluate " in line)
    assert f"--frames {footage} --render" in evaluate and "--gt" not in evaluate and "--poses" not in evaluate
    assert "--method colmap" not in plan and "dpsr fit " in plan
    # With ground truth given, the poses and the COLMAP baseline are back in the report.
    gt = tmp_path / "groundtruth.txt"
    gt.write_text("0 0 0 0 0 0 0 1\n")
    plan = subprocess.run([*make, "DPSR=dpsr", f"GT={gt}", "-n", "report"], capture_output=True, text=True).stdout
    assert f"--gt {gt} --poses" in plan and "--method colmap" in plan


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_example_makefile_reruns_when_the_video_changes(tmp_path):
    video = tmp_path / "walk.mp4"
    video.write_bytes(b"stands in for a video: make only looks at its time")
    stamp = tmp_path / "out" / ".frames"
    make = [
        "make",
        "--no-print-directory",
        "-C",
        str(EXAMPLES),
        f"SCENE={video}",
        f"OUT={tmp_path / 'out'}",
        "DPSR=dpsr",
    ]
    subprocess.run([*make, str(stamp)], check=True, capture_output=True)
    (tmp_path / "unrelated.txt").write_text("a new file beside the video does not make it new")
    assert subprocess.run([*make, "-q", str(stamp)]).returncode == 0
    later = stamp.stat().st_mtime + 10
    os.utime(video, (later, later))
    assert subprocess.run([*make, "-q", str(stamp)]).returncode == 1
