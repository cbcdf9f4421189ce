import os as _os

# Every matrix here is tiny (4x4 Riccati solves, 16-state plants): a multithreaded BLAS
# only adds thread wake-ups, and on a loaded 2-core machine its spinning threads make a
# 4x4 solve ~7x slower. One BLAS thread per process (children inherit the setting); set
# before numpy is first imported, so an explicit user setting still wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
