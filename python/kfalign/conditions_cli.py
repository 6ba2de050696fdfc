"""`kfalign db ...`, `kfalign align --db`, and the conditions part of `kfalign report --db`.

Commands (a plain path as URL means SQLite; docs/conditions.md):

    kfalign db put     --db URL --tag T --since RUN [--until RUN] [--geometry G] CONSTANTS
    kfalign db get     --db URL --tag T --run R --out FILE
    kfalign db list    --db URL [--tag T]
    kfalign db history --db URL --tag T [--alignables SEL ...] [--plot FILE]
    kfalign db diff    --db URL --tag T --runs R1 R2
"""
from __future__ import annotations

import copy
import fnmatch
import html
import json
import math
import os
import time
from typing import Optional

import numpy as np

from .conditions import UpdatePolicy, _errors_of, _fmt_iov, change_chi2, decide, open_store
from .errors import InputError
from .geometry import DOFS

_T = ("Tx", "Ty", "Tz")


def _scale(dof: str):
    return (1e3, "um") if dof in _T else (1e6, "urad")


def _same_file(a, b) -> bool:
    try:
        return os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)
    except OSError:
        return False


def _db_path(url) -> Optional[str]:
    s = os.fspath(url)
    if "://" not in s:
        return s
    if s.startswith("sqlite:///"):
        return s[len("sqlite:///"):]
    return None


def _refuse_overwrite(out, inputs, what="--out"):
    for p in inputs:
        if p and _same_file(out, p):
            raise InputError(f"{what} {out}: is an input ({p}); choose another output file")


# --------------------------------------------------------------------------------------
# db put / get / list
# --------------------------------------------------------------------------------------

def _provenance_of_file(path) -> dict:
    """Provenance of a constants file: its digest, and the chi2/ndf and tracks of the last
    iteration from PATH.history.json when kfalign align wrote one."""
    from .digests import input_record

    prov = {"inputs": [input_record(path, "constants")]}
    side = str(path) + ".history.json"
    if os.path.exists(side):
        try:
            with open(side) as f:
                hist = json.load(f).get("history") or []
        except (OSError, ValueError):
            hist = []
        if hist:
            last = hist[-1]
            prov.update(chi2=last.get("chi2"), ndf=last.get("ndf"), tracks=last.get("tracks_used"))
            prov["inputs"].append(input_record(side, "history"))
    return prov


def cmd_put(a) -> int:
    from .digests import geometry_ref, input_record
    from .io import read_constants, read_geometry

    c = read_constants(a.constants)
    geo = None
    prov = _provenance_of_file(a.constants)
    if a.geometry:
        g = read_geometry(a.geometry)
        geo = geometry_ref(g)
        prov["inputs"].append(input_record(a.geometry, "geometry"))
    with open_store(a.db) as store:
        before = {(f, l) for f, l, _ in store.iovs(a.tag)} if store.has_tag(a.tag) else set()
        e = store.put(a.tag, a.since, c, until=a.until, geometry=geo, provenance=prov, src=a.constants)
        after = store.iovs(a.tag)
    closed = [(f, l) for f, l, _ in after if (f, l) not in before and f != e.run]
    print(f"stored {a.constants} as payload {e.id} of tag {a.tag!r}: IOV {_fmt_iov(*e.iov)}"
          + (f"; closed the previous IOV to {_fmt_iov(*closed[0])}" if closed else ""))
    return 0


def cmd_get(a) -> int:
    from .io import write_constants

    dbp = _db_path(a.db)
    _refuse_overwrite(a.out, [dbp], "--out")
    with open_store(a.db, create=False) as store:
        e = store.get(a.tag, a.run)
    c = e.constants
    al = {n: {"delta": v["delta"], **({"error": v["error"]} if v["error"] is not None else {})}
          for n, v in c["alignables"].items()}
    write_constants(a.out, al, c["parameters"] if c["parameters"] else None, c["covariance"], geometry=c["geometry"])
    print(f"tag {a.tag!r}, run {a.run}: payload {e.id} (made for run {e.run}), IOV {_fmt_iov(*e.iov)} -> {a.out}")
    return 0


def cmd_list(a) -> int:
    with open_store(a.db, create=False) as store:
        tags = store.tags()
        if a.tag:
            tags = [t for t in tags if t["tag"] == a.tag]
            if not tags:
                store.iovs(a.tag)  # raises: no such tag
        for t in tags:
            ivs = t["iovs"]
            print(f"tag {t['tag']}: geometry {t['geometry']} ({t['digest'][:19]}...), {len(ivs)} IOV(s), "
                  f"{t['entries']} entr{'y' if t['entries'] == 1 else 'ies'} "
                  f"({t['entries'] - len(ivs)} not deployed)")
            if a.tag or len(ivs) <= 12:
                for (f, l), pid in zip(ivs, [p for _, _, p in store.iovs(t["tag"])]):
                    print(f"  {_fmt_iov(f, l):>16s}  payload {pid}")
            else:
                print(f"  runs {ivs[0][0]} .. {'open' if ivs[-1][1] is None else ivs[-1][1]} (--tag {t['tag']} lists them)")
        if not tags:
            print(f"{store.label}: no tags")
    return 0


# --------------------------------------------------------------------------------------
# history and diff
# --------------------------------------------------------------------------------------

def _sets(specs, names) -> list:
    """[(label, [alignable names])] for the --alignables selections (default: one set of all)."""
    if not specs:
        return [("all alignables", list(names))]
    out = []
    for spec in specs:
        pats = [p.strip() for p in spec.split(",") if p.strip()]
        chosen = [n for n in names if any(p in ("all", "*") or fnmatch.fnmatchcase(n, p) for p in pats)]
        if not chosen:
            raise InputError(f"--alignables {spec!r}: matches none of the tag's alignables "
                             f"({', '.join(list(names)[:12])}{', ...' if len(names) > 12 else ''})")
        out.append((spec, chosen))
    return out


def _free_params(entries, names) -> list:
    """(alignable, dof) free in any entry, in alignable then dof order."""
    have = set()
    for e in entries:
        have.update(_errors_of(e.constants))
    return [(n, d) for n in names for d in DOFS if (n, d) in have]


def history_rows(entries, params) -> list:
    rows = []
    for e in entries:
        errs = _errors_of(e.constants)
        vals = {}
        for n, d in params:
            al = e.constants["alignables"].get(n)
            vals[(n, d)] = (None if al is None else al["delta"][d], errs.get((n, d)))
        dec = e.decision or {}
        rows.append({"entry": e.id, "run": e.run, "deployed": e.deployed, "iov": e.iov, "values": vals,
                     "chi2_ndf": dec.get("chi2_ndf"), "reasons": dec.get("reasons")})
    return rows


def _cell(v, e, dof) -> str:
    if v is None:
        return f"{'-':>18s}"
    s, _ = _scale(dof)
    return f"{s * v:8.2f} +-{s * (e or 0.0):6.2f}  "


def cmd_history(a) -> int:
    with open_store(a.db, create=False) as store:
        entries = store.entries(a.tag)
    if not entries:
        print(f"tag {a.tag!r}: no entries")
        return 0
    names = list(dict.fromkeys(n for e in entries for n in e.constants["alignables"]))
    sets = _sets(a.alignables, names)
    for label, chosen in sets:
        params = _free_params(entries, chosen)
        print(f"# {label}: {len(params)} free parameter(s); values in um and urad; * deployed")
        rows = history_rows(entries, params)
        if len(params) <= 6:
            print(f"{'entry':>5s} {'run':>6s}   {'IOV':>14s} {'chi2/ndf':>9s} "
                  + " ".join(f"{n + '.' + d:>18s}" for n, d in params))
            for r in rows:
                iov = _fmt_iov(*r["iov"]) if r["iov"] else "-"
                c = f"{r['chi2_ndf']:9.2f}" if r["chi2_ndf"] is not None else f"{'-':>9s}"
                print(f"{r['entry']:5d} {r['run']:6d} {'*' if r['deployed'] else ' '} {iov:>14s} {c} "
                      + " ".join(_cell(*r["values"][p], p[1]) for p in params))
        else:
            for r in rows:
                iov = _fmt_iov(*r["iov"]) if r["iov"] else "not deployed"
                print(f"entry {r['entry']} run {r['run']}: {iov}")
                for p in params:
                    print(f"    {p[0] + '.' + p[1]:24s} {_cell(*r['values'][p], p[1])}")
    if a.plot:
        _refuse_overwrite(a.plot, [_db_path(a.db)], "--plot")
        truth = None
        if a.truth:
            from .runs import read_truths

            truth = read_truths(a.truth)
        plot_history(entries, sets, a.plot, title=f"tag {a.tag}", truth=truth)
        print(f"wrote {a.plot}")
    return 0


def plot_history(entries, sets, path, title="", truth=None) -> None:
    """Each free dof of each alignable against run with error bars, one row of panels per
    alignable set: filled markers deployed entries, open markers not deployed, the line
    the constants in use (the deployed IOVs). truth: optional {run: {name: 6-vector}}."""
    from matplotlib.figure import Figure

    rows = []
    for label, chosen in sets:
        params = _free_params(entries, chosen)
        dofs = [d for d in DOFS if any(pd == d for _, pd in params)]
        rows.append((label, chosen, params, dofs))
    ncols = max([len(r[3]) for r in rows] + [1])
    fig = Figure(figsize=(4.2 * ncols, 0.6 + 3.0 * len(rows)), layout="constrained")
    axes = fig.subplots(len(rows), ncols, squeeze=False)
    deployed = [e for e in entries if e.deployed and e.iov]
    deployed.sort(key=lambda e: e.iov[0])
    last_run = max(e.run for e in entries)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray",
              "tab:olive", "tab:cyan"]
    for ri, (label, chosen, params, dofs) in enumerate(rows):
        for ci in range(ncols):
            ax = axes[ri, ci]
            if ci >= len(dofs):
                ax.set_visible(False)
                continue
            dof = dofs[ci]
            s, unit = _scale(dof)
            names = [n for n, d in params if d == dof]
            for k, n in enumerate(names):
                col = colors[k % len(colors)]
                lab = n if len(names) <= 10 else None
                for dep in (True, False):
                    es = [e for e in entries if e.deployed == dep and n in e.constants["alignables"]]
                    if not es:
                        continue
                    errs = [_errors_of(e.constants).get((n, dof), 0.0) for e in es]
                    ax.errorbar([e.run for e in es], [s * e.constants["alignables"][n]["delta"][dof] for e in es],
                                yerr=[s * x for x in errs], fmt="o", ms=4, capsize=2, color=col,
                                mfc=col if dep else "none", label=lab if dep else None)
                # the constants in use: a step along the deployed IOVs
                xs, ys = [], []
                for e in deployed:
                    if n not in e.constants["alignables"]:
                        continue
                    a0, b0 = e.iov
                    b0 = last_run + 0.5 if b0 is None else b0 + 0.5
                    v = s * e.constants["alignables"][n]["delta"][dof]
                    xs += [a0 - 0.5, b0]
                    ys += [v, v]
                if xs:
                    ax.plot(xs, ys, "-", color=col, lw=1.0, alpha=0.7)
                if truth:
                    tr = [r for r in sorted(truth) if n in truth[r]]
                    ax.plot(tr, [s * truth[r][n][DOFS.index(dof)] for r in tr], "x", color="k", ms=6, alpha=0.7,
                            label="truth" if k == 0 else None)
            ax.set_xlabel("run")
            ax.set_ylabel(f"{dof} ({unit})")
            ax.set_title(f"{label}: {dof}", fontsize=10)
            ax.grid(alpha=0.3)
            if ci == 0:
                ax.legend(fontsize=8)
    fig.suptitle((title + ": " if title else "") + "constants against run (filled: deployed, open: not deployed; "
                 "line: constants in use)", fontsize=10)
    fig.savefig(path, dpi=100)


def cmd_diff(a) -> int:
    r1, r2 = a.runs
    with open_store(a.db, create=False) as store:
        e1, e2 = store.get(a.tag, r1), store.get(a.tag, r2)
    print(f"tag {a.tag!r}: run {r1} -> payload {e1.id} IOV {_fmt_iov(*e1.iov)}; "
          f"run {r2} -> payload {e2.id} IOV {_fmt_iov(*e2.iov)}")
    rows = diff_rows(e1.constants, e2.constants)
    if e1.id == e2.id:
        print("same payload: no difference")
    print(f"{'alignable':14s} {'dof':4s} {'run ' + str(r1):>12s} {'run ' + str(r2):>12s} {'difference':>12s} "
          f"{'error':>10s} {'diff/error':>10s}  unit")
    for r in rows:
        s, unit = _scale(r["dof"])
        q = f"{r['pull']:10.2f}" if r["pull"] is not None else f"{'-':>10s}"
        print(f"{r['alignable']:14s} {r['dof']:4s} {s * r['v1']:12.3f} {s * r['v2']:12.3f} {s * r['diff']:12.3f} "
              f"{s * r['error']:10.3f} {q}  {unit}")
    chi2, ndf, _ = change_chi2(e1.constants, e2.constants)
    print(f"chi2 of the difference with the covariance of run {r2}'s constants: {chi2:.4g} for ndf {ndf}"
          + (f" (chi2/ndf {chi2 / ndf:.4g})" if ndf else ""))
    return 0


def diff_rows(c1, c2) -> list:
    """Per alignable and dof free in either: values, difference (2 - 1), the error of the
    difference sqrt(e1^2 + e2^2) (independent data) and difference / error."""
    e1, e2 = _errors_of(c1), _errors_of(c2)
    names = list(dict.fromkeys(list(c1["alignables"]) + list(c2["alignables"])))
    rows = []
    for n in names:
        for d in DOFS:
            if (n, d) not in e1 and (n, d) not in e2:
                continue
            v1 = c1["alignables"][n]["delta"][d] if n in c1["alignables"] else 0.0
            v2 = c2["alignables"][n]["delta"][d] if n in c2["alignables"] else 0.0
            err = math.hypot(e1.get((n, d), 0.0), e2.get((n, d), 0.0))
            rows.append({"alignable": n, "dof": d, "v1": v1, "v2": v2, "diff": v2 - v1, "error": err,
                         "pull": (v2 - v1) / err if err > 0 else None})
    return rows


# --------------------------------------------------------------------------------------
# parsers
# --------------------------------------------------------------------------------------

def _run_arg(s):
    import argparse

    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a run number (integer >= 0), got {s!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a run number >= 0, got {v}")
    return v


def add_db_parser(sub) -> None:
    db = sub.add_parser("db", help="the conditions store: alignment constants per tag and interval of validity",
                        description="The conditions store (SQLite file or SQLAlchemy URL): alignment constants per "
                                    "tag and interval of validity [first run, last run], with provenance and the "
                                    "update decision (docs/conditions.md).")
    dsub = db.add_subparsers(dest="db_command", required=True, metavar="COMMAND",
                             help="put, get, list, history or diff (kfalign db COMMAND --help)")
    url_help = "SQLAlchemy URL (postgresql+psycopg://...) or a path (SQLite file)"

    p = dsub.add_parser("put", help="store a constants file as a new IOV [SINCE, open) (or [SINCE, UNTIL])")
    p.add_argument("--db", required=True, metavar="URL", help=url_help + "; created if missing")
    p.add_argument("--tag", required=True, help="the tag: one series of constants with its IOVs")
    p.add_argument("--since", required=True, type=_run_arg, help="first run of the IOV")
    p.add_argument("--until", type=_run_arg, default=None, help="last run (default: open, closing the previous IOV)")
    p.add_argument("--geometry", default=None,
                   help="the nominal geometry (needed when the constants file records no geometry digest)")
    p.add_argument("constants", metavar="CONSTANTS", help="alignment-constants/1 JSON")
    p.set_defaults(func=cmd_put)

    g = dsub.add_parser("get", help="write the constants valid for a run")
    g.add_argument("--db", required=True, metavar="URL", help=url_help)
    g.add_argument("--tag", required=True, help="the tag: one series of constants with its IOVs")
    g.add_argument("--run", required=True, type=_run_arg)
    g.add_argument("--out", required=True, help="constants file to write")
    g.set_defaults(func=cmd_get)

    li = dsub.add_parser("list", help="the tags, their geometry and IOVs")
    li.add_argument("--db", required=True, metavar="URL", help=url_help)
    li.add_argument("--tag", default=None, help="only this tag, with all its IOVs")
    li.set_defaults(func=cmd_list)

    h = dsub.add_parser("history", help="every entry of a tag (deployed or not), optionally plotted")
    h.add_argument("--db", required=True, metavar="URL", help=url_help)
    h.add_argument("--tag", required=True, help="the tag: one series of constants with its IOVs")
    h.add_argument("--alignables", action="append", default=None, metavar="SEL",
                   help="an alignable set: names or glob patterns, comma-separated; repeat for several sets "
                        "(one row of plots each; default: all)")
    h.add_argument("--plot", default=None, metavar="FILE", help="PNG: each dof against run with error bars")
    h.add_argument("--truth", default=None, metavar="RUNS_JSON",
                   help="the runs.json of `kfalign simulate --runs`: the true deltas on the plot")
    h.set_defaults(func=cmd_history)

    d = dsub.add_parser("diff", help="per-alignable differences between the constants of two runs, in units of "
                                     "their errors")
    d.add_argument("--db", required=True, metavar="URL", help=url_help)
    d.add_argument("--tag", required=True, help="the tag: one series of constants with its IOVs")
    d.add_argument("--runs", required=True, nargs=2, type=_run_arg, metavar=("R1", "R2"))
    d.set_defaults(func=cmd_diff)


def add_align_arguments(al) -> None:
    """The conditions options of `kfalign align`."""
    al.add_argument("--db", default=None, metavar="URL",
                    help="conditions store: start from the constants valid for --run and store the result, "
                         "as a new IOV from --run if the update decision (config 'update:') says so")
    al.add_argument("--tag", default=None, help="tag in --db")
    al.add_argument("--run", default=None, type=_run_arg, help="run number of the hits (with --db)")


# --------------------------------------------------------------------------------------
# align --db
# --------------------------------------------------------------------------------------

class AlignRun:
    """`kfalign align --db URL --tag T --run R`: the constants in use before, the entry after."""

    def __init__(self, a, geo, cfg):
        from .digests import geometry_ref

        if not a.tag or a.run is None:
            raise InputError("--db needs --tag and --run")
        self.a = a
        self.policy = UpdatePolicy.from_config(a.config)
        g = copy.copy(geo)
        if cfg.alignables is not None:
            g.alignables = cfg.alignables
        self.geo_ref = geometry_ref(g)
        self.store = open_store(a.db)
        dbp = _db_path(a.db)
        _refuse_overwrite(a.out, [dbp], "--out")
        self.store.check_open(a.tag, a.run)  # fail before aligning if the IOV could not be added
        tg = self.store.tag_geometry(a.tag)
        if tg is not None and tg["digest"] != self.geo_ref["digest"]:
            raise InputError(f"{a.geometry}: refused: tag {a.tag!r} holds constants of geometry {tg['name']} "
                             f"({tg['digest']}), this geometry (with its alignables) is {self.geo_ref['digest']}")
        self.in_use = self.store.find(a.tag, a.run) if tg is not None else None
        self.start = None
        if self.in_use is not None:
            c = self.in_use.constants
            self.start = {n: [v["delta"][d] for d in DOFS] for n, v in c["alignables"].items()}
        self.t0 = time.perf_counter()

    def describe_start(self) -> str:
        if self.in_use is None:
            return f"tag {self.a.tag!r}: no constants in use for run {self.a.run}; starting from the nominal geometry"
        return (f"tag {self.a.tag!r}: starting from payload {self.in_use.id} (IOV {_fmt_iov(*self.in_use.iov)}), "
                f"the constants in use for run {self.a.run}")

    def record(self, res) -> dict:
        from .digests import input_record
        from .io import read_constants

        a = self.a
        new = read_constants(a.out)
        dec = decide(None if self.in_use is None else self.in_use.constants, new, self.policy)
        dec["compared_with"] = None if self.in_use is None else {"payload": self.in_use.id,
                                                                 "iov": list(self.in_use.iov)}
        inputs = [input_record(a.geometry, "geometry")] + [input_record(h, "hits") for h in a.hits]
        if a.config:
            inputs.append(input_record(a.config, "config"))
        if a.start:
            inputs.append(input_record(a.start, "start"))
        cfg_doc = None
        if a.config:
            from .io import _load_document

            cfg_doc = _load_document(a.config)
        last = res.history[-1] if res.history else {}
        prov = {"inputs": inputs,
                "config": {"file": a.config, "content": cfg_doc,
                           "options": {"dofs": a.dofs, "iterations": a.iterations, "vertex_constraint":
                                       bool(a.vertex_constraint), "local": bool(a.local), "start": a.start}},
                "chi2": last.get("chi2"), "ndf": last.get("ndf"), "tracks": last.get("tracks_used"),
                "seconds": time.perf_counter() - self.t0}
        try:
            e = self.store.put(a.tag, a.run, new, deploy=dec["deploy"], geometry=self.geo_ref, provenance=prov,
                               decision=dec, src=a.out)
        finally:
            self.store.close()
        dec["entry"] = e.id
        return dec


def describe_decision(dec, tag, run) -> str:
    warn = "".join(f"\nwarning: {w}" for w in dec.get("warnings") or [])
    return _describe_decision(dec, tag, run) + warn


def _describe_decision(dec, tag, run) -> str:
    figs = f"chi2 {dec['chi2']:.4g} / ndf {dec['ndf']}"
    if dec.get("max_pull"):
        figs += f", largest change {dec['max_pull']['parameter']} = {dec['max_pull']['pull']:.2f} sigma"
    if dec["deploy"]:
        return (f"update decision: DEPLOY ({'; '.join(dec['reasons'])}); {figs}; entry {dec['entry']} is the IOV "
                f"[{run}, open) of tag {tag!r}")
    return f"update decision: keep the constants in use ({figs}: below every threshold); stored as entry " \
           f"{dec['entry']}, not deployed"


# --------------------------------------------------------------------------------------
# report --db
# --------------------------------------------------------------------------------------

def _c2(d) -> str:
    return "–" if d.get("chi2_ndf") is None else f"{d['chi2_ndf']:.3g}"


def _mp(mp) -> str:
    return "–" if not mp else html.escape(mp["parameter"]) + f" {mp['pull']:.2f}"


def report_section(db, tag, out_dir, sets=None, truth=None) -> tuple:
    """(html, [png names], summary dict) of a tag: the trend plot and the deployed updates."""
    e = html.escape
    with open_store(db, create=False) as store:
        entries = store.entries(tag)
    if not entries:
        raise InputError(f"--tag {tag}: no entries in {db}")
    names = list(dict.fromkeys(n for x in entries for n in x.constants["alignables"]))
    sets = _sets(sets, names)
    png = "conditions_history.png"
    plot_history(entries, sets, os.path.join(out_dir, png), title=f"tag {tag}", truth=truth)
    dep = sorted([x for x in entries if x.deployed], key=lambda x: x.iov[0])
    out = [f"<h2>Conditions: tag <code>{e(tag)}</code></h2>",
           f"<p>{len(entries)} entries, {len(dep)} deployed (IOVs), {len(entries) - len(dep)} kept out by the "
           "update decision.</p>",
           f"<img src='{png}' alt='constants against run'>",
           "<h3>Deployed updates</h3>",
           "<table id='deployed'><tr><th>IOV</th><th>entry</th><th>made for run</th><th>χ²/ndf of the change</th>"
           "<th>largest change (σ)</th><th>reasons</th><th>tracks</th><th>created</th></tr>"]
    summary = {"tag": tag, "entries": len(entries), "deployed": []}
    for x in dep:
        d = x.decision or {}
        mp = d.get("max_pull")
        out.append(f"<tr><td>{e(_fmt_iov(*x.iov))}</td><td>{x.id}</td><td>{x.run}</td>"
                   f"<td>{_c2(d)}</td>"
                   f"<td>{_mp(mp)}</td>"
                   f"<td>{e('; '.join(d.get('reasons') or ['db put (no decision)']))}</td>"
                   f"<td>{x.provenance.get('tracks') or '–'}</td><td>{e(str(x.provenance.get('created_at')))}</td></tr>")
        summary["deployed"].append({"iov": list(x.iov), "entry": x.id, "run": x.run,
                                    "reasons": d.get("reasons")})
    out.append("</table>")
    kept = [x for x in entries if not x.deployed]
    if kept:
        out.append("<h3>Not deployed</h3><table id='kept'><tr><th>entry</th><th>run</th><th>χ²/ndf of the change"
                   "</th><th>largest change (σ)</th></tr>")
        for x in kept:
            d = x.decision or {}
            mp = d.get("max_pull")
            out.append(f"<tr><td>{x.id}</td><td>{x.run}</td>"
                       f"<td>{_c2(d)}</td>"
                       f"<td>{_mp(mp)}</td></tr>")
        out.append("</table>")
    return "\n".join(out), [png], summary


def conditions_page(db, tag, out_dir, sets=None) -> str:
    """out_dir/index.html with only the conditions section (report --db without an alignment)."""
    os.makedirs(out_dir, exist_ok=True)
    body, _, summary = report_section(db, tag, out_dir, sets)
    path = os.path.join(out_dir, "index.html")
    with open(path, "w", encoding="utf-8") as f:
        f.write("<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>kfalign conditions report</title>"
                "<style>body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}"
                "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px}"
                "th{background:#eee}img{max-width:100%}</style></head><body>\n<h1>Conditions report</h1>\n"
                + body + "\n</body></html>\n")
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump({"conditions": summary}, f, indent=1)
    return path
