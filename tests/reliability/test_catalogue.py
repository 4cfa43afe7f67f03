"""The catalogue of bad inputs and faults (docs/reliability.md), each through the real CLI.

Every case asserts three things: the exit code, one line on stderr and no traceback, and nothing left that
could pass for an artifact (no output, no ``.tmp`` for a run refused before any work, no lock file, no empty folder).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth

runner = CliRunner()
TINY_FIT = [
    "--init-iters",
    "4",
    "--iters-per-frame",
    "2",
    "--refine-iters",
    "2",
    "--rays",
    "128",
    "--samples",
    "8",
    "--surface-samples",
    "2",
    "--final-res",
    "16",
    "--max-window",
    "6",
    "--overlap",
    "2",
    "--holdout",
    "5",
    "--device",
    "cpu",
]


@dataclass
class World:
    """Good inputs to break: a 12-frame scene, its depth, track and fit artifacts, a scene of other frames."""

    root: Path
    scene: Path
    other: Path
    depth: Path
    track: Path
    fit: Path

    def copy_scene(self, name: str) -> Path:
        target = self.root / "cases" / name
        shutil.copytree(self.scene, target)
        return target


def _cli(*args: str) -> None:
    result = runner.invoke(app, ["-q", *args])
    assert result.exit_code == 0, result.output


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    root = tmp_path_factory.mktemp("reliability")
    scene = synth(
        SynthConfig(frames=12, width=48, height=36, distance=2.4, exposure_drift=0.0, workers=1, seed=4), root / "scene"
    )
    other = synth(SynthConfig(frames=6, width=48, height=36, distance=1.0, workers=1, seed=8), root / "other")
    w = World(root, scene, other, root / "depth.h5", root / "track.h5", root / "fit.h5")
    _cli("depth", str(scene), "-o", str(w.depth))
    _cli("track", str(scene), "--depth", str(w.depth), "--features", "image", "--no-global-ba", "-o", str(w.track))
    _cli(
        "fit",
        str(scene),
        "--poses",
        "gt",
        "--iters",
        "5",
        "--rays",
        "128",
        "--samples",
        "8",
        "--surface-samples",
        "0",
        "--final-res",
        "16",
        "--device",
        "cpu",
        "-o",
        str(w.fit),
    )
    return w


def _garbage(path: Path, size: int = 3000) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(np.random.default_rng(0).integers(0, 256, size, dtype=np.uint8).tobytes())
    return path


def _edit_intrinsics(w: World, name: str, **changes) -> Path:
    scene = w.copy_scene(name)
    path = scene / "intrinsics.json"
    data = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = value
    path.write_text(json.dumps(data))
    return scene


def _nan_in_groundtruth(w: World, name: str) -> Path:
    scene = w.copy_scene(name)
    lines = (scene / "groundtruth.txt").read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    parts = lines[k].split()
    parts[1] = "nan"
    lines[k] = " ".join(parts)
    (scene / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return scene


def _nan_depth(w: World) -> Path:
    path = w.root / "cases" / "nan_depth.h5"
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(w.depth, path)
    with h5py.File(path, "a") as f:
        inv = f["depth/inv_depth"][()]
        inv[2, 3, 4] = np.nan
        f["depth/inv_depth"][...] = inv
    return path


def _mixed_sizes(w: World) -> Path:
    folder = w.root / "cases" / "mixed"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(1)
    for k, size in enumerate([(36, 48), (36, 48), (40, 48)]):
        cv2.imwrite(str(folder / f"{k}.png"), rng.integers(0, 256, (*size, 3), dtype=np.uint8))
    return folder


def _one_image(w: World) -> Path:
    folder = w.root / "cases" / "single"
    folder.mkdir(parents=True)
    shutil.copy(next((w.scene / "images").iterdir()), folder / "0.png")
    return folder


def _unreadable_image(w: World) -> Path:
    scene = w.copy_scene("unreadable")
    _garbage(sorted((scene / "images").iterdir())[3])
    return scene


def _empty(w: World) -> Path:
    folder = w.root / "cases" / "empty"
    folder.mkdir(parents=True)
    (folder / "notes.txt").write_text("no images here")
    return folder


def _a_file(w: World, name: str = "a_file.txt") -> Path:
    path = w.root / "cases" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("not a folder")
    return path


def _a_folder(w: World, name: str) -> Path:
    path = w.root / "cases" / name
    path.mkdir(parents=True)
    return path


def _nan_tum(w: World) -> Path:
    path = w.root / "cases" / "nan_poses.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("0.0 0 0 0 0 0 0 1\n0.1 0 0 inf 0 0 0 1\n")
    return path


# (id, argv from the world and the case's output path, exit code, a fragment the message must hold)
Case = tuple[str, Callable[[World, Path], list[str]], int, str]
CASES: list[Case] = [
    # depth
    ("depth-missing-folder", lambda w, o: ["depth", str(w.root / "nope"), "-o", str(o)], 2, "does not exist"),
    ("depth-no-images", lambda w, o: ["depth", str(_empty(w)), "-o", str(o)], 2, "no images"),
    (
        "depth-one-image",
        lambda w, o: ["depth", str(_one_image(w)), "--fov", "60", "-o", str(o)],
        2,
        "at least 2 frames",
    ),
    ("depth-unreadable-image", lambda w, o: ["depth", str(_unreadable_image(w)), "-o", str(o)], 2, "cannot read image"),
    (
        "depth-mixed-resolutions",
        lambda w, o: ["depth", str(_mixed_sizes(w)), "--fov", "60", "-o", str(o)],
        2,
        "resolution",
    ),
    (
        "depth-garbage-video",
        lambda w, o: ["depth", str(_garbage(w.root / "cases" / "garbage.mp4")), "--fov", "60", "-o", str(o)],
        2,
        "video",
    ),
    (
        "depth-intrinsics-fx-zero",
        lambda w, o: ["depth", str(_edit_intrinsics(w, "fx0", fx=0)), "-o", str(o)],
        2,
        "intrinsics.json: fx",
    ),
    (
        "depth-intrinsics-fx-nan",
        lambda w, o: ["depth", str(_edit_intrinsics(w, "fxnan", fx=float("nan"))), "-o", str(o)],
        2,
        "intrinsics.json: fx",
    ),
    (
        "depth-intrinsics-missing-field",
        lambda w, o: ["depth", str(_edit_intrinsics(w, "nocy", cy=None)), "-o", str(o)],
        2,
        "'cy' is missing",
    ),
    (
        "depth-intrinsics-not-a-number",
        lambda w, o: ["depth", str(_edit_intrinsics(w, "fxtext", fx="wide")), "-o", str(o)],
        2,
        "'fx' must be a number",
    ),
    (
        "depth-max-side-negative",
        lambda w, o: ["depth", str(w.scene), "--max-side", "-5", "-o", str(o)],
        2,
        "--max-side",
    ),
    ("depth-size-too-small", lambda w, o: ["depth", str(w.scene), "--size", "4x4", "-o", str(o)], 2, "at least 8x8"),
    ("depth-size-garbage", lambda w, o: ["depth", str(w.scene), "--size", "big", "-o", str(o)], 2, "320x240"),
    (
        "depth-intrinsics-nan-flag",
        lambda w, o: ["depth", str(w.scene), "--intrinsics", "nan,40,24,18", "-o", str(o)],
        2,
        "--intrinsics",
    ),
    ("depth-fov-zero", lambda w, o: ["depth", str(w.scene), "--fov", "0", "-o", str(o)], 2, "--fov"),
    (
        "depth-output-is-a-folder",
        lambda w, o: ["depth", str(w.scene), "-o", str(_a_folder(w, "out_folder"))],
        2,
        "is a folder",
    ),
    (
        "depth-output-parent-is-a-file",
        lambda w, o: ["depth", str(w.scene), "-o", str(_a_file(w) / "d.h5")],
        2,
        "cannot create the folder",
    ),
    ("depth-unknown-model", lambda w, o: ["depth", str(w.scene), "--model", "midas9", "-o", str(o)], 2, "--model"),
    (
        "depth-network-without-weights",
        lambda w, o: ["depth", str(w.scene), "--model", "dpt-hybrid", "-o", str(o)],
        2,
        "needs its weights",
    ),
    (
        "depth-weights-missing-file",
        lambda w, o: [
            "depth",
            str(w.scene),
            "--model",
            "da2-vits",
            "--weights",
            str(w.root / "none.pth"),
            "-o",
            str(o),
        ],
        2,
        "does not exist",
    ),
    (
        "depth-weights-corrupt",
        lambda w, o: [
            "depth",
            str(w.scene),
            "--model",
            "da2-vits",
            "--weights",
            str(_garbage(w.root / "cases" / "bad.pth")),
            "-o",
            str(o),
        ],
        2,
        "bad.pth",
    ),
    ("depth-unknown-device", lambda w, o: ["depth", str(w.scene), "--device", "tpu", "-o", str(o)], 2, "--device"),
    (
        "depth-weights-with-geometric",
        lambda w, o: ["depth", str(w.scene), "--weights", str(w.depth), "-o", str(o)],
        2,
        "--weights",
    ),
    # track
    (
        "track-depth-missing",
        lambda w, o: ["track", str(w.scene), "--depth", str(w.root / "none.h5"), "-o", str(o)],
        2,
        "does not exist",
    ),
    (
        "track-depth-corrupt",
        lambda w, o: ["track", str(w.scene), "--depth", str(_garbage(w.root / "cases" / "corrupt.h5")), "-o", str(o)],
        2,
        "corrupt",
    ),
    (
        "track-depth-of-other-frames",
        lambda w, o: ["track", str(w.other), "--depth", str(w.depth), "-o", str(o)],
        2,
        "computed from",
    ),
    (
        "track-intrinsics-other-than-depth",
        lambda w, o: ["track", str(w.scene), "--intrinsics", "30,30,24,18", "--depth", str(w.depth), "-o", str(o)],
        2,
        "was computed with intrinsics",
    ),
    (
        "track-depth-is-a-track",
        lambda w, o: ["track", str(w.scene), "--depth", str(w.track), "-o", str(o)],
        2,
        "'track' artifact",
    ),
    (
        "track-depth-with-nan",
        lambda w, o: ["track", str(w.scene), "--depth", str(_nan_depth(w)), "-o", str(o)],
        2,
        "NaN",
    ),
    ("track-unknown-method", lambda w, o: ["track", str(w.scene), "--method", "orbslam", "-o", str(o)], 2, "--method"),
    ("track-fba-without-depth", lambda w, o: ["track", str(w.scene), "-o", str(o)], 2, "--depth"),
    (
        "track-window-too-small",
        lambda w, o: ["track", str(w.scene), "--depth", str(w.depth), "--window", "1", "-o", str(o)],
        2,
        "--window",
    ),
    (
        "track-export-into-a-folder",
        lambda w, o: [
            "track",
            str(w.scene),
            "--depth",
            str(w.depth),
            "--export-tum",
            str(_a_folder(w, "tum_folder")),
            "-o",
            str(o),
        ],
        2,
        "is a folder",
    ),
    # fit
    ("fit-neither-track-nor-poses", lambda w, o: ["fit", str(w.scene), "-o", str(o)], 2, "either --track"),
    (
        "fit-track-of-other-frames",
        lambda w, o: ["fit", str(w.other), "--track", str(w.track), *TINY_FIT, "-o", str(o)],
        2,
        "computed from",
    ),
    (
        "fit-track-is-a-depth",
        lambda w, o: ["fit", str(w.scene), "--track", str(w.depth), *TINY_FIT, "-o", str(o)],
        2,
        "'depth' artifact",
    ),
    (
        "fit-unknown-preset",
        lambda w, o: ["fit", str(w.scene), "--track", str(w.track), "--preset", "turbo", "-o", str(o)],
        2,
        "--preset",
    ),
    (
        "fit-poses-with-inf",
        lambda w, o: ["fit", str(w.scene), "--poses", str(_nan_tum(w)), "--iters", "2", "-o", str(o)],
        2,
        "tz is inf",
    ),
    (
        "fit-output-is-a-folder",
        lambda w, o: ["fit", str(w.scene), "--track", str(w.track), *TINY_FIT, "-o", str(_a_folder(w, "fit_folder"))],
        2,
        "is a folder",
    ),
    # render
    ("render-fit-missing", lambda w, o: ["render", str(w.root / "none.h5"), "-o", str(o)], 2, "does not exist"),
    ("render-not-a-fit", lambda w, o: ["render", str(w.depth), "-o", str(o)], 2, "'depth' artifact"),
    (
        "render-output-is-a-file",
        lambda w, o: ["render", str(w.fit), "-o", str(_a_file(w, "render_file.txt"))],
        2,
        "is a file",
    ),
    ("render-unknown-selection", lambda w, o: ["render", str(w.fit), "--frames", "some", "-o", str(o)], 2, "--frames"),
    ("render-chunk-zero", lambda w, o: ["render", str(w.fit), "--chunk", "0", "-o", str(o)], 2, "--chunk"),
    # evaluate
    (
        "evaluate-gt-missing",
        lambda w, o: ["evaluate", "--gt", str(w.root / "nowhere"), "--poses", str(w.track), "-o", str(o)],
        2,
        "nowhere",
    ),
    (
        "evaluate-output-is-a-file",
        lambda w, o: ["evaluate", "--gt", str(w.scene), "--poses", str(w.track), "-o", str(_a_file(w, "report.txt"))],
        2,
        "is a file",
    ),
    ("evaluate-nothing-to-do", lambda w, o: ["evaluate", "--gt", str(w.scene), "-o", str(o)], 2, "nothing to evaluate"),
    (
        "evaluate-gt-with-nan",
        lambda w, o: ["evaluate", "--gt", str(_nan_in_groundtruth(w, "gtnan")), "--poses", str(w.track), "-o", str(o)],
        2,
        "tx is nan",
    ),
    (
        "evaluate-unknown-alignment",
        lambda w, o: ["evaluate", "--gt", str(w.scene), "--poses", str(w.track), "--align", "affine", "-o", str(o)],
        2,
        "--align",
    ),
    (
        "evaluate-poses-corrupt",
        lambda w, o: [
            "evaluate",
            "--gt",
            str(w.scene),
            "--poses",
            str(_garbage(w.root / "cases" / "poses.h5")),
            "-o",
            str(o),
        ],
        2,
        "corrupt",
    ),
]
CASES += [
    ("export-not-a-track", lambda w, o: ["export", str(w.depth), "-o", str(o)], 2, "'depth' artifact"),
    ("export-unknown-format", lambda w, o: ["export", str(w.track), "--format", "obj", "-o", str(o)], 2, "--format"),
    (
        "export-frames-gone",
        lambda w, o: ["export", str(w.track), "--frames", str(w.root / "gone"), "-o", str(o)],
        2,
        "not there",
    ),
]
if not torch.cuda.is_available():
    CASES += [
        (
            "depth-cuda-without-cuda",
            lambda w, o: ["depth", str(w.scene), "--model", "da2-vits", "--device", "cuda", "-o", str(o)],
            2,
            "CUDA",
        ),
        (
            "fit-cuda-without-cuda",
            lambda w, o: ["fit", str(w.scene), "--poses", "gt", "--iters", "2", "--device", "cuda", "-o", str(o)],
            2,
            "CUDA",
        ),
        ("render-cuda-without-cuda", lambda w, o: ["render", str(w.fit), "--device", "cuda", "-o", str(o)], 2, "CUDA"),
    ]


def assert_refused(result, code: int, fragment: str) -> None:
    """The exit code, one line on stderr naming the problem, no traceback."""
    assert result.exit_code == code, (result.exit_code, result.output)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert fragment in lines[0], lines[0]
    assert "Traceback" not in result.output


def assert_nothing_left(out: Path) -> None:
    leftovers = [p for p in (out, out.with_name(out.name + ".tmp"), out.with_name(out.name + ".lock")) if p.exists()]
    assert not leftovers, leftovers


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_refused_with_one_line(world, case):
    name, argv, code, fragment = case
    out = world.root / "outputs" / name / ("report" if name.startswith(("evaluate", "render")) else "out.h5")
    result = runner.invoke(app, ["-q", *argv(world, out)])
    assert_refused(result, code, fragment)
    if name.startswith(("evaluate", "render")):
        assert not out.exists(), sorted(out.rglob("*"))  # not even an empty report folder
    else:
        assert_nothing_left(out)


def test_the_catalogue_covers_thirty_cases_across_the_stages():
    stages = {name.split("-")[0] for name, *_ in CASES}
    assert len(CASES) >= 30 and {"depth", "track", "fit", "render", "evaluate"} <= stages
