"""Head pose of the demo actors: placement in the lab and smooth rigid head motion.

An actor's markers in the lab are ``m = R(t) q + T(t)`` with ``q`` the face in the actor's
frame (mm); ``R, T`` combine the actor's placement (:func:`lab_placement`) with a motion
about a neck pivot (:func:`head_pose`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lsfcorpus.demo.noise import smooth_noise

__all__ = ["AVATAR_TO_LAB", "NECK_PIVOT_CM", "head_pose", "head_quaternions", "lab_placement"]

#: Avatar frame (X left, Y up, Z forward) to the lab (Z up): X -> -X, Y -> Z, Z -> Y.
AVATAR_TO_LAB = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
#: The pivot of the head motion, avatar frame, cm.
NECK_PIVOT_CM = np.array([0.0, -11.0, -3.0])


def head_pose(rng: np.random.Generator, n_frames: int, rate: float, pivot_mm: np.ndarray,
              lab_rot: np.ndarray, lab_t: np.ndarray, motion: bool
              ) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame rigid pose ``lab = R q + T`` of the actor's head.

    The head turns about a neck pivot with smooth random yaw, pitch and roll (std 3°,
    2.5°, 1.5°; a fast part over ~0.7 s and a slow drift over ~4 s) and translates smoothly
    (std 10 mm per axis), then the placement in the lab is applied.

    Returns
    -------
    R : (n_frames, 3, 3) float64
    T : (n_frames, 3) float64, mm
    """
    if motion:
        fast = smooth_noise(rng, n_frames, 3, rate, 0.7)
        slow = smooth_noise(rng, n_frames, 3, rate, 4.0)
        angles = (0.6 * fast + 0.8 * slow) * np.array([3.0, 2.5, 1.5])  # deg, yaw pitch roll
        shift = 10.0 * (0.5 * smooth_noise(rng, n_frames, 3, rate, 0.8)
                        + 0.87 * smooth_noise(rng, n_frames, 3, rate, 3.0))
        rot = Rotation.from_euler("YXZ", angles, degrees=True).as_matrix()
    else:
        rot = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
        shift = np.zeros((n_frames, 3))
    r_total = np.einsum("ij,fjk->fik", lab_rot, rot)
    t_local = pivot_mm[None, :] - np.einsum("fij,j->fi", rot, pivot_mm) + shift
    t_total = t_local @ lab_rot.T + lab_t[None, :]
    return r_total, t_total



def lab_placement(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """An actor's placement in the lab: a yaw of ±30° about the lab's Z and a position, mm.

    Returns
    -------
    lab_rot : (3, 3) float64
        Avatar frame to lab (Z up), turned by the yaw.
    lab_t : (3,) float64
        Position of the actor's origin, mm (X, Y within ±300, Z 1450–1700).
    """
    yaw = rng.uniform(-30.0, 30.0)
    lab_rot = Rotation.from_euler("z", yaw, degrees=True).as_matrix() @ AVATAR_TO_LAB
    lab_t = np.array([rng.uniform(-300, 300), rng.uniform(-300, 300), rng.uniform(1450, 1700)])
    return lab_rot, lab_t


def head_quaternions(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(n, 4)`` as ``x, y, z, w`` with ``w >= 0`` of rotations ``(n, 3, 3)``."""
    quat = Rotation.from_matrix(rot).as_quat()  # x, y, z, w
    quat *= np.where(quat[:, 3:] < 0, -1.0, 1.0)  # w >= 0
    return quat
