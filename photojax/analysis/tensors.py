"""Invariants of a symmetric (2, 2) tensor (stress or fabric)."""
from __future__ import annotations

import numpy as np


def principal_stresses(sigma) -> tuple[float, float]:
    """(s1, s2), s1 >= s2, of a (2, 2) tensor."""
    w = np.linalg.eigvalsh(np.asarray(sigma, float))
    return float(w[1]), float(w[0])


def shear_stress(sigma) -> float:
    """Shear part (s1 - s2) / 2 of a (2, 2) stress tensor."""
    s = np.asarray(sigma, float)
    return float(np.sqrt(0.25 * (s[0, 0] - s[1, 1]) ** 2 + s[0, 1] ** 2))


def anisotropy(tensor) -> float:
    """``(l1 - l2) / (l1 + l2)`` of a symmetric (2, 2) tensor (0 isotropic); for a fabric
    tensor this is half the usual ``a = 2 (l1 - l2)``."""
    l1, l2 = principal_stresses(tensor)
    return float((l1 - l2) / (l1 + l2)) if (l1 + l2) != 0 else float("nan")
