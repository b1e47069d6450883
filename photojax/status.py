"""Per-problem result codes, shared by every solver in photojax.

Solvers never raise under ``vmap``: each problem (a disk's fit, a power-law fit, a packing's
energy minimisation) carries an integer code. :class:`Status` holds the codes of the least
squares solvers; other solvers extend it with codes of their own (numbers above those of
:class:`Status`), so one table of names serves all.
"""
from __future__ import annotations

__all__ = ["Status"]


class Status:
    """Result codes of a least-squares problem."""

    CONVERGED = 0  #: relative cost decrease or step below tolerance
    MAX_STEPS = 1  #: iteration budget exhausted
    DIVERGED = 2  #: non-finite residuals/parameters or damping blew up
    FAILED = 3  #: solver stopped but the fit is poor (e.g. residual rms far above the noise)
    NO_DATA = 4  #: nothing to fit: the problem has no data (e.g. a disk with no pixel in the image)
    NAMES = {0: "converged", 1: "max_steps", 2: "diverged", 3: "failed", 4: "no_data"}

    @classmethod
    def name(cls, code) -> str:
        """The name of ``code`` (``"unknown(c)"`` for a code the class does not define)."""
        return cls.NAMES.get(int(code), f"unknown({int(code)})")
