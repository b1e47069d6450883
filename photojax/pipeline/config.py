"""The config file: one section per stage's settings type, TOML or YAML.

A config is a :class:`Config`, a frozen bundle of the stages' settings objects. A file maps
onto it section by section (``[image]`` -> :class:`~photojax.image.settings.ImageSettings`,
``[solver]`` -> :class:`~photojax.inverse.settings.SolveSettings`, ...); every key has the
settings type's default, and unknown sections, unknown keys and bad values raise
``ValueError`` naming the key and what it accepts. :data:`DEFAULTS` is derived from the
settings types (never a second copy); ``docs/config.md`` is generated from them
(:func:`config_reference`).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from photojax.image.settings import CalibrationSettings, ContactSettings, DetectSettings, ImageSettings
from photojax.inverse.settings import SolveSettings
from photojax.scene import PEGS2_F_SIGMA, PEGS2_M_PER_PX, Optics
from photojax.series.settings import SeriesSettings
from photojax.settings import Settings, setting, settings_table

__all__ = ["AnalysisSettings", "Config", "DEFAULTS", "OpticsSettings", "OutputSettings", "config_reference",
           "dump_config", "load_config", "validate_config"]

#: output file names of a frame folder (a user-chosen name must differ from them)
OUTPUT_FILES = ("contacts.csv", "disks.csv", "summary.json", "overlay.png")


@dataclass(frozen=True)
class OpticsSettings(Settings):
    """Material and camera (config ``[optics]``); defaults: PeGS2's for its sample images."""

    section = "optics"
    f_sigma: float = setting(PEGS2_F_SIGMA, "material fringe value (thickness-integrated stress per fringe)",
                             units="N/m", lo=0.0, hi=1e7, open_lo=True)
    m_per_px: float = setting(PEGS2_M_PER_PX, "image scale", units="m/px", lo=0.0, hi=1.0, open_lo=True)
    polariscope: str = setting("dark", "'dark' (unloaded disks dark) or 'bright' field; 'auto': the one whose "
                               "force fit of the disks with the most fringe signal costs less by "
                               "polariscope_margin (else polariscope_fallback)", choices=("dark", "bright", "auto"))
    polariscope_fallback: str = setting("dark", "polariscope 'auto' uses when the fit comparison is not clear",
                                        choices=("dark", "bright"))
    polariscope_margin: float = setting(2.0, "'auto': the higher fit cost over the lower one that decides",
                                        lo=1.0, hi=1e6)
    blur_sigma_px: float = setting(0.0, "camera point-spread function (Gaussian sigma)", units="px", lo=0.0,
                                   hi=50.0)

    def optics(self) -> Optics:
        """The :class:`~photojax.scene.Optics` of these settings ('auto': the fallback polariscope,
        until :func:`photojax.pipeline.polariscope.choose_polariscope` has chosen)."""
        pol = self.polariscope_fallback if self.polariscope == "auto" else self.polariscope
        return Optics(f_sigma=self.f_sigma, m_per_px=self.m_per_px, polariscope=pol, blur_sigma_px=self.blur_sigma_px)


@dataclass(frozen=True)
class AnalysisSettings(Settings):
    """Contact numbers, rattlers, stress (config ``[analysis]``)."""

    section = "analysis"
    rattler_min_contacts: int = setting(2, "disks with fewer contacts are rattlers (removed iteratively); 2 is "
                                        "the paper's frictional definition, 3 the frictionless one", lo=0, hi=10,
                                        integer=True)
    z_force_threshold: float = setting(0.1, "Z (and the rattlers) count a contact when its fitted force exceeds "
                                       "this threshold (the paper's force threshold); every kept contact stays in "
                                       "the tables and the stress with its force", lo=0.0, hi=1e6)
    z_force_units: str = setting("mean", "units of z_force_threshold: 'mean' (a fraction of the mean force of "
                                 "the counted contacts, so weak contacts near the noise do not count whatever "
                                 "the load) or 'N' (newtons)", choices=("mean", "N"))
    z_significance: float = setting(3.0, "Z counts a contact only if its force is also this many standard "
                                    "errors above zero (resolved by the photograph; 0: the threshold alone)",
                                    lo=0.0, hi=100.0)
    trusted_sides: bool = setting(True, "Z, the rattlers, the stress and P take a shared contact's force from "
                                  "the side whose disk's fit converged when the other disk's fit did not "
                                  "(Newton's third law; a failed fit is not a measurement); false: the mean of "
                                  "both sides for Z, each disk's own forces for its stress")


def _file_name(v):
    if (not isinstance(v, str) or not v or v in (".", "..") or "/" in v or "\\" in v or v.startswith(".")
            or not v.isprintable() or len(v.encode()) > 255):
        raise ValueError(f"must be a plain file name (no folders, not hidden), got {v!r}")
    if v.lower() in OUTPUT_FILES:
        raise ValueError(f"must differ from the frame's other outputs ({', '.join(OUTPUT_FILES)}), got {v!r}")
    return v


@dataclass(frozen=True)
class OutputSettings(Settings):
    """What a frame folder holds (config ``[output]``)."""

    section = "output"
    overlay: bool = setting(True, "write overlay.png (observed | fitted | force network)")
    adjacency_name: str = setting("adjacency.txt", "PeGS2-style adjacency list file name (inside the frame "
                                  "folder)", check=_file_name)


SECTIONS = {"image": ImageSettings, "detect": DetectSettings, "contacts": ContactSettings,
            "optics": OpticsSettings, "solver": SolveSettings, "analysis": AnalysisSettings,
            "output": OutputSettings, "calibrate": CalibrationSettings, "series": SeriesSettings}


@dataclass(frozen=True)
class Config:
    """Every stage's settings: what ``photojax solve`` and :func:`photojax.solve_image` run with."""

    image: ImageSettings = field(default_factory=ImageSettings)
    detect: DetectSettings = field(default_factory=DetectSettings)
    contacts: ContactSettings = field(default_factory=ContactSettings)
    optics: OpticsSettings = field(default_factory=OpticsSettings)
    solver: SolveSettings = field(default_factory=SolveSettings)
    analysis: AnalysisSettings = field(default_factory=AnalysisSettings)
    output: OutputSettings = field(default_factory=OutputSettings)
    calibrate: CalibrationSettings = field(default_factory=CalibrationSettings)
    series: SeriesSettings = field(default_factory=SeriesSettings)

    def replace(self, **sections) -> "Config":
        """A copy with whole sections replaced (settings objects or mappings of changes)."""
        changes = {}
        for sec, v in sections.items():
            if sec not in SECTIONS:
                raise ValueError(f"unknown config section [{sec}] (known: {', '.join(SECTIONS)})")
            base = getattr(self, sec)
            if sec == "solver" and isinstance(v, dict) and "preset" in v:  # a named preset, then its keys
                v = dict(v)
                base = SolveSettings.preset(v.pop("preset"))
            changes[sec] = v if isinstance(v, Settings) else SECTIONS[sec].from_mapping(v, base)
        return dataclasses.replace(self, **changes)

    def to_mapping(self) -> dict:
        """Nested dict ``{section: {key: value}}`` (the form a config file holds)."""
        return {sec: getattr(self, sec).to_mapping() for sec in SECTIONS}


def validate_config(cfg=None) -> Config:
    """A :class:`Config` from a nested mapping ``{section: {key: value}}`` (or a Config, or
    None for the defaults), rejecting unknown sections and keys and bad values."""
    if cfg is None:
        return Config()
    if isinstance(cfg, Config):
        return cfg
    if not isinstance(cfg, dict):
        raise ValueError(f"config must be a table of sections, got {type(cfg).__name__}")
    for sec, vals in cfg.items():
        if sec in SECTIONS and not isinstance(vals, dict):
            raise ValueError(f"config section [{sec}] must be a table, got {vals!r}")
    return Config().replace(**cfg)


def load_config(path) -> Config:
    """Read a TOML (``.toml``) or YAML (``.yaml`` / ``.yml``) config and validate it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            import tomllib

            data = tomllib.loads(text)
    except Exception as e:  # parse errors of either format
        raise ValueError(f"could not parse config {path}: {e}") from None
    try:
        return validate_config(data)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(a) for a in v) + "]"
    raise TypeError(type(v))


def dump_config(cfg: Config, *, only_changed: bool = False) -> str:
    """TOML text of a config (``only_changed``: the keys that differ from the defaults)."""
    lines, ref = [], DEFAULTS
    for sec, vals in cfg.to_mapping().items():
        items = [(k, v) for k, v in vals.items() if not only_changed or ref[sec][k] != v]
        if items:
            lines += [f"[{sec}]"] + [f"{k} = {_toml_value(v)}" for k, v in items] + [""]
    return "\n".join(lines)


def config_reference() -> str:
    """Markdown reference of every config key: type, admissible values, default, units."""
    return settings_table(SECTIONS.values())


#: the defaults of every key, ``{section: {key: value}}`` (derived from the settings types)
DEFAULTS = Config().to_mapping()
