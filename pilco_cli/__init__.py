"""The ``pilco`` command-line tool: stages, run directories and artifact formats.

The numerics live in :mod:`core`; this package turns files into arrays, calls :mod:`core`,
and turns arrays back into files.
"""

from __future__ import annotations

import hashlib
import os
from importlib import metadata
from pathlib import Path

# One BLAS thread unless the user says otherwise: PILCO's matrices are small (n <= a few
# hundred), where a second thread costs more than it gains and, on a busy machine, stalls
# (measured: 1.4 ms against 6-32 ms per moment-matching call). It also makes results
# independent of the machine's core count. Set before numpy is first imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__all__ = ["__code_id__", "__version__", "code_id"]

try:
    __version__ = metadata.version("pilco")
except metadata.PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "unknown"

#: The suffixes of the files that make pilco's behaviour: its Python code and its MJCF models.
_CODE_SUFFIXES = (".py", ".xml")


def code_id(roots: list[Path] | None = None) -> str:
    """A fingerprint of pilco's code on disk: 16 hex digits of a SHA-256.

    Over every ``.py`` and ``.xml`` file under ``roots`` (default: the ``core`` and
    ``pilco_cli`` package directories), each as its path relative to its root and its bytes,
    in sorted order. The version number says which release; this says which code, edits of a
    source checkout included, so that a run (or a sweep) made by more than one version of the
    code can say so.
    """
    if roots is None:
        here = Path(__file__).resolve().parent
        roots = [here.parent / "core", here]
    h = hashlib.sha256()
    for root in roots:
        files = sorted(p for p in root.rglob("*") if p.suffix in _CODE_SUFFIXES and p.is_file())
        for p in files:
            rel = f"{root.name}/{p.relative_to(root).as_posix()}".encode()
            data = p.read_bytes()
            h.update(len(rel).to_bytes(8, "little") + rel + len(data).to_bytes(8, "little"))
            h.update(data)
    return h.hexdigest()[:16]


#: :func:`code_id` when this process first imported ``pilco_cli``, which a pilco process does
#: before it loads any other of its modules: the code the process runs. A stage records this,
#: not the files as they are when it starts, which may have been edited under a running process.
__code_id__ = code_id()
