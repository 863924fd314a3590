"""The robot pose at each frame's capture time, interpolated from the state stream.

Position is interpolated linearly and orientation by slerp between the two
RobotState samples around the capture stamp; outside the stream the nearest
end is held. The 6-D pose is then x, y, z and zyx Euler (yaw, pitch, roll),
with the angles unwrapped along the episode so a yaw near +-pi does not jump.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from workstation.geometry import quat_to_euler_zyx, slerp

F64 = npt.NDArray[np.float64]


def poses_at(stamps_ns: npt.NDArray[np.int64], state_ns: npt.NDArray[np.int64],
             positions: F64, quats_xyzw: F64) -> F64:
    """6-D poses (N, 6) at ``stamps_ns`` from a state stream (M,), (M, 3), (M, 4)."""
    if len(state_ns) == 0:
        raise ValueError("no robot state to interpolate from")
    order = np.argsort(state_ns, kind="stable")
    t = state_ns[order].astype(np.int64)
    pos = positions[order]
    quat = quats_xyzw[order]
    out = np.empty((len(stamps_ns), 6))
    hi = np.searchsorted(t, stamps_ns, side="left")
    for i, (stamp, j) in enumerate(zip(stamps_ns, hi, strict=True)):
        if j <= 0:
            p, q = pos[0], quat[0]
        elif j >= len(t):
            p, q = pos[-1], quat[-1]
        else:
            span = float(t[j] - t[j - 1])
            a = 0.0 if span <= 0 else float(stamp - t[j - 1]) / span
            p = pos[j - 1] + a * (pos[j] - pos[j - 1])
            q = slerp(quat[j - 1], quat[j], a)
        out[i, :3] = p
        out[i, 3:] = quat_to_euler_zyx(q)
    out[:, 3:] = np.unwrap(out[:, 3:], axis=0)
    return out
