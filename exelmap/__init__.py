"""exelmap: explainable, element-based HD-map change detection and update (after ExelMap, Wild et al. 2024)."""

__version__ = "0.1.0"
