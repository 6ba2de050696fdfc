"""The interface between the alignment driver and where the tracks are fitted.

`kfalign.align.align` asks a backend, once per iteration, for the median track
chi2/ndf (the adaptive outlier cut) and for the normal equations b, M summed over
all tracks. Two implement it: `kfalign.align.LocalBackend` (this process, the Rust
core on all threads) and `kfalign.distributed.DaskBackend` (partitions of the
tracks on Dask workers, the sums added in a fixed order).
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

from .geometry import Geometry


@runtime_checkable
class Backend(Protocol):
    #: tracks dropped before fitting (bad input rows, counted by the caller)
    n_bad_input: int
    #: notes on the vertex grouping ({reason: count}), empty without vertices
    vertex_notes: dict
    #: whether `accumulate` can return the block-sparse M (sparse=True)
    supports_sparse: bool

    def median_chi2_ndf(self, geometry: Geometry) -> float:
        """The median chi2/ndf of the converged tracks fitted on `geometry`."""
        ...

    def accumulate(self, geometry: Geometry, spec: tuple, n_par: int, max_chi2_ndf: float, local: bool,
                   sparse: bool = False, gradient: str = "marginal", tracks_from: str = "upstream") -> dict:
        """Fit every track on `geometry` and sum the normal equations over the free
        parameters: the dict of `_core.Detector.accumulate` (b, M or its CSR arrays, chi2,
        ndf, hits per alignable, per-track and per-vertex outcomes). spec: the arrays
        (plane_alignable, frame_origin, frame_axes, par_index)."""
        ...
