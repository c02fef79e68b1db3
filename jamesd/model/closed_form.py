"""James's own forward kinematics, the ground truth the URDF is tested against.

The closed form of icub-main ``src/armFeedfwdModel/main.cpp`` (facts §7, reduced algebraically there), in the
board angles: θ1 = board j1, θ2 = board j0, θ3 = board j2, θ4 = board j3, with l1 = 0.05, l2 = 0.22,
l3 = 0.16 m and a = θ2/2 + π/4 (the shoulder link turns by half of θ2: a coupled double joint).
Checked against the source (radian inputs despite its "(deg)" comment; the expression reduces exactly to this
one, 2.8e-16 m over 2000 random configurations): docs/model.md §1.
"""

from __future__ import annotations

import numpy as np

L1 = 0.05  # shoulder link (m)
L2 = 0.22  # upper arm (m)
L3 = 0.16  # forearm (m)


def hand_position_board(board_deg: np.ndarray) -> np.ndarray:
    """Hand position (m) from the four board angles ``[j0, j1, j2, j3]`` (deg); batched over leading axes."""
    b = np.radians(np.asarray(board_deg, dtype=float))
    t1, t2, t3, t4 = b[..., 1], b[..., 0], b[..., 2], b[..., 3]
    s1, c1 = np.sin(t1), np.cos(t1)
    s2, c2 = np.sin(t2), np.cos(t2)
    s3, c3 = np.sin(t3), np.cos(t3)
    s4, c4 = np.sin(t4), np.cos(t4)
    a = t2 / 2.0 + np.pi / 4.0
    x = L3 * (c2 * s3 * s4 - s2 * c4) - L2 * s2 + L1 * np.cos(a)
    y = (-L3 * s1 * s2 * s3 * s4 + L3 * c1 * c3 * s4 - L3 * s1 * c2 * c4 - L2 * s1 * c2
         - L1 * s1 * np.sin(a))
    z = (-L3 * c1 * s2 * s3 * s4 - L3 * s1 * c3 * s4 - L3 * c1 * c2 * c4 - L2 * c1 * c2
         - L1 * c1 * np.sin(a))
    return np.stack([x, y, z], axis=-1)
