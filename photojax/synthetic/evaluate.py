"""Compare a pipeline result with the ground truth of a synthetic photograph."""
from __future__ import annotations

import numpy as np


def contact_key(i, j, beta):
    """Key of a contact seen from disk ``i``: ``(i, j)`` for a disk-disk contact, ``(i, -1, side)``
    for a wall, ``side`` = the nearest quarter turn of ``beta`` (0 right, 1 bottom, 2 left, 3 top)."""
    return (i, j) if j >= 0 else (i, -1, int(np.round(beta / (np.pi / 2))) % 4)


def truth_contacts(frame) -> dict:
    """``{contact_key: (fn, ft)}`` (N) of a :class:`PackingFrame`'s true contacts, per disk side."""
    beta = np.asarray(frame.contacts.beta)
    part = np.asarray(frame.contacts.partner)
    f = np.asarray(frame.forces.f)
    al = np.asarray(frame.forces.alpha)
    return {contact_key(i, part[i, k], beta[i, k]): (f[i, k] * np.cos(al[i, k]), f[i, k] * np.sin(al[i, k]))
            for i, k in zip(*np.nonzero(np.asarray(frame.contacts.mask)))}


def match_frame(frame, disks_df, contacts_df) -> dict:
    """Compare a pipeline result with a :class:`PackingFrame`'s truth.

    Args:
      frame: the truth.
      disks_df, contacts_df: :class:`photojax.pipeline.frame.FrameResult` tables (``x, y, r`` and
        ``id1, id2, beta, fn, ft``).

    Returns:
      dict with ``k`` (truth index of each detected disk), ``centre_err`` and ``radius_err``
      (px, per detected disk), ``precision`` and ``recall`` of the contacts (per disk side),
      and ``force_err`` (``|F_found - F_true| / |F_true|`` of each matched contact). With a
      ``counted`` column (the pipeline keeps touching contacts whose force is consistent with
      zero), the precision is that of the contacts it counts, the recall that of every row.
    """
    from scipy.spatial import cKDTree

    c = np.asarray(frame.disks.centers, float)
    r = np.asarray(frame.disks.radii, float)
    d, k = cKDTree(c).query(disks_df[["x", "y"]].to_numpy())
    tr = truth_contacts(frame)
    found = {contact_key(k[row.id1], k[row.id2] if row.id2 >= 0 else -1, row.beta): (row.fn, row.ft)
             for row in contacts_df.itertuples()}
    claimed = set(found) if "counted" not in contacts_df else {
        contact_key(k[row.id1], k[row.id2] if row.id2 >= 0 else -1, row.beta)
        for row in contacts_df[contacts_df.counted].itertuples()}
    tp = set(found) & set(tr)
    err = np.array([np.hypot(found[q][0] - tr[q][0], found[q][1] - tr[q][1]) / np.hypot(*tr[q]) for q in tp])
    return {"k": k, "centre_err": d, "radius_err": np.abs(disks_df.r.to_numpy() - r[k]),
            "precision": len(claimed & set(tr)) / max(len(claimed), 1), "recall": len(tp) / max(len(tr), 1),
            "force_err": err}
