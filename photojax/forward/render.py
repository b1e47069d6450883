"""Forward model: contact forces -> photoelastic image.

Layout: all disks share one template of integer pixel offsets (a disk of the largest
radius) around their rounded centres; pixels outside each disk are masked. All disks and all contacts are evaluated in one
vectorised call over (N, P, K); masked contacts and padded pixels contribute nothing. A
square per-disk crop (``layout="crop"``) is used where a local blur must be applied.
Compared with square crops the pixel list evaluates ``pi/4`` of the work for one size
class (``benchmarks/forward.py`` records the measurement).
"""
from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.forward.blur import gaussian_blur
from photojax.forward.optics import photoelastic_intensity
from photojax.scene import Contacts, Disks, Forces, Optics, validate_scene
from photojax.forward.stress import (ArcLoad, arc_geometry, arc_nodes, contact_geometry, residual_halo, stress_at,
                                      stress_elements)


class PixelSet(NamedTuple):
    """Per-disk pixel lists, padded to P.

    Attributes:
      rows, cols: (N, P) int32 image indices (``y = row``, ``x = col``).
      valid: (N, P) bool, inside the image and within ``radius + pad`` of the centre.
      side: crop side (int) for ``layout="crop"`` (rows/cols then form an (S, S) grid
        in row-major order), else 0.
    """

    rows: np.ndarray
    cols: np.ndarray
    valid: np.ndarray
    side: int = 0


def pixel_template(rmax: float, pad: float = 0.0, margin: int = 0) -> np.ndarray:
    """Integer offsets (P, 2) as (dx, dy) covering every pixel whose centre can lie within
    ``rmax + pad`` of a centre rounded to the nearest pixel (a disk of offsets of radius
    ``rmax + pad + 0.71``); with ``margin > 0`` the full square crop of half-side
    ``ceil(rmax + pad) + 1 + margin`` in row-major order."""
    half = int(math.ceil(rmax + max(pad, 0.0))) + 1 + margin
    off = np.arange(-half, half + 1)
    dy, dx = np.meshgrid(off, off, indexing="ij")
    t = np.stack([dx.ravel(), dy.ravel()], -1)
    if margin > 0:
        return t
    keep = (t**2).sum(1) <= (rmax + max(pad, 0.0) + 0.7072) ** 2
    return t[keep]


def crop_side(rmax: float, pad: float = 0.0, margin: int = 0) -> int:
    """Side (px) of the square crops of ``disk_pixels(..., layout="crop", margin=margin)``:
    ``pixel_template(rmax, pad, max(margin, 1))`` is that square."""
    return 2 * (int(math.ceil(rmax + max(pad, 0.0))) + 1 + max(margin, 1)) + 1


def disk_pixels(disks: Disks, shape: tuple[int, int], pad: float = 0.0, layout: str = "list",
                margin: int = 0, rmax: float | None = None) -> PixelSet:
    """Host-side pixel sets of every disk.

    All disks share one template of integer offsets around their rounded centres
    (:func:`pixel_template`), so building the sets is pure broadcasting.

    Args:
      disks: geometry (px).
      shape: image (H, W).
      pad: valid pixels have their centre within ``r + pad`` px (negative shrinks).
      layout: ``"list"`` (template disk, padded to the largest radius) or ``"crop"``
        (square, row-major, side ``S``; every in-image pixel of the crop is valid).
      margin: extra crop border (px) for ``layout="crop"`` (e.g. for blur).
      rmax: template radius (default: the largest radius); a subset of a frame's disks given
        the frame's gets exactly its rows of the frame's sets.
    """
    if layout not in ("list", "crop"):
        raise ValueError(f"layout must be 'list' or 'crop', got {layout!r}")
    c = np.asarray(disks.centers, float)
    r = np.asarray(disks.radii, float)
    H, W = shape
    if rmax is None:
        rmax = float(r.max()) if len(r) else 1.0
    elif len(r) and float(r.max()) > rmax:
        raise ValueError(f"rmax = {rmax} is below the largest radius {float(r.max())}")
    t = pixel_template(rmax, pad, max(margin, 1) if layout == "crop" else 0)
    ci = np.rint(c).astype(np.int64)
    cols = ci[:, None, 0] + t[None, :, 0]
    rows = ci[:, None, 1] + t[None, :, 1]
    inimg = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
    if layout == "crop":
        S = crop_side(rmax, pad, margin)
        assert t.shape[0] == S * S
        return PixelSet(rows.astype(np.int32), cols.astype(np.int32), inimg, S)
    d2 = (cols - c[:, None, 0]) ** 2 + (rows - c[:, None, 1]) ** 2
    valid = inimg & (d2 <= (r[:, None] + pad) ** 2)
    return PixelSet(rows.astype(np.int32), cols.astype(np.int32), valid, 0)


def relative_points(disks: Disks, pix: PixelSet, dtype=None):
    """(N, P, 2) pixel-centre coordinates relative to each disk centre, px, (x, y)."""
    c = jnp.asarray(disks.centers, dtype)
    return jnp.stack([jnp.asarray(pix.cols, c.dtype) - c[:, None, 0],
                      jnp.asarray(pix.rows, c.dtype) - c[:, None, 1]], -1)


def exclusion_mask(points, radius_px, beta, mask, exclusion_px):
    """(P,) bool: True where a point lies within ``exclusion_px`` of an active contact."""
    pts = jnp.asarray(points)
    pk = radius_px * jnp.stack([jnp.cos(beta), jnp.sin(beta)], -1)
    return _near_contacts(pts[..., 0], pts[..., 1], pk, mask, exclusion_px)


def _near_contacts(x, y, pk, mask, exclusion_px):
    """Broadcast shape of x, y: within ``exclusion_px`` of an active contact point pk (K, 2)."""
    near = jnp.zeros(jnp.broadcast_shapes(jnp.shape(x), jnp.shape(y)), bool)
    for k in range(pk.shape[0]):
        near = near | (((x - pk[k, 0]) ** 2 + (y - pk[k, 1]) ** 2 < exclusion_px ** 2) & mask[k])
    return near


def _subsample_offsets(s: int):
    o = (np.arange(s) + 0.5) / s - 0.5
    ox, oy = np.meshgrid(o, o)
    return np.stack([ox.ravel(), oy.ravel()], -1)  # (s*s, 2)


class _Light(NamedTuple):
    """Static light settings of the pixel model: fringe value (N/m), polariscope, s x s
    sub-pixel samples, the contact exclusion radius (px) and whether the geometry rows are
    arc elements (:func:`photojax.forward.stress.stress_elements` then sums them)."""

    f_sigma: object
    polariscope: str
    supersample: int
    exclusion_px: float
    elements: bool = False


def _intensity_xy(x, y, disk, light: _Light, clip_rim=True, halo=None):
    """Intensity at points ``(x, y)`` (px from the centre; any broadcastable arrays) of one
    disk ``disk = (radius_px, geo, mask, I0, bg)`` with contact geometry ``geo`` (K, 5)
    (:func:`photojax.forward.stress.contact_geometry`); samples with ``|x| >= R`` get ``bg``
    (``clip_rim=False``: the caller masks them). ``halo``: optional ``(K, p)`` of the disk's
    residual-stress halo (:func:`photojax.forward.stress.residual_halo`), added to the load
    stress."""
    radius_px, geo, mask, I0, bg = disk
    f_sigma, polariscope, supersample, exclusion_px = light[:4]
    stress_fn = stress_elements if light.elements else stress_at
    acc = 0.0
    offs = _subsample_offsets(supersample) if supersample > 1 else np.zeros((1, 2))
    for ox, oy in offs:  # static s x s sub-pixel grid, averaged
        # numpy float64 scalars would promote float32 inputs: cast to the input dtype
        xs, ys = (x + jnp.asarray(ox, jnp.result_type(x)), y + jnp.asarray(oy, jnp.result_type(y))) \
            if supersample > 1 else (x, y)
        sxx, syy, sxy = stress_fn(xs, ys, geo, radius_px)
        if halo is not None:
            hxx, hyy, hxy = residual_halo(jnp.stack(jnp.broadcast_arrays(xs, ys), -1), radius_px, *halo)
            sxx, syy, sxy = sxx + hxx, syy + hyy, sxy + hxy
        I = photoelastic_intensity(sxx, syy, sxy, f_sigma, I0, bg, polariscope)
        acc = acc + (jnp.where(xs * xs + ys * ys < radius_px ** 2, I, bg) if clip_rim else I)
    I = acc / len(offs) if supersample > 1 else acc
    if exclusion_px > 0:
        I = jnp.where(_near_contacts(x, y, geo[:, :2], mask, exclusion_px), bg, I)
    return I


def disk_intensity(points, radius_px, f, alpha, beta, mask, optics: Optics, supersample: int = 1,
                   exclusion_px: float = 0.0):
    """Intensity of one disk at points (P, 2) px relative to its centre.

    Points outside the disk (``|x| >= R``) get ``background``; with ``supersample = s`` each
    point is the mean over an s x s grid of sub-pixel samples (anti-aliasing). Points
    within ``exclusion_px`` of a contact are set to ``background`` (the point-load model
    is invalid there). Brightness and background: ``optics.I0`` / ``optics.background``.

    Returns:
      (P,) intensity, image units.
    """
    pts = jnp.asarray(points)
    geo = contact_geometry(radius_px, f, alpha, beta, mask, optics.m_per_px)
    light = _Light(optics.f_sigma, optics.polariscope, int(supersample), float(exclusion_px))
    return _intensity_xy(pts[:, 0], pts[:, 1], (radius_px, geo, mask, optics.I0, optics.background), light)


class _RenderData(NamedTuple):
    """The traced inputs of :func:`_render_jit`, disks grouped by contact count: centres
    (N, 2), radii (N,), f, alpha, beta, mask (N, K), f_sigma, m_per_px, per-disk I0 and
    background (N,), the background outside disks, the group boundaries, the contacts'
    arc half-lengths (N, K) px (unused for point loads) and the halo's ``K`` (N/m) and ``p``
    (N,) (unused without a halo)."""

    centers: object
    radii: object
    f: object
    alpha: object
    beta: object
    mask: object
    f_sigma: object
    m_per_px: object
    I0: object
    bg: object
    bg_out: object
    bounds: object
    half_width: object = None
    halo_K: object = None
    halo_p: object = None


class _RenderSpec(NamedTuple):
    """The static inputs of :func:`_render_jit` (one compiled kernel per value)."""

    shape: tuple
    half: int
    polariscope: str
    supersample: int
    exclusion_px: float
    pad: float
    groups: tuple
    arc: tuple | None = None  # (profile, nodes) of finite-width contacts; None: point loads
    halo: bool = False  # residual-stress halos (halo_K, halo_p)


@partial(jax.jit, static_argnames=("spec",))
def _render_jit(data: _RenderData, *, spec: _RenderSpec):
    """Evaluate each disk on its (S, S) crop, S = 2 half + 1, and paste it into the image
    (``dynamic_update_slice``), in one loop over the disks of each contact count.

    Disks are sorted by their number of active contacts, active contacts first
    (:func:`_group_by_contacts`); ``groups`` (static) lists the counts present and ``bounds``
    (traced, (len(groups) + 1,)) where each group starts, so a disk with k contacts costs k
    contact evaluations whatever the padded K, and new frames with the same set of counts
    reuse the compiled kernel. Measured on the 1200-disk frame (``benchmarks/forward.py``):
    per-contact constants computed once before the loops and the crop evaluated as a
    column x row broadcast run 2.2x faster than per-disk point lists; a loop is 3x faster
    than one big vmap followed by pasting (the per-disk working set stays in cache) and
    ~100x faster than a scatter (XLA's CPU scatter costs ~150 ns per element)."""
    centers, radii, f, alpha, beta, mask, f_sigma, m_per_px, I0, bg, bg_out, bounds, half_width, hK, hp = data
    shape, half, polariscope, supersample, exclusion_px, pad, groups, arc, halo = spec
    H, W = shape
    S = 2 * half + 1
    light = _Light(f_sigma, polariscope, supersample, exclusion_px, arc is not None)
    ci = jnp.round(centers).astype(jnp.int32)
    if arc is None:
        geo, nq, emask = contact_geometry(radii, f, alpha, beta, mask, m_per_px), 1, mask  # (N, K, 5)
    else:  # n elements per contact, contact-major (N, K n, 5); each element masked as its contact
        nq = arc[1]
        geo = arc_geometry(radii, f, alpha, beta, mask, m_per_px, half_width, arc_nodes(arc[1], arc[0]))
        emask = jnp.repeat(mask, nq, axis=-1)
    idx = jnp.arange(S, dtype=jnp.int32)
    # Crops start at the rounded centre - half, clamped into the image: every in-image pixel
    # of a disk lies in its clamped crop, so no padded copy of the image is needed (filling
    # and slicing one costs as much as a fifth of the whole render). Images smaller than a
    # crop are padded by S on every side instead.
    P = S if (H < S or W < S) else 0
    r0 = jnp.clip(ci[:, 1] - half + P, 0, H + 2 * P - S)
    c0 = jnp.clip(ci[:, 0] - half + P, 0, W + 2 * P - S)
    dx = (c0[:, None] - P + idx).astype(centers.dtype) - centers[:, 0:1]  # (N, S) column offsets
    dy = (r0[:, None] - P + idx).astype(centers.dtype) - centers[:, 1:2]  # (N, S) row offsets
    single = supersample == 1

    def paste(k, i, im):
        x, y = dx[i][None, :], dy[i][:, None]
        # one sample per pixel: pixels with |x| >= R keep the background (one test, here)
        vals = _intensity_xy(x, y, (radii[i], geo[i, :k * nq], emask[i, :k * nq], I0[i], bg[i]), light,
                             clip_rim=not single, halo=(hK[i], hp[i]) if halo else None)
        d2 = x * x + y * y
        inside = d2 < radii[i] ** 2 if single else d2 <= (radii[i] + pad) ** 2
        old = jax.lax.dynamic_slice(im, (r0[i], c0[i]), (S, S))
        return jax.lax.dynamic_update_slice(im, jnp.where(inside, vals, old), (r0[i], c0[i]))

    img = jnp.full((H + 2 * P, W + 2 * P), bg_out, centers.dtype)
    for g, k in enumerate(groups):
        img = jax.lax.fori_loop(bounds[g], bounds[g + 1], partial(paste, k), img)
    return img[P:P + H, P:P + W] if P else img


def _group_by_contacts(mask):
    """Host-side: disk order sorted by active-contact count (stable), the per-disk contact
    order with active contacts first, the counts present and the group boundaries."""
    mask = np.asarray(mask, bool)
    counts = mask.sum(1)
    order = np.argsort(counts, kind="stable")
    slots = np.argsort(~mask[order], axis=1, kind="stable")
    groups, starts = np.unique(counts[order], return_index=True)
    bounds = np.append(starts, len(order)).astype(np.int32)
    return order, slots, tuple(int(k) for k in groups), bounds


# one compiled kernel per image shape (op by op, the blur's pad, reshapes and two
# convolutions each compiled, and looked up in the persistent cache, separately)
_blur_jit = jax.jit(gaussian_blur, static_argnames=("sigma_px", "radius_px"))


class _Options(NamedTuple):
    """The keyword options of :func:`render` (see there) and the contacts' width (an
    :class:`~photojax.forward.stress.ArcLoad`, None for point loads)."""

    I0: object = None
    background: object = None
    supersample: int = 1
    exclusion_px: float = 0.0
    dtype: object = None
    width: ArcLoad | None = None
    halo: tuple | None = None


def _render_inputs(shape, scene, o: _Options, dtype):
    """Host-side arguments of :func:`_render_jit` (disks grouped by contact count)."""
    disks, contacts, forces, optics = scene
    I0, background, supersample = o.I0, o.background, o.supersample
    n = int(np.asarray(disks.radii).shape[0])
    pad = 0.75 if supersample > 1 else 0.0
    half = int(math.ceil(float(np.max(disks.radii)) + pad)) + 1
    order, slots, groups, bounds = _group_by_contacts(contacts.mask)
    dt = np.dtype(dtype)  # numpy inputs go to the compiled kernel without extra dispatches
    per_contact = lambda x: np.take_along_axis(np.asarray(x)[order], slots, 1).astype(dt)
    per_disk = lambda x: np.broadcast_to(np.asarray(x, float), (n,))[order].astype(dt)
    hw, arc = None, None
    if o.width is not None:
        hw = per_contact(np.broadcast_to(np.asarray(o.width.half_width, float), np.shape(contacts.mask)))
        arc = (o.width.profile, int(o.width.nodes))
        arc_nodes(arc[1], arc[0])  # checks the profile and the node count
    data = _RenderData(np.asarray(disks.centers)[order].astype(dt), per_disk(disks.radii), per_contact(forces.f),
                       per_contact(forces.alpha), per_contact(contacts.beta),
                       np.take_along_axis(np.asarray(contacts.mask, bool)[order], slots, 1),
                       np.asarray(optics.f_sigma, dt), np.asarray(optics.m_per_px, dt),
                       per_disk(optics.I0 if I0 is None else I0), per_disk(optics.background if background is None else background),
                       np.asarray(optics.background, dt), bounds, hw,
                       *((per_disk(o.halo[0]), per_disk(o.halo[1])) if o.halo is not None else (None, None)))
    spec = _RenderSpec(tuple(shape), half, optics.polariscope, int(supersample), float(o.exclusion_px), pad, groups,
                       arc, o.halo is not None)
    return data, spec


def render(shape, disks: Disks, contacts: Contacts, forces: Forces, optics: Optics, *, I0=None,
           background=None, supersample: int = 1, exclusion_px: float = 0.0,
           dtype=None, halo=None):
    """Render a full photoelastic image.

    Args:
      shape: (H, W) px.
      disks, contacts, forces, optics: the scene (see :mod:`photojax.scene`).
      I0, background: optional per-disk (N,) brightness and background inside each disk;
        default ``optics.I0`` / ``optics.background``. Outside disks the image is
        ``optics.background``.
      supersample: s x s sub-pixel samples per pixel (anti-aliasing of fine fringes).
      exclusion_px: pixels within this distance of a contact are set to the background.
      dtype: computation dtype (default: JAX's default float).
      halo: optional ``(K, p)``, each a scalar or (N,): every disk's residual-stress halo
        (:func:`photojax.forward.stress.residual_halo`; ``K`` N/m, ``p`` > 0), added to the
        load stress as a tensor.

    Returns:
      (H, W) image; optionally blurred by ``optics.blur_sigma_px`` (applied to the whole
      image, background included, as a camera's point-spread function does).
    """
    return _render(shape, (disks, contacts, forces, optics),
                   _Options(I0, background, supersample, exclusion_px, dtype, halo=_check_halo(halo)))


def _check_halo(halo):
    """``halo`` as ``(K, p)`` float arrays, or None (``ValueError`` naming the bad value)."""
    if halo is None:
        return None
    if len(halo) != 2:
        raise ValueError("halo must be (K, p): the halo's stress scale (N/m) and exponent, scalars or (N,)")
    K, p = (np.asarray(v, float) for v in halo)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(p)) and np.all(p > 0)):
        raise ValueError("halo (K, p) must be finite with p > 0")
    return K, p


def render_width(shape, disks: Disks, contacts: Contacts, forces: Forces, optics: Optics, width: ArcLoad,
                 **options):
    """:func:`render` with every contact's load spread over a rim arc
    (:func:`photojax.forward.stress.arc_geometry`).

    Args:
      shape, disks, contacts, forces, optics: as in :func:`render`.
      width: :class:`~photojax.forward.stress.ArcLoad`: arc half-length (px; scalar, (K,) or
        (N, K)), pressure profile and quadrature nodes. ``half_width = 0`` renders the point
        loads (to rounding).
      options: :func:`render`'s keywords (``I0``, ``background``, ``supersample``,
        ``exclusion_px``, ``dtype``, ``halo``).

    Returns:
      (H, W) image, as :func:`render`. Each contact costs ``width.nodes`` point loads.
    """
    if not isinstance(width, ArcLoad):
        raise TypeError(f"width must be an ArcLoad, got {type(width).__name__}")
    hw = np.asarray(width.half_width, float)
    if not np.all(np.isfinite(hw)) or np.any(hw < 0):
        raise ValueError("ArcLoad.half_width must be finite and >= 0 px")
    options["halo"] = _check_halo(options.get("halo"))
    return _render(shape, (disks, contacts, forces, optics), _Options(**options, width=width))


def _render(shape, scene, o: _Options):
    """:func:`render` / :func:`render_width` on ``scene = (disks, contacts, forces, optics)``."""
    disks, contacts, forces, optics = scene
    validate_scene(disks, contacts, forces, optics)
    H, W = int(shape[0]), int(shape[1])
    if H <= 0 or W <= 0:
        raise ValueError(f"image shape must be positive, got {shape}")
    dtype = o.dtype or jax.dtypes.canonicalize_dtype(np.float64)  # JAX's default float
    n = int(np.asarray(disks.radii).shape[0])
    if n == 0:
        return gaussian_blur(jnp.full((H, W), optics.background, dtype), float(optics.blur_sigma_px))
    data, spec = _render_inputs((H, W), scene, o, dtype)
    img = _render_jit(data, spec=spec)
    blur = float(optics.blur_sigma_px)
    return _blur_jit(img, sigma_px=blur) if blur > 0 else img
