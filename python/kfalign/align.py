"""Closed-form minimum-chi2 alignment with the Kalman global covariance.

Each iteration refits every track in the current geometry, accumulates the
normal equations b = sum D^T V^-1 r, M = sum D^T V^-1 R V^-1 D in Rust
(theory.md section 4), solves M delta = -b with the constraints
(kfalign.solve), and moves the alignables. Converged when the expected chi2
decrease per free parameter and the largest single-mode chi2 are small.
"""
from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from .backend import Backend
from .errors import InputError
from . import _core
from .fit import FitOptions, build_detector, prepare, track_batch
from .geometry import DOFS, NDOF, Alignable, Geometry
from .io import Hits, read_constants, write_constants, write_geometry
from .outputs import check_threads
from .schema import GRADIENTS, SPARSE_ERRORS, SPARSE_METHODS, TRACKS_FROM  # noqa: F401  (solver: gradient, method, errors, tracks_from: the values they take)
from . import moves
from . import solve as solver

#: status codes of the accumulation beyond the fit's own
# the outcome names by code, defined once in the core (alignment::group)
TRACK_STATUS = list(_core.TRACK_OUTCOMES)


@dataclass
class VertexOptions:
    """Vertex constraints in the alignment: tracks with the same (event, vertex) in the
    hits table are accumulated together with a common-vertex fit, without refitting them."""

    max_chi2_ndf: float = 10.0  # vertices above are rejected; their tracks are used alone
    min_tracks: int = 2
    max_tracks: int = 15  # larger vertices are split into sub-vertices of at most this many
    beam_spot: Optional[dict] = None  # {x, y, sigma_x, sigma_y}: vertex x, y measured by the beam
    mass: Optional[dict] = None  # {mother: M, daughters: [m1, m2]}: mass constraint (needs a field)

    @classmethod
    def from_dict(cls, d, src="config") -> "VertexOptions":
        """The ``vertex:`` section of a config (a mapping, or true), checked by the config's schema."""
        return AlignConfig.from_dict({"vertex": d}, src).vertex

    def validate(self, src="vertex") -> None:
        if not (self.max_chi2_ndf > 0):
            raise InputError(f"{src}: max_chi2_ndf must be > 0")
        if int(self.min_tracks) < 2:
            raise InputError(f"{src}: min_tracks must be >= 2 (a vertex of one track constrains nothing)")
        if int(self.max_tracks) < int(self.min_tracks):
            raise InputError(f"{src}: max_tracks must be >= min_tracks")
        if self.beam_spot is not None:
            bs = self.beam_spot
            miss = {"x", "y", "sigma_x", "sigma_y"} - set(bs)
            if miss:
                raise InputError(f"{src}: beam_spot needs {sorted(miss)}")
            if not (bs["sigma_x"] > 0 and bs["sigma_y"] > 0):
                raise InputError(f"{src}: beam_spot widths must be > 0")
        if self.mass is not None:
            m = self.mass
            if "mother" not in m or "daughters" not in m:
                raise InputError(f"{src}: mass needs mother and daughters")
            if not (float(m["mother"]) > 0) or any(not (float(x) >= 0) for x in m["daughters"]):
                raise InputError(f"{src}: masses must be positive")

    def core_kwargs(self, geometry) -> dict:
        """The keyword arguments of `_core.VertexOptions` (a dict, picklable for Dask)."""
        kw = {"max_chi2_ndf": float(self.max_chi2_ndf)}
        if self.beam_spot is not None:
            bs = self.beam_spot
            kw["beamspot"] = (float(bs["x"]), float(bs["y"]), float(bs["sigma_x"]), float(bs["sigma_y"]))
        if self.mass is not None:
            if geometry.field is None:
                raise InputError("vertex mass constraint: needs a magnetic field (momenta from q/p states); "
                                 "the geometry has field: none")
            kw["mother_mass"] = float(self.mass["mother"])
            kw["daughter_masses"] = [float(x) for x in self.mass["daughters"]]
        return kw


SPARSE_ABOVE = 4000

VERTEX_STATUS = list(_core.VERTEX_OUTCOMES)


@dataclass
class AlignConfig:
    """Everything the alignment can be told (the YAML config has the same keys)."""

    dofs: Optional[list] = None  # restrict the dofs of every alignable
    alignables: Optional[list] = None  # list of Alignable, replaces the geometry's
    fix: list = field(default_factory=list)  # alignables that do not move (added to the geometry's)
    lagrange: list = field(default_factory=list)  # [{alignables: spec, modes: [...], value: 0 | {mode: v}}]
    survey: list = field(default_factory=list)  # [{alignables: spec, dofs: [...], value: 0 | {dof: v}, sigma: s | {dof: s}}]
    max_iterations: int = 10
    delta_chi2_per_dof: float = 4.0
    # converged only when no eigenmode of M and no parameter moves by more than its
    # error in the last step (a weak mode, e.g. a z-scale, still moving is not converged)
    max_mode_chi2: float = 1.0
    max_step_sigma: float = 1.0
    # secant (Anderson) acceleration of the iterations once the steps are within a few
    # errors: a mode that converges linearly (the marginal gradient's expectation moves
    # with the geometry, which M does not see) is extrapolated to its limit
    accelerate: bool = True
    # tracks above are outliers, not accumulated; None: adaptive, max(10, 5 x the median
    # chi2/ndf of the previous iteration's tracks) so that a grossly misaligned start keeps its tracks
    max_chi2_ndf: Optional[float] = None
    min_hits: int = 10  # alignables with fewer hits are fixed (and reported)
    # the adaptive cut never accepts a track above this chi2/ndf (a garbage table whose median is huge)
    chi2_ndf_ceiling: float = 1.0e4
    eigenvalue_cut: Optional[float] = None
    precondition: bool = True
    local: bool = False  # block-diagonal second derivatives (the 'local' method), for comparison only
    # sparse normal equations and a sparse solve for large systems; None: when there are
    # more than SPARSE_ABOVE free parameters. No eigen-analysis, no full covariance then.
    sparse: Optional[bool] = None
    sparse_method: str = "ldlt"  # ldlt (sparse LDL^T, faer) | direct (sparse LU, SuperLU) | minres
    # the LDL^T's ordering: auto (nested dissection from schema.ND_FROM free parameters on, AMD
    # below) | amd (faer) | nested_dissection (METIS)
    sparse_ordering: str = "auto"
    errors: Optional[str] = None  # sparse solver: all | selected | none (None: see SPARSE_ERRORS)
    error_alignables: object = None  # errors: selected: the alignables (a selection, as in constraints)
    # the gradient's treatment of the scattering (theory section 8): marginal (unbiased: the
    # kinks move with their sensors, less the expectation of the gradient at the truth) |
    # profile (the exact gradient of the refitted chi2) | fixed (the scattering held: biased)
    gradient: str = "marginal"
    # where a track without a vertex begins, the end whose state the scattering has not
    # touched yet (the marginal gradient's reference, theory 8.2): upstream (at its lowest
    # z: beam telescopes, tracks entering from one side) | beam_line (at the end nearer to
    # where it passes closest to the z axis: a vertex detector around the interaction
    # region, whose backward tracks fly to lower z). A track in a vertex begins there.
    tracks_from: str = "upstream"
    fit: FitOptions = field(default_factory=FitOptions)
    vertex: "VertexOptions" = None  # vertex constraints (theory section 6); None: off

    # update: the update decision of `align --db` (kfalign.conditions.UpdatePolicy), read there
    KEYS = ("dofs", "alignables", "constraints", "cuts", "convergence", "solver", "fit", "vertex", "update")

    @classmethod
    def from_dict(cls, d: dict, src: str = "config") -> "AlignConfig":
        """The config from a YAML/JSON document, validated as a whole first (kfalign.schema:
        every key has a type and a range; errors name ``src`` and the key)."""
        from .schema import check_config

        s = check_config(d, src)
        d = d or {}
        c = cls()
        if s.dofs is not None:
            c.dofs = dof_list(s.dofs, f"{src}: dofs")
        if s.alignables is not None:
            c.alignables = [Alignable(name=a.name, modules=list(a.modules), dofs=dof_list(a.dofs, f"{src}: alignables[{i}].dofs"),
                                      frame=a.frame) for i, a in enumerate(s.alignables)]
            seen: dict = {}
            for i, a in enumerate(c.alignables):
                if a.name in seen:
                    raise InputError(f"{src}: alignables[{i}]: duplicate alignable name {a.name!r}, "
                                     f"also alignables[{seen[a.name]}]")
                seen[a.name] = i
        raw_cons = d.get("constraints") or {}
        if s.constraints is not None:
            if s.constraints.fix is not None:
                c.fix = list(s.constraints.fix)
            # the validated specs as written (their text names the constraints in the outputs)
            c.lagrange = list(raw_cons.get("lagrange") or [])
            c.survey = list(raw_cons.get("survey") or [])
        if s.cuts is not None:
            c.max_chi2_ndf = s.cuts.track_chi2_ndf
            c.min_hits = s.cuts.min_hits
            c.chi2_ndf_ceiling = s.cuts.track_chi2_ndf_ceiling
        if s.convergence is not None:
            for k in ("max_iterations", "delta_chi2_per_dof", "max_mode_chi2", "max_step_sigma", "accelerate"):
                setattr(c, k, getattr(s.convergence, k))
        if s.solver is not None:
            for k, attr in (("eigenvalue_cut", "eigenvalue_cut"), ("precondition", "precondition"),
                            ("local", "local"), ("sparse", "sparse"), ("method", "sparse_method"),
                            ("ordering", "sparse_ordering"), ("gradient", "gradient"), ("tracks_from", "tracks_from"), ("errors", "errors"), ("error_alignables", "error_alignables")):
                setattr(c, attr, getattr(s.solver, k))
        if s.vertex is not None:
            v = s.vertex
            c.vertex = VertexOptions(max_chi2_ndf=v.max_chi2_ndf, min_tracks=v.min_tracks, max_tracks=v.max_tracks,
                                     beam_spot=None if v.beam_spot is None else v.beam_spot.model_dump(),
                                     mass=None if v.mass is None else v.mass.model_dump())
        if s.fit is not None:
            for k in s.fit.model_fields_set:
                x = getattr(s.fit, k)
                setattr(c.fit, k, tuple(x) if k == "seed_sigma" and x is not None else x)
        c.check_errors(src)
        return c

    def to_dict(self) -> dict:
        """The config as the YAML document that from_dict reads (for checking one built in Python)."""
        import dataclasses

        d: dict = {}
        if self.dofs is not None:
            d["dofs"] = self.dofs
        if self.alignables is not None:
            d["alignables"] = [{"name": a.name, "modules": a.modules, "dofs": a.dofs, "frame": a.frame}
                               if isinstance(a, Alignable) else a for a in self.alignables]
        d["constraints"] = {"fix": self.fix, "lagrange": self.lagrange, "survey": self.survey}
        d["cuts"] = {"track_chi2_ndf": self.max_chi2_ndf, "track_chi2_ndf_ceiling": self.chi2_ndf_ceiling,
                     "min_hits": self.min_hits}
        d["convergence"] = {k: getattr(self, k) for k in ("max_iterations", "delta_chi2_per_dof", "max_mode_chi2",
                                                          "max_step_sigma", "accelerate")}
        d["solver"] = {"eigenvalue_cut": self.eigenvalue_cut, "precondition": self.precondition, "local": self.local,
                       "sparse": self.sparse, "method": self.sparse_method, "ordering": self.sparse_ordering,
                       "gradient": self.gradient,
                       "tracks_from": self.tracks_from, "errors": self.errors, "error_alignables": self.error_alignables}
        if isinstance(self.fit, FitOptions):
            f = dataclasses.asdict(self.fit)
            if isinstance(f.get("seed_sigma"), tuple):
                f["seed_sigma"] = list(f["seed_sigma"])
            d["fit"] = f
        else:
            d["fit"] = self.fit
        if self.vertex is not None:
            v = self.vertex
            d["vertex"] = (dataclasses.asdict(v) if isinstance(v, VertexOptions) else v)
            if isinstance(d["vertex"], dict):
                d["vertex"] = {k: x for k, x in d["vertex"].items() if x is not None}
        return d

    def check(self, src: str = "AlignConfig") -> None:
        """Check a config built in Python as a YAML one is checked (kfalign.schema): InputError naming the key."""
        from .schema import check_config

        check_config(self.to_dict(), src)
        self.check_errors(src)

    def check_errors(self, src: str = "config") -> None:
        if self.tracks_from not in TRACKS_FROM:
            raise InputError(f"{src}: solver.tracks_from must be one of {', '.join(TRACKS_FROM)}, got {self.tracks_from!r}")
        if self.errors is not None and self.errors not in SPARSE_ERRORS:
            raise InputError(f"{src}: solver.errors must be one of {', '.join(SPARSE_ERRORS)}, got {self.errors!r}")
        if self.errors == "selected" and self.error_alignables is None:
            raise InputError(f"{src}: solver.errors: selected needs solver.error_alignables (e.g. 'L*' or "
                             f"[mod01, mod02])")
        if self.error_alignables is not None and self.errors != "selected":
            raise InputError(f"{src}: solver.error_alignables is given but solver.errors is "
                             f"{self.errors or 'not set'} (set solver.errors: selected)")
        ea = self.error_alignables
        if ea is not None and not (isinstance(ea, str) or (isinstance(ea, list) and ea
                                                           and all(isinstance(x, str) for x in ea))):
            raise InputError(f"{src}: solver.error_alignables must be a name, a pattern or a list of them, "
                             f"got {ea!r}")

    def sparse_errors(self) -> tuple:
        """(the sparse solver's errors choice, why)."""
        if self.errors is not None:
            return self.errors, "solver: errors"
        if self.sparse_method == "ldlt":
            return "auto", ("the default with ldlt: every error by selected inversion of the factor (about twice "
                            "the factorisation's flops, 2-3x its time, in place) where its workspace fits in the "
                            "memory available, else none")
        return "none", (f"the default with method {self.sparse_method} (no factor to invert; "
                        f"solver: errors: all factorises once for them)")

    @classmethod
    def from_yaml(cls, path) -> "AlignConfig":
        """Read and validate a config file: YAML (kfalign's loader: YAML 1.2 numbers, so 1e-3
        is a number; duplicate keys refused) or JSON for .json."""
        from .io import _load_document

        return cls.from_dict(_load_document(path) or {}, str(path))


def dof_list(x, where: str) -> list:
    if isinstance(x, str):
        x = [s.strip() for s in x.split(",") if s.strip()]
    if not isinstance(x, (list, tuple)):
        raise InputError(f"{where}: must be a list of dofs ({', '.join(DOFS)}), got {x!r}")
    bad = [s for s in x if s not in DOFS]
    if bad:
        raise InputError(f"{where}: unknown dof(s) {bad}; known: {list(DOFS)}")
    return [d for d in DOFS if d in x]


@dataclass
class AlignResult:
    """Alignment constants (total deltas per alignable), their covariance and the history."""

    deltas: dict  # name -> np.ndarray(6), Tx..Rz in the alignable's frame
    parameters: list  # [(name, dof)] free parameters, the order of `covariance`
    covariance: np.ndarray
    history: list  # one dict per iteration
    solution: object  # the last kfalign.solve.Solution (eigen-analysis)
    converged: bool
    fixed_low_hits: list  # alignables fixed for having too few hits
    geometry: Geometry = field(repr=False)
    nominal: Geometry = field(repr=False)
    frames: dict = field(repr=False)
    track_status: dict = field(default_factory=dict)  # reason -> count in the last iteration
    vertex_status: dict = field(default_factory=dict)  # vertices used / rejected (reason) in the last iteration
    vertices: dict = field(default_factory=dict, repr=False)  # per-vertex arrays of the last iteration
    gauge: Optional[dict] = field(default=None, repr=False)  # the constraints it was solved in (kfalign.compare)
    last_step: Optional[tuple] = field(default=None, repr=False)  # (params, Newton step, applied step): --resume
    #: the path `align` wrote this result to (its checkpoint after the last iteration), if any
    written_to: Optional[str] = field(default=None, repr=False)
    #: {name, digest} of `geometry` (kfalign.digests.geometry_ref), formed once per run
    geometry_ref: Optional[dict] = field(default=None, repr=False)

    @property
    def errors(self) -> np.ndarray:
        if self.covariance is None:  # sparse solve: the errors alone
            return np.asarray(self.solution.errors)
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    def constants(self) -> dict:
        """{name: {delta, error}}; an alignable whose errors were not computed (solver: errors:
        selected or none) has no 'error'."""
        names = [al.name for al in self.geometry.alignables]
        row = {n: i for i, n in enumerate(names)}
        # every alignable's deltas and errors as two arrays (one conversion each, not one per value)
        D = np.zeros((len(names), NDOF))
        for n, dv in self.deltas.items():
            if n in row:
                D[row[n]] = np.asarray(dv, dtype=np.float64).reshape(NDOF)
        E = np.zeros((len(names), NDOF))
        col = {d: i for i, d in enumerate(DOFS)}
        if len(self.parameters):
            rows = np.array([row.get(a, -1) for a, _ in self.parameters])
            cols = np.array([col[d] for _, d in self.parameters])
            keep = rows >= 0
            E[rows[keep], cols[keep]] = np.asarray(self.errors, dtype=np.float64)[keep]
        finite = np.isfinite(E).all(axis=1)
        out = {}
        for n, dv, ev, ok in zip(names, D.tolist(), E.tolist(), finite.tolist()):
            out[n] = {"delta": dict(zip(DOFS, dv))}
            if ok:
                out[n]["error"] = dict(zip(DOFS, ev))
        return out

    def write(self, path) -> None:
        """The contract's constants JSON (delta, error, parameters, covariance), and beside it
        PATH.history.json: the iterations and the last eigen-analysis (for reports and --resume)."""
        from .digests import geometry_ref

        write_constants(path, self.constants(), [f"{a}.{d}" for a, d in self.parameters], self.covariance,
                        geometry=self.geometry_ref or geometry_ref(self.geometry), gauge=self.gauge,
                        errors=getattr(self.solution, "errors_computed", "all"))
        sol = self.solution
        eigen = {"eigenvalues": [float(w) for w in sol.eigenvalues], "mode_chi2": [float(c) for c in sol.mode_chi2],
                 "weak_modes": list(sol.weak_modes), "dropped_modes": list(sol.dropped_modes)}
        _write_sidecar(path, self.history, self.converged, eigen, self.fixed_low_hits, self.last_step)
        if self.vertices and len(self.vertices.get("vertex_status", [])):
            import pyarrow as pa
            import pyarrow.parquet as pq

            v = self.vertices
            pos = np.asarray(v["vertex_position"])
            t = pa.table({"status": pa.array([VERTEX_STATUS[s] for s in v["vertex_status"]]),
                          "chi2": pa.array(v["vertex_chi2"]), "ndf": pa.array(v["vertex_ndf"], pa.int32()),
                          "ntracks": pa.array(v["vertex_ntracks"], pa.int32()),
                          "x": pa.array(pos[:, 0]), "y": pa.array(pos[:, 1]), "z": pa.array(pos[:, 2])})
            from .io import _atomic_write

            _atomic_write(str(path) + ".vertices.parquet", lambda f: pq.write_table(t, f))

    def aligned_geometry(self) -> Geometry:
        return moves.apply_deltas(self.nominal, self.deltas, frames=self.frames)

    def write_geometry(self, path) -> None:
        write_geometry(self.aligned_geometry(), path)

    def summary_table(self, max_rows: Optional[int] = None) -> str:
        """Per alignable: the free dofs' delta +- error. max_rows: with more alignables, only
        those whose largest free dof is the most significant (|delta| / error; |delta| without
        errors), in their order, and a last line saying how many are left out."""
        lines = [f"{'alignable':12s} " + " ".join(f"{d:>20s}" for d in DOFS)]
        err = {(a, d): e for (a, d), e in zip(self.parameters, self.errors)}
        als = list(self.geometry.alignables)
        if max_rows is not None and len(als) > max_rows:
            def size(al):
                dv = self.deltas.get(al.name, np.zeros(NDOF))
                v = [abs(dv[i]) / e if np.isfinite(e := err[(al.name, d)]) and e > 0 else abs(dv[i])
                     for i, d in enumerate(DOFS) if (al.name, d) in err]
                return max(v, default=-1.0)
            keep = set(sorted(range(len(als)), key=lambda k: -size(als[k]))[:max_rows])
            left = len(als) - len(keep)
            als = [a for k, a in enumerate(als) if k in keep]
        else:
            left = 0
        for al in als:
            dv = self.deltas.get(al.name, np.zeros(NDOF))
            cells = []
            for i, d in enumerate(DOFS):
                if (al.name, d) in err:
                    scale, unit = (1e3, "um") if i < 3 else (1e3, "mrad")
                    cells.append(f"{scale * dv[i]:9.2f} +-{scale * err[(al.name, d)]:6.2f}{unit:>4s}")
                else:
                    cells.append(f"{'-':>20s}")
            lines.append(f"{al.name:12s} " + " ".join(cells))
        if left:
            lines.append(f"... and {left} more alignables (the largest steps shown; all in the constants file)")
        return "\n".join(lines)


def _step_record(last):
    """The previous iteration's Newton and applied steps (the accelerator's state), for --resume."""
    params, newton, applied = last
    return {"parameters": [f"{a}.{d}" for a, d in params], "newton": [float(x) for x in newton],
            "applied": [float(x) for x in applied]}


def _step_from_record(rec):
    try:
        params = [tuple(p.rsplit(".", 1)) for p in rec["parameters"]]
        return params, np.asarray(rec["newton"], float), np.asarray(rec["applied"], float)
    except (KeyError, TypeError, ValueError, AttributeError):
        return None


def _sidecar_path(path) -> str:
    return str(path) + ".history.json"


def _write_sidecar(path, history, converged, eigen=None, fixed_low_hits=(), last_step=None) -> None:
    from .io import _atomic_write

    text = json.dumps({"history": history, "converged": converged, "eigen": eigen or {},
                       **({"last_step": _step_record(last_step)} if last_step is not None else {}),
                       "fixed_low_hits": list(fixed_low_hits)}, indent=1, default=float)
    _atomic_write(_sidecar_path(path), lambda f: f.write(text.encode("utf-8")))


def _alignables(geometry: Geometry, config: AlignConfig) -> list:
    # copies (the run restricts their dofs); explicit: deepcopy costs ~100 us per alignable
    als = [Alignable(name=a.name, modules=list(a.modules), dofs=list(a.dofs), frame=a.frame)
           for a in (config.alignables if config.alignables is not None else geometry.alignables)]
    ids = {m.id for m in geometry.modules}
    owner = {}
    for a in als:
        bad = [m for m in a.modules if m not in ids]
        if bad:
            raise InputError(f"alignable {a.name!r}: unknown module id(s) {bad}")
        if config.dofs is not None:
            a.dofs = [d for d in a.dofs if d in config.dofs]
        if a.dofs:
            for m in a.modules:
                if m in owner:
                    raise InputError(f"module {m} belongs to two alignables with free dofs: {owner[m]!r} and {a.name!r}")
                owner[m] = a.name
    return als


def spec_arrays(geometry: Geometry, alignables: list, frames: dict, params: list):
    idx = geometry.module_index()
    nplanes = len(geometry.modules) + len(geometry.scatterers)
    plane_al = np.full(nplanes, -1, np.int32)
    names = [a.name for a in alignables]
    fo = np.zeros((len(names), 3))
    fa = np.zeros((len(names), 3, 3))
    pi = np.full((len(names), NDOF), -1, np.int64)
    pindex = {p: i for i, p in enumerate(params)}
    for k, a in enumerate(alignables):
        o, q = frames[a.name]
        fo[k], fa[k] = o, q
        for m in a.modules:
            if any(pindex.get((a.name, d)) is not None for d in DOFS):
                plane_al[idx[m]] = k
        for j, d in enumerate(DOFS):
            if (a.name, d) in pindex:
                pi[k, j] = pindex[(a.name, d)]
    return plane_al, fo, fa, pi


def build_constraints(geometry, nominal, alignables, params, config, fixed) -> tuple:
    """Lagrange constraints and survey penalties over the free params."""
    cons = []
    geo_c = dict(geometry.constraints or {})
    lag = list(geo_c.get("lagrange", []) or []) + list(config.lagrange or [])
    for i, spec in enumerate(lag):
        if not isinstance(spec, dict):
            raise InputError(f"constraints.lagrange[{i}]: must be a mapping with alignables and modes, "
                             f"got {spec!r}; e.g. constraints: {{lagrange: [{{alignables: all, modes: [Tx, Ty]}}]}}")
        names = moves.select_alignables(nominal, spec.get("alignables", "all"))
        names = [n for n in names if n not in fixed]
        modes = spec.get("modes", list(moves.ALL_MODES))
        unknown = [m for m in modes if m not in moves.ALL_MODES]
        if unknown:
            raise InputError(f"constraints.lagrange[{i}]: unknown mode(s) {unknown}; known: {list(moves.ALL_MODES)}")
        mnames, G = moves.mode_constraints(nominal, names, params, modes)
        val = spec.get("value", 0.0)
        for mname, row in zip(mnames, G):
            v = float(val.get(mname, 0.0)) if isinstance(val, dict) else float(val)
            cons.append(solver.Constraint(name=f"{mname} of {spec.get('alignables', 'all')}", row=row, value=v,
                                          mode=mname, members=tuple(names)))
    surv = []
    pindex = {p: i for i, p in enumerate(params)}
    sv = list(geo_c.get("survey", []) or []) + list(config.survey or [])
    for i, spec in enumerate(sv):
        names = moves.select_alignables(nominal, spec.get("alignables", spec.get("alignable", "all")))
        dofs = dof_list(spec.get("dofs", spec.get("dof", list(DOFS))), f"constraints.survey[{i}].dofs")
        if "sigma" not in spec:
            raise InputError(f"constraints.survey[{i}]: needs sigma")
        for n in names:
            for d in dofs:
                if (n, d) not in pindex:
                    continue
                val = spec.get("value", 0.0)
                sig = spec["sigma"]
                v = float(val.get(d, 0.0)) if isinstance(val, dict) else float(val)
                s = float(sig.get(d)) if isinstance(sig, dict) else float(sig)
                surv.append(solver.Survey(param_index=pindex[(n, d)], value=v, sigma=s))
    return cons, surv


def _gauge(alignables, frames, params, fixed, geometry, config, cons, surv) -> dict:
    """The record of the gauge (kfalign.compare) written with the constants."""
    from .compare import gauge_record

    lag = list((geometry.constraints or {}).get("lagrange", []) or []) + list(config.lagrange or [])
    return gauge_record(alignables, frames, params, fixed, lag, cons, surv)


class LocalBackend:  # implements kfalign.backend.Backend
    """Fits and accumulates in this process (Rust, all threads). A backend turns a
    geometry and an alignment spec into the summed normal equations; see
    kfalign.distributed for one that spreads the tracks over Dask workers."""

    supports_sparse = True

    def __init__(self, geometry: Geometry, hits: Hits, options: FitOptions, threads: Optional[int] = None,
                 vertex: Optional[VertexOptions] = None):
        from .outputs import check_threads

        threads = check_threads(threads, "threads")
        if vertex is not None:
            vertex.validate()
            if hits is not None and len(hits) and not np.any(hits.vertex >= 0):
                raise InputError(f"{hits.source or 'hits'}: a vertex constraint needs the hits' vertex column, and "
                                 "no hit has a vertex id (the column is absent or all -1)")
        self.prep = prepare(geometry, hits, options, on_bad="fail")
        prep = self.prep
        good = np.array([b is None for b in prep.bad], bool)
        self.vertex = vertex
        self.vertex_notes: dict = {}
        gidx = np.flatnonzero(good)
        self.groups = None
        if vertex is not None:
            gidx, self.groups, self.vertex_notes = vertex_groups(hits, prep, gidx, vertex)
        lens = prep.offsets[gidx + 1] - prep.offsets[gidx]
        from .fit import hit_ranges

        rows = hit_ranges(prep.offsets[gidx], lens)
        off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        # the batch is built once and fitted in every iteration; it holds the hits, so the
        # prepared per-hit columns are let go
        self.batch = track_batch(prep.plane[rows], prep.m[rows], prep.sigma[rows], off, prep.p[gidx], prep.q[gidx])
        del rows
        prep.plane = prep.m = prep.sigma = prep.order = None
        self.n_bad_input = int((~good).sum())
        self.first_bad = next((b for b in prep.bad if b is not None), None)
        self.threads = int(threads or 0)
        self.core_kw = options.core_kwargs()
        self.vertex_kw = {} if vertex is None else {"groups": self.groups,
                                                    "vertex": _core.VertexOptions(**vertex.core_kwargs(geometry))}

    def close(self) -> None:
        """Nothing to release (the interface of kfalign.distributed's backend)."""

    @property
    def hit_args(self) -> tuple:
        """(plane, m, sigma, offsets, p, q) of the good tracks in the batch's order (new arrays
        from the batch, which holds them for the fits)."""
        return tuple(self.batch.arrays())

    def median_chi2_ndf(self, geometry: Geometry) -> float:
        f = build_detector(geometry).fit(self.batch, threads=self.threads, **self.core_kw)
        ok = (f["status"] == 0) & (f["ndf"] > 0)
        return float(np.median(f["chi2"][ok] / f["ndf"][ok])) if ok.any() else 1.0

    def accumulate(self, geometry: Geometry, spec: tuple, n_par: int, max_chi2_ndf: float, local: bool,
                   sparse: bool = False, gradient: str = "marginal", tracks_from: str = "upstream") -> dict:
        det = build_detector(geometry)
        return det.accumulate(self.batch, _core.AlignSpec(*spec, n_par, gradient=gradient, tracks_from=tracks_from),
                              max_chi2_ndf=max_chi2_ndf,
                              local=local, threads=self.threads, sparse=sparse, **self.core_kw, **self.vertex_kw)


def _accelerated_step(sol, params, prev, enabled: bool, linear_sigma: float = 3.0, max_factor: float = 20.0):
    """The step to apply: the Newton step f_k, or once it is within `linear_sigma` errors
    of every parameter (the linear regime) the Anderson(1) / secant step of the fixed-point
    iteration, f_k - gamma (dx + df) with df = f_k - f_{k-1}, dx the previous applied step
    and gamma = <df, f_k> / <df, df> in the metric of the errors: a mode converging
    linearly with ratio rho is moved to its limit f_k / (1 - rho). Constraint rows stay
    satisfied (every term lies in their null space). Returns (step, accelerated)."""
    f = np.asarray(sol.delta, float)
    if not enabled or prev is None or prev[0] != list(params) or not np.all(np.isfinite(f)):
        return f, False
    err = np.asarray(sol.errors, float)
    ok = np.isfinite(err) & (err > 0)
    if not ok.any() or np.max(np.abs(f[ok]) / err[ok]) > linear_sigma:
        return f, False
    w = np.where(ok, 1.0 / np.where(ok, err, 1.0) ** 2, 0.0)
    df = f - prev[1]
    den = float(np.sum(w * df * df))
    if not den > 0:
        return f, False
    gamma = float(np.sum(w * df * f)) / den
    cand = f - gamma * (prev[2] + df)
    norm = lambda v: float(np.sqrt(np.sum(w * v * v)))  # noqa: E731
    if not np.all(np.isfinite(cand)) or norm(cand) > max_factor * max(norm(f), 1e-300):
        return f, False
    return cand, True


def track_outcomes(status, n_bad_input: int = 0, cut: Optional[float] = None) -> str:
    """'tracks: N; ok: a, outlier (chi2/ndf above C): b, ...': the real reason a fit gave nothing."""
    st = np.asarray(status, np.int64)
    counts = {TRACK_STATUS[k]: int(c) for k, c in enumerate(np.bincount(st, minlength=len(TRACK_STATUS))) if c}
    if "outlier" in counts and cut is not None:
        counts[f"outlier (chi2/ndf above {cut:.4g})"] = counts.pop("outlier")
    if n_bad_input:
        counts["bad input"] = int(n_bad_input)
    total = len(st) + int(n_bad_input)
    return f"tracks: {total}" + ("; " + ", ".join(f"{k}: {v}" for k, v in counts.items()) if counts else "")


def _read_sidecar(path: str) -> dict:
    """The history sidecar of --resume; InputError (naming it) if it is not one."""
    try:
        with open(path) as f:
            side = json.load(f)
    except OSError as e:
        raise InputError(f"{path}: cannot read the history sidecar: {e.strerror or e}") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: corrupt history sidecar (not JSON: {e}); remove it to resume without "
                         "the history, or start again without --resume") from None
    if not isinstance(side, dict) or not isinstance(side.get("history", []), list) or \
            not all(isinstance(h, dict) for h in side.get("history", [])):
        raise InputError(f"{path}: corrupt history sidecar (expected a mapping with a list 'history' of "
                         "iterations); remove it, or start again without --resume")
    side.setdefault("history", [])
    return side


def _check_resume(out: str, prev: dict, geo_al: Geometry, names: list) -> None:
    """--resume continues only the same problem: refuse constants of another geometry or alignables."""
    from .digests import geometry_ref

    ref = geometry_ref(geo_al)
    g = prev.get("geometry")
    if g is not None and g.get("digest") != ref["digest"]:
        raise InputError(f"{out}: --resume: these constants belong to another geometry or set of alignables "
                         f"({g.get('name')!r}, {g['digest'][:19]}...) than this run's ({ref['name']!r}, "
                         f"{ref['digest'][:19]}...); give another --out, or drop --resume to start again")
    have, want = set(prev["alignables"]), set(names)
    if have != want:
        extra, missing = sorted(have - want), sorted(want - have)
        raise InputError(f"{out}: --resume: its alignables are not this run's (not in the run: "
                         f"{extra[:5]}{'...' if len(extra) > 5 else ''}; missing: {missing[:5]}"
                         f"{'...' if len(missing) > 5 else ''}); give another --out, or drop --resume")


def fix_low_hits(alignables, names, hits, params, fixed, fixed_low_hits, min_hits, log):
    """Fix (in `fixed`, recorded in `fixed_low_hits`) the free alignables with fewer than
    `min_hits` hits; the new free parameters, or None when nothing changed."""
    counts = dict(zip(names, hits))
    free = {p[0] for p in params}
    low = [n for n in names if n not in fixed and n in free and counts[n] < min_hits]
    if not low:
        return None
    fixed.update(low)
    fixed_low_hits.extend(low)
    log(f"fixed {len(low)} alignable(s) with fewer than {min_hits} hits: {', '.join(low)}")
    params = [(a.name, d) for a in alignables if a.name not in fixed for d in a.dofs]
    if not params:
        raise InputError("nothing to align: every alignable has too few hits")
    return params


def _accumulate(backend: Backend, geometry, spec, n_par, cut, local, sparse, gradient="marginal",
                tracks_from="upstream") -> dict:
    kw = {"gradient": gradient, "tracks_from": tracks_from}
    if not sparse:
        return backend.accumulate(geometry, spec, n_par, cut, local, **kw)
    if not getattr(backend, "supports_sparse", False):
        raise InputError(f"{type(backend).__name__} does not support the sparse normal equations "
                         f"({n_par} parameters); run it in one process or add to the config: solver: {{sparse: false}}")
    return backend.accumulate(geometry, spec, n_par, cut, local, sparse=True, **kw)


def step_map(params, deltas, inverse: bool = True):
    """J^-1 (or J) over the free params, as a sparse block-diagonal matrix, or None where J = 1.

    J (per alignable, moves.compose_jacobian restricted to its free dofs) maps a step of
    the free dofs, composed after the current deltas, to the change of the total deltas:
    with a rotation free and the alignable translated (the planes off their nominal z),
    a rotation step about the frame origin also moves the translations. The derivatives
    are taken with respect to the step; the solve is done in the total deltas, whose
    covariance the constants report and on which the constraints and survey are stated.
    """
    import scipy.sparse as sps

    by_name: dict = {}
    for i, (n, d) in enumerate(params):
        by_name.setdefault(n, []).append((i, DOFS.index(d)))
    n_par = len(params)
    rows, cols, vals = [np.arange(n_par)], [np.arange(n_par)], [np.ones(n_par)]
    for n, entries in by_name.items():
        dof = np.array([e[1] for e in entries])
        # without a free rotation, or at zero deltas, the block is 1 (the diagonal above)
        if dof.max() < 3 or not np.any(deltas[n]):
            continue
        Jb = moves.compose_jacobian(deltas[n])[np.ix_(dof, dof)]
        eye = np.eye(len(dof))
        if np.array_equal(Jb, eye):
            continue
        idx = np.array([e[0] for e in entries])
        blk = (np.linalg.inv(Jb) if inverse else Jb) - eye
        rows.append(np.repeat(idx, len(idx)))
        cols.append(np.tile(idx, len(idx)))
        vals.append(blk.ravel())
    if len(vals) == 1:
        return None
    return sps.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_par, n_par))


def sparse_normal_matrix(acc: dict, n_par: int):
    """M of a sparse accumulation (``accumulate(..., sparse=True)``: the CSR arrays
    M_data, M_indices, M_indptr of the full symmetric M) as a scipy.sparse CSR matrix,
    without copying the arrays."""
    import scipy.sparse as sps

    return sps.csr_matrix((acc["M_data"], acc["M_indices"], acc["M_indptr"]), shape=(n_par, n_par))


def vertex_groups(hits: Hits, prep, gidx: np.ndarray, vo: VertexOptions):
    """Order the good tracks so that the tracks of each (event, vertex) are contiguous,
    split vertices above max_tracks into nearly equal sub-vertices, and return
    (track order, group offsets over it, notes). Tracks without a vertex are groups of one."""
    notes: dict = {}
    first = prep.order[prep.offsets[:-1]] if len(prep.offsets) > 1 else np.zeros(0, np.int64)
    vtx = hits.vertex[first] if len(first) else np.zeros(0, np.int64)
    # the vertex id must be the same on all hits of a track
    if len(prep.order):
        t_of = np.repeat(np.arange(len(first)), np.diff(prep.offsets))
        incons = hits.vertex[prep.order] != vtx[t_of]
        if incons.any():
            k = int(np.flatnonzero(incons)[0])
            row = int(prep.order[k])
            raise InputError(f"{hits.source or 'hits'}: row {row} (event {int(hits.event[row])}, track "
                             f"{int(hits.track[row])}): vertex differs between the hits of the track")
    ev = prep.event[gidx]
    vx = vtx[gidx]
    key_v = np.where(vx >= 0, vx, -1)
    # within an event: single tracks first, then each vertex's tracks
    order = np.lexsort((prep.track[gidx], key_v < 0, key_v, ev))
    g = gidx[order]
    ev, kv = ev[order], key_v[order]
    starts = [0]
    n_single_vertex = 0
    n_split = 0
    i = 0
    n = len(g)
    while i < n:
        if kv[i] < 0:
            i += 1
            starts.append(i)
            continue
        j = i
        while j < n and ev[j] == ev[i] and kv[j] == kv[i]:
            j += 1
        size = j - i
        if size < vo.min_tracks:
            n_single_vertex += 1
            for k in range(i + 1, j + 1):
                starts.append(k)
        else:
            parts = -(-size // int(vo.max_tracks))
            if parts > 1:
                n_split += 1
            # split points relative to the vertex's own start: independent of what precedes it
            bounds = i + np.linspace(0, j - i, parts + 1).round().astype(int)
            starts.extend(int(b) for b in bounds[1:])
        i = j
    groups = np.array(sorted(set(starts)), np.int64)
    # a vertex id that appears in several events names a different vertex in each (per event)
    ids = vx[vx >= 0]
    evs = prep.event[gidx][vx >= 0]
    if len(ids):
        pairs = np.unique(np.stack([ids, evs], 1), axis=0)
        reused = int(np.sum(np.bincount(np.unique(pairs[:, 0], return_inverse=True)[1]) > 1))
        if reused:
            notes["vertex ids used in several events (grouped per event)"] = reused
    if n_single_vertex:
        notes[f"vertices with fewer than {vo.min_tracks} tracks (tracks used alone)"] = n_single_vertex
    if n_split:
        notes[f"vertices split into sub-vertices of at most {vo.max_tracks} tracks"] = n_split
    return g, groups, notes


def _first_duplicate(names):
    seen = set()
    for n in names:
        if n in seen:
            return n
        seen.add(n)
    return None


def _as_names(x) -> list:
    """A list of alignable names; one name (a string) is that name, not its letters."""
    if x is None:
        return []
    if isinstance(x, str):
        return [x]
    out = list(x)
    bad = [n for n in out if not isinstance(n, str)]
    if bad:
        raise InputError(f"constraints.fix: expected alignable names (strings), got {bad[0]!r}")
    return out


def _names(cons: dict) -> dict:
    return {k: (_as_names(v) if k == "fix" else v) for k, v in cons.items()}


def _check_constraint_specs(geometry: Geometry, geo_al: Geometry, config: "AlignConfig") -> None:
    """Before any work: the constraints of the geometry and of the config are well typed
    (kfalign.schema) and every alignable selection in them matches an alignable."""
    from .schema import check_constraints

    src = f"{geometry.source or 'geometry'}: constraints"
    check_constraints(geometry.constraints or {}, src)
    check_constraints({"lagrange": list(config.lagrange or []), "survey": list(config.survey or [])},
                      "config: constraints")
    geo_c = geometry.constraints or {}
    for key in ("lagrange", "survey"):
        for i, spec in enumerate(list(geo_c.get(key, []) or []) + list(getattr(config, key) or [])):
            sel = spec.get("alignables", spec.get("alignable", "all")) if key == "survey" else spec.get("alignables", "all")
            try:
                moves.select_alignables(geo_al, sel)
            except InputError as e:
                raise InputError(f"constraints.{key}[{i}]: {e}") from None


def setup_run(geometry: Geometry, config: AlignConfig, start: Optional[dict] = None):
    """What an alignment run moves: (alignables, the geometry with them, their names,
    the fixed ones, their nominal frames, the start deltas)."""
    alignables = _alignables(geometry, config)
    geo_al = copy.copy(geometry)
    geo_al.alignables = alignables
    names = [a.name for a in alignables]
    dup = _first_duplicate(names)
    if dup is not None:
        raise InputError(f"alignables: duplicate alignable name {dup!r}")
    _check_constraint_specs(geometry, geo_al, config)
    fix = list(_names(geometry.constraints or {}).get("fix", []) or []) + _as_names(config.fix)
    name_set = set(names)
    unknown = [f for f in fix if f not in name_set]
    if unknown:
        raise InputError(f"constraints.fix: unknown alignable(s) {unknown}")
    frames = moves.frames_of(geometry, alignables)
    deltas = {n: np.zeros(NDOF) for n in names}
    for n, v in (start or {}).items():
        if n not in deltas:
            raise InputError(f"start constants: unknown alignable {n!r}")
        deltas[n] = np.asarray(v, float).reshape(NDOF).copy()
    return alignables, geo_al, names, fix, frames, deltas


def align(geometry: Geometry, hits: Hits, dofs=None, config: Optional[AlignConfig] = None, threads: Optional[int] = None,
          start: Optional[dict] = None, out: Optional[str] = None, resume: bool = False, progress: bool = False,
          log: Optional[Callable[[str], None]] = None, iterations: Optional[int] = None,
          backend=None, vertex_constraint: bool = False) -> AlignResult:
    """Align `geometry` with the tracks in `hits`.

    dofs: restrict the free dofs of every alignable (e.g. ["Tx", "Ty", "Rz"]).
    config: AlignConfig (constraints, cuts, convergence, solver, fit options).
    start: name -> 6-vector of start deltas. out: constants file written atomically
    after each iteration; resume: continue from it. backend: where tracks are fitted
    and accumulated (default LocalBackend; `hits` may then be None).
    """
    config = copy.deepcopy(config) if config is not None else AlignConfig()
    if dofs is not None:
        config.dofs = dof_list(dofs, "dofs")
    if iterations is not None:
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)):
            raise InputError(f"iterations must be an integer >= 1, got {iterations!r}")
        config.max_iterations = int(iterations)
    config.check()
    log = log or (lambda s: None)
    nominal = geometry
    alignables, geo_al, names, fix, frames, deltas = setup_run(geometry, config, start)
    history: list = []
    resumed_step = None
    threads = check_threads(threads, "threads")
    if out:
        from .outputs import check_dir_writable

        check_dir_writable(out, "out")  # before iteration 1, not after it
    if resume and out and os.path.exists(out):
        prev = read_constants(out)
        _check_resume(out, prev, geo_al, names)
        for n, a in prev["alignables"].items():
            if n in deltas:
                deltas[n] = np.array([a["delta"].get(d, 0.0) for d in DOFS])
        if os.path.exists(_sidecar_path(out)):
            side = _read_sidecar(_sidecar_path(out))
            history = side["history"]
            if side.get("last_step") is not None:
                resumed_step = _step_from_record(side["last_step"])
        log(f"resuming from {out} after {len(history)} iteration(s)")

    if vertex_constraint and config.vertex is None:
        config.vertex = VertexOptions()
    if config.vertex is not None:
        config.vertex.validate()
    backend = backend or LocalBackend(geometry, hits, config.fit, threads, vertex=config.vertex)
    if not isinstance(backend, Backend):
        raise InputError(f"backend {type(backend).__name__}: not a kfalign.backend.Backend (needs n_bad_input, "
                         f"vertex_notes, supports_sparse, median_chi2_ndf and accumulate)")
    n_bad_input = backend.n_bad_input

    fixed = set(fix)
    fixed_low_hits: list = []
    from .digests import geometry_ref

    geo_ref = geometry_ref(geo_al)  # what the constants belong to: the same for every iteration
    median_chi2_ndf = None
    sol = None
    converged = False
    start_it = len(history)
    prev_step = resumed_step  # (params, Newton step, applied step) of the previous iteration
    for it in range(start_it, start_it + config.max_iterations):
        t0 = time.perf_counter()
        params = [(a.name, d) for a in alignables if a.name not in fixed for d in a.dofs]
        if not params:
            raise InputError("nothing to align: every alignable is fixed or has no free dofs")
        cur = moves.apply_deltas(geo_al, deltas, frames=frames)
        if config.max_chi2_ndf is not None:
            cut = float(config.max_chi2_ndf)
        else:
            if median_chi2_ndf is None:  # first iteration: one fit pass for the chi2 distribution
                median_chi2_ndf = backend.median_chi2_ndf(cur)
            cut = min(max(10.0, 5.0 * median_chi2_ndf), float(config.chi2_ndf_ceiling))
        spec = spec_arrays(cur, alignables, frames, params)
        sparse = config.sparse if config.sparse is not None else len(params) > SPARSE_ABOVE
        acc = _accumulate(backend, cur, spec, len(params), cut, bool(config.local), sparse, config.gradient,
                          config.tracks_from)
        # alignables without enough hits cannot be determined: fix them and redo this iteration
        try:
            low_params = fix_low_hits(alignables, names, acc["hits"], params, fixed, fixed_low_hits,
                                      config.min_hits, log)
        except InputError as e:  # say why: what became of the tracks
            first = getattr(backend, "first_bad", None)
            raise InputError(f"{e}; {track_outcomes(acc['track_status'], n_bad_input, cut)}"
                             + (f"; the first bad input: {first}" if first else "")) from None
        if low_params is not None:
            params = low_params
            spec = spec_arrays(cur, alignables, frames, params)
            acc = _accumulate(backend, cur, spec, len(params), cut, bool(config.local), sparse, config.gradient,
                          config.tracks_from)
        alpha0 = np.array([deltas[n][DOFS.index(d)] for n, d in params])
        # the alignables of the run (the config's may replace the geometry's) define the sets and frames
        cons, surv = build_constraints(geometry, geo_al, alignables, params, config, fixed)
        # the system in the total deltas: a step dp moves them by J dp (moves.compose_jacobian),
        # so the constraints, the survey and the covariance are those of the constants
        Jinv = step_map(params, deltas)
        b_tot = acc["b"] if Jinv is None else Jinv.T @ acc["b"]
        if sparse:
            M = sparse_normal_matrix(acc, len(params))
            if Jinv is not None:
                M = (Jinv.T @ M @ Jinv).tocsr()
            err_mode, why = config.sparse_errors()
            err_sel = None
            if err_mode == "selected":
                try:
                    chosen = set(moves.select_alignables(geo_al, config.error_alignables))
                except InputError as e:
                    raise InputError(f"solver.error_alignables: {e}") from None
                err_sel = np.array([n in chosen for n, _ in params], bool)
            if it == start_it:
                order = (f", ordering {solver.resolved_ordering(config.sparse_ordering, len(params))}"
                         if config.sparse_method == "ldlt" or (config.sparse_method == "minres" and err_mode != "none")
                         else "")
                log(f"solver: sparse {config.sparse_method}{order}, errors: {err_mode} ({why})")
            sol = solver.solve_sparse(M, b_tot, params, constraints=cons, survey=surv, alpha0=alpha0,
                                      method=config.sparse_method, errors=err_mode, error_params=err_sel,
                                      ordering=config.sparse_ordering)
            if err_mode == "auto" and (it == start_it or sol.errors_computed == "none"):
                log("solver: " + next((x for x in sol.notes if x.startswith("errors:")), f"errors: {sol.errors_computed}"))
        else:
            modev = moves.mode_vectors(geo_al, [n for n in names if n not in fixed], params)
            M = acc["M"]
            if Jinv is not None:
                M = Jinv.T @ (Jinv.T @ M).T
                M = 0.5 * (M + M.T)
            sol = solver.solve(M, b_tot, params, constraints=cons, survey=surv, alpha0=alpha0,
                               eigenvalue_cut=config.eigenvalue_cut, precondition=config.precondition,
                               mode_vectors=modev)
        applied, accelerated = _accelerated_step(sol, params, prev_step, config.accelerate)
        prev_step = (list(params), np.asarray(sol.delta, float), applied)
        step = {n: np.zeros(NDOF) for n in names}
        for (n, d), dv in zip(params, applied if Jinv is None else Jinv @ applied):
            step[n][DOFS.index(d)] = dv
        moved = [n for n in names if np.any(step[n])]
        if moved:
            for n, v in zip(moved, moves.compose_many([deltas[n] for n in moved], [step[n] for n in moved])):
                deltas[n] = v
        st = acc["track_status"]
        okt = ((st == 0) | (st == TRACK_STATUS.index("outlier"))) & (acc["track_ndf"] > 0)
        if okt.any():
            median_chi2_ndf = float(np.median(acc["track_chi2"][okt] / acc["track_ndf"][okt]))
        counts = {TRACK_STATUS[k]: int(c) for k, c in enumerate(np.bincount(st, minlength=len(TRACK_STATUS))) if c}
        if n_bad_input:
            counts["bad input"] = n_bad_input
        vcounts = {}
        if "vertex_status" in acc and len(acc["vertex_status"]):
            vs = acc["vertex_status"]
            vcounts = {VERTEX_STATUS[k]: int(c) for k, c in enumerate(np.bincount(vs, minlength=4)) if c}
            vcounts.update(backend.vertex_notes)
        with np.errstate(divide="ignore", invalid="ignore"):
            pull_step = np.abs(sol.delta) / sol.errors
        if len(pull_step) and np.all(np.isnan(pull_step)):  # no errors computed: the largest |step|
            imax = int(np.argmax(np.abs(sol.delta)))
        else:
            imax = int(np.nanargmax(pull_step)) if len(pull_step) else 0
        mode_chi2 = float(np.max(sol.mode_chi2)) if len(sol.mode_chi2) else 0.0
        rec = {
            "iteration": it + 1,
            "tracks_used": int(acc["tracks"]),
            "tracks_rejected": {k: v for k, v in counts.items() if k != "ok"},
            "chi2": float(acc["chi2"]),
            "ndf": int(acc["ndf"]),
            "chi2_ndf": float(acc["chi2"] / acc["ndf"]) if acc["ndf"] else float("nan"),
            "chi2_ndf_cut": cut,
            "delta_chi2": float(sol.delta_chi2),
            "n_free": int(sol.n_free),
            "max_mode_chi2": mode_chi2,
            "largest_step": f"{params[imax][0]}.{params[imax][1]}",
            "largest_step_over_error": (float(pull_step[imax]) if np.isfinite(pull_step[imax]) else None)
            if len(pull_step) else 0.0,
            "errors": getattr(sol, "errors_computed", "all"),
            "accelerated": accelerated,
            "vertices": vcounts,
            "seconds": time.perf_counter() - t0,
        }
        history.append(rec)
        log(f"iteration {rec['iteration']}: {rec['tracks_used']} tracks, chi2/ndf {rec['chi2_ndf']:.4f}, "
            f"delta chi2 {rec['delta_chi2']:.2f} ({rec['delta_chi2'] / max(rec['n_free'], 1):.3f}/dof), "
            f"largest step {rec['largest_step']} = "
            + (f"{rec['largest_step_over_error']:.2f} sigma, " if rec["largest_step_over_error"] is not None
               else f"{1e3 * abs(sol.delta[imax]):.2f} um/mrad (no errors), ")
            + f"max mode chi2 {mode_chi2:.2f}, {rec['seconds']:.1f} s")
        # without errors (solver: errors: none) the step criterion cannot be applied
        step_sigma = rec["largest_step_over_error"] if rec["largest_step_over_error"] is not None else float("nan")
        converged = bool(sol.delta_chi2 / max(sol.n_free, 1) < config.delta_chi2_per_dof
                         and mode_chi2 < config.max_mode_chi2
                         and not (step_sigma >= config.max_step_sigma))
        result = AlignResult(deltas={n: v.copy() for n, v in deltas.items()}, parameters=params,
                             covariance=sol.covariance, history=history, solution=sol, converged=converged,
                             fixed_low_hits=fixed_low_hits, geometry=geo_al, nominal=nominal, frames=frames,
                             track_status=counts, vertex_status=vcounts,
                             gauge=_gauge(alignables, frames, params, fixed, geometry, config, cons, surv),
                             last_step=prev_step,
                             vertices={k: acc[k] for k in ("vertex_status", "vertex_chi2", "vertex_ndf",
                                                           "vertex_ntracks", "vertex_position") if k in acc},
                             geometry_ref=geo_ref)
        if out:
            result.write(out)
            result.written_to = out
        if converged:
            break
    if sol is None:
        raise InputError("no iteration was run (max_iterations < 1)")
    return result
