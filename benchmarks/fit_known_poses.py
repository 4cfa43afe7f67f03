"""Does the fit keep exact poses, and does it correct perturbed ones? A 16-frame 48x36 walk of 3 m by default.

    python benchmarks/fit_known_poses.py [--variants "fast;fast --no-fba-loss"] [--seed 0] [--frames 16]
        [--size 48x36] [--distance 3]

The scene's own track (``dpsr depth`` then ``dpsr track --features image``) is copied with its poses replaced
by the ground truth, brought into the track's units and gauge by Sim(3) (so that the track's depth scale still
holds): once exact, once with each frame after the first moved by 2 cm and 1 degree (random directions, in the
ground truth's metres). Each variant of ``dpsr fit`` arguments then starts from both; the table gives the mean
translation (m) and rotation (degrees) error of the start and of the fit's poses against the exact ones, and the
centres' error after a Sim(3) alignment (what ATE measures: blind to the gauge's scale, which the fit may move),
over the train frames (the fit refines those; a held-out frame's trajectory pose is chained from them). The last
column is the mean error of the held-out frames' view poses (``/fit/view_c2w``, fitted to their frozen field).
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np
from evo.core.geometry import umeyama_alignment
from typer.testing import CliRunner

from dpsr_cli.main import app
from stages.common import progress
from stages.common.geometry import se3_exp
from stages.common.posed import aligned_ground_truth_poses, read_posed
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth

runner = CliRunner()


def _invoke(*args: str) -> None:
    result = runner.invoke(app, ["-q", *args])
    if result.exit_code != 0:
        raise SystemExit(f"dpsr {' '.join(args)} failed: {result.output}")


def _pose_errors(c2w: np.ndarray, exact: np.ndarray, scale: float) -> tuple[float, float]:
    """Mean centre error (ground-truth metres) and mean rotation error (degrees)."""
    metres = np.linalg.norm(c2w[:, :3, 3] - exact[:, :3, 3], axis=1).mean() / scale
    cos = (np.einsum("nij,nij->n", c2w[:, :3, :3], exact[:, :3, :3]) - 1) / 2
    return float(metres), float(np.degrees(np.arccos(np.clip(cos, -1, 1))).mean())


def _errors(c2w: np.ndarray, exact: np.ndarray, scale: float) -> tuple[float, float, float]:
    """:func:`_pose_errors` and the mean centre error after a Sim(3) alignment (ground-truth metres)."""
    R, t, s = umeyama_alignment(c2w[:, :3, 3].T, exact[:, :3, 3].T, True)
    aligned = np.linalg.norm(s * c2w[:, :3, 3] @ R.T + t - exact[:, :3, 3], axis=1).mean() / scale
    return (*_pose_errors(c2w, exact, scale), float(aligned))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", default="fast;fast --no-fba-loss", help="';'-separated: preset [fit args]")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbation")
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--size", default="48x36", help="WxH")
    parser.add_argument("--distance", type=float, default=3.0, help="metres walked")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    progress.set_enabled(False)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        scene = synth(
            SynthConfig(
                frames=args.frames,
                width=width,
                height=height,
                distance=args.distance,
                exposure_drift=0.0,
                workers=1,
                seed=4,
            ),
            root / "scene",
        )
        _invoke("depth", str(scene), "-o", str(root / "depth.h5"))
        _invoke("track", str(scene), "--depth", str(root / "depth.h5"), "--features", "image", "-o", str(root / "t.h5"))
        exact, _, s = aligned_ground_truth_poses(read_posed(root / "t.h5", None, need_frames=False), scene)
        exact = np.linalg.inv(exact[0]) @ exact  # the track's gauge: frame 0 at the origin
        rng = np.random.default_rng(args.seed)
        perturbed = exact.copy()
        for k in range(1, len(perturbed)):
            direction = rng.normal(size=(2, 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            perturbed[k] = perturbed[k] @ se3_exp(np.r_[0.02 * s * direction[0], np.deg2rad(1.0) * direction[1]])
        print(
            "| fit | start | start error (m / deg / m after Sim(3)) | after the fit (m / deg / m after Sim(3)) "
            "| held-out view poses (m / deg) |"
        )
        print("|---|---|---|---|---|")
        for variant in args.variants.split(";"):
            preset, *extra = shlex.split(variant)
            for label, start in (("exact", exact), ("2 cm / 1 deg", perturbed)):
                track = root / "track.h5"
                shutil.copy(root / "t.h5", track)
                with h5py.File(track, "r+") as f:
                    f["poses/c2w"][...] = start
                    relative = [np.linalg.inv(start[k]) @ start[k - 1] for k in range(1, len(start))]
                    f["poses/relative"][...] = np.stack([np.eye(4), *relative])
                out = root / "fit.h5"
                out.unlink(missing_ok=True)
                fit_args = ["--track", str(track), "--depth", str(root / "depth.h5"), "--preset", preset]
                _invoke("fit", str(scene), *fit_args, "--holdout", "5", "--device", "cpu", *extra, "-o", str(out))
                with h5py.File(out) as f:
                    fitted = f["poses/c2w"][()]
                    train = ~f["fit/test"][()].astype(bool)
                    views = f["fit/view_c2w"][()][~train]
                before, after = _errors(start[train], exact[train], s), _errors(fitted[train], exact[train], s)
                held_out = _pose_errors(views, exact[~train], s)
                print(
                    f"| {variant} | {label} | {' / '.join(f'{v:.4f}' for v in before)} | "
                    f"{' / '.join(f'{v:.4f}' for v in after)} | {' / '.join(f'{v:.4f}' for v in held_out)} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
