"""``dpsr render``: images, depth and video from a fit artifact.

Views are the fit's own frames (``--frames train|test|all``) or arbitrary poses from a file (``--poses``,
TUM or transforms.json, in the fit's world frame). A fit frame is drawn through its learned colour transform
(its exposure and white balance); other views keep the field's colours.

Each view is rendered by the field whose centre is nearest its camera; where two fields are nearly as close,
their colours and depths are blended with a weight that ramps from 0 (the nearer field alone) to 1/2
(equidistant), so a video crossing the switch does not jump. A fit frame chooses only among the fields that
were trained with it (a held-out frame: the field its pose was optimised against, the first that covers it),
as LocalRF evaluates: another field has seen that stretch of the scene from farther away, if at all.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import torch

from ..common import progress
from ..common.artifacts import InputRef, create_artifact, open_artifact, read_array, reserved
from ..common.atomic import commit_tmp, output_folder
from ..common.datasets import load_ground_truth
from ..common.device import resolve_device
from ..common.errors import DpsrInputError
from ..common.geometry import Intrinsics, orthonormalize
from ..common.radiance import vm_kernel
from ..common.radiance.appearance import apply_affine
from ..common.radiance.field import VMField
from ..common.radiance.volume import RENDER_CHUNK, SamplingConfig, render_image

log = logging.getLogger("dpsr")

STAGE = "render"
SCHEMA_VERSION = 1
SELECTIONS = ("train", "test", "all")
BLEND_START = 0.7  # blending starts when the nearest field is this close, relative to the second nearest


@dataclass
class RenderConfig:
    """Options of ``dpsr render``.

    Attributes:
        frames: which of the fit's frames to render: ``train``, ``test`` (held out) or ``all``.
        size: output ``(W, H)``; default the fit's working size (intrinsics scale with it).
        chunk: rays rendered at once (memory against speed).
        device: ``auto``, ``cpu`` or ``cuda``.
        kernel: the factor lookup on the CPU: ``auto``, ``fused`` (the compiled kernel) or ``torch`` (reference).
        fps: frame rate of ``--video``.
        path: ``smooth``: render a smoothed path through all the fit's cameras instead of its frames.
        path_sigma: smoothing of that path, in frames (Gaussian).
    """

    frames: str = "test"
    size: tuple[int, int] | None = None
    chunk: int = RENDER_CHUNK
    device: str = "auto"
    kernel: str = "auto"
    fps: float = 10.0
    path: str | None = None
    path_sigma: float = 3.0


@dataclass
class Views:
    names: list[str]
    c2w: np.ndarray
    sha1: list[str]  # content hash of the frame each view reproduces; empty for arbitrary poses
    frames: list[int] | None = None  # the fit frame each view reproduces; None for arbitrary poses


@dataclass
class Scene:
    """What rendering needs from a fit artifact."""

    fields: list[VMField]
    sampling: SamplingConfig
    intrinsics: Intrinsics
    width: int
    height: int
    names: list[str]
    c2w: np.ndarray  # [N, 4, 4] the fit's trajectory
    view_c2w: np.ndarray  # [N, 4, 4] the pose each fit frame is rendered from (held-out frames': fitted views)
    test: np.ndarray
    sha1: list[str]
    ranges: np.ndarray  # [F, 2] half-open frame range of each field
    appearance: np.ndarray | None  # [N, 3, 4] each fit frame's colour transform [A | b]; None: the field's colours

    def candidates(self, frame: int | None) -> list[int]:
        """Fields that may render fit frame ``frame`` (every field for an arbitrary pose)."""
        if frame is None:
            return list(range(len(self.fields)))
        covering = [k for k, (lo, hi) in enumerate(self.ranges) if lo <= frame < hi]
        if not covering:
            return list(range(len(self.fields)))
        return covering[:1] if self.test[frame] else covering


def read_scene(path: Path, device: str = "cpu") -> Scene:
    """Fields, sampling, camera and frames of a fit artifact."""
    with open_artifact(path, "fit") as (f, header):
        if "fields" not in f or not len(f["fields"]):
            raise DpsrInputError(f"{Path(path).name} holds no field")
        fields = [VMField.read(f["fields"][key], device) for key in sorted(f["fields"])]
        ranges = np.array([f["fields"][key].attrs["frame_range"] for key in sorted(f["fields"])], np.int64).reshape(
            -1, 2
        )
        # A fit written before placed_strat existed shaded every stratified sample: render it as it was trained.
        sampling = SamplingConfig(**{"placed_strat": 0, **json.loads(f.attrs["config"])["sampling"]})
        K = Intrinsics(*read_array(f, "fit/intrinsics").tolist())
        width, height = int(f["frames/intrinsics"].attrs["width"]), int(f["frames/intrinsics"].attrs["height"])
        c2w = read_array(f, "poses/c2w")
        view_c2w = read_array(f, "fit/view_c2w") if "fit/view_c2w" in f else c2w  # fixed-pose fits: the same
        test = read_array(f, "fit/test").astype(bool)
        sha1 = [h.decode() if isinstance(h, bytes) else str(h) for h in f["frames/sha1"][()]]
        appearance = read_array(f, "fit/appearance") if "fit/appearance" in f else None
    return Scene(fields, sampling, K, width, height, header.frame_names, c2w, view_c2w, test, sha1, ranges, appearance)


def field_weights(centres: np.ndarray, position: np.ndarray) -> list[tuple[int, float]]:
    """Which fields render a camera at ``position``, with their blend weights (summing to 1)."""
    dist = np.linalg.norm(centres - position, axis=-1)
    order = np.argsort(dist)
    if len(order) == 1:
        return [(int(order[0]), 1.0)]
    near, second = dist[order[0]], dist[order[1]]
    ratio = near / max(second, 1e-12)
    w = 0.5 * float(np.clip((ratio - BLEND_START) / (1 - BLEND_START), 0.0, 1.0))
    return [(int(order[0]), 1 - w)] + ([(int(order[1]), w)] if w > 0 else [])


def render_view(
    scene: Scene,
    c2w: np.ndarray,
    K: Intrinsics,
    width: int,
    height: int,
    frame: int | None = None,
    chunk: int = RENDER_CHUNK,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera ``c2w`` (fit frame ``frame``, or any pose) seen through its nearest fields, blended: colour
    ``[H, W, 3]`` in [0, 1] (a fit frame through its colour transform), depth and opacity ``[H, W]``."""
    device = scene.fields[0].centre.device
    candidates = scene.candidates(frame)
    centres = np.stack([scene.fields[k].centre.cpu().numpy() for k in candidates]).astype(np.float64)
    intr = torch.as_tensor(K.as_array(), dtype=torch.float32, device=device)
    pose = torch.as_tensor(c2w, dtype=torch.float32, device=device)
    colour = np.zeros((height, width, 3), np.float32)
    depth = np.zeros((height, width), np.float32)
    acc = np.zeros((height, width), np.float32)
    for j, w in field_weights(centres, c2w[:3, 3]):
        out = render_image(scene.fields[candidates[j]], intr, pose, width, height, scene.sampling, chunk)
        colour += w * out["rgb"].cpu().numpy()
        depth += w * out["depth"].cpu().numpy()
        acc += w * out["acc"].cpu().numpy()
    if frame is not None and scene.appearance is not None:  # a fit frame, as that frame saw it
        colour = apply_affine(colour, scene.appearance[frame])
    return np.clip(colour, 0, 1), depth, acc


def run(config: RenderConfig, fit: Path, out: Path, poses: Path | None = None, video: Path | None = None) -> Path:
    """Render views of ``fit`` into the folder ``out`` (``render.h5``, PNGs); return the render.h5 path."""
    if config.frames not in SELECTIONS:
        raise DpsrInputError(f"--frames must be one of {', '.join(SELECTIONS)}, got {config.frames!r}")
    if config.chunk < 1:
        raise DpsrInputError(f"--chunk must be at least 1, got {config.chunk}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DpsrInputError(f"-o {out} is a file; dpsr render writes a folder (render.h5, rgb/, depth/)")
    with output_folder(out, "render folder"), reserved(out / "render.h5"):
        return _run(config, fit, out, poses, video)


def _run(config: RenderConfig, fit: Path, out: Path, poses: Path | None, video: Path | None) -> Path:
    device = resolve_device(config.device)
    vm_kernel.use(config.kernel)
    scene = read_scene(fit, device)
    if config.path not in (None, "smooth"):
        raise DpsrInputError(f"--path must be smooth, got {config.path!r}")
    views = (
        smooth_path(scene.c2w, config.path_sigma) if config.path == "smooth" else _views(scene, config.frames, poses)
    )
    if not views.names:
        raise DpsrInputError(
            f"--frames {config.frames} selects no frame of {Path(fit).name} (it holds {len(scene.names)}, "
            f"{int(scene.test.sum())} held out)"
        )
    width, height = config.size or (scene.width, scene.height)
    K = scene.intrinsics.scaled(width / scene.width, height / scene.height)
    n = len(views.names)
    rgb = np.zeros((n, height, width, 3), np.uint8)
    depth = np.zeros((n, height, width), np.float32)
    acc = np.zeros((n, height, width), np.float32)
    start = time.perf_counter()
    for i in progress.track(range(n), "render"):
        frame = None if views.frames is None else views.frames[i]
        colour, depth[i], acc[i] = render_view(scene, views.c2w[i], K, width, height, frame, config.chunk)
        rgb[i] = np.round(colour * 255).astype(np.uint8)
    wall = time.perf_counter() - start
    log.info("rendered %d views at %dx%d in %.1f s", n, width, height, wall)

    path = out / "render.h5"
    with create_artifact(path, STAGE, config, inputs=[InputRef.of(Path(fit))], schema_version=SCHEMA_VERSION) as f:
        g = f.create_group("render")
        g.attrs.update(
            {
                "selection": "poses file" if poses is not None else config.frames,
                "wall_s": wall,
                "width": width,
                "height": height,
            }
        )
        g.create_dataset("names", data=np.array(views.names, dtype=object), dtype=h5py.string_dtype())
        sha = g.create_dataset("sha1", data=np.array(views.sha1, dtype=object), dtype=h5py.string_dtype())
        sha.attrs["meaning"] = (
            "sha1 of the frame file each view reproduces (as in the fit's /frames/sha1); empty for --poses views"
        )
        g.create_dataset("rgb", data=rgb, chunks=(1, height, width, 3), compression="gzip").attrs["units"] = (
            "sRGB uint8"
        )
        g.create_dataset("depth", data=depth.astype(np.float16), chunks=(1, height, width), compression="gzip").attrs[
            "units"
        ] = "z-depth, world units of the fit"
        g.create_dataset("acc", data=acc.astype(np.float16), chunks=(1, height, width), compression="gzip").attrs[
            "meaning"
        ] = "opacity reached before the far bound"
        ds = g.create_dataset("c2w", data=views.c2w)
        ds.attrs["convention"] = "camera-to-world, OpenCV camera axes"
        g.create_dataset("intrinsics", data=K.as_array()).attrs["order"] = "fx fy cx cy"
    _write_images(out, views.names, rgb, depth)
    if video is not None:
        _write_video(Path(video), rgb, config.fps)
    return path


def _views(scene: Scene, selection: str, poses: Path | None) -> Views:
    if poses is not None:
        truth = load_ground_truth(poses)
        names = truth.names or [f"{t:.6f}" for t in truth.timestamps]
        return Views(names, truth.c2w, [""] * len(names))
    keep = {"train": ~scene.test, "test": scene.test, "all": np.ones_like(scene.test)}[selection]
    idx = np.nonzero(keep)[0]
    return Views([scene.names[i] for i in idx], scene.view_c2w[idx], [scene.sha1[i] for i in idx], idx.tolist())


def smooth_path(c2w: np.ndarray, sigma: float) -> Views:
    """A novel path through every camera: positions and rotations smoothed by a Gaussian over frames.

    Rotations are averaged as matrices and projected back onto SO(3) (the chordal mean), which is exact
    enough for the small angles between neighbouring frames.
    """
    n = len(c2w)
    offsets = np.arange(-int(3 * sigma), int(3 * sigma) + 1)
    weights = np.exp(-0.5 * (offsets / max(sigma, 1e-6)) ** 2)
    out = np.repeat(np.eye(4)[None], n, 0)
    for k in range(n):
        idx = np.clip(k + offsets, 0, n - 1)
        w = weights / weights.sum()
        out[k, :3, :] = (w[:, None, None] * c2w[idx, :3, :]).sum(0)
    return Views([f"path_{k:05d}" for k in range(n)], orthonormalize(out), [""] * n)


def colour_depth(depth: np.ndarray) -> np.ndarray:
    """A depth map as a BGR image: inverse depth, normalised by its 2nd-98th percentiles, TURBO colour map."""
    inv = 1.0 / np.maximum(depth, 1e-6)
    lo, hi = np.percentile(inv, [2, 98])
    norm = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    return cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def _write_images(out: Path, names: list[str], rgb: np.ndarray, depth: np.ndarray) -> None:
    (out / "rgb").mkdir(exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    for name, image, d in zip(names, rgb, depth):
        stem = Path(name).stem
        cv2.imwrite(str(out / "rgb" / f"{stem}.png"), image[..., ::-1])
        cv2.imwrite(str(out / "depth" / f"{stem}.png"), colour_depth(d))


def _write_video(path: Path, rgb: np.ndarray, fps: float) -> None:
    """H.264 (yuv420p, which every player opens) through the ffmpeg that imageio-ffmpeg ships; written whole."""
    import imageio_ffmpeg

    path.parent.mkdir(parents=True, exist_ok=True)
    # yuv420p needs even sides: repeat the last row or column rather than resample the views.
    h, w = rgb.shape[1:3]
    frames = np.pad(rgb, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    tmp = path.with_name(f"{path.stem}.tmp{path.suffix}")  # ffmpeg picks the container by the extension
    try:
        writer = imageio_ffmpeg.write_frames(
            str(tmp),
            (w + w % 2, h + h % 2),
            fps=fps,
            codec="libx264",
            pix_fmt_out="yuv420p",
            macro_block_size=1,
            ffmpeg_log_level="error",
        )
        writer.send(None)
        for image in frames:
            writer.send(np.ascontiguousarray(image))
        writer.close()
    except (OSError, RuntimeError) as exc:
        tmp.unlink(missing_ok=True)
        raise DpsrInputError(
            f"cannot write the video {path} (try a .mp4 name): {str(exc).strip().splitlines()[0]}"
        ) from None
    commit_tmp(tmp, path)
