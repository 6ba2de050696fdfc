"""`kfalign report`: an HTML page of plots that shows whether an alignment worked.

Inputs: the nominal geometry, the hits, the constants written by the alignment
(``C``; several files are shown side by side, with ``--labels``) and optionally
the true deltas (``--truth``, e.g. the truth.json of ``kfalign simulate``),
compared with each alignment in the gauge its constraints fix (kfalign.compare:
the same chi2, pulls and collective-mode table as ``kfalign compare``). With
``--max-tracks`` the fits use a sample, and the page says so. Optional inputs
found beside the constants are used when present and skipped otherwise:

- ``C.history.json`` (written by ``kfalign align``): chi2/ndf and expected
  chi2 decrease per iteration, the eigenvalue spectrum and the weakest modes;
- ``C.vertices.parquet`` (columns chi2, ndf): vertex-fit chi2 distributions.

Every track is fitted in the nominal geometry ("before") and in the nominal
geometry moved by each alignment's constants ("after", ``moves.apply_deltas``
with the nominal frames). Units on the plots: um for mm quantities, urad for
angles (azimuthal residuals and rotations).
"""
from __future__ import annotations

import copy
import html
import json
import math
import re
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
    return {n: float(f[0][2]) for n, f in moves.frames_of(geometry, geometry.alignables).items()}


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


_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink")


def _after_label(labels, i) -> str:
    return "after alignment" if len(labels) == 1 else f"after: {labels[i]}"


def _plot_modules(out_dir, before, afters, labels, field, title, ylabel_fmt, fname, plots, ref=None):
    keys = _groups(before)
    fig, axes = _figure(9.0, 2.6 + 2.4 * len(keys), nrows=len(keys), sharex=True)
    series = [(before, "before alignment (nominal geometry)", dict(marker="o", mfc="none", color="0.55", ls="none"))]
    for i, st in enumerate(afters):
        series.append((st, _after_label(labels, i), dict(marker="os^dv<"[i % 6], color=_COLORS[i % 6], ls="none")))
    for ax, (meas, c) in zip(axes[:, 0], keys):
        scale, unit = (1.0, "") if field == "pull_width" else _meas_scale(meas)
        for stats, lab, kw in series:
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


def _plot_track_chi2(out_dir, res_before, res_afters, labels, plots):
    fig, axes = _figure(8.0, 4.5)
    ax = axes[0, 0]
    vals = [_chi2_ndf(res_before)] + [_chi2_ndf(r) for r in res_afters]
    allv = np.concatenate(vals)
    allv = allv[np.isfinite(allv) & (allv > 0)]
    lo = min(0.05, float(allv.min())) if len(allv) else 0.05
    hi = max(20.0, float(allv.max())) if len(allv) else 20.0
    bins = np.geomspace(lo, hi * 1.001, 61)
    series = [(vals[0], "before alignment", dict(color="0.55", histtype="step", lw=1.5))]
    series += [(v, _after_label(labels, i), dict(color=_COLORS[i % 6], histtype="step", lw=1.5))
               for i, v in enumerate(vals[1:])]
    for v, lab, kw in series:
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


def _grid(ndofs):
    ncols = 2 if ndofs > 1 else 1
    nrows = (ndofs + ncols - 1) // ncols
    fig, axes = _figure(10.0 if ncols == 2 else 8.0, 1.0 + 3.0 * nrows, nrows=nrows, ncols=ncols)
    for k in range(ndofs, nrows * ncols):
        axes[k // ncols, k % ncols].set_visible(False)
    return fig, [axes[k // ncols, k % ncols] for k in range(ndofs)]


def _free_dofs(alignments) -> list:
    return [d for d in DOFS if any(fd == d for a in alignments for _, fd in _free(a["constants"]))]


def _plot_parameters(out_dir, geometry, alignments, plots):
    z = _alignable_z(geometry)
    dofs = _free_dofs(alignments)
    if not dofs:
        dofs = [d for d in DOFS if any(e["delta"][d] != 0 for a in alignments
                                       for e in a["constants"]["alignables"].values())]
    if not dofs:
        return False
    fig, axes = _grid(len(dofs))
    many = len(alignments) > 1
    for k, (ax, dof) in enumerate(zip(axes, dofs)):
        scale, unit = _dof_scale(dof)
        for i, a in enumerate(alignments):
            constants, truth = a["constants"], a["truth"]
            free = set(_free(constants))
            col = _COLORS[i % 6]
            names = [n for n in constants["alignables"] if (n, dof) in free or not free]
            if truth is not None:
                tn = [n for n in truth["alignables"] if n in z]
                ax.plot([z[n] for n in tn], [scale * truth["alignables"][n]["delta"][dof] for n in tn], "x",
                        color=col if many else "tab:red", ms=7,
                        label=f"truth, gauge of {a['label']}" if many else "truth (in the alignment's gauge)")
            y = [scale * constants["alignables"][n]["delta"][dof] for n in names]
            e = [scale * ((constants["alignables"][n].get("error") or {}).get(dof, 0.0)) for n in names]
            ax.errorbar([z[n] + 1.5 * i for n in names], y, yerr=e, fmt="o", ms=4, color=col, capsize=2,
                        label=f"{a['label']}: estimate ± error" if many else "estimate ± error")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("alignable z (mm)")
        ax.set_ylabel(f"{dof} ({unit})")
        ax.set_title(f"{dof}", fontsize=10)
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=8)
    has_truth = any(a["truth"] is not None for a in alignments)
    fig.suptitle("Alignment parameters against z" + (" (with truth)" if has_truth else ""))
    _save(fig, out_dir, "parameters.png", plots)
    return True


def _plot_differences(out_dir, geometry, alignments, plots):
    """estimate - truth against z for the free parameters, with the errors."""
    z = _alignable_z(geometry)
    dofs = _free_dofs(alignments)
    if not dofs:
        return False
    fig, axes = _grid(len(dofs))
    many = len(alignments) > 1
    for k, (ax, dof) in enumerate(zip(axes, dofs)):
        scale, unit = _dof_scale(dof)
        for i, a in enumerate(alignments):
            constants, truth = a["constants"], a["truth"]
            names = [n for n, d in _free(constants) if d == dof]
            diff = [scale * (constants["alignables"][n]["delta"][dof]
                             - truth["alignables"].get(n, {"delta": {}})["delta"].get(dof, 0.0)) for n in names]
            err = [scale * constants["alignables"][n]["error"][dof] for n in names]
            ax.errorbar([z[n] + 1.5 * i for n in names], diff, yerr=err, fmt="o", ms=4,
                        color=_COLORS[i % 6] if many else "tab:purple", capsize=2,
                        label=f"{a['label']}: estimate − truth ± error" if many else "estimate − truth ± error")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("alignable z (mm)")
        ax.set_ylabel(f"{dof} estimate − truth ({unit})")
        ax.set_title(dof, fontsize=10)
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=8)
    fig.suptitle("Alignment parameters: estimate − truth (in the alignment's gauge) against z")
    _save(fig, out_dir, "differences.png", plots)
    return True


def _plot_pulls(out_dir, alignments, plots):
    dofs = _free_dofs(alignments)
    if not dofs:
        return False
    ncols = min(3, len(dofs))
    nrows = (len(dofs) + ncols - 1) // ncols
    fig, axes = _figure(3.6 * ncols + 0.6, 1.0 + 3.0 * nrows, nrows=nrows, ncols=ncols)
    lim = 5.0
    bins = np.linspace(-lim, lim, 21)
    xg = np.linspace(-lim, lim, 200)
    many = len(alignments) > 1
    for k, dof in enumerate(dofs):
        ax = axes[k // ncols, k % ncols]
        npar = 0
        for i, a in enumerate(alignments):
            constants, truth = a["constants"], a["truth"]
            names = [n for n, d in _free(constants) if d == dof]
            if not names:
                continue
            est = np.array([constants["alignables"][n]["delta"][dof] for n in names])
            err = np.array([constants["alignables"][n]["error"][dof] for n in names])
            tv = np.array([truth["alignables"].get(n, {"delta": {}})["delta"].get(dof, 0.0) for n in names])
            pull = (est - tv) / err
            npar = max(npar, len(pull))
            rms = float(np.sqrt(np.mean(pull ** 2)))
            stats = f"N = {len(pull)}\nmean = {np.mean(pull):.2f}\nrms = {rms:.2f}"
            if many:
                ax.hist(np.clip(pull, -lim, lim), bins=bins, histtype="step", lw=1.5, color=_COLORS[i % 6],
                        label=f"{a['label']}: mean {np.mean(pull):.2f}, rms {rms:.2f}")
            else:
                ax.hist(np.clip(pull, -lim, lim), bins=bins, color="tab:blue", alpha=0.7, label=stats)
        w = bins[1] - bins[0]
        ax.plot(xg, npar * w * np.exp(-0.5 * xg ** 2) / np.sqrt(2 * np.pi), color="k", lw=1.2,
                label="unit Gaussian")
        ax.set_xlabel(f"({dof} estimate − truth) / error")
        ax.set_ylabel("parameters per bin")
        ax.set_title(dof, fontsize=10)
        ax.legend(fontsize=7 if many else 8, loc="upper left")
    for k in range(len(dofs), nrows * ncols):
        axes[k // ncols, k % ncols].set_visible(False)
    fig.suptitle("Pulls of the alignment parameters (free parameters; outer bins: overflow)")
    _save(fig, out_dir, "pulls.png", plots)
    return True


def _plot_history(out_dir, histories, labels, plots):
    fig, axes = _figure(8.0, 6.0, nrows=2, sharex=True)
    many = len(histories) > 1
    allc, its = [], []
    anyd = False
    for i, (history, lab) in enumerate(zip(histories, labels)):
        if not history:
            continue
        it = [h.get("iteration", j + 1) for j, h in enumerate(history)]
        its += it
        c = [h.get("chi2_ndf", float("nan")) for h in history]
        allc += c
        d = np.array([h.get("delta_chi2", float("nan")) for h in history], float)
        nf = np.array([max(int(h.get("n_free", 1) or 1), 1) for h in history])
        col = _COLORS[i % 6]
        axes[0, 0].plot(it, c, "o-", color=col, label=lab if many else None)
        pre = f"{lab}: " if many else ""
        axes[1, 0].plot(it, np.where(d > 0, d, np.nan), "o-", color=col if many else "tab:orange",
                        label=pre + "Δχ² (expected decrease)")
        axes[1, 0].plot(it, np.where(d > 0, d / nf, np.nan), "s--", color=col if many else "tab:green",
                        label=pre + "Δχ² / free parameters")
        anyd = anyd or bool(np.any(d > 0))
    ax = axes[0, 0]
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_ylabel("track χ²/ndf")
    ax.set_title("χ²/ndf of the tracks at the start of each iteration", fontsize=10)
    ax.grid(alpha=0.3)
    if many:
        ax.legend(fontsize=8)
    if np.nanmax(allc, initial=0) > 20 * max(np.nanmin(allc, initial=1), 1e-9):
        ax.set_yscale("log")
    ax = axes[1, 0]
    if anyd:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("Δχ²")
    ax.set_title("expected χ² decrease of each iteration's step", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_xticks(sorted(set(its)))
    fig.suptitle("Convergence")
    _save(fig, out_dir, "convergence.png", plots)


def _plot_eigen(out_dir, eigens, labels, plots):
    data = [(np.asarray(e.get("eigenvalues") or [], float), np.asarray(e.get("mode_chi2") or [], float), lab, i)
            for i, (e, lab) in enumerate(zip(eigens, labels))]
    data = [x for x in data if len(x[0])]
    if not data:
        return False
    two = any(len(mc) == len(w) for w, mc, _, _ in data)
    many = len(eigens) > 1
    fig, axes = _figure(8.0, 6.0 if two else 4.0, nrows=2 if two else 1, sharex=True)
    n_np = 0
    for w, mc, lab, i in data:
        idx = np.arange(len(w))
        pos = w > 0
        n_np += int((~pos).sum())
        axes[0, 0].semilogy(idx[pos], w[pos], "o", ms=4, color=_COLORS[i % 6], label=lab if many else None)
        if two and len(mc) == len(w):
            ok = mc > 0
            axes[1, 0].semilogy(idx[ok], mc[ok], "o", ms=4, color=_COLORS[i % 6] if many else "tab:orange",
                                label=lab if many else None)
    ax = axes[0, 0]
    ax.set_ylabel("eigenvalue")
    ax.set_title("Eigenvalue spectrum of the alignment matrix (ascending)"
                 + (f"; {n_np} ≤ 0 not shown" if n_np else ""), fontsize=10)
    ax.grid(alpha=0.3, which="both")
    if many:
        ax.legend(fontsize=8)
    if two:
        ax = axes[1, 0]
        ax.set_ylabel("mode χ²")
        ax.set_title("χ² of each eigenmode in the last step", fontsize=10)
        ax.grid(alpha=0.3, which="both")
    axes[-1, 0].set_xlabel("mode index (weakest first)")
    fig.suptitle("Eigenvalue spectrum")
    _save(fig, out_dir, "eigenvalues.png", plots)
    return True


def _plot_vertices(out_dir, verts, labels, plots):
    data = []
    for i, (v, lab) in enumerate(zip(verts, labels)):
        if v is None:
            continue
        chi2, ndf = v[0], v[1]
        ok = np.isfinite(chi2) & np.isfinite(ndf) & (ndf > 0)
        if ok.any():
            data.append((chi2[ok], ndf[ok], lab, i))
    if not data:
        return False
    many = len(verts) > 1
    fig, axes = _figure(10.0, 4.0, ncols=2)
    hi = 5.0
    for chi2, ndf, lab, i in data:
        v = chi2 / ndf
        pre = f"{lab}: " if many else ""
        kw = dict(histtype="step", lw=1.5, color=_COLORS[i % 6]) if many else dict(color="tab:blue", alpha=0.8)
        axes[0, 0].hist(np.clip(v, 0, hi), bins=np.linspace(0, hi, 51),
                        label=f"{pre}{len(v)} vertices, median {np.median(v):.2f}", **kw)
        p = chi2_sf(chi2, ndf)
        axes[0, 1].hist(p, bins=np.linspace(0, 1, 21), label=pre.rstrip(": ") or None, **kw)
    ax = axes[0, 0]
    ax.set_xlabel("vertex χ²/ndf (last bin: overflow)")
    ax.set_ylabel("vertices per bin")
    ax.set_title("vertex χ²/ndf", fontsize=10)
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    n_max = max(len(d[0]) for d in data)
    ax.axhline(n_max / 20, color="k", lw=1, ls="--", label="flat (expected)")
    ax.set_xlabel("vertex χ² probability")
    ax.set_ylabel("vertices per bin")
    ax.set_title("vertex χ² probability", fontsize=10)
    ax.legend(fontsize=8)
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


_OVERLAP = re.compile(r"(\w+) \((\d\.\d\d)\)")


def clean_weak_mode(line: str) -> str:
    """A weak-mode description without overlaps that round to 0.00-0.04 (files written
    before the solver stopped listing them)."""
    m = re.search(r"no named global mode matches well \(best overlaps: ([^)]*\)(?:, [^)]*\))*)\)", line)
    if not m:
        return line
    keep = [f"{n} ({v})" for n, v in _OVERLAP.findall(m.group(1)) if float(v) >= 0.05]
    new = ("no named global mode matches well (best overlaps: " + ", ".join(keep) + ")" if keep
           else "no named global mode overlaps it")
    return line[:m.start()] + new + line[m.end():]


def _labels(paths, labels) -> list:
    if labels is None:
        if len(paths) == 1:
            return ["alignment"]
        stems = [os.path.splitext(os.path.basename(p))[0] for p in paths]
        return stems if len(set(stems)) == len(stems) else [f"{i + 1}: {s}" for i, s in enumerate(stems)]
    labels = [str(x) for x in labels]
    if len(labels) != len(paths):
        raise InputError(f"--labels: {len(labels)} label(s) for {len(paths)} constants file(s); give one per file")
    if len(set(labels)) != len(labels):
        raise InputError(f"--labels: the labels must differ, got {labels}")
    return labels


def make_report(geometry, hits, constants_path, truth_path=None, out_dir="report", max_tracks=None,
                config=None, threads=None, labels=None, progress=False, log=None, extra=None) -> str:
    """Write out_dir/index.html (with its PNGs and summary.json); returns the path of index.html.

    geometry: a Geometry or a geometry file (the NOMINAL geometry); hits: a Hits or a
    Parquet file; constants_path: the alignment's constants file, or a list of them shown
    side by side (``labels``: one name each); truth_path: optional true deltas (a
    constants file, errors not needed), compared with each alignment in the gauge its
    constraints fix (kfalign.compare); max_tracks: fit only the first N tracks (the page
    says that it shows a sample); config: the align config (a path or an AlignConfig)
    whose alignables replace the geometry's, when the alignment used one; progress: a
    progress bar for the fits; log: callable for progress lines (default: none); extra:
    (html, [png], summary) of a further section (the conditions of `report --db`,
    conditions_cli).
    """
    from . import compare as cmp
    from .fit import fit
    from .io import read_constants, read_geometry, read_hits

    say = log or (lambda s: None)
    t0 = time.perf_counter()
    geo = read_geometry(geometry) if not isinstance(geometry, Geometry) else geometry
    geo_src = geo.source or (geometry if isinstance(geometry, (str, os.PathLike)) else "the geometry")
    cfg = None
    if config is not None:
        from .align import AlignConfig

        cfg = AlignConfig.from_yaml(config) if isinstance(config, (str, os.PathLike)) else config
        if cfg.alignables is not None:
            geo = copy.copy(geo)
            geo.alignables = copy.deepcopy(cfg.alignables)
    if isinstance(hits, (str, os.PathLike)):
        say(f"report: reading {hits}")
        hits = read_hits(hits, geometry=geo)
    paths = [str(p) for p in constants_path] if isinstance(constants_path, (list, tuple)) else [str(constants_path)]
    if not paths:
        raise InputError("--constants: give at least one constants file")
    labels = _labels(paths, labels)
    names = {a.name for a in geo.alignables}
    truth = None
    if truth_path is not None:
        truth_path = str(truth_path)
        truth = read_constants(truth_path)
        unknown = [n for n in truth["alignables"] if n not in names]
        if unknown:
            raise InputError(f"{truth_path}: alignable(s) {', '.join(unknown[:5])} not in the alignables of {geo_src}")
    alignments = []
    for path, label in zip(paths, labels):
        constants = read_constants(path)
        unknown = [n for n in constants["alignables"] if n not in names]
        if unknown:
            raise InputError(f"{path}: alignable(s) {', '.join(unknown[:5])} not in the alignables of "
                             f"{geo_src} (was the alignment run with a --config that defines alignables? pass it too)")
        a = {"label": label, "path": path, "constants": constants, "hist": _read_history(path + ".history.json"),
             "verts": _read_vertices(path + ".vertices.parquet"), "truth": None, "compare": None}
        if truth is not None and constants.get("parameters"):
            # the truth in the gauge of this alignment: its record, else the geometry (and config)
            use_cfg = cfg if constants.get("gauge") is None else None
            r = cmp.compare(constants, truth, geometry=geo, config=use_cfg)
            a["truth"] = r.pop("truth")
            a["compare"] = r
        elif truth is not None:
            a["truth"] = truth
        alignments.append(a)

    out_dir = str(out_dir)
    if os.path.abspath(out_dir) in {os.path.abspath(p) for p in paths + [truth_path or ""]}:
        raise InputError(f"{out_dir}: is an input; choose another report folder")
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out_dir}: cannot create the report folder: {e.strerror or e}") from None
    for old in _EXPLAIN:
        p = os.path.join(out_dir, old)
        if os.path.exists(p):
            os.remove(p)

    n_total = int(len(np.unique(np.stack([hits.event, hits.track], axis=1), axis=0))) if len(hits) else 0
    hits = _subset(hits, max_tracks)
    n_sample = int(len(np.unique(np.stack([hits.event, hits.track], axis=1), axis=0))) if len(hits) else 0
    sample = f"{n_sample} of {n_total} tracks (--max-tracks)" if n_sample < n_total else f"all {n_total} tracks"
    say(f"report: fitting {sample} in the nominal geometry (before)")
    res_b = fit(geo, hits, threads=threads, progress=progress)
    st_b = module_stats(res_b, geo)
    res_as, st_as = [], []
    for a in alignments:
        say(f"report: fitting {sample} in the geometry of {a['label']} ({a['path']})")
        deltas = {n: [e["delta"][d] for d in DOFS] for n, e in a["constants"]["alignables"].items()}
        r = fit(moves.apply_deltas(geo, deltas), hits, threads=threads, progress=progress)
        res_as.append(r)
        st_as.append(module_stats(r, geo))
    say("report: plots")

    plots: list = []
    skipped: list = []
    _plot_modules(out_dir, st_b, st_as, labels, "mean", "Residual mean per module", "mean residual {coord} ({unit})",
                  "residual_mean.png", plots, ref=0.0)
    _plot_modules(out_dir, st_b, st_as, labels, "width", "Residual width per module", "residual rms {coord} ({unit})",
                  "residual_width.png", plots)
    _plot_modules(out_dir, st_b, st_as, labels, "pull_width", "Pull width per module", "pull rms {coord}",
                  "pull_width.png", plots, ref=1.0)
    _plot_track_chi2(out_dir, res_b, res_as, labels, plots)
    if not _plot_parameters(out_dir, geo, alignments, plots):
        skipped.append("alignment parameters: the constants have no free or non-zero parameters")
    if truth is None:
        skipped.append("pulls of the alignment parameters: no --truth given")
    elif _plot_differences(out_dir, geo, alignments, plots):
        _plot_pulls(out_dir, alignments, plots)
    else:
        skipped.append("pulls of the alignment parameters: no parameter has an error > 0")
    hists = [a["hist"] for a in alignments]
    with_hist = [(h, lab) for h, lab in zip(hists, labels) if h is not None]
    for a in alignments:
        if a["hist"] is None:
            skipped.append(f"convergence and eigenvalues{' of ' + a['label'] if len(labels) > 1 else ''}: "
                           f"{a['path']}.history.json not found")
    if with_hist:
        hl = [(h.get("history") or [], lab) for h, lab in with_hist]
        if any(x for x, _ in hl):
            _plot_history(out_dir, [x for x, _ in hl], [lab for _, lab in hl], plots)
        else:
            skipped.append("convergence: the history file lists no iteration")
        if not _plot_eigen(out_dir, [h.get("eigen") or {} for h, _ in with_hist], [lab for _, lab in with_hist], plots):
            skipped.append("eigenvalue spectrum: the history file has no eigenvalues")
    verts = [a["verts"] for a in alignments]
    for a in alignments:
        if a["verts"] is None:
            skipped.append(f"vertex χ²{' of ' + a['label'] if len(labels) > 1 else ''}: "
                           f"{a['path']}.vertices.parquet not found")
    if any(v is not None for v in verts) and not _plot_vertices(out_dir, verts, labels, plots):
        skipped.append("vertex χ²: no vertex with ndf > 0")

    per = []
    for a, r_a in zip(alignments, res_as):
        c = a["compare"]
        rows = summary_rows(a["constants"], a["truth"])
        full = None if c is None or c["chi2"] is None else {"chi2": c["chi2"], "ndf": c["ndf"]}
        if full is None and a["truth"] is not None:
            f2 = _full_chi2(a["constants"], a["truth"])
            full = None if f2 is None else {"chi2": f2[0], "ndf": f2[1]}
        hist = a["hist"] or {}
        per.append({
            "label": a["label"], "constants": a["path"], "fitted_after": int(r_a.ok.sum()),
            "chi2_ndf_after": _total_chi2_ndf(r_a), "iterations": len(hist.get("history") or []),
            "converged": hist.get("converged"), "free_parameters": len(_free(a["constants"])),
            "dofs": rows, "chi2_diff": full,
            "modes": None if c is None else c["modes"],
            "gauge": None if c is None else {**c["gauge"], "source": c["gauge_source"]},
            "warnings": [] if c is None else c["warnings"],
            "weak_modes": [clean_weak_mode(w) for w in ((hist.get("eigen") or {}).get("weak_modes") or [])],
            "vertices": None if a["verts"] is None else {"n": int(len(a["verts"][0])), "status": a["verts"][2]},
        })
    first = per[0]
    summary = {
        "geometry": str(geo_src), "hits": str(hits.source or "hits"), "constants": paths[0] if len(paths) == 1 else paths,
        "truth": truth_path, "tracks": n_sample, "tracks_total": n_total, "sample": n_sample < n_total,
        "fitted_before": int(res_b.ok.sum()), "chi2_ndf_before": _total_chi2_ndf(res_b),
        **{k: first[k] for k in ("fitted_after", "chi2_ndf_after", "iterations", "converged", "free_parameters",
                                 "dofs", "chi2_diff", "modes", "vertices")},
        "alignments": per, "plots": plots, "skipped": skipped,
    }
    if extra is not None:
        summary["conditions"] = extra[2]
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    path = os.path.join(out_dir, "index.html")
    with open(path, "w", encoding="utf-8") as f:
        f.write(_html(summary, time.perf_counter() - t0, extra[0] if extra else ""))
    say(f"report: {len(plots)} plots -> {path}")
    return path


def _coef(label, v) -> str:
    from .compare import _mode_unit, _scale

    u = _mode_unit(label.split()[0])
    x = _scale(u) * v
    return f"{x:+.3g} {u}" if abs(x) >= 5e-4 else f"0 {u}"


def _mode_cell(m) -> str:
    from .compare import _mode_unit, _scale

    s = _scale(_mode_unit(m["mode"]))
    if m["fixed_by_gauge"]:
        return "0 (fixed by the constraints)"
    return f"{s * m['value']:.3g} ± {s * m['error']:.3g} (pull {m['pull']:.2f})"


def _html(s, seconds, extra="") -> str:
    e = html.escape
    per = s["alignments"]
    many = len(per) > 1
    out = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'><title>kfalign alignment report</title>",
           "<style>body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
           "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
           "th{background:#eee}td:first-child,th:first-child{text-align:left}img{max-width:100%;border:1px solid #ddd}"
           "p.note{color:#444}code{background:#f4f4f4}</style></head><body>",
           "<h1>Alignment report</h1>",
           "<table id='inputs'>"]
    for k in ("geometry", "hits", "truth"):
        out.append(f"<tr><th>{k}</th><td><code>{e(str(s[k])) if s[k] else '–'}</code></td></tr>")
    for a in per:
        out.append(f"<tr><th>constants{': ' + e(a['label']) if many else ''}</th>"
                   f"<td><code>{e(a['constants'])}</code></td></tr>")
    out.append("</table>")
    if s["sample"]:
        out.append(f"<p id='sample'><b>The track fits on this page (the headline's χ²/ndf, the residual, pull and "
                   f"track-χ² plots) use a sample: the first {s['tracks']} of the {s['tracks_total']} tracks of the "
                   f"hits file (--max-tracks).</b> The constants, their errors and the vertex χ² are the alignment's, "
                   f"from all its tracks.</p>")
    conv = {None: "unknown (no history)", True: "yes", False: "no"}
    out.append("<table id='headline'><tr>" + ("<th>alignment</th>" if many else "")
               + "<th>tracks fitted here</th><th>fitted before</th><th>fitted after</th>"
               "<th>χ²/ndf before</th><th>χ²/ndf after</th><th>iterations</th><th>converged</th>"
               "<th>free parameters</th></tr>")
    tracks = f"{s['tracks']} of {s['tracks_total']} (sample)" if s["sample"] else f"{s['tracks']}"
    for a in per:
        out.append("<tr>" + (f"<td>{e(a['label'])}</td>" if many else "")
                   + f"<td>{tracks}</td><td>{s['fitted_before']}</td><td>{a['fitted_after']}</td>"
                   f"<td>{s['chi2_ndf_before']:.3f}</td><td>{a['chi2_ndf_after']:.3f}</td>"
                   f"<td>{a['iterations']}</td><td>{conv[a['converged']]}</td><td>{a['free_parameters']}</td></tr>")
    out.append("</table>")
    out.append("<h2>Summary per degree of freedom</h2>")
    if any(a["dofs"] for a in per):
        out.append("<table id='summary'><tr>" + ("<th>alignment</th>" if many else "")
                   + "<th>dof</th><th>free parameters</th><th>rms(estimate − truth)</th>"
                   "<th>median error</th><th>pull mean</th><th>pull rms</th><th>unit</th></tr>")
        for a in per:
            for r in a["dofs"]:
                scale, unit = _dof_scale(r["dof"])
                lab = f"<td>{e(a['label'])}</td>" if many else ""
                out.append(f"<tr class='dof' data-dof='{r['dof']}'>{lab}<td>{r['dof']}</td><td>{r['n']}</td>"
                           f"<td>{_fmt(r['rms_diff'], scale)}</td><td>{_fmt(r['median_error'], scale)}</td>"
                           f"<td>{_fmt(r['pull_mean'])}</td><td>{_fmt(r['pull_rms'])}</td><td>{unit}</td></tr>")
        out.append("</table>")
        for a in per:
            c = a["chi2_diff"]
            if c:
                out.append(f"<p class='chi2'>{e(a['label']) + ': ' if many else ''}full covariance: "
                           f"χ²(estimate − truth) = {c['chi2']:.4g} for {c['ndf']} independent parameters "
                           f"(χ²/ndf = {c['chi2'] / max(c['ndf'], 1):.3g}; good: about 1).</p>")
        if s["truth"] is None:
            out.append("<p class='note'>No truth given: only the errors are shown.</p>")
        else:
            gs = [a["gauge"] for a in per if a["gauge"]]
            if gs:
                out.append("<p class='note'>The truth is compared in the gauge of each alignment: moved along the "
                           "global modes that its constraints fix (Lagrange conditions, fixed alignables) until it "
                           "meets them, as the estimate does (<code>kfalign compare</code>). "
                           + " ".join(f"{e(a['label']) + ': t' if many else 'T'}he truth was moved along "
                                      + (", ".join(f"{e(k)} ({_coef(k, v)})"
                                                   for k, v in a["gauge"]["mode_coefficients"].items()) or "nothing")
                                      + "." for a in per if a["gauge"]) + "</p>")
            for a in per:
                for w in a["warnings"]:
                    out.append(f"<p class='note warning'>{e(a['label']) + ': ' if many else ''}{e(w)}</p>")
    else:
        out.append("<p>No free parameter (no error &gt; 0) in the constants.</p>")
    if any(a["modes"] for a in per):
        out.append("<h2>Collective modes of estimate − truth</h2>")
        keys = []
        for a in per:
            for m in a["modes"] or []:
                if (m["set"], m["mode"]) not in keys:
                    keys.append((m["set"], m["mode"]))
        out.append("<table id='modes'><tr><th>set</th><th>mode</th>"
                   + "".join(f"<th>{e(a['label']) if many else 'value ± error (pull)'}</th>" for a in per)
                   + "<th>unit</th></tr>")
        from .compare import _mode_unit

        for k in keys:
            cells = []
            for a in per:
                m = next((x for x in a["modes"] or [] if (x["set"], x["mode"]) == k), None)
                cells.append("–" if m is None else _mode_cell(m))
            out.append(f"<tr class='mode' data-set='{e(k[0])}' data-mode='{k[1]}'><td>{e(k[0])}</td><td>{k[1]}</td>"
                       + "".join(f"<td>{e(c)}</td>" for c in cells) + f"<td>{_mode_unit(k[1])}</td></tr>")
        out.append("</table>")
        out.append("<p class='note'>The mean translations (Tx, Ty, Tz), rotations (Rx, Ry, Rz), z-shearings (Szx, "
                   "Szy) and z-scale (Szz) of estimate − truth over each set, with their errors from the full "
                   "covariance. Good: pulls of about 1 or less; the modes the constraints fix are 0 by "
                   "construction. Shearings and the z-scale in 1e-6 (1 µm per m).</p>")
    for name in s["plots"]:
        title = name[:-4].replace("_", " ")
        out.append(f"<h2>{e(title[0].upper() + title[1:])}</h2>")
        out.append(f"<img src='{e(name)}' alt='{e(title)}'>")
        note = _EXPLAIN.get(name, "")
        if s["sample"] and name in _SAMPLED:
            note += f" (Sample: {s['tracks']} of {s['tracks_total']} tracks.)"
        out.append(f"<p class='note'>{e(note)}</p>")
        if name == "vertices.png":
            for a in per:
                if a.get("vertices") and a["vertices"]["status"]:
                    out.append("<p>" + (f"{e(a['label'])}: v" if many else "V") + "ertices by status: "
                               + ", ".join(f"{e(k)}: {v}" for k, v in a["vertices"]["status"].items()) + ".</p>")
        if name == "eigenvalues.png":
            for a in per:
                if a["weak_modes"]:
                    out.append(f"<p>Weakest modes{' of ' + e(a['label']) if many else ''}:</p><ul id='weak-modes'>"
                               + "".join(f"<li><code>{e(w)}</code></li>" for w in a["weak_modes"]) + "</ul>")
    if extra:
        out.append(extra)
    if s["skipped"]:
        out.append("<h2>Skipped</h2><ul id='skipped'>" + "".join(f"<li>{e(x)}</li>" for x in s["skipped"]) + "</ul>")
    out.append(f"<p class='note'>Made by kfalign report in {seconds:.1f} s.</p></body></html>")
    return "\n".join(out) + "\n"


_SAMPLED = ("residual_mean.png", "residual_width.png", "pull_width.png", "track_chi2.png")


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------

def add_arguments(parser) -> None:
    """The options of `kfalign report`."""
    parser.add_argument("--geometry", default=None, help="the NOMINAL geometry the alignment started from")
    parser.add_argument("--hits", default=None, help="hits table (Parquet)")
    parser.add_argument("--constants", default=None, nargs="+", metavar="C",
                        help="constants of kfalign align (C.history.json and C.vertices.parquet beside it are used "
                             "if present); several files: shown side by side")
    parser.add_argument("--labels", nargs="+", default=None, metavar="LABEL",
                        help="one name per constants file, e.g. 'tracks' 'tracks + vertices' (default: the file names)")
    parser.add_argument("--truth", default=None,
                        help="true deltas (constants JSON, e.g. simulate's truth.json), compared in each "
                             "alignment's gauge")
    parser.add_argument("--out", required=True, help="report folder: index.html, PNGs, summary.json")
    parser.add_argument("--config", default=None,
                        help="the align --config, if it defined the alignables (or for constants without a gauge record)")
    parser.add_argument("--max-tracks", type=int, default=None,
                        help="fit only the first N tracks for the plots (default all; the page says it is a sample)")
    from .outputs import threads_arg

    parser.add_argument("--threads", type=threads_arg, default=None,
                        help="worker threads of the fits, 1 to 4 per core (default all cores)")
    parser.add_argument("--db", default=None, metavar="URL",
                        help="conditions store: add the trend plots and the deployed updates of --tag "
                             "(alone, without --geometry/--hits/--constants: a conditions report)")
    parser.add_argument("--tag", default=None, help="tag in --db")
    parser.add_argument("--no-progress", action="store_true", help="no progress lines or bars")


def run(args) -> int:
    import sys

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
    quiet = getattr(args, "no_progress", False)
    path = make_report(args.geometry, args.hits, args.constants, truth_path=args.truth, out_dir=args.out,
                       max_tracks=args.max_tracks, config=args.config, threads=args.threads,
                       labels=getattr(args, "labels", None), progress=not quiet,
                       log=None if quiet else (lambda s: print(s, file=sys.stderr, flush=True)), extra=extra)
    with open(os.path.join(args.out, "summary.json")) as f:
        s = json.load(f)
    sample = f"{s['tracks']} of {s['tracks_total']} tracks" if s["sample"] else f"{s['tracks']} tracks"
    after = ", ".join(f"{a['chi2_ndf_after']:.3f}" + (f" ({a['label']})" if len(s["alignments"]) > 1 else "")
                      for a in s["alignments"])
    print(f"chi2/ndf {s['chi2_ndf_before']:.3f} before, {after} after alignment ({sample}); "
          f"{len(s['plots'])} plots, {len(s['skipped'])} skipped -> {path}")
    for a in s["alignments"]:
        c = a["chi2_diff"]
        if c:
            print(f"{a['label']}: chi2/ndf(estimate - truth, in the alignment's gauge) = "
                  f"{c['chi2'] / max(c['ndf'], 1):.3g} ({c['ndf']} parameters)")
    return 0
