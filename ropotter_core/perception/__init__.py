"""ropotter_core.perception: marker tracking, cropping, revolution merge, FPS and RoPotter-2D."""

from ropotter_core.perception.cross_section import CrossSection, cross_section, slab_points
from ropotter_core.perception.pipeline import FrameResult, Perception, PerceptionConfig

__all__ = ["CrossSection", "FrameResult", "Perception", "PerceptionConfig", "cross_section", "slab_points"]
