"""Photographs -> tables: the config file, one frame's pipeline, its outputs."""
from photojax.pipeline.config import Config, load_config, validate_config
from photojax.pipeline.frame import FrameResult, solve_image
from photojax.pipeline.outputs import write_frame

__all__ = ["Config", "FrameResult", "load_config", "solve_image", "validate_config", "write_frame"]
