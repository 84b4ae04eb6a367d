"""Shared test fixtures."""

from __future__ import annotations

import os

# Keep the 2-core CI machine from oversubscribing: every library gets one thread per process.
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
