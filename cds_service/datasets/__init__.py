"""Access to external datasets (I/O lives here, not in the learning core)."""

from .lasa import LASA_SHAPES, LasaShape, load_lasa_shape

__all__ = ["LASA_SHAPES", "LasaShape", "load_lasa_shape"]
