"""gmld-logs: merge LiDAR maps from separate field sessions with GMLD learned local descriptors."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gmld-logs")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
