"""`kfalign report`: an HTML page of plots that shows whether an alignment worked.

Inputs: the nominal geometry, the hits, the constants written by the alignment
(``C``) and optionally the true deltas (``--truth``, e.g. the truth.json of
``kfalign simulate``). Optional inputs found beside the constants are used
when present and skipped otherwise:

- ``C.history.json`` (written by ``kfalign align``): chi2/ndf and expected
  chi2 decrease per iteration, the eigenvalue spectrum and the weakest modes;
- ``C.vertices.parquet`` (columns chi2, ndf): vertex-fit chi2 distributions.

Every track is fitted twice: in the nominal geometry ("before") and in the
nominal geometry moved by the constants ("after", ``moves.apply_deltas`` with
the nominal frames). Units on the plots: um for mm quantities, urad for
angles (azimuthal residuals and rotations).
"""
from __future__ import annotations

import copy
import html
import json
import math
import os
import time
from typing import Optional

import numpy as np

from . import moves
from .errors import InputError
from .geometry import DOFS, Geometry

__all__ = ["make_report", "summary_rows", "module_stats", "chi2_sf", "add_arguments", "run"]

_T_DOFS = ("Tx", "Ty", "Tz")


def _dof_scale(dof: str) -> tuple:
    """(factor, unit) from mm / rad to the units of the plots."""
    return (1e3, "µm") if dof in _T_DOFS else (1e6, "µrad")


def _meas_scale(measurement: str) -> tuple:
    return (1e6, "µrad") if measurement == "azimuthal" else (1e3, "µm")


# --------------------------------------------------------------------------------------
# numbers
# --------------------------------------------------------------------------------------

def chi2_sf(x, ndf) -> np.ndarray:
    """P(chi2 > x) for integer ndf >= 1 (closed-form series; NaN where ndf < 1 or x is NaN)."""
    x = np.asarray(x, dtype=float)
    k = np.rint(np.asarray(ndf, dtype=float))
    x, k = np.broadcast_arrays(x, k)
    out = np.full(x.shape, np.nan)
    erfc = np.frompyfunc(math.erfc, 1, 1)
    for kk in np.unique(k[np.isfinite(k) & (k >= 1)]):
        sel = (k == kk) & np.isfinite(x)
        h = np.maximum(x[sel], 0.0) / 2.0
        m = int(kk) // 2
        with np.errstate(divide="ignore"):
            logh = np.log(h)
        if int(kk) % 2 == 0:
            s = np.exp(-h)  # i = 0
            for i in range(1, m):
                s = s + np.where(h > 0, np.exp(i * logh - math.lgamma(i + 1) - h), 0.0)
        else:
            s = erfc(np.sqrt(h)).astype(float)
            for i in range(m):
                s = s + np.where(h > 0, np.exp((i + 0.5) * logh - math.lgamma(i + 1.5) - h), 0.0)
        out[sel] = np.clip(s, 0.0, 1.0)
    return out


def _alignable_z(geometry: Geometry) -> dict:
    return {a.name: float(moves.alignable_frame(geometry, a)[0][2]) for a in geometry.alignables}


def _free(constants: dict) -> list:
    """[(name, dof)] with error > 0, in file order."""
    out = []
    for n, e in constants["alignables"].items():
        err = e.get("error") or {}
        out.extend((n, d) for d in DOFS if err.get(d, 0.0) > 0)
    return out


def summary_rows(constants: dict, truth: Optional[dict] = None) -> list:
    """Per dof with free parameters (error > 0): n, rms(estimate - truth), median error,
    pull rms (mm or rad; rms and pulls None without truth). Truth entries that are
    absent count as 0."""
    free = _free(constants)
    rows = []
    for dof in DOFS:
        names = [n for n, d in free if d == dof]
        if not names:
            continue
        est = np.array([constants["alignables"][n]["delta"][dof] for n in names])
        err = np.array([constants["alignables"][n]["error"][dof] for n in names])
        row = {"dof": dof, "n": len(names), "median_error": float(np.median(err)),
               "rms_diff": None, "pull_rms": None, "pull_mean": None}
        if truth is not None:
            tv = np.array([truth["alignables"].get(n, {"delta": {}})["delta"].get(dof, 0.0) for n in names])
            diff = est - tv
            row["rms_diff"] = float(np.sqrt(np.mean(diff ** 2)))
            row["pull_rms"] = float(np.sqrt(np.mean((diff / err) ** 2)))
            row["pull_mean"] = float(np.mean(diff / err))
        rows.append(row)
    return rows


def _full_chi2(constants: dict, truth: dict):
    """(chi2, rank) of estimate - truth over the free parameters with the full covariance."""
    cov = constants.get("covariance")
    params = constants.get("parameters") or []
    if cov is None or not len(params):
        return None
    diff = []
    for p in params:
        n, d = p.rsplit(".", 1)
        est = constants["alignables"][n]["delta"][d]
        tv = truth["alignables"].get(n, {"delta": {}})["delta"].get(d, 0.0)
        diff.append(est - tv)
    diff = np.array(diff)
    C = np.asarray(cov, float)
    s = np.sqrt(np.clip(np.diag(C), 0, None))
    s = np.where(s > 0, s, 1.0)
    Cs = C / np.outer(s, s)
    w, V = np.linalg.eigh(Cs)
    keep = w > 1e-10 * max(w.max(), 0.0) if len(w) else w > 0
    if not keep.any():
        return None
    z = V[:, keep].T @ (diff / s)
    return float(np.sum(z ** 2 / w[keep])), int(keep.sum())


def _ok_hit_mask(res) -> np.ndarray:
    """Hits of tracks with status ok ((event, track) joined by rank, no overflow)."""
    t, h = res.tracks, res.hits
    ue = np.unique(t["event"])
    ut = np.unique(t["track"])

    def key(ev, tr):
        ie = np.clip(np.searchsorted(ue, ev), 0, max(len(ue) - 1, 0))
        it = np.clip(np.searchsorted(ut, tr), 0, max(len(ut) - 1, 0))
        found = (ue[ie] == ev) & (ut[it] == tr) if len(ue) else np.zeros(len(ev), bool)
        return ie.astype(np.int64) * len(ut) + it, found

    tk, _ = key(t["event"], t["track"])
    hk, found = key(np.asarray(h["event"]), np.asarray(h["track"]))
    order = np.argsort(tk)
    pos = np.clip(np.searchsorted(tk[order], hk), 0, max(len(tk) - 1, 0))
    okh = np.zeros(len(hk), bool)
    if len(tk):
        match = found & (tk[order][pos] == hk)
        okh[match] = res.ok[order][pos[match]]
    return okh


def module_stats(res, geometry: Geometry) -> list:
    """Per module and measured coordinate: n, mean and rms of the residual, rms of the pull
    (hits of tracks fitted ok). Dicts with id, name, z, measurement, coord (u / v), n,
    mean, width, pull_width (residuals in mm or rad)."""
    okh = _ok_hit_mask(res)
    mod = np.asarray(res.hits["module"])
    out = []
    for m in geometry.modules:
        sel = okh & (mod == m.id)
        for c in ("u", "v")[: m.dim]:
            r = res.hits[f"res_{c}"][sel]
            pl = res.hits[f"pull_{c}"][sel]
            good = np.isfinite(r) & np.isfinite(pl)
            r, pl = r[good], pl[good]
            n = len(r)
            out.append({"id": int(m.id), "name": m.name or f"mod{m.id:02d}", "z": float(m.position[2]),
                        "measurement": m.measurement, "coord": c, "n": n,
                        "mean": float(np.mean(r)) if n else float("nan"),
                        "width": float(np.std(r)) if n > 1 else float("nan"),
                        "pull_width": float(np.std(pl)) if n > 1 else float("nan")})
    return out


def _chi2_ndf(res) -> np.ndarray:
    ok = res.ok & (res.tracks["ndf"] > 0)
    return res.tracks["chi2"][ok] / res.tracks["ndf"][ok]


def _total_chi2_ndf(res) -> float:
    ok = res.ok & (res.tracks["ndf"] > 0)
    ndf = float(np.sum(res.tracks["ndf"][ok]))
    return float(np.sum(res.tracks["chi2"][ok]) / ndf) if ndf > 0 else float("nan")


# --------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------

def _load_json(path: str) -> dict:
    from .io import _parse_json, _read_text

    doc = _parse_json(path, _read_text(path))
    if not isinstance(doc, dict):
        raise InputError(f"{path}: the top level must be a mapping")
    return doc


def _read_history(path: str):
    if not os.path.exists(path):
        return None
    doc = _load_json(path)
    hist = doc.get("history")
    if hist is not None and (not isinstance(hist, list) or not all(isinstance(h, dict) for h in hist)):
        raise InputError(f"{path}: history must be a list of mappings (one per iteration)")
    eig = doc.get("eigen") or {}
    if not isinstance(eig, dict):
        raise InputError(f"{path}: eigen must be a mapping")
    return doc


def _read_vertices(path: str):
    if not os.path.exists(path):
        return None
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        t = pq.read_table(path)
    except (OSError, pa.ArrowException, ValueError) as e:
        raise InputError(f"{path}: not a readable Parquet file ({str(e).splitlines()[0] if str(e) else e})") from None
    missing = [c for c in ("chi2", "ndf") if c not in t.column_names]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}; columns present: {', '.join(t.column_names)}")
    try:
        chi2 = np.asarray(t.column("chi2").to_numpy(zero_copy_only=False), float)
        ndf = np.asarray(t.column("ndf").to_numpy(zero_copy_only=False), float)
    except (TypeError, ValueError, pa.ArrowException):
        raise InputError(f"{path}: columns chi2 and ndf must be numeric") from None
    status = {}
    if "status" in t.column_names:
        for k in t.column("status").to_pylist():
            status[str(k)] = status.get(str(k), 0) + 1
    return chi2, ndf, status


def _subset(hits, max_tracks: Optional[int]):
    from .io import Hits

    if max_tracks is None:
        return hits
    if int(max_tracks) < 1:
        raise InputError(f"max_tracks must be >= 1, got {max_tracks}")
    pairs = np.unique(np.stack([hits.event, hits.track], axis=1), axis=0)
    if len(pairs) <= max_tracks:
        return hits
    last = pairs[int(max_tracks) - 1]
    keep = (hits.event < last[0]) | ((hits.event == last[0]) & (hits.track <= last[1]))
    return Hits(**{c: getattr(hits, c)[keep] for c in Hits.COLUMNS}, source=hits.source)


# --------------------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------------------

def _figure(w=8.0, h=4.5, nrows=1, ncols=1, sharex=False):
    try:
        from matplotlib.figure import Figure
    except ImportError:  # pragma: no cover - matplotlib is an optional dependency
        raise InputError("kfalign report needs matplotlib: pip install matplotlib (or kfalign[plots])") from None
    fig = Figure(figsize=(w, h), layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(fig, out_dir, name, plots) -> None:
    path = os.path.join(out_dir, name)
    fig.savefig(path, dpi=100)
    plots.append(name)


def _groups(stats):
    keys = []
    for s in stats:
        k = (s["measurement"], s["coord"])
        if k not in keys:
            keys.append(k)
    return keys


_COORD = {"radial": "r", "azimuthal": "φ"}


def _plot_modules(out_dir, before, after, field, title, ylabel_fmt, fname, plots, ref=None):
    keys = _groups(before)
    fig, axes = _figure(9.0, 2.6 + 2.4 * len(keys), nrows=len(keys), sharex=True)
    for ax, (meas, c) in zip(axes[:, 0], keys):
        scale, unit = (1.0, "") if field == "pull_width" else _meas_scale(meas)
        for stats, lab, kw in ((before, "before alignment (nominal geometry)",
                                dict(marker="o", mfc="none", color="0.55", ls="none")),
                               (after, "after alignment", dict(marker="o", color="tab:blue", ls="none"))):
            sel = [s for s in stats if (s["measurement"], s["coord"]) == (meas, c) and s["n"]]
            ax.plot([s["z"] for s in sel], [scale * s[field] for s in sel], label=lab, ms=5, **kw)
        if ref is not None:
            ax.axhline(ref, color="k", lw=0.8, ls="--")
        coord = _COORD.get(meas, c)
        ax.set_ylabel(ylabel_fmt.format(coord=coord, unit=unit))
        ax.set_title(f"{meas} sensors, coordinate {coord}", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=9)
    axes[-1, 0].set_xlabel("module z (mm)")
    fig.suptitle(title)
    _save(fig, out_dir, fname, plots)


def _plot_track_chi2(out_dir, res_before, res_after, plots):
    fig, axes = _figure(8.0, 4.5)
    ax = axes[0, 0]
    vals = [_chi2_ndf(res_before), _chi2_ndf(res_after)]
    allv = np.concatenate(vals)
    allv = allv[np.isfinite(allv) & (allv > 0)]
    lo = min(0.05, float(allv.min())) if len(allv) else 0.05
    hi = max(20.0, float(allv.max())) if len(allv) else 20.0
    bins = np.geomspace(lo, hi * 1.001, 61)
    for v, lab, kw in ((vals[0], "before alignment", dict(color="0.55", histtype="step", lw=1.5)),
                       (vals[1], "after alignment", dict(color="tab:blue", histtype="step", lw=1.5))):
        v = v[np.isfinite(v)]
        ax.hist(np.clip(v, lo, None), bins=bins,
                label=f"{lab}: {len(v)} tracks, median {np.median(v):.3g}" if len(v) else lab, **kw)
    ax.axvline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("track χ²/ndf")
    ax.set_ylabel("tracks per bin (logarithmic bins)")
    ax.set_title("Track χ²/ndf before and after alignment")
    ax.legend(fontsize=9)
    _save(fig, out_dir, "track_chi2.png", plots)


def _plot_parameters(out_dir, geometry, constants, truth, plots):
    z = _alignable_z(geometry)
    free = set(_free(constants))
    dofs = [d for d in DOFS if any(fd == d for _, fd in free)]
    if not dofs:
        dofs = [d for d in DOFS if any(e["delta"][d] != 0 for e in constants["alignables"].values())]
    if not dofs:
        return False
    ncols = 2 if len(dofs) > 1 else 1
    nrows = (len(dofs) + ncols - 1) // ncols
    fig, axes = _figure(10.0 if ncols == 2 else 8.0, 1.0 + 3.0 * nrows, nrows=nrows, ncols=ncols)
    for k, dof in enumerate(dofs):
        ax = axes[k // ncols, k % ncols]
        scale, unit = _dof_scale(dof)
        names = [n for n in constants["alignables"] if (n, dof) in free or not free]
        if truth is not None:
            tn = [n for n in truth["alignables"] if n in z]
            ax.plot([z[n] for n in tn], [scale * truth["alignables"][n]["delta"][dof] for n in tn], "x",
                    color="tab:red", ms=7, label="truth")
        y = [scale * constants["alignables"][n]["delta"][dof] for n in names]
        e = [scale * ((constants["alignables"][n].get("error") or {}).get(dof, 0.0)) for n in names]
        ax.errorbar([z[n] for n in names], y, yerr=e, fmt="o", ms=4, color="tab:blue", capsize=2,
                    label="estimate ± error")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("alignable z (mm)")
        ax.set_ylabel(f"{dof} ({unit})")
        ax.set_title(f"{dof}", fontsize=10)
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=9)
    for k in range(len(dofs), nrows * ncols):
        axes[k // ncols, k % ncols].set_visible(False)
    fig.suptitle("Alignment parameters against z" + (" (with truth)" if truth is not None else ""))
    _save(fig, out_dir, "parameters.png", plots)
    return True


def _plot_differences(out_dir, geometry, constants, truth, plots):
    """estimate - truth against z for the free parameters, with the errors."""
    z = _alignable_z(geometry)
    free = _free(constants)
    dofs = [d for d in DOFS if any(fd == d for _, fd in free)]
    if not dofs:
        return False
    ncols = 2 if len(dofs) > 1 else 1
    nrows = (len(dofs) + ncols - 1) // ncols
    fig, axes = _figure(10.0 if ncols == 2 else 8.0, 1.0 + 3.0 * nrows, nrows=nrows, ncols=ncols)
    for k, dof in enumerate(dofs):
        ax = axes[k // ncols, k % ncols]
        scale, unit = _dof_scale(dof)
        names = [n for n, d in free if d == dof]
        diff = [scale * (constants["alignables"][n]["delta"][dof]
                         - truth["alignables"].get(n, {"delta": {}})["delta"].get(dof, 0.0)) for n in names]
        err = [scale * constants["alignables"][n]["error"][dof] for n in names]
        ax.errorbar([z[n] for n in names], diff, yerr=err, fmt="o", ms=4, color="tab:purple", capsize=2,
                    label="estimate − truth ± error")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("alignable z (mm)")
        ax.set_ylabel(f"{dof} estimate − truth ({unit})")
        ax.set_title(dof, fontsize=10)
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=9)
    for k in range(len(dofs), nrows * ncols):
        axes[k // ncols, k % ncols].set_visible(False)
    fig.suptitle("Alignment parameters: estimate − truth against z")
    _save(fig, out_dir, "differences.png", plots)
    return True


def _plot_pulls(out_dir, constants, truth, plots):
    free = _free(constants)
    dofs = [d for d in DOFS if any(fd == d for _, fd in free)]
    if not dofs:
        return False
    ncols = min(3, len(dofs))
    nrows = (len(dofs) + ncols - 1) // ncols
    fig, axes = _figure(3.6 * ncols + 0.6, 1.0 + 3.0 * nrows, nrows=nrows, ncols=ncols)
    lim = 5.0
    bins = np.linspace(-lim, lim, 21)
    xg = np.linspace(-lim, lim, 200)
    for k, dof in enumerate(dofs):
        ax = axes[k // ncols, k % ncols]
        names = [n for n, d in free if d == dof]
        est = np.array([constants["alignables"][n]["delta"][dof] for n in names])
        err = np.array([constants["alignables"][n]["error"][dof] for n in names])
        tv = np.array([truth["alignables"].get(n, {"delta": {}})["delta"].get(dof, 0.0) for n in names])
        pull = (est - tv) / err
        rms = float(np.sqrt(np.mean(pull ** 2)))
        ax.hist(np.clip(pull, -lim, lim), bins=bins, color="tab:blue", alpha=0.7,
                label=f"N = {len(pull)}\nmean = {np.mean(pull):.2f}\nrms = {rms:.2f}")
        w = bins[1] - bins[0]
        ax.plot(xg, len(pull) * w * np.exp(-0.5 * xg ** 2) / np.sqrt(2 * np.pi), color="k", lw=1.2,
                label="unit Gaussian")
        ax.set_xlabel(f"({dof} estimate − truth) / error")
        ax.set_ylabel("parameters per bin")
        ax.set_title(dof, fontsize=10)
        ax.legend(fontsize=8, loc="upper left")
    for k in range(len(dofs), nrows * ncols):
        axes[k // ncols, k % ncols].set_visible(False)
    fig.suptitle("Pulls of the alignment parameters (free parameters; outer bins: overflow)")
    _save(fig, out_dir, "pulls.png", plots)
    return True


def _plot_history(out_dir, history, plots):
    it = [h.get("iteration", i + 1) for i, h in enumerate(history)]
    c = [h.get("chi2_ndf", float("nan")) for h in history]
    d = [h.get("delta_chi2", float("nan")) for h in history]
    nf = [max(int(h.get("n_free", 1) or 1), 1) for h in history]
    fig, axes = _figure(8.0, 6.0, nrows=2, sharex=True)
    ax = axes[0, 0]
    ax.plot(it, c, "o-", color="tab:blue")
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_ylabel("track χ²/ndf")
    ax.set_title("χ²/ndf of the tracks at the start of each iteration", fontsize=10)
    ax.grid(alpha=0.3)
    if np.nanmax(c, initial=0) > 20 * max(np.nanmin(c, initial=1), 1e-9):
        ax.set_yscale("log")
    ax = axes[1, 0]
    dd = np.array(d, float)
    ax.plot(it, np.where(dd > 0, dd, np.nan), "o-", color="tab:orange", label="Δχ² (expected decrease)")
    ax.plot(it, np.where(dd > 0, dd / np.array(nf), np.nan), "s--", color="tab:green", label="Δχ² / free parameters")
    if np.any(dd > 0):
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("Δχ²")
    ax.set_title("expected χ² decrease of each iteration's step", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=9)
    ax.set_xticks(it)
    fig.suptitle("Convergence")
    _save(fig, out_dir, "convergence.png", plots)


def _plot_eigen(out_dir, eigen, plots):
    w = np.asarray(eigen.get("eigenvalues") or [], float)
    mc = np.asarray(eigen.get("mode_chi2") or [], float)
    if not len(w):
        return False
    two = len(mc) == len(w)
    fig, axes = _figure(8.0, 6.0 if two else 4.0, nrows=2 if two else 1, sharex=True)
    ax = axes[0, 0]
    idx = np.arange(len(w))
    pos = w > 0
    ax.semilogy(idx[pos], w[pos], "o", ms=4, color="tab:blue")
    ax.set_ylabel("eigenvalue")
    n_np = int((~pos).sum())
    ax.set_title("Eigenvalue spectrum of the alignment matrix (ascending)"
                 + (f"; {n_np} ≤ 0 not shown" if n_np else ""), fontsize=10)
    ax.grid(alpha=0.3, which="both")
    if two:
        ax = axes[1, 0]
        ok = mc > 0
        ax.semilogy(idx[ok], mc[ok], "o", ms=4, color="tab:orange")
        ax.set_ylabel("mode χ²")
        ax.set_title("χ² of each eigenmode in the last step", fontsize=10)
        ax.grid(alpha=0.3, which="both")
    axes[-1, 0].set_xlabel("mode index (weakest first)")
    fig.suptitle("Eigenvalue spectrum")
    _save(fig, out_dir, "eigenvalues.png", plots)
    return True


def _plot_vertices(out_dir, chi2, ndf, plots):
    ok = np.isfinite(chi2) & np.isfinite(ndf) & (ndf > 0)
    chi2, ndf = chi2[ok], ndf[ok]
    if not len(chi2):
        return False
    fig, axes = _figure(10.0, 4.0, ncols=2)
    ax = axes[0, 0]
    v = chi2 / ndf
    hi = 5.0
    ax.hist(np.clip(v, 0, hi), bins=np.linspace(0, hi, 51), color="tab:blue", alpha=0.8,
            label=f"{len(v)} vertices, median {np.median(v):.2f}")
    ax.set_xlabel("vertex χ²/ndf (last bin: overflow)")
    ax.set_ylabel("vertices per bin")
    ax.set_title("vertex χ²/ndf", fontsize=10)
    ax.legend(fontsize=9)
    ax = axes[0, 1]
    p = chi2_sf(chi2, ndf)
    ax.hist(p, bins=np.linspace(0, 1, 21), color="tab:blue", alpha=0.8)
    ax.axhline(len(p) / 20, color="k", lw=1, ls="--", label="flat (expected)")
    ax.set_xlabel("vertex χ² probability")
    ax.set_ylabel("vertices per bin")
    ax.set_title("vertex χ² probability", fontsize=10)
    ax.legend(fontsize=9)
    fig.suptitle("Vertex fits")
    _save(fig, out_dir, "vertices.png", plots)
    return True


# --------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------

_EXPLAIN = {
    "residual_mean.png": "Mean residual (measured − fitted) per module. Good: after alignment every module is at "
                         "zero within its statistical error; a pattern in z before alignment is the misalignment.",
    "residual_width.png": "Residual rms per module. Good: after alignment the widths are as small as the "
                          "resolution and the track extrapolation allow, and smaller than before.",
    "pull_width.png": "Pull rms per module (residual over its expected error from the fit). Good: 1 (dashed line) "
                      "for every module after alignment; above 1: misalignment or underestimated resolution.",
    "track_chi2.png": "Track χ²/ndf (logarithmic axis). Good: after alignment the distribution peaks at about 1 "
                      "(dashed line) with a median just below 1 and no tail to large values.",
    "parameters.png": "Estimated alignment parameters (with errors) against the z of the alignable, and the truth "
                      "when given. Good: estimates on the truth within their errors; smooth trends in z usually "
                      "mean a weak mode (shearing, scaling, twist) that the constraints fix arbitrarily.",
    "differences.png": "Estimate − truth of the free parameters against z, with their errors. Good: scattered "
                       "around zero within the errors; a common offset or a trend in z is a weakly constrained "
                       "global mode (the points are then correlated, see the full-covariance χ² above).",
    "pulls.png": "(estimate − truth) / error of the free parameters, with a unit Gaussian. Good: mean 0, rms 1. "
                 "Pulls are only meaningful when the truth obeys the alignment's constraints (e.g. the fixed "
                 "alignables not misaligned).",
    "convergence.png": "Track χ²/ndf at the start of each iteration, and the χ² decrease expected from the step "
                       "taken. Good: χ²/ndf drops to about 1 and Δχ² per free parameter falls below 1 after one or "
                       "two iterations (the problem is nearly linear).",
    "eigenvalues.png": "Eigenvalues of the constrained alignment matrix (ascending) and the χ² of each mode in the "
                       "last step. Good: no eigenvalue orders of magnitude below the rest; the weakest modes are "
                       "listed below with the global motions they resemble.",
    "vertices.png": "Vertex fit χ²/ndf and χ² probability. Good: the probability is flat; a peak at 0 means "
                    "misaligned tracks or underestimated errors.",
}


def _fmt(x, scale=1.0, digits=3) -> str:
    if x is None or not np.isfinite(x):
        return "–"
    return f"{scale * x:.{digits}g}"


def make_report(geometry, hits, constants_path, truth_path=None, out_dir="report", max_tracks=None,
                config=None, threads=None, extra=None) -> str:
    """Write out_dir/index.html (with its PNGs and summary.json); returns the path of index.html.

    geometry: a Geometry or a geometry file (the NOMINAL geometry); hits: a Hits or a
    Parquet file; constants_path: the alignment's constants file; truth_path:
    optional true deltas (a constants file, errors not needed); max_tracks: fit only
    the first N tracks; config: the align config (a path or an AlignConfig) whose
    alignables replace the geometry's, when the alignment used one. extra: (html, [png],
    summary) of a further section (the conditions of `report --db`, conditions_cli).
    """
    from .fit import fit
    from .io import read_constants, read_geometry, read_hits

    t0 = time.perf_counter()
    geo = read_geometry(geometry) if not isinstance(geometry, Geometry) else geometry
    geo_src = geo.source or (geometry if isinstance(geometry, (str, os.PathLike)) else "the geometry")
    if config is not None:
        from .align import AlignConfig

        cfg = AlignConfig.from_yaml(config) if isinstance(config, (str, os.PathLike)) else config
        if cfg.alignables is not None:
            geo = copy.copy(geo)
            geo.alignables = copy.deepcopy(cfg.alignables)
    if isinstance(hits, (str, os.PathLike)):
        hits = read_hits(hits, geometry=geo)
    constants_path = str(constants_path)
    constants = read_constants(constants_path)
    names = {a.name for a in geo.alignables}
    unknown = [n for n in constants["alignables"] if n not in names]
    if unknown:
        raise InputError(f"{constants_path}: alignable(s) {', '.join(unknown[:5])} not in the alignables of "
                         f"{geo_src} (was the alignment run with a --config that defines alignables? pass it too)")
    truth = None
    if truth_path is not None:
        truth_path = str(truth_path)
        truth = read_constants(truth_path)
        unknown = [n for n in truth["alignables"] if n not in names]
        if unknown:
            raise InputError(f"{truth_path}: alignable(s) {', '.join(unknown[:5])} not in the alignables of {geo_src}")
    hist = _read_history(constants_path + ".history.json")
    verts = _read_vertices(constants_path + ".vertices.parquet")

    out_dir = str(out_dir)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out_dir}: cannot create the report folder: {e.strerror or e}") from None
    for old in _EXPLAIN:
        p = os.path.join(out_dir, old)
        if os.path.exists(p):
            os.remove(p)

    hits = _subset(hits, max_tracks)
    deltas = {n: [e["delta"][d] for d in DOFS] for n, e in constants["alignables"].items()}
    aligned = moves.apply_deltas(geo, deltas)
    res_b = fit(geo, hits, threads=threads)
    res_a = fit(aligned, hits, threads=threads)
    st_b, st_a = module_stats(res_b, geo), module_stats(res_a, geo)

    plots: list = []
    skipped: list = []
    _plot_modules(out_dir, st_b, st_a, "mean", "Residual mean per module", "mean residual {coord} ({unit})",
                  "residual_mean.png", plots, ref=0.0)
    _plot_modules(out_dir, st_b, st_a, "width", "Residual width per module", "residual rms {coord} ({unit})",
                  "residual_width.png", plots)
    _plot_modules(out_dir, st_b, st_a, "pull_width", "Pull width per module", "pull rms {coord}",
                  "pull_width.png", plots, ref=1.0)
    _plot_track_chi2(out_dir, res_b, res_a, plots)
    if not _plot_parameters(out_dir, geo, constants, truth, plots):
        skipped.append("alignment parameters: the constants have no free or non-zero parameters")
    if truth is None:
        skipped.append("pulls of the alignment parameters: no --truth given")
    elif _plot_differences(out_dir, geo, constants, truth, plots):
        _plot_pulls(out_dir, constants, truth, plots)
    else:
        skipped.append("pulls of the alignment parameters: no parameter has an error > 0")
    history = (hist or {}).get("history") or []
    eigen = (hist or {}).get("eigen") or {}
    if hist is None:
        skipped.append(f"convergence and eigenvalues: {constants_path}.history.json not found")
    else:
        if history:
            _plot_history(out_dir, history, plots)
        else:
            skipped.append("convergence: the history file lists no iteration")
        if not _plot_eigen(out_dir, eigen, plots):
            skipped.append("eigenvalue spectrum: the history file has no eigenvalues")
    if verts is None:
        skipped.append(f"vertex χ²: {constants_path}.vertices.parquet not found")
    elif not _plot_vertices(out_dir, verts[0], verts[1], plots):
        skipped.append("vertex χ²: no vertex with ndf > 0")

    rows = summary_rows(constants, truth)
    full = _full_chi2(constants, truth) if truth is not None else None
    summary = {
        "geometry": str(geo_src), "hits": str(hits.source or "hits"), "constants": constants_path,
        "truth": truth_path, "tracks": int(len(res_a.tracks["status"])),
        "fitted_before": int(res_b.ok.sum()), "fitted_after": int(res_a.ok.sum()),
        "chi2_ndf_before": _total_chi2_ndf(res_b), "chi2_ndf_after": _total_chi2_ndf(res_a),
        "iterations": len(history), "converged": (hist or {}).get("converged"),
        "free_parameters": len(_free(constants)), "dofs": rows,
        "chi2_diff": None if full is None else {"chi2": full[0], "ndf": full[1]},
        "vertices": None if verts is None else {"n": int(len(verts[0])), "status": verts[2]},
        "plots": plots, "skipped": skipped,
    }
    if extra is not None:
        summary["conditions"] = extra[2]
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    path = os.path.join(out_dir, "index.html")
    weak = list(eigen.get("weak_modes") or [])
    with open(path, "w", encoding="utf-8") as f:
        f.write(_html(summary, rows, weak, time.perf_counter() - t0, extra[0] if extra else ""))
    return path


def _html(s, rows, weak, seconds, extra="") -> str:
    e = html.escape
    out = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'><title>kfalign alignment report</title>",
           "<style>body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
           "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
           "th{background:#eee}td:first-child,th:first-child{text-align:left}img{max-width:100%;border:1px solid #ddd}"
           "p.note{color:#444}code{background:#f4f4f4}</style></head><body>",
           "<h1>Alignment report</h1>",
           "<table id='inputs'>"]
    for k in ("geometry", "hits", "constants", "truth"):
        out.append(f"<tr><th>{k}</th><td><code>{e(str(s[k])) if s[k] else '–'}</code></td></tr>")
    out.append("</table>")
    conv = {None: "unknown (no history)", True: "yes", False: "no"}[s["converged"]]
    out.append("<table id='headline'><tr><th>tracks</th><th>fitted before</th><th>fitted after</th>"
               "<th>χ²/ndf before</th><th>χ²/ndf after</th><th>iterations</th><th>converged</th>"
               "<th>free parameters</th></tr>")
    out.append(f"<tr><td>{s['tracks']}</td><td>{s['fitted_before']}</td><td>{s['fitted_after']}</td>"
               f"<td>{_fmt(s['chi2_ndf_before'], digits=4)}</td><td>{_fmt(s['chi2_ndf_after'], digits=4)}</td>"
               f"<td>{s['iterations']}</td><td>{conv}</td><td>{s['free_parameters']}</td></tr></table>")
    out.append("<h2>Summary per degree of freedom</h2>")
    if rows:
        out.append("<table id='summary'><tr><th>dof</th><th>free parameters</th><th>rms(estimate − truth)</th>"
                   "<th>median error</th><th>pull mean</th><th>pull rms</th><th>unit</th></tr>")
        for r in rows:
            scale, unit = _dof_scale(r["dof"])
            out.append(f"<tr class='dof' data-dof='{r['dof']}'><td>{r['dof']}</td><td>{r['n']}</td>"
                       f"<td>{_fmt(r['rms_diff'], scale)}</td><td>{_fmt(r['median_error'], scale)}</td>"
                       f"<td>{_fmt(r['pull_mean'])}</td><td>{_fmt(r['pull_rms'])}</td><td>{unit}</td></tr>")
        out.append("</table>")
        if s["chi2_diff"]:
            c = s["chi2_diff"]
            out.append(f"<p>Full covariance: χ²(estimate − truth) = {c['chi2']:.4g} for {c['ndf']} independent "
                       f"parameters (χ²/ndf = {c['chi2'] / max(c['ndf'], 1):.3g}; good: about 1).</p>")
        if s["truth"] is None:
            out.append("<p class='note'>No truth given: only the errors are shown.</p>")
    else:
        out.append("<p>No free parameter (no error &gt; 0) in the constants.</p>")
    for name in s["plots"]:
        title = name[:-4].replace("_", " ")
        out.append(f"<h2>{e(title[0].upper() + title[1:])}</h2>")
        out.append(f"<img src='{e(name)}' alt='{e(title)}'>")
        out.append(f"<p class='note'>{e(_EXPLAIN.get(name, ''))}</p>")
        if name == "vertices.png" and s.get("vertices") and s["vertices"]["status"]:
            out.append("<p>Vertices by status: " + ", ".join(f"{e(k)}: {v}" for k, v in s["vertices"]["status"].items())
                       + ".</p>")
        if name == "eigenvalues.png" and weak:
            out.append("<p>Weakest modes:</p><ul id='weak-modes'>"
                       + "".join(f"<li><code>{e(w)}</code></li>" for w in weak) + "</ul>")
    if extra:
        out.append(extra)
    if s["skipped"]:
        out.append("<h2>Skipped</h2><ul id='skipped'>" + "".join(f"<li>{e(x)}</li>" for x in s["skipped"]) + "</ul>")
    out.append(f"<p class='note'>Made by kfalign report in {seconds:.1f} s.</p></body></html>")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------

def add_arguments(parser) -> None:
    """The options of `kfalign report`."""
    parser.add_argument("--geometry", default=None, help="the NOMINAL geometry the alignment started from")
    parser.add_argument("--hits", default=None, help="hits table (Parquet)")
    parser.add_argument("--constants", default=None,
                        help="constants of kfalign align (its .history.json and .vertices.parquet are used if present)")
    parser.add_argument("--truth", default=None, help="true deltas (constants JSON, e.g. simulate's truth.json)")
    parser.add_argument("--out", required=True, help="report folder: index.html, PNGs, summary.json")
    parser.add_argument("--config", default=None, help="the align --config, if it defined the alignables")
    parser.add_argument("--max-tracks", type=int, default=None, help="fit only the first N tracks (default all)")
    parser.add_argument("--threads", type=int, default=None, help="worker threads of the fits (default all cores)")
    parser.add_argument("--db", default=None, metavar="URL",
                        help="conditions store: add the trend plots and the deployed updates of --tag "
                             "(alone, without --geometry/--hits/--constants: a conditions report)")
    parser.add_argument("--tag", default=None, help="tag in --db")


def run(args) -> int:
    have = [args.geometry, args.hits, args.constants]
    if args.db or args.tag:
        if not (args.db and args.tag):
            raise InputError("kfalign report: --db and --tag go together")
        from . import conditions_cli

        if not any(have):
            path = conditions_cli.conditions_page(args.db, args.tag, args.out)
            print(f"conditions of tag {args.tag!r} -> {path}")
            return 0
    if not all(have):
        raise InputError("kfalign report: needs --geometry, --hits and --constants (or --db and --tag)")
    extra = None
    if args.db:
        os.makedirs(args.out, exist_ok=True)
        extra = conditions_cli.report_section(args.db, args.tag, args.out)
    path = make_report(args.geometry, args.hits, args.constants, truth_path=args.truth, out_dir=args.out,
                       max_tracks=args.max_tracks, config=args.config, threads=args.threads, extra=extra)
    with open(os.path.join(args.out, "summary.json")) as f:
        s = json.load(f)
    print(f"chi2/ndf {s['chi2_ndf_before']:.4g} before, {s['chi2_ndf_after']:.4g} after alignment "
          f"({s['tracks']} tracks); {len(s['plots'])} plots, {len(s['skipped'])} skipped -> {path}")
    return 0
