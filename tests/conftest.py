import os

# Tests measure behaviour, not speed: keep BLAS/torch to one thread so parallel helpers and
# the two cores of CI are not oversubscribed.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
