"""``dpsr view``: a track or a fit in the browser (viser).

The scene shows every posed frame as a camera frustum holding its image (held-out frames in orange), the path of
the camera centres, the ground-truth trajectory aligned to it by Sim(3) when given (black), and a fit's refined
depth fused into points. For a fit, the field is rendered from the browser's own camera at a low resolution and
drawn behind the scene, each time the camera moves; a side panel shows a held-out frame's render beside the
real frame.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..common.artifacts import read_header
from ..common.device import resolve_device
from ..common.geometry import Intrinsics, quat_to_rotmat, rotmat_to_quat
from ..common.posed import Posed, aligned_ground_truth_poses, fused_points, has_refined_depth, read_posed
from .run import Scene, read_scene, render_view

log = logging.getLogger("dpsr")

HELD_OUT_COLOUR = (255, 140, 0)
TRAIN_COLOUR = (40, 90, 200)
THUMBNAIL_SIDE = 96  # longer side of the image each frustum carries, pixels


@dataclass
class ViewConfig:
    """Options of ``dpsr view``.

    Attributes:
        host: address the viewer listens on (``0.0.0.0`` to reach it from another machine).
        port: its port.
        live_size: ``(W, H)`` of the field renders drawn behind the scene as the browser's camera moves.
        max_points: the most points of the fused refined depth shown.
        device: ``auto``, ``cpu`` or ``cuda`` for the live renders.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    live_size: tuple[int, int] = (96, 72)
    max_points: int = 200_000
    device: str = "auto"


def run(
    config: ViewConfig,
    artifact: Path,
    gt: Path | None = None,
    frames: Path | None = None,
    serve_s: float | None = None,
) -> Path:
    """Serve the viewer of ``artifact`` (a track or a fit) until interrupted, or for ``serve_s`` seconds; return
    the artifact's path.

    Args:
        gt: ground truth (any form ``dpsr evaluate --gt`` takes) drawn aligned by Sim(3).
        frames: where the frames are, if not where the artifact says.
    """
    import viser

    artifact = Path(artifact)
    posed = read_posed(artifact, frames, need_frames=True)
    scene = read_scene(artifact, resolve_device(config.device)) if read_header(artifact).stage == "fit" else None
    server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
    size = _frustum_size(posed.c2w[:, :3, 3])
    _place_camera(server, posed.c2w, size)
    _add_cameras(server, posed, size)
    if gt is not None:
        _add_ground_truth(server, posed, Path(gt), size)
    if has_refined_depth(artifact):
        points = fused_points(artifact, posed)
        keep = np.random.default_rng(0).permutation(len(points.xyz))[: config.max_points]
        server.scene.add_point_cloud("/points", points.xyz[keep], points.rgb[keep], point_size=size * 0.05)
    if scene is not None:
        _serve_field(server, scene, config)
        _add_held_out_panel(server, scene, posed, config)
    log.info("dpsr view: open http://%s:%d (Ctrl-C stops)", config.host, config.port)
    try:
        end = math.inf if serve_s is None else time.monotonic() + serve_s
        while time.monotonic() < end:
            time.sleep(min(0.2, max(end - time.monotonic(), 0.0)))
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return artifact


def _frustum_size(centres: np.ndarray) -> float:
    """A frustum scale that suits the path: a few times the median step, or a share of the extent."""
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    extent = float(np.linalg.norm(centres.max(0) - centres.min(0))) if len(centres) else 1.0
    step = float(np.median(steps)) if len(steps) else 0.0
    return max(3.0 * step, 0.02 * extent, 1e-3)


def _place_camera(server, c2w: np.ndarray, size: float) -> None:
    """Up is the first camera's up (-y in OpenCV axes); the view starts behind and above it, looking along the path."""
    up = -c2w[0, :3, 1]
    server.scene.set_up_direction(up)
    centres = c2w[:, :3, 3]
    target = centres.mean(0)
    forward = target - centres[0]
    forward = forward / np.linalg.norm(forward) if np.linalg.norm(forward) > 1e-9 else c2w[0, :3, 2]
    span = max(float(np.linalg.norm(centres.max(0) - centres.min(0))), 5 * size)
    server.initial_camera.position = centres[0] - 0.6 * span * forward + 0.4 * span * up
    server.initial_camera.look_at = target
    server.initial_camera.up = up


def _wxyz(R: np.ndarray) -> np.ndarray:
    x, y, z, w = rotmat_to_quat(R)
    return np.array([w, x, y, z])


def _add_cameras(server, posed: Posed, size: float) -> None:
    K, width, height = posed.intrinsics, posed.frames.width, posed.frames.height
    fov = 2 * math.atan(height / (2 * K.fy))
    scale = THUMBNAIL_SIDE / max(width, height)
    thumb = (max(1, round(width * scale)), max(1, round(height * scale)))
    for k, (name, c2w) in enumerate(zip(posed.names, posed.c2w)):
        image = cv2.resize(posed.frames.read(int(posed.index[k])), thumb, interpolation=cv2.INTER_AREA)
        server.scene.add_camera_frustum(
            f"/cameras/{Path(name).stem}",
            fov=fov,
            aspect=width / height,
            scale=size,
            image=image,
            color=HELD_OUT_COLOUR if posed.test[k] else TRAIN_COLOUR,
            wxyz=_wxyz(c2w[:3, :3]),
            position=c2w[:3, 3],
        )
    centres = posed.c2w[:, :3, 3]
    if len(centres) > 1:
        segments = np.stack([centres[:-1], centres[1:]], 1)
        server.scene.add_line_segments("/path", segments, TRAIN_COLOUR, thickness=size * 0.05)


def _add_ground_truth(server, posed: Posed, gt: Path, size: float) -> None:
    aligned = aligned_ground_truth(posed, gt)
    segments = np.stack([aligned[:-1], aligned[1:]], 1)
    server.scene.add_line_segments("/ground_truth", segments, (0, 0, 0), thickness=size * 0.05)


def aligned_ground_truth(posed: Posed, gt: Path) -> np.ndarray:
    """The ground-truth centres of the posed frames ``[M, 3]``, brought into the artifact's frame by the Sim(3)
    that maps them best onto its centres."""
    return aligned_ground_truth_poses(posed, gt)[0][:, :3, 3]


def _serve_field(server, scene: Scene, config: ViewConfig) -> None:
    """Draw the field behind the scene from each browser's camera, once per camera move (the latest move wins)."""
    width, height = config.live_size
    lock = threading.Lock()

    def draw(camera) -> None:
        if not lock.acquire(blocking=False):
            return  # a render is under way; the camera's next update draws the newer view
        try:
            c2w = np.eye(4)
            w, x, y, z = camera.wxyz
            c2w[:3, :3] = quat_to_rotmat(np.array([x, y, z, w]))
            c2w[:3, 3] = camera.position
            fy = 0.5 * height / math.tan(camera.fov / 2)
            K = Intrinsics(fy, fy, width / 2, height / 2)
            colour = render_view(scene, c2w, K, width, height)[0]
            camera.client.scene.set_background_image(np.round(colour * 255).astype(np.uint8), format="jpeg")
        finally:
            lock.release()

    @server.on_client_connect
    def _(client) -> None:
        client.camera.on_update(draw)


def _add_held_out_panel(server, scene: Scene, posed: Posed, config: ViewConfig) -> None:
    """A dropdown of held-out frames; the render of the chosen one (at the fit's size) beside the real frame."""
    held = [k for k in range(len(posed.names)) if posed.test[k]]
    if not held:
        return
    names = [posed.names[k] for k in held]
    with server.gui.add_folder("Held-out views"):
        choice = server.gui.add_dropdown("frame", tuple(names), initial_value=names[0])
        render_image_handle = server.gui.add_image(np.zeros((8, 8, 3), np.uint8), label="render")
        real_image_handle = server.gui.add_image(np.zeros((8, 8, 3), np.uint8), label="real")

    def show(_=None) -> None:
        k = held[names.index(choice.value)]
        i = int(posed.index[k])
        colour = render_view(scene, scene.view_c2w[i], scene.intrinsics, scene.width, scene.height, frame=i)[0]
        rgb = np.round(colour * 255).astype(np.uint8)
        real = cv2.resize(posed.frames.read(i), (scene.width, scene.height), interpolation=cv2.INTER_AREA)
        render_image_handle.image, real_image_handle.image = rgb, real

    choice.on_update(show)
    show()
