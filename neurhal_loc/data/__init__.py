"""RGB-D data: Frame records, dataset layouts, query lists and synthetic scenes."""

from .dataset import Dataset
from .frame import Frame
from .layouts import READERS, detect_layout, load_dataset
from .queries import load_queries

__all__ = ["Dataset", "Frame", "READERS", "detect_layout", "load_dataset", "load_queries"]
