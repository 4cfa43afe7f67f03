"""The stage configs as the one source of the CLI's defaults.

Every option that sets a config field defaults to ``None``; only what the user gave overrides the stage's
config (:func:`override`). ``--help`` shows each such option's default as the config holds it, read only when
help is asked for, so that starting ``dpsr`` does not import torch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from typer.core import TyperCommand

# CLI parameter name -> dotted path of the config field it sets (a tuple of paths: one per element of the value)
FieldMap = Mapping[str, "str | tuple[str, ...]"]

DEPTH_FIELDS: FieldMap = {
    "model": "model",
    "weights": "weights",
    "device": "device",
    "batch_size": "batch_size",
    "bf16": "bf16",
    "input_size": "input_size",
    "pose_rounds": "geometric.pose_rounds",
}
FRAME_FIELDS: FieldMap = {"size": "size", "max_side": "max_side", "intrinsics": "intrinsics", "fov": "fov"}
TRACK_FIELDS: FieldMap = {
    "method": "method",
    "features": "features",
    "weights": "weights",
    "points": "fba.points",
    "window": "fba.window.keyframes",
    "shape_gate": "fba.shape_gate",
    "overlap": "overlap",
    "seed": "seed",
}
FIT_FIELDS: FieldMap = {
    "preset": "preset",
    "iters": "train.iters",
    "init_iters": "incremental.init_iters",
    "iters_per_frame": "incremental.iters_per_frame",
    "refine_iters": "incremental.refine_iters",
    "max_drift": "incremental.max_drift",
    "max_window": "incremental.max_window",
    "overlap": "incremental.overlap",
    "single_field": "incremental.single_field",
    "flow_weight": "incremental.flow_weight",
    "fba_weight": "incremental.fba_weight",
    "rays": "train.rays",
    "samples": "sampling.strat",
    "surface_samples": "sampling.surface",
    "placed_samples": "sampling.placed_strat",
    "final_res": "train.final_res",
    "depth_weight": "train.depth_weight",
    "holdout": "holdout",
    "device": "device",
    "kernel": "kernel",
    "seed": "seed",
}
RENDER_FIELDS: FieldMap = {
    "frames": "frames",
    "size": "size",
    "chunk": "chunk",
    "fps": "fps",
    "path": "path",
    "device": "device",
    "kernel": "kernel",
}
EVALUATE_FIELDS: FieldMap = {
    "align": "align",
    "against": "against",
    "rpe_delta": "rpe_delta_m",
    "depth_max": "depth_max_m",
    "lpips_weights": "lpips_weights",
}
SYNTH_FIELDS: FieldMap = {
    "scene": "scene",
    "motion": "motion",
    "frames": "frames",
    "size": ("width", "height"),
    "seed": "seed",
    "length": "length",
    "distance": "distance",
    "fov": "fov",
    "exposure_drift": "exposure_drift",
    "supersample": "supersample",
    "workers": "workers",
}
EXPORT_FIELDS: FieldMap = {
    "format": "format",
    "text": "text",
    "source": "source",
    "min_alpha": "min_alpha",
    "size": "size",
    "max_side": "max_side",
}
VIEW_FIELDS: FieldMap = {
    "host": "host",
    "port": "port",
    "live_size": "live_size",
    "max_points": "max_points",
    "device": "device",
}
TRAIN_FBA_FIELDS: FieldMap = {
    "steps": "steps",
    "frames": "frames",
    "scenes_per_kind": "scenes_per_kind",
    "lr": "lr",
    "max_rotation": "max_rotation_deg",
    "max_translation": "max_translation",
    "seed": "seed",
}


def within(prefix: str, fields: FieldMap) -> dict[str, str | tuple[str, ...]]:
    """``fields`` as fields of the sub-config ``prefix`` (``FRAME_FIELDS`` within ``frames``)."""
    return {
        k: tuple(f"{prefix}.{p}" for p in v) if isinstance(v, tuple) else f"{prefix}.{v}" for k, v in fields.items()
    }


def field_value(config: Any, path: str | tuple[str, ...]) -> Any:
    """The value of the dotted field ``path`` of a (nested) dataclass (a tuple for a tuple of paths)."""
    if isinstance(path, tuple):
        return tuple(field_value(config, p) for p in path)
    for name in path.split("."):
        config = getattr(config, name)
    return config


FIELDS_OF_FRAMES = within("frames", FRAME_FIELDS)  # the frame flags of a stage config with ``frames``


def _replace(config: Any, names: list[str], value: Any) -> Any:
    if not hasattr(config, names[0]):
        raise AttributeError(f"{type(config).__name__} has no field {names[0]!r}")
    inner = value if len(names) == 1 else _replace(getattr(config, names[0]), names[1:], value)
    return dataclasses.replace(config, **{names[0]: inner})


def override(config: Any, fields: FieldMap, values: Mapping[str, Any]) -> Any:
    """``config`` with the fields of the given (not ``None``) ``values`` replaced; the original is untouched."""
    for param, value in values.items():
        if value is None:
            continue
        paths = fields[param]
        for path, part in zip(paths, value) if isinstance(paths, tuple) else [(paths, value)]:
            config = _replace(config, path.split("."), part)
    return config


def _shown(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, tuple):
        return "x".join(map(str, value)) if len(value) == 2 else ",".join(map(str, value)) or "none"
    return str(value)


def config_command(defaults: Callable[[], tuple[Any, FieldMap]]) -> type[TyperCommand]:
    """A command class whose ``--help`` shows, for each mapped option, the default of ``defaults()``'s config."""

    class ConfigCommand(TyperCommand):
        def format_help(self, ctx, formatter) -> None:
            config, fields = defaults()
            for param in self.params:
                if param.name in fields and param.default is None:
                    value = field_value(config, fields[param.name])
                    if value is not None:
                        # For this help text only (dpsr exits after it): a run still sees None, "not given".
                        shown = value if getattr(param, "secondary_opts", None) else _shown(value)  # a --x/--no-x pair
                        param.default, param.show_default = shown, True
            super().format_help(ctx, formatter)

    return ConfigCommand
