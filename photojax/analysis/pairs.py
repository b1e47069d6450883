"""One force per shared contact from its two one-sided fits (Newton's third law).

In independent mode every disk is fitted on its own, so a contact between disks ``i`` and
``j`` is measured twice: slot ``k`` of ``i`` and slot ``l`` of ``j``. Both measure the same
force: by the sign conventions of :mod:`photojax.scene` (the force on a disk is
``-f (cos(beta - alpha), sin(beta - alpha))`` and ``beta_j = beta_i + pi``), equal and opposite
forces have the same ``f`` and the same ``alpha`` on both sides.

A side whose disk's fit is not trusted (its status is not ``converged``: the fit failed, ran
out of steps or had no data) is not a measurement of the contact. Where the other side is
trusted, the contact takes the trusted side's value; where both or neither are, the mean of
the finite sides. This keeps Z and the pressure of a frame from absorbing the spurious forces
of a failed fit (typically large forces on near-contacts), as long as its neighbours'
fits converged.
"""
from __future__ import annotations

import numpy as np

from photojax.scene import Forces

__all__ = ["pair_mean", "repair_forces", "shared_slots"]


def shared_slots(contacts):
    """The shared contacts of a frame, each once.

    Args:
      contacts: (N, K) :class:`~photojax.scene.Contacts`.

    Returns:
      ``(i, k, j, l)``: four (C,) int arrays, ``i < j``, slot ``k`` of disk ``i`` and slot ``l``
      of disk ``j`` are the same contact (walls and one-sided slots are left out; two contacts
      between the same disks are matched by angle,
      :func:`photojax.inverse.newton3.pair_contacts`).
    """
    from photojax.inverse.newton3 import pair_contacts

    pairs = pair_contacts(np.asarray(contacts.partner), np.asarray(contacts.mask, bool),
                          np.asarray(contacts.beta, float))
    return tuple(pairs[:, c] for c in range(4))


def _weights(a, b, ta, tb):
    """Side weights (C,) each: the trusted finite sides, else the finite sides."""
    fa, fb = np.isfinite(a), np.isfinite(b)
    wa, wb = fa & ta, fb & tb
    none = ~(wa | wb)
    return np.where(none, fa, wa).astype(float), np.where(none, fb, wb).astype(float)


def pair_mean(contacts, f, se, trusted):
    """Each shared contact's value in both its slots: the mean of its trusted sides.

    ``m = (w_a a + w_b b) / (w_a + w_b)`` with ``w`` 1 for a finite side whose disk is
    trusted (0 otherwise; both 1 for finite sides where neither is trusted), and the standard
    error combined alike, ``s = sqrt(w_a s_a^2 + w_b s_b^2) / (w_a + w_b)``. A contact
    with no finite side stays NaN. Walls and one-sided slots keep their own values.

    Args:
      contacts: (N, K) Contacts.
      f, se: (N, K) per-slot values and standard errors (e.g. N).
      trusted: (N,) bool, the disks whose fitted forces are measurements.

    Returns:
      ``(f, se)``: new (N, K) float arrays.
    """
    f, se = np.array(f, float), np.array(se, float)
    i, k, j, l = shared_slots(contacts)
    if len(i):
        t = np.asarray(trusted, bool)
        a, b, sa, sb = f[i, k], f[j, l], se[i, k], se[j, l]
        wa, wb = _weights(a, b, t[i], t[j])
        n = wa + wb
        with np.errstate(all="ignore"):
            m = (np.where(wa > 0, a, 0.0) * wa + np.where(wb > 0, b, 0.0) * wb) / n
            s = np.sqrt(np.where(wa > 0, sa, 0.0) ** 2 * wa + np.where(wb > 0, sb, 0.0) ** 2 * wb) / n
        f[i, k] = f[j, l] = np.where(n > 0, m, np.nan)
        se[i, k] = se[j, l] = np.where(n > 0, s, np.nan)
    return f, se


def repair_forces(contacts, forces: Forces, trusted) -> Forces:
    """The forces with every untrusted side of a shared contact replaced by its trusted
    partner's ``(f, alpha)`` (Newton's third law); trusted disks and walls keep their own.

    Args:
      contacts: (N, K) Contacts.
      forces: (N, K) per-disk fitted forces.
      trusted: (N,) bool.

    Returns:
      (N, K) :class:`~photojax.scene.Forces` (numpy).
    """
    f, al = np.array(forces.f, float), np.array(forces.alpha, float)
    i, k, j, l = shared_slots(contacts)
    if len(i):
        t = np.asarray(trusted, bool)
        for (p, q, r, s) in ((i, k, j, l), (j, l, i, k)):
            use = ~t[p] & t[r] & np.isfinite(f[r, s])
            f[p[use], q[use]], al[p[use], q[use]] = f[r[use], s[use]], al[r[use], s[use]]
    return Forces(f, al)
