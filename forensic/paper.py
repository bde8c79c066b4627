"""Constants printed in the paper (Section "Simulation Results"), in one place.

These are the paper's values, not designed or calibrated ones: the observer bank and the
replayer import them as defaults, ``forensic design`` evaluates :data:`PAPER_GAINS` beside
its own certified gains, and the calibration can replace the thresholds.

The paper prints the detector (= isolator) gains as 2 x 4 matrices; the gain ``L_alpha`` is
4 x q with q = 2 outputs, so each printed matrix is stored here transposed. The output
matrix is not printed: :data:`DEFAULT_C` picks ``y = [v; a]`` (speed in m/s, acceleration in
m/s^2), the ordering for which ``A_alpha - L_alpha C`` is Hurwitz in both modes and the
highway case studies are reproduced (see ``/work/shared/PAPER_NOTES.md`` item 1 and
``docs/design-and-calibration.md``).
"""

from __future__ import annotations

import numpy as np

#: Output matrix C (2, 4): ``y = C zeta`` with ``zeta = [h, v, a, u]``, selecting ``[v; a]``.
DEFAULT_C: np.ndarray = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])

#: Printed detector/isolator gains per mode index, each (4, 2) = transpose of the printed
#: 2 x 4 matrix. Mode 1 is highway, mode 2 is urban. Units: 1/s (per unit of output).
PAPER_GAINS: dict[int, np.ndarray] = {
    1: np.array([[3.0, 0.2, 5.0, 0.9], [3.0, -0.2, -0.5, 0.8]]).T,
    2: np.array([[0.6, 0.2, 0.8, 0.2], [1.2, 0.2, 0.8, 0.2]]).T,
}

#: Detection threshold of the V2X detection scheme on ``r_c`` (m^2).
J_DS: float = 0.25

#: Isolation threshold of the V2I isolation scheme on ``|psi|`` (m).
J_IS: float = 0.75

for _gain in PAPER_GAINS.values():
    _gain.setflags(write=False)
DEFAULT_C.setflags(write=False)
