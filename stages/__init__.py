"""dpsr's library: one package per pipeline stage, plus ``stages.common`` shared by all."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("dpsr")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
