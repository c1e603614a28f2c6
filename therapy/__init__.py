"""ExoClinic's therapy domain: kinematics, dynamics, anthropometrics, devices, control.

numpy and the standard library only: no I/O, no web, no MuJoCo (see ENGINEERING.md).
"""

import os as _os

# One BLAS thread unless the user asks for more, set before numpy loads its BLAS (every entry
# point imports this package first): the product's matrices are small (a 480 × 25 fit, 7 × 7
# dynamics), and OpenBLAS's worker threads spinning against other work on a busy 2-core PC
# made one least-squares fit 145 × slower (61 ms instead of 0.42 ms).
for _name in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_name, "1")
