"""Settings of the force solve (:func:`photojax.inverse.fit_forces`, config ``[solver]``).

One set of defaults serves the Python API, the config file and the command line. They were
chosen on the speed-vs-error suite (``benchmarks/speed_vs_error.py``: 200 disks, R 30-50 px,
2-6 contacts, noise 0.02 I0; half at 1.5-4 fringes, half at 8-12; results in
``benchmarks/results/speed_vs_error.json``) and on the solver tests' hard cases:

* one Levenberg-Marquardt start per disk: two starts gave the same median and p95 force
  errors and the same convergence at both loads, at twice the time;
* every pixel (``subsample = 1``): the ``"fast"`` preset (checkerboard pixels, 8 scales) is as
  reliable on whole disks (99 % / 86 % converged at moderate / high loads, against 100 % /
  84 %) and 2.5x faster in float32, but less accurate (0.044 % against 0.030 % median error at
  moderate loads), and on disks cut by the image border (a third of their area missing) it
  misses the forces (3.1 % median error against 0.4 %, ``tests/test_solve.py``'s cut-disk
  case): a photograph always has such disks.

The ``"fast"`` preset (``SolveSettings.preset("fast")``, or ``preset = "fast"`` in a config's
``[solver]`` section) is the checkerboard with a coarser multi-start grid, for large series
where speed matters more than the hard disks. The ``"photograph"`` preset turns on, each on
``"auto"``, the model terms real photographs may need (finite contact width, residual-stress
halo, illumination planes): off by default because each costs a refit of the frame, and
rendered test frames do not need them.
"""
from __future__ import annotations

from dataclasses import dataclass

from photojax.settings import Settings, setting

__all__ = ["PRESETS", "SolveSettings"]


def _distances(v) -> tuple:
    """A list of distances in (0, 0.9] (units of R)."""
    v = tuple(float(a) for a in (v if isinstance(v, (list, tuple)) else [v]))
    if any(not 0.0 < a <= 0.9 for a in v):
        raise ValueError(f"must be a list of distances in (0, 0.9] (units of R), e.g. [0.2, 0.3, 0.4], or [] (off), "
                         f"got {list(v)}")
    return v


@dataclass(frozen=True)
class SolveSettings(Settings):
    """How contact forces are fitted to the pixels of every disk.

    The image model, the initial guess and the batched Levenberg-Marquardt solve are
    described in :mod:`photojax.inverse`; each field below says which part it tunes.
    """

    section = "solver"
    # ---- model and pixels
    newton3: bool = setting(False, "one force per shared disk-disk contact, the frame fitted jointly (after the "
                            "independent fit); otherwise each disk is fitted on its own")
    blur_model: str = setting("auto", "camera blur model: 'local' (plane-wave contrast loss on pixel lists, "
                              "fast), 'exact' (blurred square crops), 'auto' (local while blur <= R / 40; exact in "
                              "Newton's-third-law mode)", choices=("auto", "local", "exact"))
    fit_I0: bool = setting(True, "fit each disk's fringe brightness I0 (else fixed at the optics' value)")
    fit_background: bool = setting(True, "fit each disk's background (else fixed at the optics' value)")
    subsample: int = setting(1, "use every q-th pixel (2: checkerboard, 4: every other row and column)",
                             lo=1, hi=16, integer=True)
    exclusion_px: object = setting("auto", "radius of the patch excluded around each contact (the point-load "
                                   "model fails there); 'auto': max(3, 0.12 R), plus 2 blur sigma", units="px",
                                   lo=0.0, hi=1000.0, choices=("auto",))
    rim_px: float = setting(1.0, "width of the rim band excluded", units="px", lo=0.0, hi=100.0)
    max_fringe_density: float = setting(0.4, "pixels nearer a contact than where its estimated fringe density "
                                        "reaches this are excluded (aliased fringes)", units="fringes/px",
                                        lo=0.0, hi=10.0, open_lo=True)
    saturation: object = setting("auto", "clip level: pixels at or above it are fitted as clipped; 'auto' (the "
                                 "image maximum when > 0.1 % of the disk pixels sit there) or 'none'",
                                 lo=-1e12, hi=1e12, choices=("auto", "none"))
    # ---- finite contact width (photojax.inverse.width, photojax.inverse.selection)
    contact_width: str = setting("off", "contacts spread over rim arcs (Hertz-like pressure) instead of point loads: "
                                 "'off', 'on' (always) or 'auto' (kept where it lowers the frame's BIC by "
                                 "width_evidence); a refit of the independent fit", choices=("off", "auto", "on"))
    contact_half_width: object = setting("fit", "arc half-length in units of R ('fit': one value per frame, "
                                         "fitted)", units="R", lo=0.0, hi=0.5, choices=("fit",))
    contact_width_law: str = setting("uniform", "'uniform': the same half-width at every contact; 'hertz': "
                                     "a / R = h sqrt(f / F1) (2-D Hertz, a ~ sqrt(F), h fitted per frame)",
                                     choices=("uniform", "hertz"))
    contact_width_max: float = setting(0.15, "largest half-width searched, units of R", units="R", lo=0.001,
                                       hi=0.5)
    contact_profile: str = setting("hertz", "pressure profile over the arc: 'hertz' (sqrt(1 - (s/a)^2)) or "
                                   "'uniform'", choices=("hertz", "uniform"))
    width_evidence: float = setting(10.0, "'auto' keeps the width term when the frame's BIC drops by more than "
                                    "this", lo=0.0, hi=1e6)
    # ---- illumination planes (photojax.inverse.illumination)
    illumination: str = setting("off", "each disk's fringe brightness a plane over the disk, I0 (1 + gx x/R + "
                                "gy y/R), instead of a constant (vignetting, uneven light): 'off', 'plane' (always) "
                                "or 'auto' (kept where it lowers the frame's BIC by illumination_evidence); a refit "
                                "of the independent fit", choices=("off", "plane", "auto"))
    illumination_background: bool = setting(False, "the background a plane over each disk too (four "
                                             "illumination parameters per disk instead of two)")
    illumination_max_gradient: float = setting(0.6, "largest brightness change of a plane from the disk centre to "
                                               "its rim, relative to I0 (below 1: the brightness stays positive)",
                                               lo=0.01, hi=0.99)
    illumination_evidence: float = setting(200.0, "'auto' keeps the illumination planes when the frame's BIC "
                                           "(two or four parameters per disk) drops by more than this times the "
                                           "number of disks with data (not tried where the blur is modelled "
                                           "exactly)", lo=0.0, hi=1e6)
    # ---- residual-stress halo (photojax.inverse.halo)
    halo: str = setting("off", "a residual-stress rim halo in every disk (amplitude per disk, exponent per frame; "
                        "photojax.forward.stress.residual_halo): 'off', 'on' (always) or 'auto' (kept where it "
                        "lowers the frame's BIC by halo_evidence); a refit of the independent fit",
                        choices=("off", "auto", "on"))
    halo_p: object = setting("fit", "exponent p of the halo's profile sigma_r - sigma_theta = K p (r/R)^p ('fit': "
                             "the best of 2, 3, 5, 8, 12 per frame)", lo=0.5, hi=50.0, choices=("fit",))
    halo_evidence: float = setting(10.0, "'auto' keeps the halo when the frame's BIC drops by more than this",
                                   lo=0.0, hi=1e6)
    # ---- balance and bounds
    balance: str = setting("exact", "'exact' (forces in the null space of each disk's balance matrix) or "
                           "'penalty' (residuals on the net force and torque)", choices=("exact", "penalty"))
    balance_weight: float = setting(1.0, "weight of the balance penalty residuals ('penalty' only), per "
                                    "sqrt(pixel)", lo=0.0, hi=1e6)
    bounds: bool = setting(True, "penalty residuals for fn >= 0 and |ft| <= mu fn (violations left are flagged in "
                           "the contacts tables either way)")
    mu: float = setting(0.85, "friction coefficient of the Coulomb bound", lo=0.0, hi=10.0)
    bound_weight: float = setting(1.0, "weight of the bound residuals per sqrt(pixel) and fringe force",
                                  lo=0.0, hi=1e6)
    # ---- initial guess and multi-start
    n_sweeps: int = setting(2, "contact-by-contact refinement sweeps of the initial guess", lo=0, hi=20,
                            integer=True)
    n_scales: int = setting(12, "multi-start grid: scale factors around the G^2 guesses", lo=1, hi=64,
                            integer=True)
    span: float = setting(3.0, "the scale factors cover [1/span, span]", lo=1.0, hi=100.0)
    n_starts: int = setting(1, "Levenberg-Marquardt starts per disk (the best candidates of the grid)",
                            lo=1, hi=16, integer=True)
    grid_magnitudes: int = setting(36, "contact refinement of the guess: magnitudes of its coarse grid "
                                   "(log-spaced over 0.1-4 times the G^2 scale)", lo=4, hi=1024, integer=True)
    grid_directions: int = setting(9, "contact refinement of the guess: directions of its coarse grid (over "
                                   "+-0.8 rad)", lo=3, hi=129, integer=True)
    rescue: int = setting(2, "extra rounds for disks whose residual stays far above the noise, each from the "
                          "guess stage and the disk's best fit so far (the lower cost kept); the first on the "
                          "guess grid, the others on the rescue grid", lo=0, hi=10, integer=True)
    rescue_grid_magnitudes: int = setting(141, "grid_magnitudes of the rescue rounds after the first: a denser "
                                          "grid finds the narrow basins of high loads (8-20 rim fringes)", lo=4,
                                          hi=1024, integer=True)
    rescue_grid_directions: int = setting(17, "grid_directions of the rescue rounds after the first", lo=3,
                                          hi=129, integer=True)
    warm_refit: str = setting("auto", "refit cold (from the guess stage) a warm-started disk whose fit does not "
                              "converge or fails the misfit test, the lower cost kept: 'on', 'off', or 'auto' (on, "
                              "except in the retry rounds' warm fits, where the cold answer would repeat the "
                              "frame's own first pass)", choices=("auto", "on", "off"))
    neighbour_rescue: int = setting(4, "rounds restarting the disks that still fail from their converged "
                                    "neighbours' forces on shared contacts (warm, lower cost kept; 0: off)",
                                    lo=0, hi=10, integer=True)
    retry_exclusion: tuple = setting(
        (0.2, 0.3, 0.4, 0.5, 0.25, 0.35, 0.45), "retry rounds for the disks still unresolved after the rescue and "
        "neighbour rounds, one per distance in turn: refitted from the guess stage with every pixel nearer than it "
        "to a contact left out (fewer, wider fringes: a wider basin), then warm on the ordinary pixels, kept where "
        "the cost per pixel is lower; [] turns them off", units="R", check=lambda v: _distances(v), kind="list")
    retry_search: int = setting(2, "sweeps of the retry rounds' per-contact coordinate search (each contact's "
                                "magnitude x direction grid, the others held, on the ordinary pixels), from each "
                                "round's answer and, after the last round, from the best fit of each disk still "
                                "unresolved; each result refitted warm, kept where the cost per pixel is lower; 0 "
                                "turns it off", lo=0, hi=10, integer=True)
    retry_beam: int = setting(3, "after the search round, for each disk still unresolved, this many best "
                              "candidates of each contact's search grid around its best fit, each a warm start "
                              "on the ordinary pixels, kept where the cost per pixel is lower; 0 turns it off",
                              lo=0, hi=16, integer=True)
    retry_max_fraction: float = setting(0.5, "no retry round when more than this fraction of the frame's disks "
                                        "is unresolved (then the model, not the search, misses the photograph)",
                                        lo=0.0, hi=1.0)
    stage1_steps: int = setting(0, "optional LM steps with I0 held at the image estimate before the full fit",
                                lo=0, hi=1000, integer=True)
    # ---- Levenberg-Marquardt
    max_steps: int = setting(40, "iterations per disk", lo=1, hi=1000, integer=True)
    tol: object = setting("auto", "relative tolerance on the cost decrease and the step ('auto': 1e-8 in "
                          "float64, 1e-5 in float32)", lo=0.0, hi=0.1, open_lo=True, choices=("auto",))
    engine: str = setting("lm", "least-squares engine: photojax's batched LM, jaxopt's or optimistix's",
                          choices=("lm", "jaxopt", "optimistix"))
    fail_factor: float = setting(2.5, "status 'failed' when the residual rms exceeds this many times the "
                                 "expected misfit sqrt(noise^2 + (model_error I0)^2)", lo=1.0, hi=1000.0)
    model_error: float = setting(0.02, "the model's own rms error per pixel, relative to I0, allowed in the "
                                 "misfit test (point samples against pixel-averaged fringes)", lo=0.0, hi=1.0)
    batch_size: int = setting(128, "disks per compiled chunk (memory ~ batch x pixels x parameters)",
                              lo=1, hi=4096, integer=True)
    dtype: str = setting("auto", "computation dtype; 'auto' follows the image (float32 or float64)",
                         choices=("auto", "float32", "float64"))
    # ---- Newton's third law
    newton3_exact_max: int = setting(6000, "dense joint fit: largest number of frame force unknowns for an exact "
                                     "frame null space (above it, balance is a penalty)", lo=1, hi=1_000_000, integer=True)
    newton3_steps: int = setting(30, "iterations of the joint blocked LM", lo=1, hi=1000, integer=True)
    newton3_solver: str = setting("sparse", "the joint fit's linear algebra: 'sparse' (per-disk blocks, brightness "
                                  "and background eliminated per disk, sparse LU; the independent fit's pixels and "
                                  "blur model) or 'dense' (the frame's dense normal matrix, exact blur: small "
                                  "frames)", choices=("sparse", "dense"))

    @staticmethod
    def preset(name: str) -> "SolveSettings":
        """A named preset: ``"default"`` (the defaults), ``"fast"`` (checkerboard pixels,
        8 scales: see the module docstring) or ``"photograph"`` (the defaults with every
        optional model term of real photographs on ``"auto"``: each kept where the frame's
        evidence asks for it, at the cost of one refit per term)."""
        if name not in PRESETS:
            raise ValueError(f"unknown solver preset {name!r}; choose one of {', '.join(PRESETS)}")
        return PRESETS[name]


PRESETS = {"default": SolveSettings(), "fast": SolveSettings(subsample=2, n_scales=8),
           "photograph": SolveSettings(contact_width="auto", illumination="auto", halo="auto")}
