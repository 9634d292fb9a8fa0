"""munin: friction identification, observer design, admittance control and validation for
planar parallel haptic master devices (first the Munin of the TU Delft Haptics Lab)."""

import os as _os

# One BLAS thread per process, unless the caller chose otherwise. munin's matrices are 3x3 to
# 9x9 (kinematics, observer design, the Z-width loops' eigenvalues), where a threaded BLAS only
# costs: after a parallel call OpenBLAS keeps its threads spinning for about 0.1 s of CPU, which
# a 10 s admittance run spent on top of its 0.16 s (CPU 44x real time instead of 56x), and
# which steals a core from the other worker of a process pool. Set before numpy is imported
# (by importing munin_cli first), inherited by the pool's spawned workers; Dask's nanny sets the
# same for its workers.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
del _var

__version__ = "0.1.0"
