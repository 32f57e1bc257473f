"""Test-suite settings shared by every test module.

The suite's problems are small: a multi-threaded BLAS only adds contention on a shared 2-core
machine (measured: 8 s with one thread against 31-53 s with two while another process ran),
so the tests use one BLAS thread. It must be set before numpy is first imported. For the same
reason `pilco optimize` and `pilco run` use one thread for J and dJ/dθ (``PILCO_THREADS``, the
default of ``--threads``) and one process (``PILCO_JOBS``, of ``--jobs``) unless a test asks for
more.
"""

import os

for _var in (
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "PILCO_THREADS",
    "PILCO_JOBS",
):
    os.environ.setdefault(_var, "1")
