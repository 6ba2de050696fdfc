"""Type stubs of kfalign's Rust extension (src/python.rs). Arrays are numpy arrays:
float64 unless named otherwise; N hits, T tracks, P planes, A alignables, D the
state dimension (4 without a field, 5 with q/p)."""
from typing import Any, Callable, Optional, Sequence, Tuple

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
I32 = npt.NDArray[np.int32]

STATUS_NAMES: list[str]
"""Track outcome names by code (the same list as TRACK_OUTCOMES)."""
TRACK_OUTCOMES: list[str]
VERTEX_OUTCOMES: list[str]
NDOF: int
"""The rigid-body dofs per alignable (len(DOF_NAMES))."""
DOF_NAMES: list[str]
GRADIENTS: list[str]
MEASUREMENT_KINDS: list[str]
"""The contract's measurement types by code."""
MEASUREMENT_DIMS: list[int]

class FitConfig:
    def __init__(self, mass: float = 0.13957, default_p: float = 10.0, max_iter: int = 10, tol_chi2: float = 1e-3,
                 seed_sigma: Tuple[float, float, float] = ..., material: bool = True,
                 max_hits_per_track: int = 1000) -> None: ...

class TrackBatch:
    """Hits of many tracks: track t is rows offsets[t]..offsets[t+1]."""
    def __init__(self, plane: I64, m: F64, sigma: F64, offsets: I64, p: F64, q: F64) -> None: ...
    @property
    def n_tracks(self) -> int: ...
    @property
    def n_hits(self) -> int: ...
    def __len__(self) -> int: ...
    def arrays(self) -> Tuple[I64, F64, F64, I64, F64, F64]:
        """The columns back as new arrays: (plane, m, sigma, offsets, p, q)."""

class AlignSpec:
    """What may move: plane_alignable (P,) int32, frame_origin (A, 3), frame_axes (A, 3, 3),
    par_index (A, NDOF) int64 (-1: not free), n_par free parameters; the gradient
    (marginal | profile | fixed) and where a track without a vertex begins (upstream |
    beam_line)."""
    def __init__(self, plane_alignable: I32, frame_origin: F64, frame_axes: F64, par_index: I64, n_par: int,
                 gradient: str = "marginal", tracks_from: str = "upstream") -> None: ...
    @property
    def n_par(self) -> int: ...
    @property
    def gradient(self) -> str: ...
    @property
    def tracks_from(self) -> str: ...

class VertexOptions:
    def __init__(self, max_chi2_ndf: float = ..., beamspot: Optional[Tuple[float, float, float, float]] = None,
                 mother_mass: Optional[float] = None, daughter_masses: Optional[Sequence[float]] = None) -> None: ...

class Detector:
    def __init__(self, origin: F64, rotation: F64, kind: I32, sigma: F64, x_over_x0: F64, bounds_kind: I32,
                 bounds: F64, field: Optional[F64] = None) -> None: ...
    @property
    def state_dim(self) -> int: ...
    @property
    def n_planes(self) -> int: ...
    def fit(self, batch: TrackBatch, fit: Optional[FitConfig] = None, threads: int = 0,
            global_cov: bool = False) -> dict:
        """status, chi2, ndf, niter, z (T,); state (T, D), covariance (T, D, D); residual, pull,
        r_diag (N, 2); hch_trace (T,) with global_cov."""
    def accumulate(self, batch: TrackBatch, spec: AlignSpec, max_chi2_ndf: float = ..., local: bool = False,
                   fit: Optional[FitConfig] = None, threads: int = 0, groups: Optional[I64] = None,
                   vertex: Optional[VertexOptions] = None, sparse: bool = False) -> dict:
        """b, M (or M_indptr, M_indices, M_data), chi2, ndf, tracks, hits; track_status, track_chi2,
        track_ndf; vertex_status, vertex_chi2, vertex_ndf, vertex_ntracks, vertex_position."""
    def vertex_fit(self, batch: TrackBatch, vertex: Optional[VertexOptions] = None,
                   fit: Optional[FitConfig] = None) -> dict: ...
    def track_model(self, batch: TrackBatch, spec: AlignSpec, track: int = 0,
                    fit: Optional[FitConfig] = None) -> dict: ...
    def vertex_model(self, batch: TrackBatch, spec: AlignSpec, vertex: VertexOptions, max_chi2_ndf: float = ...,
                     fit: Optional[FitConfig] = None) -> dict: ...
    def vertex_record(self, batch: TrackBatch, spec: AlignSpec, vertex: VertexOptions, max_chi2_ndf: float,
                      beamspot: Optional[Sequence[float]] = None, double: bool = False, check: bool = False,
                      fit: Optional[FitConfig] = None) -> dict: ...
    def vertex_records(self, batch: TrackBatch, groups: np.ndarray, spec: AlignSpec, vertex: VertexOptions,
                       max_chi2_ndf: float, beamspot: Optional[Sequence[float]] = None, double: bool = False,
                       threads: int = 1, fit: Optional[FitConfig] = None) -> dict: ...
    def track_covariance(self, batch: TrackBatch, track: int = 0, fit: Optional[FitConfig] = None) -> dict: ...

def sparse_ldlt_factor_values(n: int, indptr: I64, indices: I64, n_last: int = 0, perm: Optional[I64] = None,
                              amd_dense: Optional[float] = None, nd: bool = False) -> Tuple[int, float]:
    """(values of the LDL^T factor, flops of the factorisation) from the ordering (AMD, or
    nested dissection with nd) and the symbolic analysis alone."""

def group_hits(event: np.ndarray, track: np.ndarray, module: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A hits table grouped by track (int64 columns): (order, starts, duplicate_first), the
    rows sorted by (event, track) stably (the identity for a sorted table, one linear
    pass), the first sorted row of each track, and per row the earliest row of its track
    with the same module (-1: none)."""

def parse_plain_yaml(text: str, resolve: Callable[[str], Any], not_plain: Callable[[str], BaseException]) -> Any:
    """A plain YAML document as Python values (yaml-rust2's events; kfalign.io._rust_yaml):
    ``resolve(s)`` gives a plain scalar's value, once per distinct ``s``. Raises
    ``not_plain(reason)`` where the full loader must read it (anchors, aliases, tags, merge,
    duplicate, empty or complex keys, several documents, parse errors) and ValueError where
    yaml-rust2 and libyaml might read the text differently (tabs, CR, indicator characters, ...)."""

class LowerCsc:
    """The lower triangle of a symmetric CSC matrix, held in the core until SparseLdlt.from_lower."""
    def __init__(self, n: int, indptr: npt.NDArray[Any], indices: npt.NDArray[Any], data: F64) -> None: ...
    @property
    def nnz(self) -> int: ...

class SparseLdlt:
    """Sparse LDL^T of a symmetric (indefinite) matrix given in full as CSC (int32 or int64 indices)."""
    def __init__(self, n: int, indptr: npt.NDArray[Any], indices: npt.NDArray[Any], data: F64,
                 signs: npt.NDArray[np.int8], eps: float, delta: float, threads: int = 1, n_last: int = 0,
                 perm: Optional[I64] = None, amd_dense: Optional[float] = None, nd: bool = False) -> None: ...
    @staticmethod
    def from_lower(lower: LowerCsc, signs: npt.NDArray[np.int8], eps: float, delta: float, threads: int = 1,
                   n_last: int = 0, perm: Optional[I64] = None, amd_dense: Optional[float] = None,
                   nd: bool = False) -> "SparseLdlt": ...
    def inverse_entries(self, rows: I64, cols: I64) -> F64:
        """Entries of K^-1 by selected inversion (replaces the factor: no solve afterwards)."""
    @property
    def perm(self) -> I64: ...
    @property
    def selinv_workspace(self) -> int:
        """Values the selected inversion holds beside the factor (its largest supernode's blocks)."""
    @property
    def timings(self) -> Tuple[float, float]: ...
    @property
    def inverted(self) -> bool: ...
    def solve(self, b: F64, refine: int = 10, tol: float = 1e-14) -> Tuple[F64, float]: ...
    @property
    def n(self) -> int: ...
    @property
    def n_regularized(self) -> int: ...
    @property
    def factor_nnz(self) -> int: ...
    @property
    def pivots(self) -> F64: ...
