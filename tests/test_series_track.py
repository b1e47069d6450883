"""Tracking: disks linked through frames (trackpy), contacts named by tracks, contact events;
the links checked against PeGS2's tracked positions on real images."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings, strategies as st

pytest.importorskip("trackpy")

from photojax.series import contact_events, link_disks, track_contacts  # noqa: E402



def _movie(n_frames, truth_xy, present, rng, r=10.0):
    """Per-frame detections of true disks: shuffled rows, fresh detector ids per frame.
    Returns (table, true id per row)."""
    rows = []
    for f in range(n_frames):
        idx = np.flatnonzero(present[f])
        idx = idx[rng.permutation(len(idx))]
        for det_id, k in enumerate(idx):
            rows.append((f + 1, det_id, *truth_xy[f, k], r, k))
    df = pd.DataFrame(rows, columns=["frame", "id", "x", "y", "r", "truth"])
    return df.sample(frac=1.0, random_state=int(rng.integers(1 << 30))).reset_index(drop=True)


def _same_partition(a, b):
    """Labels a and b split the rows the same way (a bijection between labels)."""
    pairs = pd.DataFrame({"a": a, "b": b}).drop_duplicates()
    return pairs["a"].is_unique and pairs["b"].is_unique


def _lattice(n_side, spacing):
    g = np.arange(n_side) * spacing + 30.0
    return np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)


def test_moving_disks_entering_and_leaving():
    rng = np.random.default_rng(1)
    n_frames, base = 6, _lattice(4, 30.0)  # r = 10, centres 30 px apart
    drift = np.array([2.0, -1.0])
    xy = np.stack([base + f * drift + rng.normal(0, 0.8, base.shape) for f in range(n_frames)])
    present = np.ones((n_frames, len(base)), bool)
    present[:3, 5] = False  # enters at frame 4
    present[4:, 9] = False  # leaves after frame 4
    df = _movie(n_frames, xy, present, rng)
    out = link_disks(df)
    assert list(out.columns) == list(df.columns) + ["track"] and out["track"].dtype.kind == "i"
    pd.testing.assert_frame_equal(out.drop(columns="track"), df)
    assert _same_partition(out["truth"], out["track"])
    assert sorted(out["track"].unique()) == list(range(len(base)))
    first = out.sort_values("frame").drop_duplicates("track").set_index("track")["frame"]
    assert first.is_monotonic_increasing  # ids by first appearance
    assert first[out.loc[out.truth == 5, "track"].iloc[0]] == 4


def test_memory_keeps_a_missed_disk():
    rng = np.random.default_rng(2)
    base = _lattice(3, 30.0)
    xy = np.stack([base + rng.normal(0, 0.5, base.shape) for _ in range(5)])
    present = np.ones((5, len(base)), bool)
    present[2, 4] = False  # missed once
    df = _movie(5, xy, present, rng)
    assert _same_partition(df["truth"], link_disks(df, memory=1)["track"])
    assert link_disks(df)["track"].nunique() == len(base) + 1  # without memory it comes back as a new track


def test_link_disks_bad_input():
    df = pd.DataFrame({"frame": [1, 1], "id": [0, 0], "x": [1.0, 5.0], "y": [1.0, 1.0], "r": [2.0, 2.0]})
    with pytest.raises(ValueError, match="twice in frame 1"):
        link_disks(df)
    with pytest.raises(ValueError, match="lacks the column"):
        link_disks(df.drop(columns="r"))
    with pytest.raises(ValueError, match="row 1"):
        link_disks(df.assign(id=[0, 1], x=[1.0, np.nan]))
    with pytest.raises(ValueError, match="search_range"):
        link_disks(df.assign(id=[0, 1]), search_range=0.0)
    with pytest.raises(ValueError, match="LinkSettings"):
        link_disks(df.assign(id=[0, 1]), settings={"gate": 1.0})
    assert link_disks(df.iloc[:0])["track"].size == 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), n_side=st.integers(1, 4), n_frames=st.integers(2, 5),
       step=st.floats(0.0, 4.0), drop=st.floats(0.0, 0.3))
def test_link_recovers_truth_whatever_the_row_order(seed, n_side, n_frames, step, drop):
    """Displacements below the search range (5 px) recover the true tracks; the track of each
    detection does not depend on the order of the rows."""
    rng = np.random.default_rng(seed)
    base = _lattice(n_side, 30.0)
    angle = rng.uniform(0, 2 * np.pi, (n_frames, len(base)))
    moves = step * np.stack([np.cos(angle), np.sin(angle)], -1)
    xy = base + np.cumsum(moves, 0)
    # each disk is in view for one run of frames (enters, leaves)
    start = rng.integers(0, n_frames, len(base))
    stop = np.maximum(start + 1, np.where(rng.random(len(base)) < drop, rng.integers(0, n_frames + 1, len(base)),
                                          n_frames))
    present = (np.arange(n_frames)[:, None] >= start) & (np.arange(n_frames)[:, None] < stop)
    df = _movie(n_frames, xy, present, rng)
    out = link_disks(df)
    assert _same_partition(out["truth"], out["track"])
    shuffled = link_disks(df.sample(frac=1.0, random_state=seed % 1000))
    key = ["frame", "truth"]
    pd.testing.assert_series_equal(out.set_index(key)["track"].sort_index(), shuffled.set_index(key)["track"].sort_index())


def _contacts_from_truth(df, truth_pairs):
    """Contacts table (both directions for disk pairs) from true pairs present per frame."""
    det = df.set_index(["frame", "truth"])["id"]
    rows = []
    for f, a, b in truth_pairs:
        if b < 0:
            rows.append((f, det[(f, a)], -1))
        else:
            rows += [(f, det[(f, a)], det[(f, b)]), (f, det[(f, b)], det[(f, a)])]
    return pd.DataFrame(rows, columns=["frame", "id1", "id2"]).assign(fn=1.0)


def test_contacts_follow_tracks_not_ids():
    """No musical chairs: the detector's ids are permuted every frame, the contact's pair of
    tracks stays the same and no spurious events appear."""
    rng = np.random.default_rng(3)
    base = _lattice(3, 30.0)
    xy = np.stack([base + rng.normal(0, 0.5, base.shape) for _ in range(4)])
    df = link_disks(_movie(4, xy, np.ones((4, len(base)), bool), rng))
    truth = [(f, 0, 1) for f in (1, 2, 3, 4)] + [(f, 4, 5) for f in (2, 3)] + [(f, 2, -1) for f in (1, 2, 4)]
    ct = track_contacts(_contacts_from_truth(df, truth), df)
    tr = df.drop_duplicates("truth").set_index("truth")["track"]
    assert ct["fn"].eq(1.0).all() and ct["track1"].dtype.kind == "i"
    for f, a, b in truth:  # every contact row carries its true disks' tracks
        rows = ct[ct.frame == f]
        want = {tr[a], tr[b]} if b >= 0 else {tr[a], -1}
        assert any({t1, t2} == want for t1, t2 in zip(rows.track1, rows.track2))
    ev = contact_events(ct)
    s45, w2 = sorted((tr[4], tr[5])), tr[2]
    expected = pd.DataFrame([(s45[0], s45[1], 2, "open"), (w2, -1, 3, "close"), (s45[0], s45[1], 4, "close"),
                             (w2, -1, 4, "open")], columns=["track1", "track2", "frame", "event"])
    expected = expected.sort_values(["frame", "track1", "track2", "event"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(ev, expected, check_dtype=False)
    # reordering the contacts rows changes nothing
    pd.testing.assert_frame_equal(contact_events(ct.sample(frac=1.0, random_state=0)), ev)


@settings(max_examples=30, deadline=None)
@given(present=st.lists(st.lists(st.booleans(), min_size=4, max_size=4), min_size=1, max_size=6))
def test_contact_events_replay_presence(present):
    """Events replayed from the first frame's contacts give back each frame's contacts;
    each unordered pair counts once although both directions are listed."""
    pairs = [(0, 1), (1, 2), (0, 3), (2, -1)]
    rows = []
    for f, row in enumerate(present, start=1):
        for (a, b), on in zip(pairs, row):
            if on:
                rows += [(f, a, b)] + ([(f, b, a)] if b >= 0 else [])
    ct = pd.DataFrame(rows, columns=["frame", "track1", "track2"], dtype=int)
    frames = list(range(1, len(present) + 1))
    ev = contact_events(ct, frames=frames)
    state = {p for p, on in zip(pairs, present[0]) if on}
    for f in frames[1:]:
        for t1, t2, e in ev.loc[ev.frame == f, ["track1", "track2", "event"]].itertuples(index=False):
            assert ((t1, t2) in state) == (e == "close")
            state ^= {(t1, t2)}
        assert state == {p for p, on in zip(pairs, present[f - 1]) if on}


def test_track_contacts_unknown_disk():
    disks = pd.DataFrame({"frame": [1, 1], "id": [0, 1], "track": [0, 1]})
    with pytest.raises(ValueError, match="disk id 5 in frame 1"):
        track_contacts(pd.DataFrame({"frame": [1], "id1": [0], "id2": [5]}), disks)


# ----------------------------------------------------------------------------- real images

def _detect_frames(paths):
    """Disks of each image, detected exactly as solve_image detects them (default Config)."""
    from photojax.pipeline.config import Config
    from photojax.pipeline.frame import _detect, _load

    cfg, rows = Config(), []
    for frame, path in paths:
        ddf, _, _ = _detect(_load(path, cfg, None), cfg, None)
        rows.append(pd.DataFrame({"frame": frame, "id": np.arange(len(ddf)), "x": ddf.x, "y": ddf.y, "r": ddf.r}))
    return pd.concat(rows, ignore_index=True)


def _match_reference(ours, ref):
    """Each detection's reference row (nearest reference centre of its frame within r/2,
    one to one): ``ours`` with a ``ref`` column (the reference table's row label)."""
    from scipy.spatial import cKDTree

    out = []
    for f, g in ours.groupby("frame"):
        rf = ref[ref.frame == f]
        d, j = cKDTree(rf[["x", "y"]].to_numpy()).query(g[["x", "y"]].to_numpy())
        assert (d < 0.5 * g["r"].to_numpy()).all(), f"frame {f}: a detection has no reference disk within r/2"
        assert len(set(j)) == len(g) == len(rf), f"frame {f}: detections and reference disks not one to one"
        out.append(g.assign(ref=rf.index.to_numpy()[j]))
    return pd.concat(out)


def _assignment_tracks(ref):
    """Track labels of a reference table whose ids are per-frame: successive frames'
    centres paired by the optimal one-to-one assignment (scipy), a method independent of
    trackpy's linking."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    frames = sorted(ref.frame.unique())
    label = pd.Series(-1, index=ref.index)
    first = ref[ref.frame == frames[0]]
    label[first.index] = np.arange(len(first))
    for a, b in zip(frames, frames[1:]):
        pa, pb = ref[ref.frame == a], ref[ref.frame == b]
        i, j = linear_sum_assignment(cdist(pa[["x", "y"]], pb[["x", "y"]]))
        assert (cdist(pa[["x", "y"]], pb[["x", "y"]])[i, j] < 0.5 * pa["r"].to_numpy()[i]).all()
        label[pb.index[j]] = label[pa.index[i]].to_numpy()
    return label


@pytest.mark.real
@pytest.mark.parametrize("case", ["step09", "step06"])
def test_links_match_pegs2_on_real_frames(case, real_data):
    """Our detections linked by link_disks give the same links as PeGS2's tracked
    positions: each PeGS2 track is exactly one of ours and vice versa, over all frames."""
    from photojax.image.pegs import read_centers

    if case == "step09":
        paths = [(k, real_data / f"step09/Step09-000{k}.tif") for k in (1, 2, 3, 4)]
        table = real_data / "step09/particle_positions.txt"
    else:  # centers_tracked.txt numbers the three frames 1..3
        paths = [(k, real_data / f"step06/Step06-00{10 + k}.jpg") for k in (1, 2, 3)]
        table = real_data / "step06/centers_tracked.txt"
    if not table.exists() or not all(p.exists() for _, p in paths):
        pytest.skip(f"real data {table.parent} absent")
    ref = read_centers(table)
    # Step09's ids are PeGS2 track ids; Step06's file numbers each frame's disks afresh
    ref_track = ref["id"] if case == "step09" else _assignment_tracks(ref)
    linked = link_disks(_detect_frames(paths))
    m = _match_reference(linked, ref)
    assert len(m) == len(ref)  # every reference disk of every frame detected
    m["ref_track"] = ref_track.loc[m["ref"]].to_numpy()
    assert _same_partition(m["track"], m["ref_track"])
    assert m["track"].nunique() == ref_track.nunique() == 29


# ----------------------------------------------------------------------------- second pass

def _triangular(n_side, spacing):
    """Centres of a triangular lattice (neighbours ``spacing`` apart)."""
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side))
    return np.stack([30.0 + spacing * (i + 0.5 * (j % 2)), 30.0 + spacing * np.sqrt(0.75) * j], -1).reshape(-1, 2)


def test_second_pass_links_a_collective_rearrangement():
    """A shear band: between frames 2 and 3 the upper rows slide sideways by up to 1.4 radii
    (a third of the disks by more than one radius), the lower rows barely move. trackpy's
    pass alone breaks those tracks; the second pass, predicting each broken track from its
    linked neighbours, links all of them and no wrong one."""
    from photojax.series.linking import LinkSettings

    rng = np.random.default_rng(4)
    r, base = 10.0, _triangular(9, 21.0)  # neighbours 2.1 radii apart
    y = (base[:, 1] - base[:, 1].min()) / np.ptp(base[:, 1])
    slide = 14.0 * np.clip((y - 0.3) / 0.4, 0.0, 1.0)  # px: 0 below 30 % of the height, 1.4 r above 70 %
    xy = np.stack([base, base + rng.normal(0, 0.3, base.shape),
                   base + np.c_[slide, 0.3 * slide] + rng.normal(0, 0.3, base.shape),
                   base + np.c_[slide, 0.3 * slide] + rng.normal(0, 0.3, base.shape)])
    assert (np.hypot(*(xy[2] - xy[1]).T) > r).mean() > 0.3
    df = _movie(4, xy, np.ones((4, len(base)), bool), rng, r=r)
    broken = link_disks(df, settings=LinkSettings(relink=False))
    assert not _same_partition(broken["truth"], broken["track"])  # the first pass alone splits tracks
    out = link_disks(df)
    assert _same_partition(out["truth"], out["track"]) and out["track"].nunique() == len(base)


def _lone_disk_moves(starts, r_new=10.0, drift=4.0):
    """A 4 x 4 lattice (r = 10, 30 px apart) drifting by ``drift`` px in x, and one more disk
    far from it that vanishes between frames 1 and 2 where new detections appear at
    ``starts`` (px, relative to where the drift takes it)."""
    base = _lattice(4, 30.0)
    lone, shift = np.array([300.0, 300.0]), np.array([drift, 0.0])
    rows = [(1, k, *p, 10.0) for k, p in enumerate(base)] + [(1, len(base), *lone, 10.0)]
    rows += [(2, k, *(p + shift), 10.0) for k, p in enumerate(base)]
    rows += [(2, len(base) + n, *(lone + shift + s), r_new) for n, s in enumerate(starts)]
    return pd.DataFrame(rows, columns=["frame", "id", "x", "y", "r"]), len(base)


def test_second_pass_refuses_ambiguous_and_resized_links():
    """A track end 0.9 r from its predicted place (the frame's drift: no linked neighbour
    nearby) is linked when it has one candidate of its size while the disks around move; it
    stays an end with two equally likely successors, with a candidate of another size, with
    one beyond the widest gate, or when nothing else moves (the gate stays at half a radius)."""
    df, n = _lone_disk_moves([(9.0, 0.0)])
    assert link_disks(df)["track"].nunique() == n + 1  # linked
    df, n = _lone_disk_moves([(9.0, 5.0), (9.0, -5.0)])
    assert link_disks(df)["track"].nunique() == n + 3  # two successors as likely: neither
    df, n = _lone_disk_moves([(9.0, 0.0)], r_new=13.0)
    assert link_disks(df)["track"].nunique() == n + 2  # another size: not the same disk
    df, n = _lone_disk_moves([(14.0, 0.0)])
    assert link_disks(df)["track"].nunique() == n + 2  # beyond the widest gate (1.25 r)
    df, n = _lone_disk_moves([(9.0, 0.0)], drift=0.0)
    assert link_disks(df)["track"].nunique() == n + 2  # nothing moves: a 0.9 r jump is not trusted


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), jump=st.floats(0.3, 0.8))
def test_second_pass_makes_no_wrong_link_on_independent_jumps(seed, jump):
    """Disks of a dense packing jumping independently up to ``jump`` radii (no collective
    motion to predict from): links may be refused, but none joins two different disks.
    (Beyond about 0.9 radii such jumps can defeat the prediction: docs/series.md.)"""
    rng = np.random.default_rng(seed)
    r, base = 10.0, _triangular(6, 21.0)
    angle, size = rng.uniform(0, 2 * np.pi, len(base)), jump * r * np.sqrt(rng.random(len(base)))
    xy = np.stack([base, base + size[:, None] * np.c_[np.cos(angle), np.sin(angle)]])
    out = link_disks(_movie(2, xy, np.ones((2, len(base)), bool), rng, r=r))
    assert out.groupby("track")["truth"].nunique().max() == 1
