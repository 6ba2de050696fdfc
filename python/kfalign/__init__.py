"""kfalign: track-based detector alignment with the Kalman-filter global covariance matrix.

Implements W. D. Hulsbergen, NIM A 600 (2009) 471.
"""
from .errors import InputError

__all__ = ["InputError"]
__version__ = "0.1.0"
