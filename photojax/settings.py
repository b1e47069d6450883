"""Immutable, documented, range-checked settings objects (one per stage).

Every stage of photojax (detection, contacts, the force solve, calibration, the jamming
protocol, ...) is configured by one frozen dataclass whose fields carry their own
documentation, units and admissible range. The same object is used by the Python API, the
TOML/YAML config file (one section per settings type) and the command line, so there is
one set of defaults and one set of checks:

    >>> from photojax.inverse import SolveSettings
    >>> s = SolveSettings(subsample=1)            # checked on construction
    >>> s.replace(n_starts=2).n_starts
    2
    >>> SolveSettings(subsample=0)
    Traceback (most recent call last):
    ...
    ValueError: solver.subsample must be an integer in [1, 16], got 0

A field is declared with :func:`setting`; values are checked (and normalised, e.g. lists to
tuples) in ``__post_init__``, so an invalid settings object cannot exist.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Callable, ClassVar

__all__ = ["Settings", "setting", "settings_table"]


def setting(default, doc: str, *, units: str = "", lo=None, hi=None, choices=None, integer: bool = False,
            check: Callable[[Any], Any] | None = None, kind: str | None = None, open_lo: bool = False):
    """Declare a settings field.

    Args:
      default: the default value (the one the API, the config file and the CLI share).
      doc: one-line description (what it does, why one would change it).
      units: physical units, e.g. ``"px"``, ``"N/m"`` (empty: dimensionless).
      lo, hi: admissible closed range of a number (``open_lo``: ``lo`` excluded).
      choices: admissible values of a string; a number field may also accept these strings
        (e.g. ``"auto"``).
      integer: the value must be an integer.
      check: custom validator ``value -> normalised value`` raising ``ValueError`` with a
        message that describes the admissible values (the field name is prepended).
      kind: the type named in the generated documentation (default: from the default).
    """
    meta = dict(doc=doc, units=units, lo=lo, hi=hi, choices=tuple(choices) if choices else None, integer=integer,
                check=check, kind=kind, open_lo=open_lo)
    return dataclasses.field(default=default, metadata=meta)


def _range_text(m) -> str:
    lo, hi = m["lo"], m["hi"]
    if lo is None and hi is None:
        return ""
    left = "(" if m["open_lo"] else "["
    return f"{left}{_fmt(lo) if lo is not None else '-inf'}, {_fmt(hi) if hi is not None else 'inf'}]"


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _check_number(name: str, v, m):
    """A finite number (an integer when ``m['integer']``) inside the field's range."""
    what = "an integer" if m["integer"] else "a finite number"
    rng = _range_text(m)
    msg = f"{name} must be {what}" + (f" in {rng}" if rng else "")
    if m["choices"]:
        msg += " or one of " + ", ".join(repr(c) for c in m["choices"])
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ValueError(f"{msg}, got {v!r}")
    if m["integer"] and not float(v).is_integer():
        raise ValueError(f"{msg}, got {v!r}")
    if not math.isfinite(float(v)):
        raise ValueError(f"{msg}, got {v!r}")
    lo, hi = m["lo"], m["hi"]
    if (lo is not None and (v < lo or (m["open_lo"] and v == lo))) or (hi is not None and v > hi):
        raise ValueError(f"{msg}, got {v!r}")
    return int(v) if m["integer"] else float(v)


def _check_field(name: str, f: dataclasses.Field, v):
    m = f.metadata
    if m.get("check") is not None:
        try:
            return m["check"](v)
        except ValueError as e:
            raise ValueError(f"{name} {e}") from None
        except TypeError:  # a value of a type the check does not handle at all
            raise ValueError(f"{name} got {v!r} ({type(v).__name__}), not a value of its kind ({m.get('kind')}): "
                             f"see its documented admissible values") from None
    d = f.default
    if m.get("choices") and isinstance(v, str):
        if v not in m["choices"]:
            raise ValueError(f"{name} must be one of {', '.join(repr(c) for c in m['choices'])}, got {v!r}")
        return v
    if isinstance(d, bool):
        if not isinstance(v, bool):
            raise ValueError(f"{name} must be true or false, got {v!r}")
        return v
    if isinstance(d, numbers.Real) or m.get("lo") is not None or m.get("hi") is not None:
        return _check_number(name, v, m)
    if isinstance(d, str):
        if not isinstance(v, str):
            raise ValueError(f"{name} must be a string, got {v!r}")
        return v
    return v


class Settings:
    """Base of the frozen settings dataclasses (``@dataclasses.dataclass(frozen=True)``).

    ``section`` names the config-file section the type maps onto. Construction checks and
    normalises every field (``ValueError`` naming ``section.field`` and the admissible
    values); :meth:`replace` returns a checked copy; :meth:`from_mapping` reads a config
    section, rejecting unknown keys.
    """

    section: ClassVar[str] = ""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = _check_field(self._name(f.name), f, getattr(self, f.name))
            object.__setattr__(self, f.name, v)

    @classmethod
    def _name(cls, key: str) -> str:
        return f"{cls.section}.{key}" if cls.section else key

    def replace(self, **changes):
        """A checked copy with ``changes`` applied (unknown names raise ``ValueError``)."""
        self._reject_unknown(changes)
        return dataclasses.replace(self, **changes)

    @classmethod
    def _reject_unknown(cls, keys):
        known = [f.name for f in dataclasses.fields(cls)]
        bad = [k for k in keys if k not in known]
        if bad:
            raise ValueError(f"unknown config key {cls._name(bad[0])} (known in [{cls.section}]: {', '.join(known)})")

    @classmethod
    def from_mapping(cls, values: dict | None, base=None):
        """Settings from a config section (a mapping of field -> value) over ``base``
        (default: the defaults)."""
        values = dict(values or {})
        cls._reject_unknown(values)
        return (base or cls()).replace(**values) if values else (base or cls())

    def to_mapping(self) -> dict:
        """Field -> value (tuples as lists), the form a config file holds."""
        out = {}
        for f in dataclasses.fields(self):
            out[f.name] = _plain(getattr(self, f.name))
        return out

    @classmethod
    def fields_doc(cls) -> list[dict]:
        """One row per field: key, type, range / choices, default, units, doc."""
        rows = []
        for f in dataclasses.fields(cls):
            m = f.metadata
            kind = m.get("kind") or type(f.default).__name__
            admissible = _range_text(m) if m else ""
            if m.get("choices"):
                admissible = (admissible + " or " if admissible else "") + ", ".join(repr(c) for c in m["choices"])
            rows.append(dict(key=cls._name(f.name), type=kind, admissible=admissible, default=_plain(f.default),
                             units=m.get("units", ""), doc=m.get("doc", "")))
        return rows


def _plain(v):
    if isinstance(v, tuple):
        return [_plain(a) for a in v]
    return v


def settings_table(types) -> str:
    """Markdown table of every field of the settings ``types`` (the config reference)."""
    lines = ["| key | type | admissible | default | units | meaning |", "|---|---|---|---|---|---|"]
    for t in types:
        for r in t.fields_doc():
            d = r["default"]
            lines.append(f"| `{r['key']}` | {r['type']} | {r['admissible']} | `{d!r}` | {r['units']} | {r['doc']} |")
    return "\n".join(lines)
