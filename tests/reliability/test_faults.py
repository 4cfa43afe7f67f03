"""Faults while writing (docs/reliability.md): a second run on the same output, a full disk, kill -9 and resume,
and the determinism the resume relies on."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

import stages.depth.run as depth_stage
from dpsr_cli.main import app
from stages.common.artifacts import completed_frames
from stages.synth.run import SynthConfig
from stages.synth.run import run as synth

runner = CliRunner()
DEPTH_DATA = depth_stage.FRAME_DATASETS
SLOW_FIT = [
    "--init-iters",
    "10",
    "--iters-per-frame",
    "10",
    "--refine-iters",
    "10",
    "--rays",
    "128",
    "--samples",
    "12",
    "--surface-samples",
    "4",
    "--final-res",
    "24",
    "--max-window",
    "6",
    "--overlap",
    "2",
    "--holdout",
    "5",
    "--device",
    "cpu",
]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """24 frames at 64x48: long enough that a run can be caught in the middle."""
    return synth(
        SynthConfig(frames=24, width=64, height=48, distance=4.0, exposure_drift=0.0, workers=1, seed=5),
        tmp_path_factory.mktemp("faults") / "scene",
    )


@pytest.fixture(scope="module")
def clean_depth(scene, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "depth.h5"
    assert runner.invoke(app, ["-q", "depth", str(scene), "-o", str(out)]).exit_code == 0
    return out


def _dpsr(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dpsr_cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _same_depth(a: Path, b: Path) -> None:
    with h5py.File(a) as fa, h5py.File(b) as fb:
        for name in DEPTH_DATA:
            assert np.array_equal(fa[f"depth/{name}"][()], fb[f"depth/{name}"][()]), name


def _wait_for_line(process: subprocess.Popen, fragment: str, timeout: float = 120.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if not line and process.poll() is not None:
            break
        if fragment in line:
            return line
    raise AssertionError(f"no {fragment!r} on stderr (exit code {process.poll()})")


def test_a_second_run_on_the_same_output_is_refused_and_the_first_finishes(scene, clean_depth, tmp_path):
    out = tmp_path / "d.h5"
    first = _dpsr("depth", str(scene), "-o", str(out))
    lock = out.with_name(out.name + ".lock")
    deadline = time.monotonic() + 60
    while not lock.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    second = runner.invoke(app, ["-q", "depth", str(scene), "-o", str(out)])
    assert second.exit_code == 2
    assert (
        f"being written by another process (pid {first.pid})" in second.stderr
        and len(second.stderr.strip().splitlines()) == 1
    )
    assert first.wait(120) == 0, first.stderr.read()
    _same_depth(out, clean_depth)
    assert not lock.exists()


def test_a_full_disk_is_one_line_and_the_resumed_run_equals_a_clean_one(scene, clean_depth, tmp_path, monkeypatch):
    out = tmp_path / "d.h5"
    original, calls = depth_stage.write_frame, {"n": 0}

    def full_after_five(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 5:
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(*args, **kwargs)

    monkeypatch.setattr(depth_stage, "write_frame", full_after_five)
    result = runner.invoke(app, ["-q", "depth", str(scene), "-o", str(out)])
    assert result.exit_code == 1 and result.stderr.strip().splitlines() == [
        "error: no space left on device; free some and rerun (a resumable stage continues where it stopped)"
    ]
    assert not out.exists() and out.with_name(out.name + ".tmp").exists()
    monkeypatch.setattr(depth_stage, "write_frame", original)
    assert runner.invoke(app, ["-q", "depth", str(scene), "-o", str(out)]).exit_code == 0
    _same_depth(out, clean_depth)


def test_a_frame_marked_done_whose_data_was_lost_is_redone(scene, clean_depth, tmp_path):
    """The done flag reached the disk but the frame's data did not (zeros): its checksum fails, it is redone."""
    out = tmp_path / "d.h5"
    tmp = out.with_name(out.name + ".tmp")
    assert runner.invoke(app, ["-q", "depth", str(scene), "-o", str(out)]).exit_code == 0
    os.replace(out, tmp)  # a finished file as the .tmp of a run about to be resumed
    with h5py.File(tmp, "a") as f:
        f["depth/inv_depth"][3] = 0
        assert not completed_frames(f["depth"], DEPTH_DATA)[3] and completed_frames(f["depth"], DEPTH_DATA).sum() == 23
    result = runner.invoke(app, ["depth", str(scene), "-o", str(out)])
    assert result.exit_code == 0 and "1 of 24 frames left" in result.stderr
    _same_depth(out, clean_depth)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() != 0, reason="mounting a tmpfs needs root")
def test_a_real_full_disk(scene, clean_depth, tmp_path):
    mount = tmp_path / "tiny"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        free = os.statvfs(mount).f_bavail * os.statvfs(mount).f_frsize
        (mount / "filler").write_bytes(b"\0" * (free - 24_000))
        out = mount / "d.h5"
        # In processes of their own, as a Makefile runs them: HDF5 does not recover from a failed write in-process.
        failed = subprocess.run(
            [sys.executable, "-m", "dpsr_cli", "-q", "depth", str(scene), "-o", str(out)],
            capture_output=True,
            text=True,
        )
        assert failed.returncode == 1 and failed.stderr.strip().splitlines() == [
            "error: no space left on device; free some and rerun (a resumable stage continues where it stopped)"
        ]
        assert not out.exists()
        (mount / "filler").unlink()
        assert (
            subprocess.run([sys.executable, "-m", "dpsr_cli", "-q", "depth", str(scene), "-o", str(out)]).returncode
            == 0
        )
        _same_depth(out, clean_depth)
    finally:
        subprocess.run(["umount", "--lazy", str(mount)], capture_output=True)


def test_kill_9_of_depth_then_rerun_is_bit_identical(scene, clean_depth, tmp_path):
    out = tmp_path / "d.h5"
    process = _dpsr("depth", str(scene), "-o", str(out))
    _wait_for_line(process, "geometric depth:")  # some frames are done
    process.send_signal(signal.SIGKILL)
    process.wait(30)
    assert not out.exists() and out.with_name(out.name + ".tmp").exists()
    result = runner.invoke(app, ["depth", str(scene), "-o", str(out)])  # the dead run's lock died with it
    assert result.exit_code == 0 and "resuming" in result.stderr
    _same_depth(out, clean_depth)


def test_ctrl_c_of_depth_in_worker_processes_is_one_line_then_resumes_bit_identical(scene, clean_depth, tmp_path):
    """Ctrl-C reaches the whole process group: the main process answers it in one line (exit 130) and stops
    its workers between frames; they print nothing, and the rerun resumes to the clean artifact."""
    out = tmp_path / "d.h5"
    process = subprocess.Popen(
        [sys.executable, "-m", "dpsr_cli", "depth", str(scene), "-o", str(out), "--workers", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's foreground job
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # a background job inherits it ignored
    )
    _wait_for_line(process, "geometric depth:")
    os.killpg(process.pid, signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr and "KeyboardInterrupt" not in stderr
    assert not out.exists() and out.with_name(out.name + ".tmp").exists()
    result = runner.invoke(app, ["depth", str(scene), "-o", str(out)])
    assert result.exit_code == 0 and "resuming" in result.stderr
    _same_depth(out, clean_depth)


def test_kill_9_of_fit_mid_field_then_resume_matches(scene, clean_depth, tmp_path):
    track = tmp_path / "track.h5"
    assert (
        runner.invoke(
            app,
            [
                "-q",
                "track",
                str(scene),
                "--depth",
                str(clean_depth),
                "--features",
                "image",
                "--no-global-ba",
                "-o",
                str(track),
            ],
        ).exit_code
        == 0
    )
    args = ["fit", str(scene), "--track", str(track), "--depth", str(clean_depth), *SLOW_FIT]
    full, part = tmp_path / "full.h5", tmp_path / "part.h5"
    assert runner.invoke(app, ["-q", *args, "-o", str(full)]).exit_code == 0
    process = _dpsr(*args, "-o", str(part))
    _wait_for_line(process, "field 0 closed")
    process.send_signal(signal.SIGKILL)
    process.wait(30)
    assert not part.exists()
    result = runner.invoke(app, ["-q", *args, "-o", str(part), "--resume"])
    assert result.exit_code == 0, result.output
    with h5py.File(full) as a, h5py.File(part) as b:
        assert sorted(a["fields"]) == sorted(b["fields"])
        # The documented tolerance of a resumed fit (README, dpsr fit): float32 noise.
        assert np.abs(a["poses/c2w"][()] - b["poses/c2w"][()]).max() < 1e-4
        last = sorted(a["fields"])[-1]
        assert (
            np.abs(a[f"fields/{last}/params/density_planes"][()] - b[f"fields/{last}/params/density_planes"][()]).max()
            < 1e-3
        )


def test_depth_and_track_are_bit_identical_between_runs(scene, clean_depth, tmp_path):
    again = tmp_path / "depth.h5"
    assert runner.invoke(app, ["-q", "depth", str(scene), "-o", str(again)]).exit_code == 0
    _same_depth(again, clean_depth)
    poses = []
    for k in range(2):
        out = tmp_path / f"track{k}.h5"
        assert (
            runner.invoke(app, ["-q", "track", str(scene), "--depth", str(clean_depth), "-o", str(out)]).exit_code == 0
        )
        with h5py.File(out) as f:
            poses.append((f["poses/c2w"][()], f["track/state"][()]))
    assert np.array_equal(poses[0][0], poses[1][0]) and np.array_equal(poses[0][1], poses[1][1])
