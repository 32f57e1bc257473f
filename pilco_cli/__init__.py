"""The ``pilco`` command-line tool: stages, run directories and artifact formats.

The numerics live in :mod:`core`; this package turns files into arrays, calls :mod:`core`,
and turns arrays back into files.
"""

from __future__ import annotations

from importlib import metadata

__all__ = ["__version__"]

try:
    __version__ = metadata.version("pilco")
except metadata.PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "unknown"
