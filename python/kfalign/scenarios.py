"""Misalignment scenarios and the ``kfalign simulate`` command.

A scenario spec is a mapping (YAML/JSON file, or an inline YAML string) of
scenario kinds to parameters; the deltas of all scenarios are added
(``moves.add_deltas``: a small-motion superposition)::

    random:  {Tx: 0.02, Ty: 0.02, Rz: 2.0e-4}          # Gaussian sigma per dof (mm, rad)
    halves:  {alignables: "L*", T: [0.05, -0.03, 0], W: [0, 0, 1.0e-4]}   # rigid motion of a set
    z_shear: {ax: 1.0e-4, ay: 0}                       # x, y += a (z - z_c)
    z_scale: {s: 1.0e-4}                               # z += s (z - z_c)
    twist:   {k: 1.0e-6}                               # rotation about z by k (z - z_c) (rad/mm)
    bowing:  {amplitude: 0.01, axis: x}                # amplitude (1 - ((z - z0)/h)^2)
    deltas:  {mod03: {Tx: 0.01}}                       # explicit deltas
    exclude: [mod00, mod11]                            # left where they are

Every scenario takes ``alignables`` (a selection: "all" (default), names or
glob patterns) and may be given as a list of such mappings (e.g. one ``halves``
entry per VELO half). Set motions are computed about the centre of their set
(``moves.set_center``); ``exclude`` then zeroes the deltas of the named
alignables without changing those of the others. The k-th ``random`` entry
draws with seed ``seed`` (k = 0) or ``[seed, k]``, for every alignable of the
geometry in its order (``moves.random_misalignment``).
"""
from __future__ import annotations

import inspect
import os
import re
import time
from typing import Mapping, Optional

import numpy as np

from . import moves
from .errors import InputError
from .geometry import DOFS, NDOF, Alignable, Geometry, default_alignables

__all__ = [
    "SCENARIOS",
    "misalign",
    "load_spec",
    "module_alignables",
    "with_alignables",
    "detector_from_args",
    "add_base_arguments",
    "add_arguments",
    "run",
]

#: scenario kind -> (required keys, optional keys with defaults); every kind also takes "alignables"
SCENARIOS = {
    "random": None,  # keys are dofs
    "halves": ((), {"T": (0.0, 0.0, 0.0), "W": (0.0, 0.0, 0.0)}),
    "z_shear": ((), {"ax": 0.0, "ay": 0.0}),
    "z_scale": (("s",), {}),
    "twist": (("k",), {}),
    "bowing": (("amplitude",), {"axis": "x", "half_length": None, "z_center": None}),
    "deltas": None,  # name -> {dof: value}
}
_TOP_KEYS = tuple(SCENARIOS) + ("exclude",)


# --------------------------------------------------------------------------------------
# the spec
# --------------------------------------------------------------------------------------

def _num(where: str, x) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise InputError(f"{where}: must be a number, got {type(x).__name__} {x!r}")
    x = float(x)
    if not np.isfinite(x):
        raise InputError(f"{where}: must be finite, got {x!r}")
    return x


def _vec3(where: str, x) -> np.ndarray:
    if not isinstance(x, (list, tuple, np.ndarray)) or len(x) != 3:
        raise InputError(f"{where}: must be a list of 3 numbers, got {x!r}")
    return np.array([_num(f"{where}[{i}]", v) for i, v in enumerate(x)])


def _entries(src: str, kind: str, value) -> list:
    """A scenario value as a list of mappings."""
    if isinstance(value, Mapping):
        return [value]
    if isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
        return list(value)
    raise InputError(f"{src}: {kind}: must be a mapping (or a list of mappings), got {value!r}")


def _check_keys(where: str, entry: Mapping, allowed) -> None:
    bad = [k for k in entry if k not in allowed]
    if bad:
        raise InputError(f"{where}: unknown key(s) {', '.join(map(repr, bad))}; known: {', '.join(allowed)}")


def misalign(geometry: Geometry, spec: Optional[Mapping], seed=0, source: str = "misalignment spec") -> dict:
    """name -> (6,) true delta (Tx, Ty, Tz, Rx, Ry, Rz) of every alignable of ``geometry``.

    ``spec``: the scenario mapping described in the module docstring (None or
    {}: no misalignment, all deltas zero). Unknown keys, bad values and
    selections that match nothing raise InputError starting with ``source``.
    """
    names = [a.name for a in geometry.alignables]
    out = {n: np.zeros(NDOF) for n in names}
    if not spec:
        return out
    if not isinstance(spec, Mapping):
        raise InputError(f"{source}: must be a mapping of scenarios ({', '.join(_TOP_KEYS)}), got {spec!r}")
    _check_keys(source, spec, _TOP_KEYS)
    parts = []
    for kind in SCENARIOS:
        if kind not in spec:
            continue
        for k, entry in enumerate(_entries(source, kind, spec[kind])):
            where = f"{source}: {kind}" + (f"[{k}]" if isinstance(spec[kind], list) else "")
            parts.append(_scenario(geometry, kind, entry, where, seed, k))
    total = moves.add_deltas(*parts) if parts else {}
    for n, v in total.items():
        out[n] = out[n] + v
    if spec.get("exclude") is not None:
        ex = spec["exclude"]
        if not isinstance(ex, (str, list)):
            raise InputError(f"{source}: exclude: must be a name, a pattern or a list of them, got {ex!r}")
        try:
            for n in moves.select_alignables(geometry, ex):
                out[n] = np.zeros(NDOF)
        except InputError as e:
            raise InputError(f"{source}: exclude: {e}") from None
    return out


def _scenario(geometry, kind, entry, where, seed, k) -> dict:
    if kind != "deltas":
        try:
            names = moves.select_alignables(geometry, entry.get("alignables", "all"))
        except InputError as e:
            raise InputError(f"{where}: {e}") from None
    if kind == "random":
        _check_keys(where, entry, DOFS + ("alignables",))
        sigma = {d: _num(f"{where}.{d}", v) for d, v in entry.items() if d != "alignables"}
        bad = [d for d, v in sigma.items() if v < 0]
        if bad:
            raise InputError(f"{where}: sigma of {bad[0]} must be >= 0, got {sigma[bad[0]]}")
        return moves.random_misalignment(geometry, sigma, seed if k == 0 else [seed, k], alignables=names)
    if kind == "deltas":
        known = {a.name for a in geometry.alignables}
        out = {}
        for n, d in entry.items():
            if n not in known:
                raise InputError(f"{where}: unknown alignable {n!r}")
            if isinstance(d, Mapping):
                _check_keys(f"{where}.{n}", d, DOFS)
                out[n] = np.array([_num(f"{where}.{n}.{dof}", d.get(dof, 0.0)) for dof in DOFS])
            else:
                if not isinstance(d, list) or len(d) != 6:
                    raise InputError(f"{where}.{n}: must be {{dof: value}} or 6 values ({', '.join(DOFS)})")
                out[n] = np.array([_num(f"{where}.{n}[{i}]", v) for i, v in enumerate(d)])
        return out
    required, optional = SCENARIOS[kind]
    _check_keys(where, entry, tuple(required) + tuple(optional) + ("alignables",))
    missing = [r for r in required if r not in entry]
    if missing:
        raise InputError(f"{where}: missing required key {missing[0]!r}")
    p = dict(optional)
    p.update({key: v for key, v in entry.items() if key != "alignables"})
    try:
        if kind == "halves":
            return moves.rigid_set_motion(geometry, names, T=_vec3(f"{where}.T", p["T"]), W=_vec3(f"{where}.W", p["W"]))
        if kind == "z_shear":
            return moves.z_shear(geometry, names, _num(f"{where}.ax", p["ax"]), _num(f"{where}.ay", p["ay"]))
        if kind == "z_scale":
            return moves.z_scale(geometry, names, _num(f"{where}.s", p["s"]))
        if kind == "twist":
            return moves.twist(geometry, names, _num(f"{where}.k", p["k"]))
        if kind == "bowing":
            hl = None if p["half_length"] is None else _num(f"{where}.half_length", p["half_length"])
            zc = None if p["z_center"] is None else _num(f"{where}.z_center", p["z_center"])
            return moves.bowing(geometry, names, _num(f"{where}.amplitude", p["amplitude"]), axis=p["axis"],
                                half_length=hl, z_center=zc)
    except InputError as e:
        msg = str(e)
        raise InputError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    raise AssertionError(kind)


def load_spec(text_or_path) -> tuple:
    """(spec dict, source) from a YAML/JSON file or an inline YAML string.

    A constants file (``format: alignment-constants/1``, e.g. another run's
    truth.json) becomes ``{"deltas": ...}``.
    """
    from .io import _load_document, _parse_yaml, read_constants

    s = str(text_or_path)
    if os.path.isfile(s):
        doc, src = _load_document(s), s
        if isinstance(doc, Mapping) and "format" in doc:
            c = read_constants(s)
            doc = {"deltas": {n: dict(v["delta"]) for n, v in c["alignables"].items()}}
    elif os.path.isdir(s):
        raise InputError(f"{s}: is a directory, not a misalignment file")
    else:
        src = "--misalign"
        if re.fullmatch(r"[^:{}\[\]\s]+\.(ya?ml|json)", s, flags=re.I):
            raise InputError(f"{s}: file not found")
        doc = _parse_yaml(src, s)
        if not isinstance(doc, Mapping):
            raise InputError(f"{src}: {s!r} is neither an existing file nor an inline YAML mapping of scenarios "
                             f"({', '.join(_TOP_KEYS)}), e.g. \"random: {{Tx: 0.02}}\"")
    if doc is None:
        doc = {}
    if not isinstance(doc, Mapping):
        raise InputError(f"{src}: the top level must be a mapping of scenarios ({', '.join(_TOP_KEYS)})")
    return dict(doc), src


# --------------------------------------------------------------------------------------
# alignables and detectors
# --------------------------------------------------------------------------------------

_SENSOR_RE = re.compile(r"^(?P<base>.+?)(?P<kind>R|Phi)$")


def module_alignables(geometry: Geometry) -> list:
    """One alignable per detector module: sensors named X + "R" and X + "Phi" (the VELO's
    R and phi sensors, e.g. L03R and L03Phi) form the alignable X (frame global: origin at
    the mean of the two sensors, global axes); every other module is its own alignable
    (local frame). Order: that of the first sensor of each module."""
    by_name = {m.name: m for m in geometry.modules if m.name}
    groups, done = [], set()
    for m in geometry.modules:
        if m.id in done:
            continue
        mt = _SENSOR_RE.match(m.name or "")
        if mt:
            base = mt.group("base")
            r, phi = by_name.get(base + "R"), by_name.get(base + "Phi")
            if r is not None and phi is not None and base not in by_name:
                groups.append(Alignable(name=base, modules=[r.id, phi.id], frame="global"))
                done.update((r.id, phi.id))
                continue
        groups.append(default_alignables([m])[0])
        done.add(m.id)
    return groups


_HALF_RE = re.compile(r"^(?P<half>[LR])[0-9]")


def half_alignables(geometry: Geometry) -> list:
    """The two VELO halves as alignables "Left" (modules named L..) and "Right" (R..), frame
    global: origin at the mean position of the half's sensors, global axes."""
    halves = {"L": [], "R": []}
    for m in geometry.modules:
        mt = _HALF_RE.match(m.name or "")
        if mt is None:
            raise InputError(f"--alignables halves: module {m.id} ({m.name!r}) is not named L.. or R.. "
                             "(a VELO-like detector's halves)")
        halves[mt.group("half")].append(m.id)
    if not halves["L"] or not halves["R"]:
        raise InputError("--alignables halves: the detector needs modules named L.. and R..")
    return [Alignable(name="Left", modules=halves["L"], frame="global"),
            Alignable(name="Right", modules=halves["R"], frame="global")]


def with_alignables(geometry: Geometry, which: Optional[str]) -> Geometry:
    """A copy of ``geometry`` with its alignables replaced: "sensors" (one per module
    plane, local frame: the contract's default), "modules" (module_alignables), or None
    (unchanged). constraints.fix entries naming a sensor are mapped to its module."""
    import copy

    if which is None:
        return geometry
    if which == "sensors":
        als = default_alignables(geometry.modules)
    elif which == "modules":
        als = module_alignables(geometry)
    elif which == "halves":
        als = half_alignables(geometry)
    else:
        raise InputError(f"--alignables: expected 'modules', 'sensors' or 'halves', got {which!r}")
    g = copy.deepcopy(geometry)
    old = {a.name: a for a in geometry.alignables}
    owner = {}
    for a in als:
        for mid in a.modules:
            owner[mid] = a.name
    g.alignables = als
    cons = dict(g.constraints or {})
    if cons.get("fix"):
        fix = []
        for n in cons["fix"]:
            mids = old[n].modules if n in old else []
            for new in (owner[m] for m in mids):
                if new not in fix:
                    fix.append(new)
        cons["fix"] = fix
        g.constraints = cons
    return g


DETECTORS = ("telescope", "velo", "velo-pixel")


def detector_from_args(args) -> tuple:
    """(nominal Geometry, default kind) from the simulate arguments."""
    from . import simulate as sim
    from .io import read_geometry

    field = None if getattr(args, "field", None) is None else [0.0, float(args.field), 0.0]
    if getattr(args, "geometry", None):
        if field is not None:
            raise InputError("--field applies to the built-in detectors; a geometry file sets its own field")
        return read_geometry(args.geometry), "beam"
    det = getattr(args, "detector", "telescope")
    if det == "telescope":
        planes = int(getattr(args, "planes", 12))
        if planes < 3:
            raise InputError(f"--planes: a telescope needs at least 3 planes, got {planes}")
        return sim.telescope(n_planes=planes, field=field), "beam"
    if det == "velo":
        return sim.velo(field=field), "vertex"
    if det == "velo-pixel":
        return sim.velo_pixel(field=field), "vertex"
    raise InputError(f"--detector: unknown detector {det!r}; known: {', '.join(DETECTORS)}")


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------

def add_base_arguments(parser) -> None:
    """The options `kfalign simulate` had before scenarios (for a parser built from scratch)."""
    parser.add_argument("--detector", default="telescope", help="telescope | velo | velo-pixel (default telescope)")
    parser.add_argument("--geometry", default=None, help="a geometry file instead of a built-in detector")
    parser.add_argument("--tracks", type=int, default=10000,
                        help="tracks to generate (default 10000); those that leave the acceptance are dropped "
                             "(the command says how many)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the simulation (default 0)")
    parser.add_argument("--planes", type=int, default=12, help="telescope planes (default 12)")
    parser.add_argument("--field", type=float, default=None,
                        help="constant field By in tesla (built-in detectors; default none)")
    parser.add_argument("--kind", default=None, help="beam | vertex | decay if the simulation has it (default: beam "
                                                     "for the telescope and geometry files, vertex for the VELOs)")
    parser.add_argument("--out", required=True, help="output folder: geometry.yaml, hits.parquet, truth.json")


def add_arguments(parser) -> None:
    """The misalignment options of `kfalign simulate` (added to its parser)."""
    parser.add_argument("--misalign", default=None, metavar="SPEC",
                        help="misalignment scenarios: a YAML/JSON file (or a constants file) or inline YAML, "
                             "e.g. \"{random: {Tx: 0.02, Ty: 0.02}, exclude: [mod00]}\"")
    parser.add_argument("--misalign-seed", type=int, default=None,
                        help="seed of the random scenarios (default: derived from --seed)")
    parser.add_argument("--alignables", choices=("modules", "sensors", "halves"), default=None,
                        help="modules: one alignable per module (VELO: R and phi sensors together, global frame); "
                             "sensors: one per sensor plane; halves: the VELO halves Left and Right "
                             "(default: the detector's own alignables)")
    parser.add_argument("--tracks-per-vertex", default=None, metavar="N|LO,HI",
                        help="tracks per primary vertex, fixed or uniform in LO..HI (kind vertex; default 5,20)")
    parser.add_argument("--vertices-per-event", type=int, default=None,
                        help="primary vertices per event (kind vertex; only if the simulation supports it)")


def _int_range(where, s):
    try:
        parts = [int(x) for x in str(s).split(",")]
    except ValueError:
        raise InputError(f"{where}: expected N or LO,HI (integers), got {s!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or parts[0] < 1 or parts[1] < parts[0]:
        raise InputError(f"{where}: expected N or LO,HI with 1 <= LO <= HI, got {s!r}")
    return tuple(parts)


def _misalign_seed(seed: int) -> int:
    """The default seed of the misalignment: a stream independent of the simulation's."""
    return int(np.random.SeedSequence([int(seed), 0x6D6973]).generate_state(1)[0])


def _describe(deltas: dict) -> str:
    moved = {n: v for n, v in deltas.items() if np.any(v)}
    if not moved:
        return "no misalignment"
    arr = np.array(list(moved.values()))
    t = 1e3 * np.abs(arr[:, :3]).max()
    r = 1e6 * np.abs(arr[:, 3:]).max()
    return f"{len(moved)} misaligned, max |T| {t:.1f} um, max |R| {r:.1f} urad"


def run(args) -> int:
    """`kfalign simulate`: nominal geometry, misalignment, tracks through the true geometry.

    Writes OUT/geometry.yaml (the nominal geometry with the chosen alignables),
    OUT/hits.parquet (simulated in the true geometry) and OUT/truth.json (the
    true deltas of every alignable, alignment-constants/1 without errors).
    """
    from . import simulate as sim
    from .io import write_constants, write_geometry, write_hits

    geo, default_kind = detector_from_args(args)
    geo = with_alignables(geo, getattr(args, "alignables", None))
    kind = getattr(args, "kind", None) or default_kind
    n_tracks = int(args.tracks)
    if n_tracks < 1:
        raise InputError(f"--tracks: must be >= 1, got {n_tracks}")
    spec, src = ({}, None)
    if getattr(args, "misalign", None):
        spec, src = load_spec(args.misalign)
    mseed = getattr(args, "misalign_seed", None)
    mseed = _misalign_seed(args.seed) if mseed is None else int(mseed)
    deltas = misalign(geo, spec, seed=mseed, source=src or "misalignment spec")
    true_geo = moves.apply_deltas(geo, deltas)

    extra = {}
    params = inspect.signature(sim.simulate_tracks).parameters
    if getattr(args, "tracks_per_vertex", None) is not None:
        if kind != "vertex":
            raise InputError(f"--tracks-per-vertex needs --kind vertex (the kind is {kind})")
        extra["tracks_per_vertex"] = _int_range("--tracks-per-vertex", args.tracks_per_vertex)
    if getattr(args, "vertices_per_event", None) is not None:
        if kind != "vertex":
            raise InputError("--vertices-per-event needs --kind vertex")
        if "vertices_per_event" not in params:
            raise InputError("--vertices-per-event: this version of the simulation has one vertex per event")
        if args.vertices_per_event < 1:
            raise InputError(f"--vertices-per-event: must be >= 1, got {args.vertices_per_event}")
        extra["vertices_per_event"] = int(args.vertices_per_event)

    t0 = time.perf_counter()
    try:
        hits, truth = sim.simulate_tracks(true_geo, n_tracks, seed=args.seed, kind=kind, **extra)
    except ValueError as e:  # bad kind or generator settings
        raise InputError(f"simulate (--kind {kind}): {e}") from None
    dt = time.perf_counter() - t0
    out = args.out
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out}: cannot create the output folder: {e.strerror or e}") from None
    write_geometry(geo, os.path.join(out, "geometry.yaml"))
    write_hits(hits, os.path.join(out, "hits.parquet"))
    write_constants(os.path.join(out, "truth.json"),
                    {n: {"delta": [float(x) for x in deltas[n]]} for n in deltas})
    n_gen = int(len(truth.gen_accepted))
    n_out = int(truth.n_tracks)
    left = ""
    if n_out < n_gen:
        left = (f"; {n_gen - n_out} of the {n_gen} generated tracks ({100.0 * (n_gen - n_out) / n_gen:.0f}%) "
                f"left the acceptance (too few measured coordinates or not measurable) and were dropped")
    print(f"simulated {n_out} tracks ({len(hits)} hits) through {geo.name} "
          f"({len(geo.alignables)} alignables, {_describe(deltas)}) in {dt:.2f} s -> {out}{left}")
    return 0
