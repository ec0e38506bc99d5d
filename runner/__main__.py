"""``python -m runner``: see runner.cli."""

import os
import sys

# Parallelism comes from worker processes (one step each): every process keeps its BLAS
# and OpenMP pools to one thread, unless the user asked otherwise. Set before numpy loads
# (the fork server and Dask's local workers inherit it). On this 2-core machine a
# multi-threaded OpenBLAS under a loaded pool made small products up to 100x slower.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from runner.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
