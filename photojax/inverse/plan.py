"""Checks and frame-level constants of a force fit, derived once from its inputs."""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from photojax.forward.render import crop_side
from photojax.forward.stress import fringe_force
from photojax.inverse.settings import SolveSettings
from photojax.scene import Contacts, Disks, Forces, Optics, validate_contacts, validate_disks, validate_optics

__all__ = ["FramePlan", "blur_plan", "frame_chunk", "check_against_image", "check_blur", "check_partners", "param_count", "plan_frame",
           "validate_image", "validate_inputs"]

#: near-field pixels per contact in the guess stage
N_NEAR = 96
#: contact classes merge while the chunk work grows by at most this fraction (chunks.contact_classes)
CLASS_MERGE_TOLERANCE = 0.1


class FramePlan(NamedTuple):
    """Everything about a frame's fit that follows from its inputs before any pixel work
    (host NumPy arrays; N disks, K contact slots).

    Attributes:
      settings: the :class:`SolveSettings`.
      n, K, shape: disks, contact slots, image (H, W).
      dtype, tol: computation dtype and LM tolerance.
      C, R, F1: (N, 2) centres, (N,) radii (px) and fringe forces (N).
      beta, kmask, partner: (N, K) contacts.
      pkx, pky: (N, K) contact points relative to the centres (px).
      excl: (N,) exclusion radius around contacts (px, blur included); rim: rim band (px).
      blur, dark: blur sigma (px) and polariscope.
      exact_blur, margin, side: blur modelled on square crops (their margin and side, px).
      rho_max: largest fringe density kept near contacts (fringes / px).
      I0_opt, bg_opt: (N,) start / fixed brightness and background.
      bs, grouped, s1: chunk size, chunks grouped by contact class, LM steps per round.
      kcls: (N,) contact slots of each disk's chunk class.
      lattice: checkerboard fit whose G^2 statistics use the fit's lattice too.
    """

    settings: SolveSettings
    n: int
    K: int
    shape: tuple
    dtype: object
    tol: float
    C: np.ndarray
    R: np.ndarray
    F1: np.ndarray
    beta: np.ndarray
    kmask: np.ndarray
    partner: np.ndarray
    pkx: np.ndarray
    pky: np.ndarray
    excl: np.ndarray
    rim: float
    blur: float
    dark: bool
    exact_blur: bool
    margin: int
    side: int
    rho_max: float
    I0_opt: np.ndarray
    bg_opt: np.ndarray
    bs: int
    grouped: bool
    s1: int
    kcls: np.ndarray
    lattice: bool

    def mdim(self, Kc: int) -> int:
        """Parameters M of a chunk with Kc contact slots."""
        return param_count(Kc, self.settings.balance)

    def chunk_class(self, pad) -> int:
        """Contact slots of the chunk of disks ``pad``."""
        return int(self.kcls[pad].max()) if self.grouped else self.K


def frame_chunk(n: int, batch_size: int) -> int:
    """The chunk size of a frame of ``n`` disks: the smallest of ``8 * (1, 2, 3, 4, 6, 8, ...)``
    (powers of two and 1.5 times them) that holds them, ``batch_size`` at most. Each size is a
    set of compiled kernels; against powers of two alone the padding of a small frame falls
    from up to 2x to at most 1.5x (a 24-disk frame: 24, not 32, and its fit 1.2-1.3x faster)."""
    sizes = [8 * m * 2 ** j for j in range(12) for m in (2, 3)]
    return int(min(batch_size, next(b for b in [8] + sizes if b >= n)))


def param_count(Kc: int, balance: str) -> int:
    """Force parameters of Kc contact slots: the balanced subspace's ``2 Kc - 3`` (at least
    1), or all ``2 Kc`` with balance by penalty."""
    return max(2 * Kc - 3, 1) if balance == "exact" else 2 * Kc


def validate_image(image) -> np.ndarray:
    """A real, finite, single-channel (H, W) array, at least 3 x 3 (``ValueError`` otherwise)."""
    a = np.asarray(image)
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"image must be a real numeric (H, W) array, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 2:
        raise ValueError(f"image must be a single-channel (H, W) array, got shape {a.shape}; "
                         "pass the photoelastic channel (e.g. green - 0.5 red)")
    if a.shape[0] < 3 or a.shape[1] < 3:
        raise ValueError(f"image is too small: {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("image contains non-finite values (NaN or inf); fix or mask them first")
    return a


def validate_inputs(image, disks: Disks, contacts: Contacts, optics: Optics, settings: SolveSettings,
                    init: Forces | None) -> np.ndarray:
    """Host-side checks of a fit's inputs before any work; returns the image array."""
    img = validate_image(image)
    validate_disks(disks)
    n = int(np.asarray(disks.radii).shape[0])
    validate_contacts(contacts, n)
    validate_optics(optics)
    check_against_image(img, disks, contacts, optics)
    if settings.newton3 and settings.newton3_solver == "dense" and settings.blur_model == "local" and \
            float(optics.blur_sigma_px) > 0:
        raise ValueError("newton3_solver='dense' models blur exactly: use blur_model='auto' or 'exact'")
    shape = np.asarray(contacts.beta).shape
    if init is not None:
        if np.asarray(init.f).shape != shape or np.asarray(init.alpha).shape != shape:
            raise ValueError(f"init forces must have shape {shape}")
        if not (np.all(np.isfinite(init.f)) and np.all(np.isfinite(init.alpha))):
            raise ValueError("init forces contain non-finite values")
    if settings.newton3:
        check_partners(np.asarray(contacts.partner), np.asarray(contacts.mask, bool), n)
    return img


def check_against_image(img, disks: Disks, contacts: Contacts, optics: Optics) -> None:
    """The checks that depend on the data: at least one contact slot, radii within the
    image's larger side, a blur below half the median radius (``ValueError`` naming the
    input and the fix)."""
    n = int(np.asarray(disks.radii).shape[0])
    K = int(np.asarray(contacts.beta).shape[1])
    if K == 0:
        raise ValueError(f"Contacts have no contact slots (shape ({n}, 0)): pad them to K >= 1 "
                         "(photojax.scene.pad_contacts; a disk without contacts has mask False everywhere)")
    if n == 0:
        return
    R = np.asarray(disks.radii, float)
    side = max(img.shape)
    if R.max() > side:
        i = int(np.argmax(R))
        raise ValueError(f"Disks.radii[{i}] = {R[i]:g} px exceeds the image's larger side ({side} px); "
                         "radii are in pixels of this image")
    check_blur(R, optics.blur_sigma_px)


def check_blur(radii, blur_sigma_px) -> None:
    """The blur must stay below half the median radius ``radii`` (px): a wider point-spread
    function washes out every fringe and leaves no pixel to fit (``ValueError`` naming
    ``optics.blur_sigma_px``)."""
    R = np.asarray(radii, float)
    if R.size == 0:
        return
    blur, half = float(blur_sigma_px), 0.5 * float(np.median(R))
    if blur >= half:
        raise ValueError(f"Optics.blur_sigma_px = {blur:g} px must be below half the median disk radius "
                         f"({half:g} px): the blur would wash out every fringe; set optics.blur_sigma_px "
                         "(the camera's point-spread sigma, usually 0-2 px)")


def check_partners(partner, kmask, n):
    """Every disk-disk contact must be listed on both sides with matching partners."""
    for i, k in zip(*np.nonzero(kmask & (partner >= 0))):
        j = int(partner[i, k])
        if j >= n or j == i:
            raise ValueError(f"Contacts.partner[{i}, {k}] = {j} is not a valid other disk index")
        if not np.any(kmask[j] & (partner[j] == i)):
            raise ValueError(f"disk {i} lists disk {j} as a partner but disk {j} does not list disk {i}; "
                             "list every disk-disk contact on both sides (newton3=True)")


def _dtype_tol(img, s: SolveSettings):
    """The computation dtype ('auto': the image's float dtype where JAX allows it) and tol."""
    jax_float = jax.dtypes.canonicalize_dtype(np.float64)  # JAX's default float (no array created)
    if s.dtype == "auto":
        dtype = img.dtype if img.dtype in (np.float32, np.float64) and (
            img.dtype == np.float32 or jax_float == jnp.float64) else jax_float
    else:
        dtype = s.dtype
    dtype = jnp.dtype(dtype)
    tol = (1e-8 if dtype == jnp.float64 else 1e-5) if s.tol == "auto" else float(s.tol)
    return dtype, tol


def blur_plan(R, s: SolveSettings, blur: float, n: int):
    """``(exact_blur, rim, margin, side, rho_max)`` of the blur model."""
    # the local model's bias grows with blur / radius (median |F| bias 0.24 % at sigma = R / 50,
    # 0.6 % at R / 25): "auto" takes it up to sigma = R / 40
    exact = blur > 0 and (s.blur_model == "exact" or (s.blur_model == "auto" and (
        s.newton3 or blur > float(np.median(R)) / 40.0)))
    # blur mixes the outside into the rim band: 2 sigma when modelled on crops, 3 sigma (0.1 %
    # leakage) for the local model, which does not model the rim
    rim = float(s.rim_px) + ((2.0 if exact else 3.0) * blur if blur > 0 else 0.0)
    margin = int(math.ceil(3 * blur)) if exact else 0
    # crops (exact blur): side of the square crop of disk_pixels(layout="crop"); lists: 0
    side = crop_side(float(R.max()) if n else 1.0, 0.0, margin) if exact else 0
    # the local blur model holds where the PSF halves the fringe contrast at most:
    # exp(-s^2 |grad phi|^2 / 2) >= 1/2  <=>  fringe density <= sqrt(2 ln 2) / (2 pi s)
    rho_max = float(s.max_fringe_density)
    if blur > 0 and not exact:
        rho_max = min(rho_max, math.sqrt(2.0 * math.log(2.0)) / (2.0 * math.pi * blur))
    return exact, rim, margin, side, rho_max


def _uses_lattice(R, excl, s: SolveSettings, n: int) -> bool:
    """Checkerboard fits (subsample 2): the G^2 and near-field statistics on the device use the
    fit's lattice too, which halves the pixel list, while each contact's near-field ring keeps
    >= 96 of its pixels (the noise and brightness estimates use every pixel)."""
    Rm = float(np.median(R)) if n else 0.0
    ring_in = max(float(np.median(excl)) if n else 0.0, 0.2 * Rm)  # the typical near-field ring
    return int(s.subsample) == 2 and 0.25 * math.pi * ((ring_in + 0.3 * Rm) ** 2 - ring_in ** 2) >= 96


def plan_frame(img, disks: Disks, contacts: Contacts, optics: Optics, s: SolveSettings, I0=None,
               background=None) -> FramePlan:
    """The :class:`FramePlan` of a fit (inputs already validated)."""
    from photojax.inverse.chunks import contact_classes

    n = int(np.asarray(disks.radii).shape[0])
    dtype, tol = _dtype_tol(img, s)
    beta = np.asarray(contacts.beta, float)
    kmask = np.asarray(contacts.mask, bool)
    R = np.asarray(disks.radii, float)
    blur = float(optics.blur_sigma_px)
    excl = np.broadcast_to(np.maximum(3.0, 0.12 * R) if s.exclusion_px == "auto" else
                           np.asarray(s.exclusion_px, float), (n,)).astype(float)
    if blur > 0:
        excl = excl + 2.0 * blur
    exact, rim, margin, side, rho_max = blur_plan(R, s, blur, n)
    # chunks: in independent mode the disks are sorted by active contacts and each chunk carries
    # only the contact slots its disks need (the basis costs P K M and the LM P M^2)
    bs = frame_chunk(n, int(s.batch_size))
    kcls = contact_classes(kmask, bs, lambda Kc: param_count(Kc, s.balance), CLASS_MERGE_TOLERANCE)
    per_disk = lambda v: np.broadcast_to(np.asarray(v, float), (n,))
    return FramePlan(
        settings=s, n=n, K=beta.shape[1], shape=img.shape, dtype=dtype, tol=tol,
        C=np.asarray(disks.centers, float), R=R, F1=fringe_force(R, optics.f_sigma, optics.m_per_px),
        beta=beta, kmask=kmask, partner=np.asarray(contacts.partner),
        pkx=R[:, None] * np.cos(beta), pky=R[:, None] * np.sin(beta), excl=excl, rim=rim, blur=blur,
        dark=optics.polariscope == "dark", exact_blur=exact, margin=margin, side=side, rho_max=rho_max,
        I0_opt=per_disk(optics.I0 if I0 is None else I0), bg_opt=per_disk(optics.background if background is None
                                                                            else background),
        # LM rounds of s1 steps: a batch iterates until its slowest problem stops, so the few
        # that need more continue together in later rounds
        bs=bs, grouped=not s.newton3, s1=min(int(s.max_steps), 8), kcls=kcls, lattice=_uses_lattice(R, excl, s, n))
