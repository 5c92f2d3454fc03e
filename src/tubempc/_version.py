"""The installed package's version (imported by artefacts' provenance, below every layer)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tubempc")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
