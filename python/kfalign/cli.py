"""Command line: `kfalign simulate`, `kfalign fit`, `kfalign align`, `kfalign report`, `kfalign mille`, `kfalign db`."""
from __future__ import annotations

import argparse
import os
import sys
import time

from .errors import InputError


def _print_fit_summary(s: dict, seconds: float, out=None) -> None:
    out = out or sys.stdout
    print(f"tracks: {s['tracks']}  fitted: {s['fitted']}  failed: {s['failed']}", file=out)
    for reason, n in sorted(s["failures"].items()):
        print(f"  failed ({reason}): {n}", file=out)
    print(f"mean chi2/ndf: {s['mean_chi2_ndf']:.4f}", file=out)
    for kind, rms in sorted(s["pull_rms"].items()):
        print(f"pull rms ({kind}): {rms:.4f}", file=out)
    if s["tracks"]:
        print(f"time: {seconds:.2f} s ({1e6 * seconds / s['tracks']:.1f} us/track)", file=out)


def cmd_fit(a) -> int:
    from .fit import fit
    from .io import read_geometry, read_hits

    from .outputs import check_output

    check_output(a.out, "--out", "fit", [("--geometry", a.geometry), ("--hits", a.hits)], a.force)
    geo = read_geometry(a.geometry)
    hits = read_hits(a.hits, geometry=geo, strict=a.strict)
    t0 = time.perf_counter()
    res = fit(geo, hits, threads=a.threads, momentum=a.momentum, on_bad="raise" if a.strict else "fail",
              progress=not a.no_progress)
    dt = time.perf_counter() - t0
    res.write(a.out)
    s = res.summary()
    _print_fit_summary(s, dt)
    bad = [st for st in res.tracks["status"] if st.startswith("bad input")]
    for st in bad[:5]:
        print(f"  {st}", file=sys.stderr)
    if len(bad) > 5:
        print(f"  ... and {len(bad) - 5} more tracks with bad input", file=sys.stderr)
    print(f"wrote {os.path.join(a.out, 'tracks.parquet')} and {os.path.join(a.out, 'residuals.parquet')}")
    return 0


#: alignables in `align`'s summary table (--full-table: all; the constants file has them all)
TABLE_ROWS = 50


def cmd_align(a) -> int:
    from .align import AlignConfig, align
    from .io import concat_hits, read_constants, read_geometry, read_hits

    from .align import VertexOptions

    from .outputs import check_output, refuse_inputs

    # the outputs before any work: never an input, never a foreign file, a folder that takes them
    inputs = [("--geometry", a.geometry), ("--hits", a.hits), ("--config", a.config), ("--start", a.start)]
    check_output(a.out, "--out", "constants", inputs, a.force)
    for side in (a.out + ".history.json", a.out + ".vertices.parquet"):
        refuse_inputs(side, "--out", inputs)
    if a.aligned_geometry:
        check_output(a.aligned_geometry, "--aligned-geometry", "geometry", inputs + [("--out", a.out)], a.force)
    geo = read_geometry(a.geometry)
    cfg = AlignConfig.from_yaml(a.config) if a.config else AlignConfig()
    if a.local:
        cfg.local = True
    if a.errors is not None:
        cfg.errors = a.errors
    if a.error_alignables is not None:
        cfg.error_alignables = [x.strip() for x in a.error_alignables.split(",") if x.strip()]
        if cfg.errors is None:
            cfg.errors = "selected"
    cfg.check_errors("kfalign align")
    if a.vertex_constraint and cfg.vertex is None:
        cfg.vertex = VertexOptions()
    backend = None
    hits = None
    if a.dask:
        from .distributed import backend_from_arg

        backend = backend_from_arg(a.dask, geo, a.hits, cfg.fit, a.threads, vertex=cfg.vertex)
    else:
        from .align import LocalBackend

        parts = [read_hits(h, geometry=geo) for h in a.hits]
        hits = parts[0] if len(parts) == 1 else concat_hits(parts)
        # the tracks prepared once, and the hits let go (align needs only the backend's batch)
        backend = LocalBackend(geo, hits, cfg.fit, a.threads, vertex=cfg.vertex)
        parts = hits = None
        import pyarrow as pa

        pa.default_memory_pool().release_unused()  # the Parquet columns' pages back to the system
    start = None
    if a.start:
        from .geometry import DOFS

        c = read_constants(a.start)
        start = {n: [v["delta"].get(d, 0.0) for d in DOFS] for n, v in c["alignables"].items()}
    ops = None
    if not a.db and (a.tag or a.run is not None):
        raise InputError("--tag and --run belong to --db (the conditions store)")
    if a.db:  # conditions store: start from the constants in use, store the result (conditions_cli)
        from .conditions_cli import AlignRun

        ops = AlignRun(a, geo, cfg)
        print(ops.describe_start())
        start = start if a.start else ops.start
    bar = None
    if not a.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=a.iterations or cfg.max_iterations, unit="iteration", desc="align", leave=False)

    def log(line):
        if bar is not None:
            bar.update(1 if line.startswith("iteration") else 0)
            bar.write(line)
        else:
            print(line)

    t0 = time.perf_counter()
    try:
        res = align(geo, hits, dofs=a.dofs, config=cfg, threads=a.threads, start=start, out=a.out, resume=a.resume,
                    log=log, iterations=a.iterations, backend=backend)
    finally:
        if bar is not None:
            bar.close()
        if backend is not None:
            backend.close()
    if res.written_to != a.out:  # align wrote it after its last iteration
        res.write(a.out)
    if a.aligned_geometry:
        res.write_geometry(a.aligned_geometry)
    print(res.summary_table(max_rows=None if a.full_table else TABLE_ROWS))
    sol = res.solution
    print(f"{'converged' if res.converged else 'NOT converged'} after {len(res.history)} iteration(s), "
          f"{len(res.parameters)} free parameters, {time.perf_counter() - t0:.1f} s")
    if res.track_status:
        print("tracks: " + ", ".join(f"{k}: {v}" for k, v in res.track_status.items()))
    if res.vertex_status:
        print("vertices: " + ", ".join(f"{k}: {v}" for k, v in res.vertex_status.items()))
    if res.fixed_low_hits:
        print(f"fixed for too few hits: {', '.join(res.fixed_low_hits)}")
    for w in sol.weak_modes[:3]:
        print(f"weak mode: {w}")
    print(f"wrote {a.out}" + (f" and {a.aligned_geometry}" if a.aligned_geometry else ""))
    if ops is not None:
        from .conditions_cli import describe_decision

        print(describe_decision(ops.record(res), a.tag, a.run))
    return 0


def _simulate(a) -> int:
    from . import runs, scenarios

    return runs.run(a) if a.runs else scenarios.run(a)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .outputs import threads_arg

    p = argparse.ArgumentParser(prog="kfalign", description="Kalman-filter track fit and detector alignment "
                                "(Hulsbergen, NIM A 600 (2009) 471). 'kfalign COMMAND --help' for a command's options.")
    p.add_argument("--version", action="version", version=f"kfalign {__version__}", help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    f = sub.add_parser("fit", help="fit the tracks of a hits table",
                       description="Fit every track of a hits table (Kalman filter + smoother) and write the "
                                   "tracks and the residuals with their pulls.")
    f.add_argument("--geometry", required=True, help="geometry file (YAML or JSON)")
    f.add_argument("--hits", required=True, help="hits table (Parquet)")
    f.add_argument("--out", required=True, help="output folder: tracks.parquet, residuals.parquet")
    f.add_argument("--threads", type=threads_arg, default=None,
                   help="worker threads, 1 to 4 per core (default: all cores)")
    f.add_argument("--force", action="store_true",
                   help="replace an existing --out folder even if it holds files other than fit outputs")
    f.add_argument("--momentum", type=float, default=10.0, help="GeV, for tracks without a p column (default 10)")
    f.add_argument("--strict", action="store_true", help="stop at the first bad input row instead of failing its track")
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    f.set_defaults(func=cmd_fit)

    al = sub.add_parser("align", help="align the detector with the tracks of a hits table",
                        description="Closed-form minimum-chi2 alignment with the global covariance of the track "
                                    "fit: iterations of fit, accumulation and solve, with constraints from the "
                                    "config; writes the constants (with the gauge they were solved in).")
    al.add_argument("--geometry", required=True, help="the NOMINAL geometry file (YAML or JSON)")
    al.add_argument("--hits", required=True, nargs="+", help="hits table(s): Parquet or ROOT")
    al.add_argument("--out", required=True, help="alignment constants (JSON), rewritten after every iteration")
    al.add_argument("--dofs", default=None, help="restrict the free dofs of every alignable, e.g. Tx,Ty,Rz")
    al.add_argument("--iterations", type=int, default=None, help="maximum iterations (default 10)")
    al.add_argument("--config", default=None, help="YAML: alignables, dofs, constraints, cuts, convergence, solver")
    al.add_argument("--start", default=None, help="constants file to start from")
    al.add_argument("--resume", action="store_true", help="continue from the constants in --out")
    al.add_argument("--aligned-geometry", default=None, help="also write the aligned geometry here")
    al.add_argument("--threads", type=threads_arg, default=None,
                    help="worker threads, 1 to 4 per core (default: all cores)")
    al.add_argument("--force", action="store_true",
                    help="replace an existing --out / --aligned-geometry that is not a kfalign file of that kind")
    al.add_argument("--local", action="store_true", help="block-diagonal second derivatives (for comparison)")
    al.add_argument("--errors", choices=["all", "selected", "none"], default=None,
                    help="which errors the sparse solver computes (config solver: errors:); default: with method "
                         "ldlt all where the selected inversion (about twice the factorisation's flops) fits in the "
                         "memory available, else none (the log says which); none with minres/direct")
    al.add_argument("--error-alignables", default=None, metavar="SPEC",
                    help="--errors selected: the alignables, comma-separated names or patterns (e.g. 'm1*,m20')")
    al.add_argument("--vertex-constraint", action="store_true",
                    help="fit tracks of one (event, vertex) with a common vertex (options: config 'vertex:')")
    al.add_argument("--dask", default=None, metavar="ADDRESS",
                    help="fit and accumulate on a Dask cluster: a scheduler address, or local[:N]")
    al.add_argument("--no-progress", action="store_true", help="no progress bar (the iteration lines are printed)")
    al.add_argument("--full-table", action="store_true",
                    help=f"print every alignable (default: at most {TABLE_ROWS}, those with the largest steps)")
    from . import conditions_cli

    conditions_cli.add_align_arguments(al)
    al.set_defaults(func=cmd_align)

    from . import mille, report, scenarios

    s = sub.add_parser("simulate", help="simulate tracks through a built-in detector or a geometry file, "
                                        "optionally misaligned (truth.json)",
                       description="Simulate tracks through a built-in detector or a geometry file moved by a "
                                   "misalignment scenario; writes the nominal geometry, the hits and the true deltas.")
    scenarios.add_base_arguments(s)
    scenarios.add_arguments(s)
    s.add_argument("--runs", default=None, metavar="SPEC",
                   help="a scenario over runs (kfalign.runs: runs, base, steps, drift): one folder of hits per run")
    s.set_defaults(func=_simulate)

    r = sub.add_parser("report", help="HTML report of an alignment: residuals, constants, pulls, convergence",
                       description="An HTML page of plots and tables that shows whether one or several "
                                   "alignments worked (with --truth: compared in each alignment's gauge).")
    report.add_arguments(r)
    r.set_defaults(func=report.run)

    from . import compare

    cp = sub.add_parser("compare", help="compare alignment constants with a simulation's truth, in the gauge "
                                        "that the alignment's constraints fix",
                        description="Express the truth in the gauge the alignment's constraints fix (moved "
                                    "along the global modes until it meets the Lagrange conditions and the fixed "
                                    "alignables, as recorded in the constants file) and print the chi2/ndf of "
                                    "estimate - truth with the full covariance, per-dof rms, median error and pulls, "
                                    "and the pulls of the collective modes.")
    compare.add_arguments(cp)
    cp.set_defaults(func=compare.run)

    mp = sub.add_parser("mille", help="write Millepede-II binary records and pede steering files",
                        description="Write Millepede-II binary records (per track or per vertex) and the "
                                    "parameter, constraint and steering files for pede.")
    mille.add_arguments(mp)
    mp.set_defaults(func=mille.run)

    conditions_cli.add_db_parser(sub)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as e:
        print(f"kfalign: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
