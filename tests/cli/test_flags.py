"""Each command maps each flag to the right config field, and with no flags passes the stage config's defaults.

The expected paths are written out here, not read from ``dpsr_cli.configs``, so a wrong mapping fails.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

import stages.depth.run
import stages.evaluate.run
import stages.export.run
import stages.fit.run
import stages.render.run
import stages.render.view
import stages.synth.run
import stages.track.run
import stages.track.train
from dpsr_cli.configs import field_value
from dpsr_cli.main import app
from stages.depth.run import DepthConfig
from stages.evaluate.run import EvaluateConfig
from stages.export.run import ExportConfig
from stages.fit.presets import fit_preset
from stages.fit.run import FitConfig
from stages.render.run import RenderConfig
from stages.render.view import ViewConfig
from stages.synth.run import SynthConfig
from stages.track.run import TrackConfig
from stages.track.train import TrainConfig

runner = CliRunner()
FRAME_FLAGS = [
    ("--size", "64x48", "frames.size", (64, 48)),
    ("--max-side", "200", "frames.max_side", 200),
    ("--intrinsics", "50,51,32,24", "frames.intrinsics", (50.0, 51.0, 32.0, 24.0)),
    ("--fov", "55", "frames.fov", 55.0),
]
# command, the stage's entry point to capture, the default config, the arguments before the flags, the flags
COMMANDS = {
    "synth": (
        (stages.synth.run, "run"),
        SynthConfig(),
        ["synth", "OUT"],
        [
            ("--scene", "rooms", "scene", "rooms"),
            ("--motion", "orbit", "motion", "orbit"),
            ("--frames", "17", "frames", 17),
            ("--size", "64x48", "width", 64),
            ("--seed", "3", "seed", 3),
            ("--length", "33", "length", 33.0),
            ("--distance", "9", "distance", 9.0),
            ("--fov", "41", "fov", 41.0),
            ("--exposure-drift", "0.2", "exposure_drift", 0.2),
            ("--supersample", "3", "supersample", 3),
            ("--workers", "2", "workers", 2),
        ],
    ),
    "depth": (
        (stages.depth.run, "run"),
        DepthConfig(),
        ["depth", "FRAMES", "-o", "d.h5"],
        [
            ("--model", "da2-vits", "model", "da2-vits"),
            ("--weights", "w.pth", "weights", Path("w.pth")),
            ("--device", "cpu", "device", "cpu"),
            ("--batch-size", "7", "batch_size", 7),
            ("--bf16", None, "bf16", True),
            ("--input-size", "266", "input_size", 266),
            ("--pose-rounds", "2", "geometric.pose_rounds", 2),
            *FRAME_FLAGS,
        ],
    ),
    "track": (
        (stages.track.run, "run"),
        TrackConfig(),
        ["track", "FRAMES", "-o", "t.h5"],
        [
            ("--method", "colmap", "method", "colmap"),
            ("--features", "image", "features", "image"),
            ("--weights", "f.pt", "weights", Path("f.pt")),
            ("--points", "123", "fba.points", 123),
            ("--window", "7", "fba.window.keyframes", 7),
            ("--shape-gate", "0.3", "fba.shape_gate", 0.3),
            ("--no-global-ba", None, "global_ba.corners", 0),
            ("--overlap", "4", "overlap", 4),
            ("--seed", "5", "seed", 5),
            *FRAME_FLAGS,
        ],
    ),
    "fit": (
        (stages.fit.run, "run"),
        FitConfig(),
        ["fit", "FRAMES", "-o", "f.h5", "--track", "t.h5"],
        [
            ("--preset", "fast", "train.iters", fit_preset("fast").train.iters),
            ("--iters", "11", "train.iters", 11),
            ("--init-iters", "12", "incremental.init_iters", 12),
            ("--iters-per-frame", "13", "incremental.iters_per_frame", 13),
            ("--refine-iters", "14", "incremental.refine_iters", 14),
            ("--max-drift", "0.7", "incremental.max_drift", 0.7),
            ("--max-window", "15", "incremental.max_window", 15),
            ("--overlap", "3", "incremental.overlap", 3),
            ("--single-field", None, "incremental.single_field", True),
            ("--freeze-poses", None, "incremental.refine_poses", False),
            ("--appearance", None, "incremental.appearance", True),
            ("--no-depth-loss", None, "train.depth_weight", 0.0),
            ("--no-flow", None, "incremental.flow_weight", 0.0),
            ("--no-fba-loss", None, "incremental.fba_weight", 0.0),
            ("--flow-weight", "0.4", "incremental.flow_weight", 0.4),
            ("--fba-weight", "0.6", "incremental.fba_weight", 0.6),
            ("--rays", "333", "train.rays", 333),
            ("--samples", "21", "sampling.strat", 21),
            ("--surface-samples", "5", "sampling.surface", 5),
            ("--placed-samples", "7", "sampling.placed_strat", 7),
            ("--final-res", "40", "train.final_res", 40),
            ("--depth-weight", "0.3", "train.depth_weight", 0.3),
            ("--holdout", "4", "holdout", 4),
            ("--device", "cpu", "device", "cpu"),
            ("--kernel", "torch", "kernel", "torch"),
            ("--seed", "9", "seed", 9),
            *FRAME_FLAGS,
        ],
    ),
    "render": (
        (stages.render.run, "run"),
        RenderConfig(),
        ["render", "fit.h5", "-o", "R"],
        [
            ("--frames", "all", "frames", "all"),
            ("--size", "64x48", "size", (64, 48)),
            ("--chunk", "100", "chunk", 100),
            ("--fps", "24", "fps", 24.0),
            ("--path", "smooth", "path", "smooth"),
            ("--device", "cpu", "device", "cpu"),
            ("--kernel", "fused", "kernel", "fused"),
        ],
    ),
    "evaluate": (
        (stages.evaluate.run, "run"),
        EvaluateConfig(),
        ["evaluate", "-o", "REPORT", "--gt", "GT"],
        [
            ("--align", "se3", "align", "se3"),
            ("--against", "colmap", "against", ("colmap",)),
            ("--rpe-delta", "2.5", "rpe_delta_m", 2.5),
            ("--depth-max", "8", "depth_max_m", 8.0),
            ("--lpips-weights", "a.ckpt", "lpips_weights", Path("a.ckpt")),
            *FRAME_FLAGS,
        ],
    ),
    "export": (
        (stages.export.run, "run"),
        ExportConfig(),
        ["export", "fit.h5", "-o", "OUT"],
        [
            ("--format", "nerfstudio", "format", "nerfstudio"),
            ("--text", None, "text", True),
            ("--source", "field", "source", "field"),
            ("--min-alpha", "0.4", "min_alpha", 0.4),
        ],
    ),
    "view": (
        (stages.render.view, "run"),
        ViewConfig(),
        ["view", "fit.h5"],
        [
            ("--host", "0.0.0.0", "host", "0.0.0.0"),
            ("--port", "9000", "port", 9000),
            ("--live-size", "64x48", "live_size", (64, 48)),
            ("--max-points", "500", "max_points", 500),
            ("--device", "cpu", "device", "cpu"),
        ],
    ),
    "train-fba": (
        (stages.track.train, "train"),
        TrainConfig(),
        ["train-fba", "w.pt"],
        [
            ("--steps", "10", "steps", 10),
            ("--frames", "20", "frames", 20),
            ("--scenes-per-kind", "1", "scenes_per_kind", 1),
            ("--lr", "0.01", "lr", 0.01),
            ("--max-rotation", "5", "max_rotation_deg", 5.0),
            ("--max-translation", "0.1", "max_translation", 0.1),
            ("--seed", "8", "seed", 8),
        ],
    ),
}


def _config_given(monkeypatch, target: tuple, argv: list[str]):
    seen = {}

    def capture(config, *args, **kwargs):
        seen["config"] = config
        return Path("captured")

    monkeypatch.setattr(*target, capture)
    result = runner.invoke(app, ["-q", *argv])
    assert result.exit_code == 0, result.output
    return seen["config"]


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_no_flags_pass_the_stage_defaults(monkeypatch, command):
    target, default, argv, _ = COMMANDS[command]
    config = _config_given(monkeypatch, target, argv)
    assert config == default


@pytest.mark.parametrize(
    "command, flag, text, path, expected",
    [(c, *flag) for c, (_, _, _, flags) in COMMANDS.items() for flag in flags],
    ids=[f"{c} {flag[0]}" for c, (_, _, _, flags) in COMMANDS.items() for flag in flags],
)
def test_each_flag_sets_its_field_and_nothing_else(monkeypatch, command, flag, text, path, expected):
    target, default, argv, _ = COMMANDS[command]
    config = _config_given(monkeypatch, target, [*argv, flag, *([] if text is None else [text])])
    assert field_value(config, path) == expected
    assert field_value(default, path) != expected, "pick a value that differs from the default"
    base = fit_preset("fast") if flag == "--preset" else default
    changed = {p for p in _leaf_paths(default) if field_value(config, p) != field_value(base, p)}
    assert changed <= {path, "height", "preset"}, changed  # --size sets width and height


def test_help_shows_the_config_default():
    result = runner.invoke(app, ["track", "--help"], env={"COLUMNS": "200"})
    window = next(line for line in result.output.splitlines() if "--window" in line)
    assert f"[default: {TrackConfig().fba.window.keyframes}]" in window


def _leaf_paths(config, prefix: str = "") -> list[str]:
    from dataclasses import fields, is_dataclass

    paths = []
    for f in fields(config):
        value = getattr(config, f.name)
        name = f"{prefix}{f.name}"
        paths += _leaf_paths(value, name + ".") if is_dataclass(value) else [name]
    return paths
