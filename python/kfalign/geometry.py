"""Detector geometry: modules (sensor planes), pure scatterers, alignables.

Frames follow the data contract (shared spec/formats.md): a module's local axes
u, v, w are the columns of its rotation R (w is the sensor normal, the plane is
w = 0); orientation [a, b, c] means R = Rz(c) @ Ry(b) @ Rx(a).
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

try:
    from . import _core
except ImportError as e:  # pragma: no cover - only without a build
    raise ImportError("kfalign's Rust extension is not built: run `make build` (or `pip install .`)") from e

#: the contract's measurement types, in the order of their codes (defined once, in the core)
MEASUREMENTS = tuple(_core.MEASUREMENT_KINDS)
#: measured coordinates per measurement type
MEAS_DIM = dict(zip(MEASUREMENTS, _core.MEASUREMENT_DIMS))
#: an alignable's rigid-body dofs (defined once, in the core)
DOFS = tuple(_core.DOF_NAMES)
NDOF = len(DOFS)


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(b: float) -> np.ndarray:
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(c_: float) -> np.ndarray:
    c, s = np.cos(c_), np.sin(c_)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_orientation(a: float, b: float, c: float) -> np.ndarray:
    """R = Rz(c) @ Ry(b) @ Rx(a): active rotations about the global axes."""
    return rot_z(c) @ rot_y(b) @ rot_x(a)


@dataclass
class Module:
    """One sensor plane."""

    id: int
    position: np.ndarray  # (3,) global mm
    rotation: np.ndarray  # (3, 3), columns: local u, v, w in global coordinates
    measurement: str  # pixel | strip | radial | azimuthal
    resolution: np.ndarray  # (MEAS_DIM,) mm, or rad for azimuthal
    x_over_x0: float = 0.0
    bounds: Optional[dict] = None  # {"u": (lo, hi), "v": (lo, hi)} or {"r": (lo, hi), "phi": (lo, hi)}
    name: Optional[str] = None

    def __deepcopy__(self, memo):
        # field by field: the generic deepcopy took ~100 us a module (2 s for 20 000)
        out = Module(self.id, _copied(self.position, memo), _copied(self.rotation, memo), self.measurement,
                     _copied(self.resolution, memo), self.x_over_x0, _copied(self.bounds, memo), self.name)
        memo[id(self)] = out  # one copy of a module that a structure holds twice
        return out

    @property
    def normal(self) -> np.ndarray:
        return self.rotation[:, 2]

    @property
    def dim(self) -> int:
        return MEAS_DIM[self.measurement]


@dataclass
class Scatterer:
    """A material plane without measurement."""

    position: np.ndarray
    rotation: np.ndarray
    x_over_x0: float
    bounds: Optional[dict] = None


@dataclass
class Alignable:
    """A set of modules moved rigidly by delta = (Tx, Ty, Tz, Rx, Ry, Rz) in its frame."""

    name: str
    modules: list
    dofs: list = field(default_factory=lambda: list(DOFS))
    frame: str = "local"  # local: frame of its first module; global: mean position, global axes

    def __deepcopy__(self, memo):
        out = Alignable(self.name, _copied(self.modules, memo), _copied(self.dofs, memo), self.frame)
        memo[id(self)] = out
        return out


def _copied(x, memo):
    """A deep copy of a field: arrays, and lists or dicts of scalars and tuples of scalars (the
    usual contents) without the generic machinery; anything else by copy.deepcopy."""
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, list) and all(isinstance(v, (int, float, str, np.integer, np.floating)) for v in x):
        return list(x)
    if isinstance(x, dict) and all(isinstance(k, str) and isinstance(v, tuple)
                                   and all(isinstance(e, (int, float)) for e in v) for k, v in x.items()):
        return dict(x)
    return copy.deepcopy(x, memo)


@dataclass
class Geometry:
    name: str
    modules: list
    field: Optional[np.ndarray] = None  # (3,) tesla; None: no field
    # dataclasses.field: the attribute `field` above shadows the name inside this class body
    scatterers: list = dataclasses.field(default_factory=list)
    alignables: list = dataclasses.field(default_factory=list)
    constraints: dict = dataclasses.field(default_factory=dict)
    source: Optional[str] = None  # file it was read from, for messages

    def __post_init__(self):
        if not self.alignables:
            self.alignables = default_alignables(self.modules)

    def module_index(self) -> dict:
        """Module id -> index in self.modules."""
        return {m.id: i for i, m in enumerate(self.modules)}

    def module(self, module_id: int) -> Module:
        return self.modules[self.module_index()[module_id]]

    @property
    def state_dim(self) -> int:
        """4 (x, y, tx, ty) without field, 5 (with q/p) in a field."""
        return 4 if self.field is None else 5

    def alignable(self, name: str) -> Alignable:
        for a in self.alignables:
            if a.name == name:
                return a
        raise KeyError(name)


def default_alignables(modules) -> list:
    """The contract's default: every module is an alignable with all six dofs, local frame."""
    return [Alignable(name=m.name or f"mod{m.id:02d}", modules=[m.id]) for m in modules]
