"""The optional ``jamming`` extra: the one place jax-md is imported.

The simulation modules (:mod:`photojax.jamming.fire`, :mod:`photojax.jamming.system`,
:mod:`photojax.jamming.protocols`) call :func:`require_jax_md` when they are imported; without
jax-md it raises :class:`MissingExtraError`, an ``ImportError`` (so ``pytest.importorskip``
and ``except ImportError`` see it) that is also a ``ValueError`` (so the command line reports
it as a usage error, exit code 2, instead of a traceback).
"""
from __future__ import annotations

__all__ = ["MESSAGE", "MissingExtraError", "require_jax_md"]

MESSAGE = "the jamming simulation needs jax-md: pip install 'photojax[jamming]'"


class MissingExtraError(ImportError, ValueError):
    """jax-md (the ``jamming`` extra) is not installed."""


def require_jax_md():
    """The ``jax_md`` package (with the submodules the simulation uses imported).

    Raises:
      MissingExtraError: jax-md is not installed (message :data:`MESSAGE`).
    """
    try:
        import jax_md
        from jax_md import energy, minimize, partition, quantity, space  # noqa: F401
    except ImportError as e:
        raise MissingExtraError(MESSAGE, name="jax_md") from e
    return jax_md
