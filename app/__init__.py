"""semmap's application layer: the command line, the FastAPI service, its database and viewers."""

import os

# One BLAS thread unless the user says otherwise, set before numpy loads its OpenBLAS. The only large
# BLAS call on the frame path is the detector's mask product (a few x 32 by 32 x 6400); OpenBLAS threads
# it and its idle threads then busy-wait, which on 2 cores took the core from onnxruntime: measured with
# `semmap model bench --spin`, MS-YOLO INT8 at 320 went from 24.2 ms to 11.1 ms with one BLAS thread. The
# service's ingest rate was the same either way (`semmap bench ingest --detector model`: within noise).
BLAS_THREADS_SET_HERE = "OPENBLAS_NUM_THREADS" not in os.environ
"""True when the variable below is semmap's default, not the user's (the training env does not inherit it)."""
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
