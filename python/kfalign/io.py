"""Reading and writing the contract's files: geometry (YAML/JSON), hits (Parquet), constants (JSON)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class Hits:
    """The hits table as numpy columns (one entry per measurement row).

    Optional contract columns that are absent are filled: sigma_u, sigma_v, p
    with NaN (meaning: use the module resolution / the default momentum), q
    with 0, vertex with -1.
    """

    event: np.ndarray  # int64
    track: np.ndarray  # int64
    module: np.ndarray  # int32
    u: np.ndarray  # float64
    v: np.ndarray  # float64 (NaN for 1-D measurements)
    sigma_u: Optional[np.ndarray] = None
    sigma_v: Optional[np.ndarray] = None
    p: Optional[np.ndarray] = None
    q: Optional[np.ndarray] = None
    vertex: Optional[np.ndarray] = None
    source: Optional[str] = None

    def __post_init__(self):
        n = len(self.event)
        self.event = np.asarray(self.event, dtype=np.int64)
        self.track = np.asarray(self.track, dtype=np.int64)
        self.module = np.asarray(self.module, dtype=np.int32)
        self.u = np.asarray(self.u, dtype=np.float64)
        self.v = np.asarray(self.v, dtype=np.float64)
        nan = lambda: np.full(n, np.nan)
        self.sigma_u = nan() if self.sigma_u is None else np.asarray(self.sigma_u, dtype=np.float64)
        self.sigma_v = nan() if self.sigma_v is None else np.asarray(self.sigma_v, dtype=np.float64)
        self.p = nan() if self.p is None else np.asarray(self.p, dtype=np.float64)
        self.q = np.zeros(n, np.int8) if self.q is None else np.asarray(self.q, dtype=np.int8)
        self.vertex = np.full(n, -1, np.int64) if self.vertex is None else np.asarray(self.vertex, dtype=np.int64)
        for name in ("track", "module", "u", "v", "sigma_u", "sigma_v", "p", "q", "vertex"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Hits column {name!r} has length {len(getattr(self, name))}, expected {n}")

    def __len__(self) -> int:
        return len(self.event)
