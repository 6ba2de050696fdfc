"""kfalign: track-based detector alignment with the Kalman-filter global covariance matrix.

Implements W. D. Hulsbergen, NIM A 600 (2009) 471. The workflow, module by module:

- ``kfalign.geometry`` / ``kfalign.io``: the detector and the contract's files
  (``read_geometry``, ``read_hits``, ``write_hits``, constants)
- ``kfalign.kalman``: a generic linear-Gaussian smoother with the global covariance (numpy)
- ``kfalign.fit``: the track fit on a detector (Rust core, parallel)
- ``kfalign.simulate``: built-in detectors and a track simulation
- ``kfalign.cli``: the ``kfalign`` command
"""
from .errors import InputError
from .fit import FitOptions, FitResult, fit
from .io import read_constants, read_geometry, read_hits, write_constants, write_geometry, write_hits

__all__ = [
    "InputError",
    "fit",
    "FitOptions",
    "FitResult",
    "read_geometry",
    "read_hits",
    "write_geometry",
    "write_hits",
    "read_constants",
    "write_constants",
]
__version__ = "0.1.0"
