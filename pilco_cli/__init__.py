"""The ``pilco`` command-line tool: stages, run directories and artifact formats.

The numerics live in :mod:`core`; this package turns files into arrays, calls :mod:`core`,
and turns arrays back into files.
"""

from __future__ import annotations

import os
from importlib import metadata

# One BLAS thread unless the user says otherwise: PILCO's matrices are small (n <= a few
# hundred), where a second thread costs more than it gains and, on a busy machine, stalls
# (measured: 1.4 ms against 6-32 ms per moment-matching call). It also makes results
# independent of the machine's core count. Set before numpy is first imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__all__ = ["__version__"]

try:
    __version__ = metadata.version("pilco")
except metadata.PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "unknown"
