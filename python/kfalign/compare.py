"""Validation against a simulation's truth in the gauge of the alignment (`kfalign compare`,
`kfalign report --truth`).

Track residuals do not see some global motions of the detector (a common translation,
rotation, shearing, ...): the alignment fixes them by its constraints (Lagrange
conditions on global modes, fixed alignables), so an estimate can only be compared with a
truth that obeys the same conditions. The raw truth of a simulation generally does not:
its deltas contain some amount of every global mode. This module moves the truth along the
global modes, t' = t + N c, until it satisfies the alignment's constraint conditions, and
compares the estimate with t':

- Lagrange rows (exactly the rows the solve used, recorded in the constants file):
  G t' = g with g = G e, the values the estimate has (the configured values);
- fixed alignables: t' = 0 on their aligned dofs (they do not move in the estimate).

N: the global modes (kfalign.moves.mode_vectors) of all alignables of the run. With fixed
alignables all nine modes (those that move some compared parameter); without, the modes
that the Lagrange rows name, or, where several rows name the same mode on different sets
(e.g. Tx of each half), each row's mode on its own set. c solves the stacked conditions by
least squares; a truth that moves the fixed alignables by more than a global mode cannot
be brought into the gauge (the fix then biases the estimate) and gives a warning.

The gauge is recorded in the constants file by `kfalign align` (key ``gauge``, an
extension of alignment-constants/1): the fixed alignables, the Lagrange specs and rows
(over ``parameters``), and the nominal frame and aligned dofs of every alignable, so that
:func:`compare` needs nothing else. For files without it, pass the geometry (and config).

The table (:func:`compare`): chi2 of (estimate - t') with the full covariance (ndf its
rank), per dof rms / median error / pull mean / pull rms, and the collective modes (mean
Tx..Rz, shearings, z-scale of all alignables and of each half where there are halves)
of estimate - t' with their errors; modes the gauge fixes have error 0 and are marked.
"""
from __future__ import annotations

import copy
import fnmatch
import json
import os
import warnings
from typing import Optional

import numpy as np

from . import moves
from .errors import InputError
from .geometry import DOFS, NDOF, Alignable, Geometry

__all__ = ["gauge_record", "gauge_from_config", "gauge_fixed_truth", "compare", "format_table",
           "add_arguments", "run"]

GAUGE_FORMAT = "kfalign-gauge/1"
_T = ("Tx", "Ty", "Tz")


# --------------------------------------------------------------------------------------
# the gauge record
# --------------------------------------------------------------------------------------

def gauge_record(alignables, frames: dict, params, fixed, lagrange_specs, constraints, survey=()) -> dict:
    """The gauge an alignment was solved in, as written to the constants file.

    alignables: the run's Alignable list (dofs as aligned); frames: name -> (o, Q) nominal;
    params: the free (name, dof); fixed: the fixed names; lagrange_specs: the specs as
    configured; constraints: the kfalign.solve.Constraint rows the solve used (over params);
    survey: the survey penalties (only counted: a penalty is not a gauge condition).
    """
    pnames = [f"{n}.{d}" for n, d in params]
    rows = []
    for c in constraints:
        r = np.asarray(c.row, float)
        rows.append({"name": str(c.name), "mode": getattr(c, "mode", "") or "",
                     "set": list(getattr(c, "members", ()) or ()), "value": float(c.value),
                     "row": {pnames[j]: float(r[j]) for j in np.flatnonzero(r)}})
    fixed = set(fixed)
    return {
        "format": GAUGE_FORMAT,
        "fixed": [a.name for a in alignables if a.name in fixed],
        "lagrange": json.loads(json.dumps(list(lagrange_specs or []), default=str)),
        "constraints": rows,
        "survey_penalties": len(list(survey)),
        "alignables": {a.name: {"origin": [float(x) for x in frames[a.name][0]],
                                "axes": np.asarray(frames[a.name][1], float).tolist(),
                                "dofs": list(a.dofs)} for a in alignables},
    }


def gauge_from_config(geometry, params, config=None) -> dict:
    """The gauge of an alignment of ``geometry`` with ``config`` (an AlignConfig, a path or
    None) over the free ``params``, built by the same functions as the solve's
    (kfalign.align.setup_run and build_constraints): for constants files without a record."""
    from . import align as A

    if config is None:
        config = A.AlignConfig()
    elif isinstance(config, (str, os.PathLike)):
        config = A.AlignConfig.from_yaml(config)
    dofs = sorted({d for _, d in params}, key=DOFS.index)
    config = copy.deepcopy(config)
    if config.dofs is None:
        config.dofs = dofs
    alignables, geo_al, names, fix, frames, _ = A.setup_run(geometry, config)
    free = {n for n, _ in params}
    fixed = set(fix) | {a.name for a in alignables if a.dofs and a.name not in free}
    unknown = [n for n, _ in params if n not in names]
    if unknown:
        raise InputError(f"the constants name alignable(s) {unknown[:5]} that the geometry/config do not define")
    cons, surv = A.build_constraints(geometry, geo_al, alignables, params, config, fixed)
    lag = list((geometry.constraints or {}).get("lagrange", []) or []) + list(config.lagrange or [])
    return gauge_record(alignables, frames, params, fixed, lag, cons, surv)


def _check_gauge(g, src: str) -> dict:
    if not isinstance(g, dict) or g.get("format") != GAUGE_FORMAT:
        raise InputError(f"{src}: gauge: expected a mapping with format {GAUGE_FORMAT!r}")
    for k in ("fixed", "constraints", "alignables"):
        if k not in g:
            raise InputError(f"{src}: gauge: missing key {k!r}")
    for n, a in g["alignables"].items():
        try:
            o = np.asarray(a["origin"], float).reshape(3)
            Q = np.asarray(a["axes"], float).reshape(3, 3)
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{src}: gauge.alignables.{n}: needs origin (3 numbers) and axes (3 x 3)") from None
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(Q))):
            raise InputError(f"{src}: gauge.alignables.{n}: not finite")
    for k, c in enumerate(g["constraints"]):
        if not isinstance(c, dict) or not isinstance(c.get("row"), dict):
            raise InputError(f"{src}: gauge.constraints[{k}]: needs a row (parameter -> coefficient)")
    return g


def _stub(g: dict):
    """A geometry holding only the alignables (for the mode functions, which take frames)."""
    als = [Alignable(name=n, modules=[], dofs=list(a.get("dofs", DOFS))) for n, a in g["alignables"].items()]
    geo = Geometry(name="gauge", modules=[], alignables=als)
    frames = {n: (np.asarray(a["origin"], float), np.asarray(a["axes"], float)) for n, a in g["alignables"].items()}
    return geo, frames


def _mode_vectors(geo, names, coords, frames) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", moves.ModeWarning)
        return moves.mode_vectors(geo, names, coords, frames=frames)


# --------------------------------------------------------------------------------------
# the truth in the gauge
# --------------------------------------------------------------------------------------

def _vec(d: dict, name: str) -> np.ndarray:
    e = d.get(name)
    if e is None:
        return np.zeros(NDOF)
    return np.array([e["delta"].get(x, 0.0) for x in DOFS], float)


def gauge_fixed_truth(estimate: dict, truth: dict, gauge: dict) -> tuple:
    """(truth', info): the truth (constants dict as read_constants returns) moved along the
    global modes into the gauge of the estimate (see the module docstring). truth' has the
    same form; info: fixed, modes used and their coefficients, the conditions' residuals,
    warnings."""
    params = [tuple(p.rsplit(".", 1)) for p in estimate["parameters"]]
    if not params:
        raise InputError("the estimate lists no free parameters ('parameters' is empty)")
    geo, frames = _stub(gauge)
    names = list(gauge["alignables"])
    missing = [n for n, _ in params if n not in gauge["alignables"]]
    if missing:
        raise InputError(f"gauge: no frame for alignable(s) {missing[:5]} of the estimate")
    fixed = [n for n in gauge["fixed"] if n in gauge["alignables"]]
    fcoords = [(n, d) for n in fixed for d in gauge["alignables"][n].get("dofs", DOFS)]
    coords = list(params) + fcoords
    t = np.array([_vec(truth["alignables"], n)[DOFS.index(d)] for n, d in coords])
    e = np.array([estimate["alignables"][n]["delta"][d] for n, d in params])
    pidx = {f"{n}.{d}": i for i, (n, d) in enumerate(params)}
    rows = gauge["constraints"]
    G = np.zeros((len(rows), len(coords)))
    for k, r in enumerate(rows):
        for p, v in r["row"].items():
            if p not in pidx:
                raise InputError(f"gauge.constraints[{k}] ({r.get('name')}): {p} is not a parameter of the estimate")
            G[k, pidx[p]] = v
    warn = []
    # the modes to move along
    allv = _mode_vectors(geo, names, coords, frames)
    cols, labels = [], []
    if fcoords:
        for m, v in allv.items():
            cols.append(v)
            labels.append(m)
    else:
        modes = [r.get("mode", "") for r in rows]
        per_set = len(set(modes)) < len(modes) or any(m not in allv for m in modes)
        for r in rows:
            m = r.get("mode", "")
            if not per_set:
                cols.append(allv[m])
                labels.append(m)
                continue
            members = [n for n in (r.get("set") or names) if n in gauge["alignables"]]
            v = _mode_vectors(geo, members, coords, frames).get(m) if m else None
            if v is None:
                raise InputError(f"gauge: constraint {r.get('name')!r} names no global mode of its set")
            cols.append(v)
            labels.append(f"{m} of {_short_set(members, names)}")
    N = np.column_stack(cols) if cols else np.zeros((len(coords), 0))
    nf = len(params)
    A_rows, rhs, kind = [], [], []
    if len(rows):
        A_rows.append(G @ N)
        rhs.append(G[:, :nf] @ e - G @ t)
        kind += ["lagrange"] * len(rows)
    if fcoords:
        A_rows.append(N[nf:])
        rhs.append(-t[nf:])
        kind += ["fixed"] * len(fcoords)
    c = np.zeros(N.shape[1])
    resid = {"lagrange": 0.0, "fixed": 0.0}
    if A_rows and N.shape[1]:
        A = np.vstack(A_rows)
        r = np.concatenate(rhs)
        c, *_ = np.linalg.lstsq(A, r, rcond=1e-10)
        res = A @ c - r
        kind = np.array(kind)
        for kk in resid:
            sel = kind == kk
            resid[kk] = float(np.max(np.abs(res[sel]))) if sel.any() else 0.0
    tp = t + N @ c
    scale = max(float(np.max(np.abs(t))) if t.size else 0.0, 1e-12)
    if resid["fixed"] > 1e-6 * scale:
        warn.append(f"the truth moves the fixed alignables by up to {resid['fixed']:.3g} beyond any global mode: "
                    f"the fix biases the estimate there, and the comparison is only approximate (keep the "
                    f"fixed alignables out of the misalignment: scenario 'exclude')")
    if resid["lagrange"] > 1e-6 * scale:
        warn.append(f"the Lagrange conditions cannot all be met by moving the truth along global modes "
                    f"(residual {resid['lagrange']:.3g})")
    if gauge.get("survey_penalties"):
        warn.append(f"{gauge['survey_penalties']} survey penalties: they pull the estimate towards the survey "
                    f"values and are not a gauge; the truth is not moved for them")
    out = {"format": truth.get("format", "alignment-constants/1"), "parameters": [], "covariance": None,
           "alignables": {n: {"delta": dict(v["delta"]), "error": None} for n, v in truth["alignables"].items()}}
    for (n, d), v in zip(coords, tp):
        out["alignables"].setdefault(n, {"delta": {x: 0.0 for x in DOFS}, "error": None})
        out["alignables"][n]["delta"][d] = float(v)
    info = {"fixed": fixed, "lagrange": gauge.get("lagrange", []),
            "modes": {lab: float(x) for lab, x in zip(labels, c)},
            "residual": resid, "warnings": warn}
    return out, info


def _short_set(members, names) -> str:
    if set(members) == set(names):
        return "all"
    if len(members) <= 3:
        return "[" + ", ".join(members) + "]"
    return f"[{members[0]}, ..., {members[-1]}] ({len(members)})"


# --------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------

def _full_chi2(diff: np.ndarray, cov: Optional[np.ndarray]):
    """(chi2, rank) of diff with the covariance (pseudo-inverse over its non-null space:
    the directions the constraints fix have variance 0)."""
    if cov is None or not len(diff):
        return None
    C = np.asarray(cov, float)
    s = np.sqrt(np.clip(np.diag(C), 0, None))
    s = np.where(s > 0, s, 1.0)
    w, V = np.linalg.eigh(C / np.outer(s, s))
    keep = w > 1e-10 * max(float(w.max()), 0.0)
    if not keep.any():
        return None
    z = V[:, keep].T @ (diff / s)
    return float(np.sum(z ** 2 / w[keep])), int(keep.sum())


def default_sets(names: list) -> list:
    """(label, names): all alignables, and the halves L* and R* where both exist."""
    sets = [("all", list(names))]
    left = [n for n in names if fnmatch.fnmatchcase(n, "L*")]
    right = [n for n in names if fnmatch.fnmatchcase(n, "R*")]
    if left and right:
        sets += [("L*", left), ("R*", right)]
    return sets


def compare(estimate, truth, gauge: Optional[dict] = None, geometry=None, config=None, sets=None) -> dict:
    """Compare an alignment's constants with the truth in the alignment's gauge.

    estimate, truth: constants files (paths) or dicts as kfalign.io.read_constants returns
    them; gauge: the record (default: the estimate's own ``gauge``; else built from
    ``geometry`` and ``config`` as the solve builds it); sets: [(label, patterns)] for the
    collective modes (default: all, and the halves L*, R* where there are both).
    Returns a JSON-able dict: chi2, ndf, chi2_ndf, dofs (per dof n, rms_diff, median_error,
    pull_mean, pull_rms), modes (per set and mode: value, error, pull, fixed_by_gauge),
    gauge (the conditions and the mode coefficients that moved the truth), truth (the
    truth in the gauge, constants form), warnings.
    """
    from .io import read_constants, read_geometry

    est_src = str(estimate) if isinstance(estimate, (str, os.PathLike)) else "estimate"
    tru_src = str(truth) if isinstance(truth, (str, os.PathLike)) else "truth"
    if isinstance(estimate, (str, os.PathLike)):
        estimate = _read_with_gauge(estimate)
    if isinstance(truth, (str, os.PathLike)):
        truth = read_constants(truth)
    params = [tuple(p.rsplit(".", 1)) for p in estimate.get("parameters") or []]
    if not params:
        raise InputError(f"{est_src}: no free parameters ('parameters' missing or empty): not an alignment's output")
    unknown = [n for n in truth["alignables"] if n not in estimate["alignables"]]
    if unknown:
        raise InputError(f"{tru_src}: alignable(s) {unknown[:5]} not in {est_src}")
    source = "the estimate's record"
    if config is not None or gauge is None and estimate.get("gauge") is None:
        if geometry is None:
            raise InputError(f"{est_src}: has no gauge record (written before kfalign recorded it, or by another "
                             f"tool): pass --geometry (and the align --config) to rebuild it")
        geo = read_geometry(geometry) if isinstance(geometry, (str, os.PathLike)) else geometry
        gauge = gauge_from_config(geo, params, config)
        source = "geometry" + (" and config" if config is not None else "")
    elif gauge is None:
        gauge = _check_gauge(estimate["gauge"], est_src)
    tp, info = gauge_fixed_truth(estimate, truth, gauge)
    e = np.array([estimate["alignables"][n]["delta"][d] for n, d in params])
    t = np.array([tp["alignables"].get(n, {"delta": {}})["delta"].get(d, 0.0) for n, d in params])
    diff = e - t
    cov = estimate.get("covariance")
    cov = None if cov is None else np.asarray(cov, float)
    err = (np.sqrt(np.clip(np.diag(cov), 0, None)) if cov is not None else
           np.array([(estimate["alignables"][n].get("error") or {}).get(d, 0.0) for n, d in params]))
    dofs = []
    for dof in DOFS:
        sel = np.array([d == dof for _, d in params])
        if not sel.any():
            continue
        dd, ee = diff[sel], err[sel]
        ok = ee > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            pulls = dd[ok] / ee[ok]
        dofs.append({"dof": dof, "n": int(sel.sum()), "rms_diff": float(np.sqrt(np.mean(dd ** 2))),
                     "median_error": float(np.median(ee)),
                     "pull_mean": float(np.mean(pulls)) if len(pulls) else None,
                     "pull_rms": float(np.sqrt(np.mean(pulls ** 2))) if len(pulls) else None})
    full = _full_chi2(diff, cov)
    # collective modes of estimate - truth'
    geo, frames = _stub(gauge)
    names = list(gauge["alignables"])
    fixed = set(info["fixed"])
    if sets is None:
        sets = default_sets(names)
    else:
        sets = [(lab, moves.select_alignables(geo, pats)) for lab, pats in sets]
    modes = []
    emed = float(np.median(err[err > 0])) if np.any(err > 0) else 0.0
    for lab, members in sets:
        members = [n for n in members if n not in fixed]
        if not members:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", moves.ModeWarning)
            mnames, R = moves.mode_constraints(geo, members, params, None, frames=frames)
        for m, row in zip(mnames, R):
            val = float(row @ diff)
            if cov is not None:
                var = float(row @ cov @ row)
            else:
                var = float(np.sum((row * err) ** 2))  # errors alone: correlations unknown
            e_m = float(np.sqrt(max(var, 0.0)))
            fixed_by_gauge = e_m <= 1e-5 * emed * float(np.linalg.norm(row))
            modes.append({"set": lab, "mode": m, "value": val, "error": e_m,
                          "pull": None if fixed_by_gauge or e_m == 0 else val / e_m,
                          "fixed_by_gauge": bool(fixed_by_gauge), "unit": _mode_unit(m)})
    warn = list(info["warnings"])
    if cov is None:
        warn.append(f"{est_src} has no covariance (a sparse solve): no full-covariance chi2, and the "
                    f"collective-mode errors ignore the correlations")
    return {"estimate": est_src, "truth_file": tru_src, "gauge_source": source,
            "chi2": None if full is None else full[0], "ndf": None if full is None else full[1],
            "chi2_ndf": None if full is None else full[0] / max(full[1], 1),
            "dofs": dofs, "modes": modes,
            "gauge": {"fixed": info["fixed"], "lagrange": info["lagrange"], "mode_coefficients": info["modes"],
                      "residual": info["residual"]},
            "warnings": warn, "truth": tp}


def _mode_unit(m: str) -> str:
    """Units of a collective mode: translations um, rotations urad, shearings and the z-scale 1e-6."""
    if m in _T:
        return "um"
    if m.startswith("R"):
        return "urad"
    return "1e-6"


def _scale(unit: str) -> float:
    return 1e3 if unit == "um" else 1e6


def _read_with_gauge(path) -> dict:
    from .io import _parse_json, _read_text, read_constants

    c = read_constants(path)
    if "gauge" not in c:  # an io.read_constants that does not pass the extension through
        doc = _parse_json(str(path), _read_text(path))
        c["gauge"] = doc.get("gauge") if isinstance(doc, dict) else None
    return c


def format_table(r: dict) -> str:
    """The text table of :func:`compare`'s result."""
    out = []
    g = r["gauge"]
    def _l(x):
        return "[" + ", ".join(map(str, x)) + "]" if isinstance(x, (list, tuple)) else str(x)

    lag = "; ".join(f"{_l(x.get('modes', 'all modes'))} of {_l(x.get('alignables', 'all'))}"
                    for x in g["lagrange"] if isinstance(x, dict))
    out.append(f"gauge ({r['gauge_source']}): fixed {_l(g['fixed']) if g['fixed'] else 'none'}; "
               f"Lagrange {lag or 'none'}")
    if g["mode_coefficients"]:
        big = max(abs(_scale(_mode_unit(m.split()[0])) * v) for m, v in g["mode_coefficients"].items())

        def num(x):
            return "0" if abs(x) <= 1e-9 * max(big, 1e-300) else f"{x:+.3g}"

        if big < 5e-4:   # below a thousandth of a um / urad
            out.append("truth not moved: it meets the constraints already")
        else:
            out.append("truth moved along " + ", ".join(
                f"{m} {num(_scale(_mode_unit(m.split()[0])) * v)} {_mode_unit(m.split()[0])}"
                for m, v in g["mode_coefficients"].items()))
    if r["chi2"] is not None:
        out.append(f"chi2/ndf of (estimate - truth), full covariance: {r['chi2']:.1f} / {r['ndf']} = "
                   f"{r['chi2_ndf']:.2f}")
    out.append("")
    out.append(f"{'dof':4s} {'n':>4s} {'rms(est-truth)':>15s} {'median error':>13s} {'pull mean':>10s} {'pull rms':>9s}")
    for d in r["dofs"]:
        unit = "um" if d["dof"] in _T else "urad"
        s = _scale(unit)
        pm = "-" if d["pull_mean"] is None else f"{d['pull_mean']:.2f}"
        pr = "-" if d["pull_rms"] is None else f"{d['pull_rms']:.2f}"
        out.append(f"{d['dof']:4s} {d['n']:4d} {s * d['rms_diff']:10.3f} {unit:4s} {s * d['median_error']:8.3f} "
                   f"{unit:4s} {pm:>10s} {pr:>9s}")
    out.append("")
    out.append("collective modes of (estimate - truth) (shearings and z-scale: 1e-6 = 1 um per m):")
    out.append(f"{'set':6s} {'mode':4s} {'value':>10s} {'error':>10s} {'pull':>7s}")
    for m in r["modes"]:
        s = _scale(m["unit"])
        if m["fixed_by_gauge"]:
            out.append(f"{m['set']:6s} {m['mode']:4s} {s * m['value']:10.3f} {'0':>10s} {'-':>7s}  {m['unit']:4s}  "
                       f"(fixed by the constraints)")
        else:
            out.append(f"{m['set']:6s} {m['mode']:4s} {s * m['value']:10.3f} {s * m['error']:10.3f} "
                       f"{m['pull']:7.2f}  {m['unit']}")
    for w in r["warnings"]:
        out.append(f"warning: {w}")
    return "\n".join(out)


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------

def add_arguments(p) -> None:
    p.add_argument("estimate", help="constants of kfalign align (JSON; records the gauge it was solved in)")
    p.add_argument("truth", help="the true deltas (constants JSON, e.g. simulate's truth.json)")
    p.add_argument("--config", default=None,
                   help="the align --config: take the constraints from it (with --geometry) instead of the record")
    p.add_argument("--geometry", default=None,
                   help="the nominal geometry: needed only for constants without a gauge record, or with --config")
    p.add_argument("--sets", nargs="+", default=None, metavar="PATTERN",
                   help="alignable sets for the collective modes, e.g. 'L*' 'R*' (default: all, and the halves "
                        "L*, R* where there are both)")
    p.add_argument("--json", default=None, metavar="FILE",
                   help="also write the result as JSON here ('-': to stdout instead of the table)")
    p.add_argument("--truth-out", default=None, metavar="FILE",
                   help="write the truth in the alignment's gauge (constants JSON) here")


def run(a) -> int:
    from .io import write_constants

    sets = None
    if a.sets:
        sets = [("all", "all")] + [(s, s) for s in a.sets]
    ins = {os.path.abspath(x) for x in (a.estimate, a.truth, a.config, a.geometry) if x}
    for out in (a.json, a.truth_out):
        if out and out != "-" and os.path.abspath(out) in ins:
            raise InputError(f"{out}: is an input; choose another output file")
    r = compare(a.estimate, a.truth, geometry=a.geometry, config=a.config, sets=sets)
    tp = r.pop("truth")
    if a.truth_out:
        write_constants(a.truth_out, {n: {"delta": v["delta"]} for n, v in tp["alignables"].items()})
    if a.json == "-":
        print(json.dumps(r, indent=1))
        return 0
    if a.json:
        with open(a.json, "w") as f:
            json.dump(r, f, indent=1)
    print(format_table(r))
    return 0
