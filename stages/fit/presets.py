"""Named schedules of ``dpsr fit`` (``--preset fast|default|quality``), as hloc names its configurations.

A preset fixes the optimisation schedule, the ray budget and the grid resolution; explicit CLI options
override it. ``default`` is the dataclasses' own defaults, sized so that 40 frames at 128x96 fit in about
ten minutes on 2 CPU cores. ``fast`` is what CI and ``make demo`` use: roughly a tenth of the work per
frame, with four times the factors' learning rate (at TensoRF's 0.02 so short a schedule underfits; docs/fit.md).
``quality`` is the paper's schedule (600 iterations per frame, a 64^3 grid growing to 640^3), with 4096 rays per
step; it is meant for a GPU.
"""

from __future__ import annotations

from dataclasses import replace

from ..common.errors import DpsrInputError
from .run import FitConfig

PRESETS: dict[str, dict[str, dict[str, object]]] = {
    "fast": {
        "train": {"iters": 300, "rays": 512, "final_res": 96, "lr_factors": 0.08},
        "sampling": {"strat": 32, "surface": 8},
        "incremental": {
            "init_iters": 60,
            "iters_per_frame": 12,
            "refine_iters": 60,
            "test_pose_iters": 15,
            "flow_pixels": 256,
            "fba_points": 32,
        },
    },
    "default": {},
    "quality": {
        "train": {"iters": 15000, "rays": 4096, "start_res": 64, "final_res": 640},
        "sampling": {"strat": 96, "placed_strat": 32, "surface": 32},
        "incremental": {
            "init_iters": 600,
            "iters_per_frame": 600,
            "refine_iters": 600,
            "test_pose_iters": 200,
            "max_window": 100,
            "overlap": 10,
            "flow_pixels": 2048,
            "fba_points": 256,
        },
    },
}


def fit_preset(name: str) -> FitConfig:
    """The :class:`FitConfig` of preset ``name``."""
    if name not in PRESETS:
        raise DpsrInputError(f"--preset must be one of {', '.join(PRESETS)}, got {name!r}")
    config = FitConfig(preset=name)
    for part, values in PRESETS[name].items():
        setattr(config, part, replace(getattr(config, part), **values))
    return config
