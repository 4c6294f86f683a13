"""GSTCN vehicle trajectory prediction."""
__version__ = "0.1.0"
