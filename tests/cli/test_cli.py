import subprocess
import sys

from typer.testing import CliRunner

import stages.common.artifacts as artifacts
from dpsr_cli.main import app
from stages import __version__

runner = CliRunner()


def test_help_lists_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "synth" in result.output and "info" in result.output


def test_no_args_shows_help():
    result = runner.invoke(app, [])
    assert "Usage" in result.output and "synth" in result.output


def test_python_dash_m_and_version():
    out = subprocess.run([sys.executable, "-m", "dpsr_cli", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"dpsr {__version__}"


def test_internal_errors_exit_1_without_traceback_unless_verbose(tmp_path, monkeypatch):
    def broken(path):
        raise RuntimeError("boom")

    monkeypatch.setattr(artifacts, "describe", broken)
    path = str(tmp_path / "x.h5")
    result = runner.invoke(app, ["info", path])
    assert result.exit_code == 1
    assert "internal error: RuntimeError: boom" in result.output and "Traceback" not in result.output
    result = runner.invoke(app, ["-v", "info", path])
    assert result.exit_code == 1 and "Traceback" in result.output


def test_usage_error_exits_2():
    result = runner.invoke(app, ["synth"])
    assert result.exit_code == 2
