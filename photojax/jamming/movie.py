"""A benchmark movie: one sample compressed quasi-statically through phi_c, every state
photographed, with its truth.

The states are those of :func:`photojax.jamming.sweep` with ``protocol="compress"``: from a
dilute random state, coarse compression steps (unjammed), the bisection's unjammed trials,
then the marginal state compressed to ``phi_c + offsets`` (log-spaced, up to
``dphi_hi``). Each step starts from the previous minimum, so the frames, sorted by phi, are one
quasi-static path of the same disks: particle ``i`` of every frame is the same disk (the
truth for tracking).

A frame is photographed by :func:`photojax.jamming.render_state` (the camera fixed: every
frame has the same pixels per unit length and the same newtons per simulation force unit,
set so the most loaded disk of the densest frame shows ``fringes`` fringes) and
:class:`photojax.synthetic.Camera` (per-disk brightness and background, vignetting, blur,
noise) with a linear lighting gradient across the view on top.

Truth per frame (:class:`MovieFrame`): the disks (px, by particle id), the contacts with
their forces (N), phi, and Z and P counted as the pipeline counts them (Z with the same force
threshold, :func:`photojax.analysis.force_threshold`; P the mean per-disk Cauchy pressure,
N/m, Voronoi cells clipped to the walls).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from photojax.settings import Settings, setting

__all__ = ["CAMERA_FIELDS", "Movie", "MovieFrame", "MovieSpec", "load_movie", "make_movie", "movie_frame",
           "rephotograph", "save_movie", "simulated_path", "truth_observables"]

#: the MovieSpec fields that only change the photographs, not the simulated path
CAMERA_FIELDS = ("radius_px", "fringes", "noise", "blur_px", "vignetting", "gradient")


@dataclass(frozen=True)
class MovieSpec(Settings):
    """The benchmark movie: the sample, its compression path and the camera."""

    section = "movie"
    n: int = setting(320, "number of disks", lo=4, hi=100_000, integer=True)
    seed: int = setting(0, "the sample's seed (diameters, start, camera noise)", lo=0, hi=2**31 - 1, integer=True)
    dist: str = setting("exp", "size distribution (the experiment's 80/20 mixture)",
                        choices=("exp", "bidisperse", "poly"))
    phi_min: float = setting(0.77, "packing fraction of the dilute start", lo=0.1, hi=0.9)
    coarse_step: float = setting(0.005, "phi step of the coarse compression (below phi_c, and above the "
                                 "largest offset)", lo=1e-4, hi=0.1)
    n_above: int = setting(92, "frames at log-spaced phi - phi_c in [dphi_lo, dphi_hi]", lo=2, hi=10_000,
                           integer=True)
    dphi_lo: float = setting(5e-3, "smallest phi - phi_c above jamming (below ~ dphi_hi / 5 the weakest "
                             "forces fall under the photographs' resolution)", lo=1e-6, hi=0.1)
    dphi_hi: float = setting(0.025, "largest phi - phi_c: the movie's last frame", lo=1e-5, hi=0.2)
    phi_max: float = setting(0.86, "upper bound of the simulated compression (above phi_c + dphi_hi; states "
                             "beyond the last offset are not frames)", lo=0.5, hi=0.95)
    radius_px: float = setting(14.0, "mean disk radius in the photographs", units="px", lo=4.0, hi=200.0)
    fringes: float = setting(3.0, "fringes at the centre of the most loaded disk of the densest frame (fixes "
                             "the force scale of every frame; fits from the automatic guess start failing above ~3)",
                             lo=0.1, hi=50.0)
    noise: float = setting(0.01, "camera noise (std, image intensity)", lo=0.0, hi=0.5)
    blur_px: float = setting(0.8, "camera blur (Gaussian sigma)", units="px", lo=0.0, hi=10.0)
    vignetting: float = setting(0.15, "radial light loss at the corners", lo=0.0, hi=0.9)
    gradient: float = setting(0.2, "linear lighting gradient: relative brightness change from the left to the "
                              "right edge", lo=0.0, hi=0.9)


class Movie(NamedTuple):
    """The simulated path: ``states`` (JammingStates sorted by phi, the same disks), their
    protocol ``tags``, the sweep's ``phi_c``, ``newton_per_unit`` (N per simulation force
    unit, the same for every frame), the ``spec`` and the simulation's wall time (s)."""

    states: list
    tags: list
    phi_c: float
    newton_per_unit: float
    spec: MovieSpec
    seconds: float


class MovieFrame(NamedTuple):
    """One photographed frame and its truth.

    Attributes:
      fringe, disk_image: (H, W) float32 photographs (dark-field fringes; unpolarised disks).
      optics: the :class:`photojax.Optics` (f_sigma, m_per_px, blur) to solve them with.
      walls: (xmin, ymin, xmax, ymax) px, the box's walls in the image.
      disks: DataFrame ``id, x, y, r`` (px; ``id`` the particle id, the same in every frame).
      contacts: DataFrame ``id1, id2, beta, f`` (one row per contact, ``id2 = -1`` a wall;
        ``f`` N, normal: frictionless).
      phi, dphi: packing fraction and ``phi - phi_c``.
      truth: :func:`truth_observables` of the frame.
      render: the :func:`photojax.jamming.render_state` dict (disks, contacts, forces in N).
    """

    fringe: np.ndarray
    disk_image: np.ndarray
    optics: object
    walls: tuple
    disks: pd.DataFrame
    contacts: pd.DataFrame
    phi: float
    dphi: float
    truth: dict
    render: dict


def _system(spec: MovieSpec):
    from photojax.jamming.system import JammingSystem

    return JammingSystem(spec.n, dist=spec.dist, potential="harmonic", seed=spec.seed, periodic=False)


def make_movie(spec: MovieSpec = MovieSpec(), *, progress=None) -> Movie:
    """Simulate the movie's compression (:func:`photojax.jamming.sweep`, ``"compress"``).

    Args:
      spec: the movie.
      progress: optional ``progress(state, tag)`` called for every kept state.

    Returns:
      :class:`Movie` (the converged states of the path, sorted by phi).
    """
    from photojax.jamming.protocols import sweep

    if spec.dphi_hi <= spec.dphi_lo:
        raise ValueError(f"dphi_hi ({spec.dphi_hi}) must exceed dphi_lo ({spec.dphi_lo})")
    t0 = time.perf_counter()
    offsets = np.geomspace(spec.dphi_lo, spec.dphi_hi, spec.n_above)
    sw = sweep(_system(spec), protocol="compress", phi_min=spec.phi_min, phi_max=spec.phi_max,
               coarse_step=spec.coarse_step, offsets=offsets, progress=progress)
    top = sw.phi_c + spec.dphi_hi * (1 + 1e-9)  # the movie ends at the largest offset
    keep = sorted((i for i, s in enumerate(sw.states) if s.converged and s.phi <= top), key=lambda i: sw.states[i].phi)
    states, tags = [sw.states[i] for i in keep], [sw.tags[i] for i in keep]
    return _with_camera(Movie(states, tags, sw.phi_c, 0.0, spec, time.perf_counter() - t0), spec)


def simulated_path(spec: MovieSpec) -> dict:
    """The fields of ``spec`` that fix the simulated path (every field but :data:`CAMERA_FIELDS`)."""
    return {k: v for k, v in spec.to_mapping().items() if k not in CAMERA_FIELDS}


def _with_camera(movie: Movie, spec: MovieSpec) -> Movie:
    """``movie`` photographed with the camera of ``spec``: its force scale set so the most
    loaded disk of the densest frame shows ``spec.fringes`` fringes at ``spec.radius_px``."""
    from photojax.jamming.photographs import render_state

    densest = render_state(movie.states[-1], radius_px=spec.radius_px, fringes=spec.fringes, quantile=1.0,
                           render=False)
    return movie._replace(spec=spec, newton_per_unit=float(densest["newton_per_unit"]))


def rephotograph(movie: Movie, **camera) -> Movie:
    """The same simulated path seen by another camera (any of :data:`CAMERA_FIELDS`), e.g.
    larger disks in the image or more fringes on the densest frame; no simulation is rerun."""
    bad = sorted(set(camera) - set(CAMERA_FIELDS))
    if bad:
        raise ValueError(f"rephotograph changes only the camera ({', '.join(CAMERA_FIELDS)}), not {bad}: "
                         "simulate a new movie (make_movie) for another path")
    return _with_camera(movie, movie.spec.replace(**camera))


def save_movie(folder, movie: Movie) -> Path:
    """Write a movie to ``folder``: one ``state_NNNN.npz`` per frame and ``movie.json``
    (spec, phi_c, force scale, tags) written last (its presence means complete)."""
    from photojax.files import write_json_atomic
    from photojax.jamming.state import save_state

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for k, st in enumerate(movie.states):
        save_state(folder / f"state_{k:04d}.npz", st)
    write_json_atomic(folder / "movie.json", {"spec": movie.spec.to_mapping(), "phi_c": movie.phi_c,
                                               "newton_per_unit": movie.newton_per_unit, "tags": movie.tags,
                                               "seconds": movie.seconds})
    return folder


def load_movie(folder, spec: MovieSpec | None = None) -> Movie | None:
    """The movie saved in ``folder``, or None when it is absent or its path was simulated with
    another spec; a spec that differs only in :data:`CAMERA_FIELDS` gets the saved path
    photographed with its camera."""
    from photojax.jamming.state import load_state

    folder = Path(folder)
    meta = folder / "movie.json"
    if not meta.is_file():
        return None
    d = json.loads(meta.read_text())
    saved = MovieSpec.from_mapping(d["spec"])
    if spec is not None and simulated_path(saved) != simulated_path(spec):
        return None
    states = [load_state(folder / f"state_{k:04d}.npz") for k in range(len(d["tags"]))]
    movie = Movie(states, list(d["tags"]), float(d["phi_c"]), float(d["newton_per_unit"]), saved,
                  float(d["seconds"]))
    return movie if spec is None or spec == saved else _with_camera(movie, spec)


def truth_observables(rs: dict, walls, *, threshold: float = 0.1, units: str = "mean",
                      min_contacts: int = 2) -> dict:
    """Z and P of a rendered state, counted as the pipeline counts them (see
    :func:`photojax.pipeline.frame.solve_image`'s analysis stage).

    Keys: ``Z`` and ``Z_nr`` (contacts whose force exceeds the threshold; ``Z_nr`` without
    rattlers, fewer than ``min_contacts``), ``Z_all`` and ``Z_nr_all`` (every contact),
    ``threshold_N`` and ``P`` (N/m, the mean over disks of the per-disk Cauchy pressure,
    Voronoi cells clipped to ``walls``)."""
    from photojax import analysis as A

    c, f, d = rs["contacts"], rs["forces"], rs["disks"]
    t = A.force_threshold(c, f, threshold, units)
    cen = np.asarray(d.centers, float)
    areas = A.voronoi_areas(np.clip(cen, np.array(walls[:2]) + 1e-6, np.array(walls[2:]) - 1e-6), bounds=walls)
    P = A.pressure(A.disk_stress(d, c, f, areas, float(rs["m_per_px"])))
    zf = dict(forces=f, min_force=t)
    return {"Z": A.coordination(c, **zf), "Z_nr": A.coordination(c, exclude_rattlers=True,
                                                                min_contacts=min_contacts, **zf),
            "Z_all": A.coordination(c), "Z_nr_all": A.coordination(c, exclude_rattlers=True,
                                                                    min_contacts=min_contacts),
            "threshold_N": float(t), "P": float(np.mean(P))}


def _photograph(rs: dict, spec: MovieSpec, rng):
    """The fringe and disk photographs of a rendered state (``render=False``) and the
    optics to solve them with."""
    import jax.numpy as jnp

    from photojax.forward.render import render
    from photojax.synthetic import Camera, disk_coverage

    cam = Camera(noise=spec.noise, blur_sigma_px=spec.blur_px, vignetting=spec.vignetting)
    disks, shape = rs["disks"], rs["shape"]
    n = len(np.asarray(disks.radii))
    I0 = cam.I0 * (1 + cam.I0_spread * rng.standard_normal(n))
    bg = cam.background * (1 + cam.background_spread * rng.standard_normal(n)).clip(0.2)
    opt = rs["optics"]._replace(I0=cam.I0, background=0.5 * cam.background, blur_sigma_px=0.0)
    img = np.asarray(render(shape, disks, rs["contacts"], rs["forces"], opt, I0=jnp.asarray(I0),
                            background=jnp.asarray(bg), supersample=cam.supersample))
    H, W = shape
    light = cam.lighting(shape) * (1 + spec.gradient * (np.arange(W)[None, :] / max(W - 1, 1) - 0.5))
    dimg = 0.1 + (cam.disk_level - 0.1) * disk_coverage(shape, np.asarray(disks.centers), np.asarray(disks.radii))
    fringe, disk_img = (cam.expose(rng, a, light) for a in (img, dimg))
    return fringe, disk_img, opt._replace(blur_sigma_px=spec.blur_px)


def movie_frame(movie: Movie, k: int, *, threshold: float = 0.1, units: str = "mean",
                min_contacts: int = 2) -> MovieFrame:
    """Photograph frame ``k`` of ``movie`` (deterministic: the noise is seeded by the movie's
    seed and ``k``) and tabulate its truth (Z counted with ``threshold`` in ``units``, as
    :func:`truth_observables`)."""
    from photojax.jamming.photographs import render_state

    if not 0 <= k < len(movie.states):
        raise ValueError(f"frame {k} is outside the movie's {len(movie.states)} frames")
    st, spec = movie.states[k], movie.spec
    rs = render_state(st, radius_px=spec.radius_px, render=False)
    big = render_state(movie.states[0], radius_px=spec.radius_px, render=False)  # the camera's view: the
    rs["shape"] = big["shape"]  # widest box; the walls at the bottom right move in as the box shrinks
    rs["forces"] = rs["forces"]._replace(f=np.asarray(st.forces.f, float) * movie.newton_per_unit)
    rs["newton_per_unit"] = movie.newton_per_unit
    o = rs["offset_px"]
    ppu = rs["px_per_unit"]
    walls = (float(o), float(o), float(o + st.box[0] * ppu), float(o + st.box[1] * ppu))
    fringe, disk_img, optics = _photograph(rs, spec, np.random.default_rng((spec.seed, k)))
    d = rs["disks"]
    disks = pd.DataFrame({"id": np.arange(len(st.radii)), "x": np.asarray(d.centers)[:, 0],
                          "y": np.asarray(d.centers)[:, 1], "r": np.asarray(d.radii)})
    pairs = np.asarray(st.pairs)
    contacts = pd.DataFrame({"id1": pairs[:, 0] if len(pairs) else [], "id2": pairs[:, 1] if len(pairs) else [],
                             "beta": np.arctan2(st.normals[:, 1], st.normals[:, 0]) if len(pairs) else [],
                             "f": np.asarray(st.normal_force) * movie.newton_per_unit})
    truth = truth_observables(rs, walls, threshold=threshold, units=units, min_contacts=min_contacts)
    return MovieFrame(fringe, disk_img, optics, walls, disks, contacts, float(st.phi), float(st.phi - movie.phi_c),
                      truth, rs)
