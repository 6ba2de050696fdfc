"""A misalignment scenario over runs: ``kfalign simulate --runs SPEC``.

SPEC (a YAML/JSON file or inline YAML) gives the true deltas of every run as a
sum of scenarios (kfalign.scenarios; each one a mapping such as
``{halves: {alignables: "R*", T: [0.004, 0, 0]}}``)::

    runs: 20                      # runs 1..20, or [first, last]
    base: {random: {Tx: 0.005}}   # every run (optional)
    steps:                        # added from that run on (optional)
      6: {halves: {alignables: "R*", T: [0.008, 0, 0]}}
    drift:                        # a linear drift (optional; or a list of such entries)
      from: 7                     # first run that moves (default first + 1)
      to: 12                      # last run that moves (default last)
      halves: {alignables: "R*", T: [0.002, 0, 0]}   # the motion per run

truth(run) = base + the steps at runs <= run + n x each drift, n = the number of
runs from `from` to min(run, to) (0 before `from`): a small-motion superposition
(moves.add_deltas). Random scenarios draw with the
misalignment seed (each section its own stream), so every run sees the same
random part. The tracks of run r are simulated with the seed (seed, r).

Output: OUT/geometry.yaml (nominal), OUT/runs.json (the runs and the true
deltas of each), and per run OUT/run0001/hits.parquet and OUT/run0001/truth.json.
"""
from __future__ import annotations

import json
import os
import time
from typing import Mapping

import numpy as np

from . import moves
from .errors import InputError
from .geometry import DOFS

__all__ = ["load_runs_spec", "run_truths", "simulate_runs", "run_dir", "run"]

_KEYS = ("runs", "base", "steps", "drift")


def run_dir(out: str, run: int) -> str:
    return os.path.join(out, f"run{int(run):04d}")


def load_runs_spec(text_or_path) -> tuple:
    """(spec, source) from a file or inline YAML, checked: runs, base, steps, drift."""
    from .scenarios import load_spec

    try:
        spec, src = load_spec(text_or_path)
    except InputError as e:
        raise InputError(str(e).replace("--misalign", "--runs", 1)) from None
    src = "--runs" if src == "--misalign" else src
    bad = [k for k in spec if k not in _KEYS]
    if bad:
        raise InputError(f"{src}: unknown key(s) {bad}; a runs scenario has {', '.join(_KEYS)}")
    if "runs" not in spec:
        raise InputError(f"{src}: missing required key 'runs' (a number of runs, or [first, last])")
    r = spec["runs"]
    if isinstance(r, int) and not isinstance(r, bool):
        first, last = 1, r
    elif isinstance(r, list) and len(r) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in r):
        first, last = r
    else:
        raise InputError(f"{src}: runs: expected a number of runs or [first, last], got {r!r}")
    if first < 0 or last < first:
        raise InputError(f"{src}: runs: need 0 <= first <= last, got [{first}, {last}]")
    steps = spec.get("steps") or {}
    if not isinstance(steps, Mapping):
        raise InputError(f"{src}: steps: must be a mapping run -> scenario")
    st = {}
    for k, v in steps.items():
        try:
            rk = int(k)
        except (TypeError, ValueError):
            raise InputError(f"{src}: steps: {k!r} is not a run number") from None
        if not first <= rk <= last:
            raise InputError(f"{src}: steps: run {rk} is outside runs [{first}, {last}]")
        st[rk] = v
    if spec.get("base") is not None and not isinstance(spec["base"], Mapping):
        raise InputError(f"{src}: base: must be a mapping of scenarios")
    d = spec.get("drift") or []
    d = [d] if isinstance(d, Mapping) else d
    if not isinstance(d, list) or not all(isinstance(x, Mapping) for x in d):
        raise InputError(f"{src}: drift: must be a mapping (from, to and scenarios) or a list of them")
    drifts = []
    for k, x in enumerate(d):
        w = f"{src}: drift" + (f"[{k}]" if isinstance(spec.get("drift"), list) else "")
        a, b = x.get("from", first + 1), x.get("to", last)
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (a, b)) or not first <= a <= b <= last:
            raise InputError(f"{w}: from/to must be run numbers with {first} <= from <= to <= {last}, "
                             f"got from {a!r}, to {b!r}")
        drifts.append({"from": a, "to": b, "scenario": {kk: v for kk, v in x.items() if kk not in ("from", "to")},
                       "where": w})
    return {"first": first, "last": last, "base": spec.get("base") or {}, "steps": st, "drifts": drifts}, src


def _seed(*k) -> int:
    return int(np.random.SeedSequence([int(x) for x in k]).generate_state(1)[0])


def run_truths(geometry, spec: dict, seed: int = 0, source: str = "--runs") -> dict:
    """run -> {alignable: (6,) true delta} for every run of a checked spec."""
    from .scenarios import misalign

    first, last = spec["first"], spec["last"]
    base = misalign(geometry, spec["base"], seed=_seed(seed, 0), source=f"{source}: base")
    drifts = [(x["from"], x["to"], misalign(geometry, x["scenario"], seed=_seed(seed, 1, k), source=x["where"]))
              for k, x in enumerate(spec["drifts"])]
    steps = {r: misalign(geometry, s, seed=_seed(seed, 2, r), source=f"{source}: steps.{r}")
             for r, s in sorted(spec["steps"].items())}
    out = {}
    for r in range(first, last + 1):
        parts = [base] + [{n: max(0, min(r, b) - a + 1) * v for n, v in dd.items()} for a, b, dd in drifts]
        parts += [s for k, s in steps.items() if k <= r]
        out[r] = moves.add_deltas(*parts)
    return out


def simulate_runs(geometry, spec: dict, n_tracks: int, out: str, seed: int = 0, misalign_seed: int = 0,
                  kind: str = "vertex", source: str = "--runs", log=print, **sim_kw) -> dict:
    """Simulate every run of ``spec`` into ``out`` (see the module doc); returns run_truths."""
    from . import simulate as sim
    from .io import write_constants, write_geometry, write_hits

    truths = run_truths(geometry, spec, seed=misalign_seed, source=source)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out}: cannot create the output folder: {e.strerror or e}") from None
    write_geometry(geometry, os.path.join(out, "geometry.yaml"))
    for r, deltas in truths.items():
        t0 = time.perf_counter()
        d = run_dir(out, r)
        os.makedirs(d, exist_ok=True)
        try:
            hits, truth = sim.simulate_tracks(moves.apply_deltas(geometry, deltas), n_tracks, seed=[int(seed), r],
                                              kind=kind, **sim_kw)
        except ValueError as e:
            raise InputError(f"simulate (--kind {kind}): {e}") from None
        write_hits(hits, os.path.join(d, "hits.parquet"))
        write_constants(os.path.join(d, "truth.json"), {n: {"delta": [float(x) for x in v]} for n, v in deltas.items()})
        log(f"run {r}: {truth.n_tracks} tracks ({len(hits)} hits) in {time.perf_counter() - t0:.1f} s -> {d}")
    doc = {"runs": [int(r) for r in truths],
           "truth": {str(r): {n: dict(zip(DOFS, map(float, v))) for n, v in t.items()} for r, t in truths.items()}}
    with open(os.path.join(out, "runs.json"), "w") as f:
        json.dump(doc, f, indent=1)
    return truths


def read_truths(path) -> dict:
    """run -> {alignable: (6,) array} from a runs.json."""
    from .io import _load_document

    doc = _load_document(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("truth"), dict):
        raise InputError(f"{path}: not a runs.json of kfalign simulate --runs (no 'truth' mapping)")
    return {int(r): {n: np.array([v[d] for d in DOFS]) for n, v in t.items()} for r, t in doc["truth"].items()}


def run(args) -> int:
    """`kfalign simulate --runs SPEC`."""
    from .scenarios import _misalign_seed, detector_from_args, with_alignables

    if getattr(args, "misalign", None):
        raise InputError("--misalign and --runs: give the misalignment of every run in the runs scenario "
                         "(its base: section)")
    geo, default_kind = detector_from_args(args)
    geo = with_alignables(geo, getattr(args, "alignables", None))
    spec, src = load_runs_spec(args.runs)
    if int(args.tracks) < 1:
        raise InputError(f"--tracks: must be >= 1, got {args.tracks}")
    mseed = args.misalign_seed if args.misalign_seed is not None else _misalign_seed(args.seed)
    simulate_runs(geo, spec, int(args.tracks), args.out, seed=args.seed, misalign_seed=mseed,
                  kind=args.kind or default_kind, source=src)
    print(f"simulated runs {spec['first']}..{spec['last']} of {geo.name} ({len(geo.alignables)} alignables) "
          f"-> {args.out} (runs.json: the truth of every run)")
    return 0
