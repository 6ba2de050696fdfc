"""Alignment accumulation spread over Dask workers.

:class:`DaskBackend` has the interface of :class:`kfalign.align.LocalBackend`
(``n_bad_input``, ``median_chi2_ndf(geometry)``, ``accumulate(...)``), so
``align(geometry, None, backend=DaskBackend(client, geometry, paths, options))``
runs the alignment loop on a Dask cluster::

    from distributed import Client
    from kfalign.distributed import DaskBackend
    with DaskBackend(Client("tcp://scheduler:8786"), geo, ["run1.parquet", "run2.parquet"], FitOptions()) as be:
        res = align(geo, None, backend=be)

Design:

- The hits are split into partitions of whole tracks: one or more per file
  (a file is split by event ranges, so all tracks of an event stay together),
  or, for an in-memory :class:`~kfalign.io.Hits`, by event ranges on the client.
  All hits of a track must be in one file; a (event, track) found in two files
  is an :class:`InputError`.
- The workers read the files (``kfalign.io.read_hits``; Parquet or ROOT) and
  prepare each partition once (``kfalign.fit.prepare``); the prepared arrays stay
  in worker memory across iterations. Each iteration sends the current geometry
  and alignment spec (small); each worker fits its partitions and accumulates
  them with the Rust core, and the client adds the partial normal equations in
  partition order (the tracks' (event, track) order), one partial at a time.
  The per-track arrays come back in the order of LocalBackend (by event, then
  track, over the whole input), so the result equals LocalBackend's up to the
  rounding of the summation order (~1e-16 relative).
- Fault tolerance: a prepared partition of a file is a Dask task whose inputs
  are the file name and event range, so when its worker dies Dask recomputes it
  (rereading the file) and reruns the lost accumulation. Partitions of an
  in-memory Hits are scattered data, which Dask cannot recompute; the client
  keeps them and scatters them again when they are lost. Either way the result
  is unchanged. (The files must not change while the backend is in use.)
- Sparse normal equations (``accumulate(..., sparse=True)``, used by the alignment
  above align.SPARSE_ABOVE parameters or with ``solver: sparse: true``): each
  partition returns its block-sparse M as CSR arrays and the client adds them
  entry by entry in partition order (scipy.sparse), so the result equals
  LocalBackend's sparse one up to the rounding of the summation order.
- Vertex constraints (``vertex=VertexOptions``): the vertex groups are formed per
  partition; since a partition holds whole events, they are LocalBackend's as
  long as no event has tracks in two files (checked: InputError).

Dask is imported only here and only when a backend is made: single-machine runs
do not need it. Packages: ``dask``, ``distributed``.
"""
from __future__ import annotations

import concurrent.futures
import os
import uuid
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np

from .errors import InputError
from . import _core
from .fit import FitOptions, build_detector, hit_ranges, prepare, track_batch
from .geometry import Geometry
from .io import Hits, read_hits

__all__ = ["DaskBackend", "backend_from_arg"]

#: the per-track and per-vertex arrays of the core's accumulate, for an input without tracks
_EMPTY_ENTRIES = {"track_status": np.zeros(0, np.int32), "track_chi2": np.zeros(0), "track_ndf": np.zeros(0, np.int32),
                  "vertex_status": np.zeros(0, np.int32), "vertex_chi2": np.zeros(0), "vertex_ndf": np.zeros(0, np.int32),
                  "vertex_ntracks": np.zeros(0, np.int32), "vertex_position": np.zeros((0, 3))}

#: event quantiles a file scan returns to place the boundaries of its partitions
_SCAN_QUANTILES = 1025


# --------------------------------------------------------------------------
# worker side (module-level functions: Dask ships them by reference)


@dataclass
class _Prepared:
    """One partition, prepared: the core's arrays for its good tracks, and the keys of all its tracks."""

    hit_args: tuple  # (plane, m, sigma, offsets, p, q) of the good tracks, as LocalBackend.hit_args
    event: np.ndarray  # every track of the partition (good or not), in (event, track) order
    track: np.ndarray
    good: np.ndarray  # bool per track: fitted (not bad input)
    n_bad: int
    acc_event: np.ndarray  # the good tracks' events in the order they are accumulated
    acc_track: np.ndarray
    groups: Optional[np.ndarray] = None  # vertex groups (offsets over the good tracks); None: no vertices
    vertex_event: Optional[np.ndarray] = None  # event of each vertex entry the core returns (groups >= 2 tracks)
    vertex_notes: Optional[dict] = None
    vertex_pairs: Optional[np.ndarray] = None  # unique (vertex id, event) of the good tracks with a vertex


def _subset(hits: Hits, rows) -> Hits:
    return Hits(**{c: getattr(hits, c)[rows] for c in Hits.COLUMNS}, source=hits.source)


def _event_mask(event: np.ndarray, lo, hi) -> np.ndarray:
    m = np.ones(len(event), bool)
    if lo is not None:
        m &= event >= lo
    if hi is not None:
        m &= event < hi
    return m


def _prepare_hits(hits: Hits, geometry: Geometry, options: FitOptions, vertex=None) -> _Prepared:
    """What LocalBackend.__init__ does, for one partition."""
    prep = prepare(geometry, hits, options, on_bad="fail")
    good = np.array([b is None for b in prep.bad], bool)
    gidx = np.flatnonzero(good)
    extra = {}
    if vertex is not None:
        from .align import vertex_groups

        gidx, groups, notes = vertex_groups(hits, prep, gidx, vertex)
        sizes = np.diff(groups)
        ev_acc = prep.event[gidx]
        first_row = prep.order[prep.offsets[gidx]] if len(gidx) else np.zeros(0, np.int64)
        vx = hits.vertex[first_row]
        pairs = np.stack([vx[vx >= 0], ev_acc[vx >= 0]], 1)
        extra = dict(groups=np.asarray(groups, np.int64), vertex_event=ev_acc[groups[:-1][sizes >= 2]],
                     vertex_notes=notes, vertex_pairs=np.unique(pairs, axis=0) if len(pairs) else pairs)
    lens = prep.offsets[gidx + 1] - prep.offsets[gidx]
    rows = hit_ranges(prep.offsets[gidx], lens)
    off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    hit_args = (prep.plane[rows], prep.m[rows], prep.sigma[rows], off, prep.p[gidx], prep.q[gidx])
    return _Prepared(hit_args=hit_args, event=np.asarray(prep.event, np.int64), track=np.asarray(prep.track, np.int64),
                     good=good, n_bad=int((~good).sum()), acc_event=np.asarray(prep.event[gidx], np.int64),
                     acc_track=np.asarray(prep.track[gidx], np.int64), **extra)


def _prepare_file(source: str, event_range, geometry: Geometry, options: FitOptions, vertex=None) -> _Prepared:
    hits = read_hits(source, geometry=geometry)
    if event_range is not None:
        hits = _subset(hits, np.flatnonzero(_event_mask(hits.event, *event_range)))
    return _prepare_hits(hits, geometry, options, vertex)


def _scan_file(source: str, geometry: Geometry, n_quantiles: int) -> tuple:
    """(rows, event values at evenly spaced ranks of the event-sorted rows)."""
    ev = np.sort(read_hits(source, geometry=geometry).event)
    if not len(ev):
        return 0, np.zeros(0, np.int64)
    return len(ev), ev[np.linspace(0, len(ev) - 1, n_quantiles).round().astype(np.int64)]


def _summary(p: _Prepared) -> dict:
    n = len(p.event)
    return {"tracks": n, "good": int(p.good.sum()), "bad": p.n_bad,
            "first": (int(p.event[0]), int(p.track[0])) if n else None,
            "last": (int(p.event[-1]), int(p.track[-1])) if n else None,
            "vertex_notes": p.vertex_notes}


def _keys(p: _Prepared) -> dict:
    return {"event": p.event, "track": p.track, "acc_event": p.acc_event, "acc_track": p.acc_track,
            "vertex_event": p.vertex_event, "vertex_pairs": p.vertex_pairs}


def _vertex_pairs(p: _Prepared):
    return p.vertex_pairs


def _fit_part(p: _Prepared, geometry: Geometry, core_kw: dict, threads: int) -> np.ndarray:
    """chi2/ndf of the partition's converged tracks with ndf > 0 (as LocalBackend.median_chi2_ndf)."""
    if not len(p.hit_args[4]):
        return np.zeros(0)
    f = build_detector(geometry).fit(track_batch(*p.hit_args), threads=threads, **core_kw)
    ok = (f["status"] == 0) & (f["ndf"] > 0)
    return f["chi2"][ok] / f["ndf"][ok]


def _accumulate_part(p: _Prepared, geometry: Geometry, spec: tuple, n_par: int, max_chi2_ndf: float, local: bool,
                     core_kw: dict, threads: int, vertex_kw: Optional[dict], sparse: bool = False,
                     gradient: str = "marginal", tracks_from: str = "upstream") -> dict:
    det = build_detector(geometry)
    kw = {} if vertex_kw is None else {"groups": p.groups, "vertex": _core.VertexOptions(**vertex_kw)}
    return det.accumulate(track_batch(*p.hit_args), _core.AlignSpec(*spec, n_par, gradient=gradient, tracks_from=tracks_from),
                          max_chi2_ndf=max_chi2_ndf, local=local, threads=threads, sparse=sparse, **core_kw, **kw)


# --------------------------------------------------------------------------
# client side


@dataclass
class _Recipe:
    """How to (re)build one partition: a file (and event range) or an in-memory part."""

    label: str
    source: Optional[str] = None
    event_range: Optional[tuple] = None  # (lo, hi): lo <= event < hi, None: unbounded
    hits: Optional[Hits] = None


def _range_label(source: str, rng) -> str:
    if rng is None:
        return source
    lo, hi = rng
    return f"{source} (events [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}))"


def _boundaries(quantile_events: np.ndarray, k: int) -> list:
    """k - 1 (or fewer, if events repeat) event values that cut a file into k parts of about equal rows."""
    q = len(quantile_events)
    cuts = [quantile_events[int(round(j * (q - 1) / k))] for j in range(1, k)]
    cuts = sorted(set(int(c) for c in cuts))
    if cuts and cuts[0] <= int(quantile_events[0]):  # the first part starts at the file's first event
        cuts = cuts[1:]
    return cuts


def _ranges_from_cuts(cuts: list) -> list:
    edges = [None] + list(cuts) + [None]
    return [(edges[i], edges[i + 1]) for i in range(len(edges) - 1)]


class DaskBackend:  # implements kfalign.backend.Backend
    """Fits and accumulates on Dask workers; same interface and results as align.LocalBackend.

    client: a ``distributed.Client``. hits: one path or a list of paths (Parquet or
    ROOT, read by the workers: the paths must be valid there), or an in-memory Hits
    (split on the client and scattered). options: the FitOptions. partitions: the
    number of partitions to aim for (default: the cluster's worker threads divided
    by threads_per_task, at least one per file). threads_per_task: Rust threads of
    each task (workers usually run one task per thread, so 1). vertex: the
    align.VertexOptions of vertex-constrained accumulation, as for LocalBackend
    (then all tracks of an event must be in one file). Use as a context
    manager or call close() to free the workers' memory (and the cluster, if this
    backend started it: see backend_from_arg).
    """

    supports_sparse = True

    def __init__(self, client, geometry: Geometry, hits: Union[Hits, str, os.PathLike, Sequence],
                 options: Optional[FitOptions] = None, partitions: Optional[int] = None, threads_per_task: int = 1,
                 vertex=None, max_resubmits: int = 3):
        self.client = client
        self.geometry = geometry
        self.options = options if options is not None else FitOptions()
        self.core_kw = self.options.core_kwargs()
        self.vertex = vertex
        self.vertex_notes: dict = {}
        self._vertex_kw = None
        if vertex is not None:
            vertex.validate()
            self._vertex_kw = vertex.core_kwargs(geometry)
        self.threads = int(threads_per_task)
        if self.threads < 1:
            raise InputError(f"threads_per_task must be >= 1, got {threads_per_task}")
        self.max_resubmits = int(max_resubmits)
        self._token = uuid.uuid4().hex[:10]
        self._n_submit = 0
        self._owned: list = []  # closed by close(), last first
        self.n_rebuilt = 0  # partitions rebuilt after their data was lost
        self._perm = None  # reorders the concatenated per-track arrays when partitions interleave
        self._vperm = None  # likewise the per-vertex arrays
        if partitions is None:
            total = sum(client.nthreads().values()) or 1
            partitions = max(1, total // self.threads)
        partitions = int(partitions)
        if partitions < 1:
            raise InputError(f"partitions must be >= 1, got {partitions}")
        if isinstance(hits, Hits):
            recipes = self._split_hits(hits, partitions)
        else:
            paths = [hits] if isinstance(hits, (str, os.PathLike)) else list(hits)
            if not paths:
                raise InputError("DaskBackend: no hits files given")
            recipes = self._split_files([os.path.abspath(os.fspath(p)) for p in paths], partitions)
        self._recipes = recipes
        self._preps = [self._submit_prepare(r, i) for i, r in enumerate(recipes)]
        self._setup()

    # -- partitions ---------------------------------------------------------

    def _key(self, what: str, i: int) -> str:
        self._n_submit += 1
        return f"kfalign-{what}-{self._token}-{self._n_submit}-{i}"

    def _split_hits(self, hits: Hits, k: int) -> list:
        order = np.argsort(hits.event, kind="stable")
        ev = hits.event[order]
        n = len(ev)
        if n == 0:
            return []
        starts = sorted(set(int(np.searchsorted(ev, ev[int(j * n // k)], "left")) for j in range(k)))
        edges = starts + [n]
        src = hits.source or "hits"
        out = []
        for a, b in zip(edges[:-1], edges[1:]):
            rows = np.sort(order[a:b])  # the table's own row order within the part
            out.append(_Recipe(label=f"{src} (events [{int(ev[a])}, {int(ev[b - 1])}])", hits=_subset(hits, rows)))
        return out

    def _split_files(self, paths: list, k: int) -> list:
        if k <= len(paths):
            return [_Recipe(label=p, source=p) for p in paths]
        scans = self.client.gather([self.client.submit(_scan_file, p, self.geometry, _SCAN_QUANTILES,
                                                       key=self._key("scan", i)) for i, p in enumerate(paths)])
        total = sum(n for n, _ in scans) or 1
        out = []
        for p, (n, qev) in zip(paths, scans):
            kf = max(1, int(round(k * n / total)))
            rngs = _ranges_from_cuts(_boundaries(qev, kf)) if n and kf > 1 else [None]
            out.extend(_Recipe(label=_range_label(p, r), source=p, event_range=r) for r in rngs)
        return out

    def _submit_prepare(self, r: _Recipe, i: int):
        if r.source is not None:
            return self.client.submit(_prepare_file, r.source, r.event_range, self.geometry, self.options,
                                      self.vertex, key=self._key("prepare", i))
        [part] = self.client.scatter([r.hits], hash=False)
        # the scattered part is released once the prepared partition exists; if that is lost,
        # _rebuild scatters the client's copy again
        return self.client.submit(_prepare_hits, part, self.geometry, self.options, self.vertex,
                                  key=self._key("prepare", i))

    def _setup(self) -> None:
        summ = self.client.gather([self.client.submit(_summary, p, key=self._key("summary", i))
                                   for i, p in enumerate(self._preps)])
        keep = [i for i, s in enumerate(summ) if s["tracks"]]
        keep.sort(key=lambda i: summ[i]["first"])
        self._recipes = [self._recipes[i] for i in keep]
        self._preps = [self._preps[i] for i in keep]
        summ = [summ[i] for i in keep]
        self.n_bad_input = int(sum(s["bad"] for s in summ))
        self.n_tracks = int(sum(s["tracks"] for s in summ))
        self.partition_labels = [r.label for r in self._recipes]
        n = len(summ)
        key_overlap = any(summ[i]["last"] >= summ[i + 1]["first"] for i in range(n - 1))
        event_shared = any(summ[i]["last"][0] >= summ[i + 1]["first"][0] for i in range(n - 1))
        vertex = self.vertex is not None
        keys = None
        if key_overlap or (vertex and event_shared):
            # files with interleaved events: no track may be in two files; merge the order
            keys = self.client.gather([self.client.submit(_keys, p, key=self._key("keys", i))
                                       for i, p in enumerate(self._preps)])
            ev = np.concatenate([k["event"] for k in keys])
            tr = np.concatenate([k["track"] for k in keys])
            part = np.concatenate([np.full(len(k["event"]), i) for i, k in enumerate(keys)])
            o = np.lexsort((tr, ev))
            dup = np.flatnonzero((ev[o][1:] == ev[o][:-1]) & (tr[o][1:] == tr[o][:-1]))
            if len(dup):
                a, b = o[dup[0]], o[dup[0] + 1]
                raise InputError(
                    f"{self._recipes[part[a]].label} and {self._recipes[part[b]].label}: event {int(ev[a])}, "
                    f"track {int(tr[a])} has hits in both ({len(dup)} such track(s)); all hits of a track "
                    f"must be in one file")
            acc_ev = np.concatenate([k["acc_event"] for k in keys])
            if vertex:  # vertices are per event: an event must not span partitions
                ue = [np.unique(k["event"]) for k in keys]
                evs = np.concatenate(ue)
                part = np.concatenate([np.full(len(u), i) for i, u in enumerate(ue)])
                o = np.argsort(evs, kind="stable")
                dup = np.flatnonzero(evs[o][1:] == evs[o][:-1])
                if len(dup):
                    a, b = o[dup[0]], o[dup[0] + 1]
                    raise InputError(
                        f"{self._recipes[part[a]].label} and {self._recipes[part[b]].label}: event {int(evs[a])} "
                        f"has tracks in both ({len(dup)} such event(s)); with vertex constraints all tracks of an "
                        f"event must be in one file")
                # each event is in one partition, ordered there as LocalBackend orders it
                self._perm = np.argsort(acc_ev, kind="stable")
                self._vperm = np.argsort(np.concatenate([k["vertex_event"] for k in keys]), kind="stable")
            else:
                self._perm = np.lexsort((np.concatenate([k["acc_track"] for k in keys]), acc_ev))
        if vertex:
            pairs = ([k["vertex_pairs"] for k in keys] if keys is not None else self.client.gather(
                [self.client.submit(_vertex_pairs, p, key=self._key("pairs", i)) for i, p in enumerate(self._preps)]))
            self.vertex_notes = self._merge_vertex_notes([s["vertex_notes"] for s in summ], pairs)

    @staticmethod
    def _merge_vertex_notes(notes: list, pairs: list) -> dict:
        """The notes of align.vertex_groups over all partitions: counts per vertex add up (no vertex
        spans partitions); the vertex ids reused in several events are counted over all of them."""
        reused_key = "vertex ids used in several events (grouped per event)"  # as align.vertex_groups words it
        out: dict = {}
        pr = np.concatenate([p for p in pairs if p is not None and len(p)]) if any(
            p is not None and len(p) for p in pairs) else np.zeros((0, 2), np.int64)
        if len(pr):
            reused = int(np.sum(np.bincount(np.unique(pr[:, 0], return_inverse=True)[1]) > 1))
            if reused:
                out[reused_key] = reused
        for nt in notes:
            for k, v in (nt or {}).items():
                if k != reused_key:
                    out[k] = out.get(k, 0) + v
        return out

    def _lost(self, fut) -> bool:
        return fut.status in ("cancelled", "lost")

    def _rebuild(self, i: int) -> None:
        self.n_rebuilt += 1
        self._preps[i] = self._submit_prepare(self._recipes[i], i)

    def _map_ordered(self, fn, args: tuple, what: str, consume) -> None:
        """fn(prepared_i, *args) for every partition; consume(result) in partition order, one result
        at a time (a worker keeps its partial until it is consumed). Partitions whose data was lost
        with a worker and could not be recomputed by Dask are rebuilt and resubmitted."""
        n = len(self._preps)
        for i in range(n):
            if self._lost(self._preps[i]):
                self._rebuild(i)
        futs = [self.client.submit(fn, self._preps[i], *args, key=self._key(what, i)) for i in range(n)]
        for i in range(n):
            for attempt in range(self.max_resubmits + 1):
                try:
                    r = futs[i].result()
                    break
                except concurrent.futures.CancelledError:
                    if attempt == self.max_resubmits:
                        raise RuntimeError(f"{self._recipes[i].label}: the partition's data was lost "
                                           f"{attempt + 1} times (workers dying?)") from None
                    for j in range(i, n):  # everything lost with the same worker, at once
                        prep_lost = j == i or self._lost(self._preps[j])
                        if prep_lost or self._lost(futs[j]):
                            if prep_lost:
                                self._rebuild(j)
                            futs[j] = self.client.submit(fn, self._preps[j], *args, key=self._key(what, j))
            futs[i] = None
            consume(r)

    # -- the backend interface ---------------------------------------------

    def median_chi2_ndf(self, geometry: Geometry) -> float:
        parts: list = []
        self._map_ordered(_fit_part, (geometry, self.core_kw, self.threads), "fit", parts.append)
        x = np.concatenate(parts) if parts else np.zeros(0)
        return float(np.median(x)) if len(x) else 1.0

    def accumulate(self, geometry: Geometry, spec: tuple, n_par: int, max_chi2_ndf: float, local: bool,
                   sparse: bool = False, gradient: str = "marginal", tracks_from: str = "upstream") -> dict:
        """The summed normal equations, as LocalBackend.accumulate. sparse: M as CSR arrays
        (M_indptr, M_indices, M_data), the partitions' sparse M added in partition order."""
        spec = tuple(np.asarray(a) for a in spec)
        n_par = int(n_par)
        n_al = len(spec[1])
        tot = {"b": np.zeros(n_par), "chi2": 0.0, "ndf": 0, "tracks": 0, "hits": np.zeros(n_al, np.uint64)}
        if sparse:
            import scipy.sparse as sps

            from .align import sparse_normal_matrix

            tot["M"] = sps.csr_matrix((n_par, n_par))
        else:
            tot["M"] = np.zeros((n_par, n_par))
        entries: dict = {}  # per-track (track_*) and per-vertex (vertex_*) arrays, by partition

        def add(r):
            tot["b"] += r["b"]
            if sparse:  # entrywise: the running sum plus this partition's, in partition order
                tot["M"] = tot["M"] + sparse_normal_matrix(r, n_par)
            else:
                tot["M"] += r["M"]
            tot["chi2"] += r["chi2"]
            tot["ndf"] += int(r["ndf"])
            tot["tracks"] += int(r["tracks"])
            tot["hits"] += np.asarray(r["hits"], np.uint64)
            for k, v in r.items():
                if k.startswith(("track_", "vertex_")):
                    entries.setdefault(k, []).append(v)

        self._map_ordered(_accumulate_part, (geometry, spec, n_par, float(max_chi2_ndf), bool(local), self.core_kw,
                                             self.threads, self._vertex_kw, bool(sparse), str(gradient), str(tracks_from)),
                          "accumulate", add)
        if sparse:
            M = tot.pop("M").tocsr()
            M.sort_indices()
            tot.update(M_indptr=M.indptr, M_indices=M.indices, M_data=M.data)
        for k, v in (entries or _EMPTY_ENTRIES).items():
            a = np.concatenate(v) if isinstance(v, list) else v
            perm = self._perm if k.startswith("track_") else self._vperm
            tot[k] = a[perm] if perm is not None else a
        return tot

    # -- lifetime -----------------------------------------------------------

    def close(self) -> None:
        """Release the prepared partitions on the workers; close the client and cluster this backend started."""
        preps, self._preps = self._preps, []
        if preps:
            try:
                self.client.cancel(preps)
            except Exception:  # the client may already be closed
                pass
        owned, self._owned = self._owned, []
        for obj in reversed(owned):
            obj.close()

    def __enter__(self) -> "DaskBackend":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def backend_from_arg(address: str, geometry: Geometry, hits_paths, options: Optional[FitOptions] = None,
                     threads: Optional[int] = None, partitions: Optional[int] = None, vertex=None) -> DaskBackend:
    """The backend for ``kfalign align --dask ADDRESS``.

    ADDRESS "local" or "local:N": a LocalCluster of N worker processes (default 2),
    one thread each, started here and closed with the backend; each task then runs
    `threads` Rust threads (default: the cores divided among the workers).
    Otherwise the address of a running scheduler ("tcp://host:8786"); each task runs
    `threads` Rust threads (default 1: Dask workers run one task per thread).
    hits_paths: one path or a list (read by the workers). vertex: the VertexOptions
    (config.vertex) or None.
    """
    try:
        import distributed
    except ImportError:
        raise InputError("--dask needs the 'dask' and 'distributed' packages (pip install dask distributed)") from None
    address = str(address).strip()
    owned = []
    if address == "local" or address.startswith("local:"):
        n = 2
        if address.startswith("local:"):
            try:
                n = int(address[len("local:"):])
            except ValueError:
                n = 0
            if n < 1:
                raise InputError(f"--dask {address}: expected local or local:N with N >= 1 workers")
        per_task = int(threads) if threads else max(1, (os.cpu_count() or 1) // n)
        cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0")
        owned.append(cluster)
        try:
            client = distributed.Client(cluster)
        except Exception:
            cluster.close()
            raise
    else:
        per_task = int(threads) if threads else 1
        try:
            client = distributed.Client(address, timeout="20s")
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"--dask {address}: cannot connect to a Dask scheduler ({e})") from None
    owned.append(client)
    try:
        be = DaskBackend(client, geometry, hits_paths, options, partitions=partitions, threads_per_task=per_task,
                         vertex=vertex)
    except BaseException:
        for obj in reversed(owned):
            obj.close()
        raise
    be._owned = owned
    return be
