"""kfalign.distributed: the Dask backend gives the normal equations, per-track arrays and
alignment results of the single-process LocalBackend, also when a worker dies."""
import os
import subprocess
import sys

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from kfalign import moves  # noqa: E402
from kfalign import simulate as S  # noqa: E402
from kfalign.align import AlignConfig, LocalBackend, VertexOptions, spec_arrays, align  # noqa: E402
from kfalign.align import sparse_normal_matrix  # noqa: E402
from kfalign.distributed import DaskBackend, _accumulate_part, _subset, backend_from_arg  # noqa: E402
from kfalign.errors import InputError  # noqa: E402
from kfalign.fit import FitOptions  # noqa: E402
from kfalign.io import write_hits  # noqa: E402

CUT = 1e9  # accumulate every fitted track


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = np.abs(b).max()
    return float(np.abs(a - b).max() / scale) if scale else float(np.abs(a - b).max())


def _new_cluster():
    return distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")


@pytest.fixture(scope="module")
def client():
    with _new_cluster() as cluster, distributed.Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A misaligned 8-plane telescope, 3000 tracks, the hits in three Parquet files by event range."""
    d = tmp_path_factory.mktemp("dask")
    geo = S.telescope(n_planes=8)
    geo.constraints = {"fix": ["mod00", "mod07"]}
    truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03}, seed=5, exclude=("mod00", "mod07"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 3000, seed=6)
    # a few bad rows: their tracks are counted as bad input by both backends
    hits.u[[5, 400]] = np.nan
    paths = []
    for k, sel in enumerate([hits.event < 1000, (hits.event >= 1000) & (hits.event < 2200), hits.event >= 2200]):
        p = str(d / f"hits{k}.parquet")
        write_hits(_subset(hits, np.flatnonzero(sel)), p)
        paths.append(p)
    params = [(a.name, dof) for a in geo.alignables[1:-1] for dof in ("Tx", "Ty", "Rz")]
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = spec_arrays(geo, geo.alignables, frames, params)
    local = LocalBackend(geo, hits, FitOptions())
    ref = local.accumulate(geo, spec, len(params), CUT, False)
    return dict(dir=d, geo=geo, hits=hits, paths=paths, params=params, spec=spec, local=local, ref=ref)


def _check_same(r, ref):
    for k in ("b", "M"):
        assert _rel(r[k], ref[k]) < 1e-12, k
    assert ref["tracks"] > 0 and abs(r["chi2"] - ref["chi2"]) <= 1e-12 * abs(ref["chi2"])
    assert r["ndf"] == ref["ndf"] and r["tracks"] == ref["tracks"]
    assert set(r) == set(ref)
    for k in ["hits"] + [k for k in ref if k.startswith(("track_", "vertex_"))]:
        assert r[k].dtype == ref[k].dtype and r[k].shape == ref[k].shape, k
        assert np.array_equal(r[k], ref[k], equal_nan=r[k].dtype.kind == "f"), k


@pytest.mark.parametrize("case", ["files", "files-split", "files-shuffled", "in-memory", "in-memory-split"])
def test_accumulate_equals_local_backend(client, data, case):
    geo, opts = data["geo"], FitOptions()
    src = {"files": data["paths"], "files-split": data["paths"], "files-shuffled": data["paths"][::-1],
           "in-memory": data["hits"], "in-memory-split": data["hits"]}[case]
    parts = 7 if case.endswith("split") else None
    with DaskBackend(client, geo, src, opts, partitions=parts) as be:
        if parts:
            assert len(be.partition_labels) == parts
        assert be.n_bad_input == data["local"].n_bad_input == 2
        r = be.accumulate(geo, data["spec"], len(data["params"]), CUT, False)
        _check_same(r, data["ref"])
        # the outlier cut and the local method go through the same path
        for cut, local in ((35.0, False), (CUT, True)):
            _check_same(be.accumulate(geo, data["spec"], len(data["params"]), cut, local),
                        data["local"].accumulate(geo, data["spec"], len(data["params"]), cut, local))
        assert be.median_chi2_ndf(geo) == data["local"].median_chi2_ndf(geo)


def test_interleaved_files_are_merged_and_a_split_track_is_an_error(client, data):
    """Files whose events interleave (even / odd events): the per-track arrays come back in the
    (event, track) order of the whole input; a track with hits in two files is an InputError."""
    geo, hits, d = data["geo"], data["hits"], data["dir"]
    paths = []
    for k in (0, 1):
        p = str(d / f"parity{k}.parquet")
        write_hits(_subset(hits, np.flatnonzero(hits.event % 2 == k)), p)
        paths.append(p)
    with DaskBackend(client, geo, paths, FitOptions()) as be:
        _check_same(be.accumulate(geo, data["spec"], len(data["params"]), CUT, False), data["ref"])
    # the hits of event 10, track 0 split between two files
    rows = np.flatnonzero((hits.event == 10) & (hits.track == 0))
    a = np.setdiff1d(np.arange(len(hits)), rows[:3])
    write_hits(_subset(hits, a), str(d / "most.parquet"))
    write_hits(_subset(hits, rows[:3]), str(d / "rest.parquet"))
    with pytest.raises(InputError, match=r"most\.parquet and .*rest\.parquet: event 10, track 0 has hits in both"):
        DaskBackend(client, geo, [str(d / "most.parquet"), str(d / "rest.parquet")], FitOptions())


def test_worker_errors_name_the_file(client, data, tmp_path):
    with pytest.raises(InputError, match="nope.parquet: file not found"):
        DaskBackend(client, data["geo"], [data["paths"][0], str(tmp_path / "nope.parquet")], FitOptions())


def _die_once_plugin(marker: str):
    """A worker plugin that kills its worker process (os._exit) when the first accumulation task
    of the cluster starts on it; the marker file makes it happen once over all processes."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class DieOnce(WorkerPlugin):
        name = "kfalign-test-die-once"

        def __init__(self, marker):
            self.marker = marker

        def transition(self, key, start, finish, *args, **kwargs):
            if finish == "executing" and "kfalign-accumulate" in str(key):
                try:
                    fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                except FileExistsError:
                    return
                os.close(fd)
                os._exit(1)

    return DieOnce(marker)


@pytest.mark.parametrize("source", ["files", "in-memory"])
def test_a_worker_dying_mid_iteration_changes_nothing(data, tmp_path, source):
    geo = data["geo"]
    args = (data["spec"], len(data["params"]), CUT, False)
    with _new_cluster() as cluster, distributed.Client(cluster) as c:
        src = data["paths"] if source == "files" else data["hits"]
        with DaskBackend(c, geo, src, FitOptions(), partitions=4) as be:
            before = be.accumulate(geo, *args)
            marker = str(tmp_path / "died")
            c.register_plugin(_die_once_plugin(marker))
            during = be.accumulate(geo, *args)
            assert os.path.exists(marker), "no worker was killed"
            after = be.accumulate(geo, *args)
            if source == "in-memory":  # scattered data is not recomputable: the client scattered it again
                assert be.n_rebuilt >= 1
    for r in (before, during, after):
        _check_same(r, data["ref"])
        for k in ("b", "M", "chi2"):  # bit for bit: the same partials added in the same order
            assert np.array_equal(r[k], before[k])


def test_align_end_to_end_equals_local(client, data):
    geo = data["geo"]
    cfg = AlignConfig(max_iterations=3)
    loc = align(geo, data["hits"], dofs=["Tx", "Ty", "Rz"], config=cfg)
    with DaskBackend(client, geo, data["paths"], cfg.fit) as be:
        dsk = align(geo, None, dofs=["Tx", "Ty", "Rz"], config=cfg, backend=be)
    assert dsk.parameters == loc.parameters
    assert len(dsk.history) == len(loc.history)
    names = sorted(loc.deltas)
    d_loc = np.concatenate([loc.deltas[n] for n in names])
    d_dsk = np.concatenate([dsk.deltas[n] for n in names])
    assert _rel(d_dsk, d_loc) < 1e-12
    assert _rel(dsk.covariance, loc.covariance) < 1e-12
    assert dsk.track_status == loc.track_status
    for h_d, h_l in zip(dsk.history, loc.history):
        assert h_d["tracks_used"] == h_l["tracks_used"]
        assert abs(h_d["chi2"] - h_l["chi2"]) <= 1e-12 * h_l["chi2"]


@pytest.fixture(scope="module")
def vdata(tmp_path_factory):
    """Tracks from common vertices (2-6 per event, vertex id 0 in every event), in three files by
    event range and in two by event parity."""
    d = tmp_path_factory.mktemp("dask-vertex")
    geo = S.telescope(n_planes=7, half_size=(40.0, 40.0))
    geo.constraints = {"fix": ["mod00", "mod06"]}
    truth = moves.random_misalignment(geo, {"Tx": 0.02, "Ty": 0.02}, seed=2, exclude=("mod00", "mod06"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 600, seed=5, kind="vertex",
                                beam_spot_center=(0.5, -0.3, -60.0), beam_spot=(0.05, 0.05, 1.0),
                                tracks_per_vertex=(2, 6), eta_range=(2.6, 3.4), backward_fraction=0.0,
                                momentum=(1.0, 3.0))
    files = {"ranges": [hits.event < 50, (hits.event >= 50) & (hits.event < 100), hits.event >= 100],
             "parity": [hits.event % 2 == 0, hits.event % 2 == 1]}
    paths = {}
    for name, sels in files.items():
        paths[name] = []
        for k, sel in enumerate(sels):
            p = str(d / f"{name}{k}.parquet")
            write_hits(_subset(hits, np.flatnonzero(sel)), p)
            paths[name].append(p)
    return dict(dir=d, geo=geo, hits=hits, paths=paths, vertex=VertexOptions())




@pytest.mark.parametrize("files, max_tracks", [("ranges", 15), ("parity", 15), ("in-memory", 15),
                                               ("ranges", 4)])
def test_vertex_constrained_accumulation_equals_local(client, vdata, files, max_tracks):
    geo, vo = vdata["geo"], VertexOptions(max_tracks=max_tracks)
    params = [(a.name, dof) for a in geo.alignables[1:-1] for dof in ("Tx", "Ty")]
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = spec_arrays(geo, geo.alignables, frames, params)
    local = LocalBackend(geo, vdata["hits"], FitOptions(), vertex=vo)
    ref = local.accumulate(geo, spec, len(params), CUT, False)
    assert (ref["vertex_status"] == 0).sum() > 100
    src = vdata["hits"] if files == "in-memory" else vdata["paths"][files]
    with DaskBackend(client, geo, src, FitOptions(), partitions=5, vertex=vo) as be:
        _check_same(be.accumulate(geo, spec, len(params), CUT, False), ref)
        assert be.vertex_notes == local.vertex_notes and local.vertex_notes
    if files == "ranges" and max_tracks == 15:  # a vertex must not span files: here event 10 does
        hits, d = vdata["hits"], vdata["dir"]
        rows = np.flatnonzero(hits.event == 10)
        one = rows[hits.track[rows] == hits.track[rows].max()]
        write_hits(_subset(hits, np.setdiff1d(np.arange(len(hits)), one)), str(d / "most.parquet"))
        write_hits(_subset(hits, one), str(d / "one.parquet"))
        with pytest.raises(InputError, match=r"event 10 has tracks in both .* with vertex constraints"):
            DaskBackend(client, geo, [str(d / "most.parquet"), str(d / "one.parquet")], FitOptions(), vertex=vo)


def test_vertex_align_end_to_end_equals_local(client, vdata):
    geo = vdata["geo"]
    cfg = AlignConfig(max_iterations=2, vertex=vdata["vertex"])
    loc = align(geo, vdata["hits"], dofs=["Tx", "Ty"], config=cfg)
    with DaskBackend(client, geo, vdata["paths"]["parity"], cfg.fit, vertex=cfg.vertex) as be:
        dsk = align(geo, None, dofs=["Tx", "Ty"], config=cfg, backend=be)
    names = sorted(loc.deltas)
    assert _rel(np.concatenate([dsk.deltas[n] for n in names]), np.concatenate([loc.deltas[n] for n in names])) < 1e-12
    assert _rel(dsk.covariance, loc.covariance) < 1e-12
    assert dsk.vertex_status == loc.vertex_status and loc.vertex_status["used"] > 100
    for k in loc.vertices:  # the last iteration's geometry differs in the last bits
        np.testing.assert_allclose(dsk.vertices[k], loc.vertices[k], rtol=1e-9, atol=1e-12, err_msg=k)


@pytest.fixture(scope="module")
def tiled(tmp_path_factory):
    """A small misaligned tiled tracker (6 layers of 4 x 4 modules), the hits in two Parquet files."""
    d = tmp_path_factory.mktemp("dask-sparse")
    nl, nx, ny, tile, dz = 6, 4, 4, (10.0, 10.0), 40.0
    geo = S.tiled_tracker(nl, nx, ny, tile, dz, x_over_x0=0.003)
    fixed = [m.name for m in geo.modules if m.position[2] in (0.0, (nl - 1) * dz)]
    rng = np.random.default_rng(3)
    truth = {m.name: np.r_[rng.normal(0, 0.02, 2), np.zeros(4)] for m in geo.modules if m.name not in fixed}
    hits, _ = S.simulate_tiled(geo, nl, nx, ny, tile, dz, 6000, seed=4, divergence=0.05, deltas=truth)
    geo.constraints = {"fix": fixed}
    paths = []
    for k, sel in enumerate([hits.event < 2500, hits.event >= 2500]):
        p = str(d / f"tiled{k}.parquet")
        write_hits(_subset(hits, np.flatnonzero(sel)), p)
        paths.append(p)
    params = [(a.name, dof) for a in geo.alignables if a.name not in fixed for dof in ("Tx", "Ty", "Rz")]
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = spec_arrays(geo, geo.alignables, frames, params)
    return dict(dir=d, geo=geo, hits=hits, paths=paths, params=params, spec=spec)


def _check_same_sparse(r, ref, n):
    from kfalign.align import sparse_normal_matrix
    M, Mref = sparse_normal_matrix(r, n), sparse_normal_matrix(ref, n)
    assert abs(M - Mref).max() <= 1e-12 * abs(Mref).max() and Mref.nnz > 0
    assert "M" not in r and set(r) == set(ref)
    _check_same({**r, "M": np.zeros(1)}, {**ref, "M": np.zeros(1)})


def test_sparse_accumulate_equals_local(client, tiled):
    geo, n = tiled["geo"], len(tiled["params"])
    local = LocalBackend(geo, tiled["hits"], FitOptions())
    ref = local.accumulate(geo, tiled["spec"], n, CUT, False, sparse=True)
    with DaskBackend(client, geo, tiled["paths"], FitOptions(), partitions=5) as be:
        assert len(be.partition_labels) == 5
        r = be.accumulate(geo, tiled["spec"], n, CUT, False, sparse=True)
        _check_same_sparse(r, ref, n)
        # the partials were summed: the partitions' M differ from the whole
        one = _accumulate_part(be._preps[0].result(), geo, tiled["spec"], n, CUT, False, be.core_kw, 1, None, True)
        assert one["tracks"] < r["tracks"]
        # the dense accumulation of the same backend agrees
        dense = be.accumulate(geo, tiled["spec"], n, CUT, False)
        assert _rel(sparse_normal_matrix(r, n).toarray(), dense["M"]) < 1e-12


def test_sparse_align_end_to_end_equals_local(client, tiled):
    """kfalign align --dask with the sparse normal equations (solver: sparse: true): the result
    of the single-process sparse run. (One iteration: later ones start from geometries that
    differ in the last bits, which this small tracker amplifies to ~1e-12 in the errors, dense
    or sparse alike.)"""
    from kfalign.cli import main
    from kfalign.io import read_constants, write_geometry
    d = tiled["dir"]
    write_geometry(tiled["geo"], d / "g.yaml")
    (d / "align.yaml").write_text("dofs: [Tx, Ty, Rz]\nsolver:\n  sparse: true\nconvergence:\n  max_iterations: 1\n")
    out = {}
    for how, extra in (("local", []), ("dask", ["--dask", "local:2", "--threads", "1"])):
        rc = main(["align", "--geometry", str(d / "g.yaml"), "--hits", *tiled["paths"], "--out", str(d / f"{how}.json"),
                   "--config", str(d / "align.yaml"), "--no-progress", *extra])
        assert rc == 0, how
        out[how] = read_constants(d / f"{how}.json")
    loc, dsk = out["local"], out["dask"]
    assert set(loc["alignables"]) == set(dsk["alignables"]) and loc["covariance"] is None
    names = sorted(loc["alignables"])
    for key in ("delta", "error"):
        a = np.array([[loc["alignables"][n][key][k] for k in ("Tx", "Ty", "Rz")] for n in names])
        b = np.array([[dsk["alignables"][n][key][k] for k in ("Tx", "Ty", "Rz")] for n in names])
        assert np.abs(a).max() > 0 and _rel(b, a) < 1e-12, key


def test_backend_from_arg_local_cluster(data):
    geo = data["geo"]
    with backend_from_arg("local:2", geo, data["paths"], FitOptions(), threads=1) as be:
        assert len(be.client.nthreads()) == 2
        cluster = be._owned[0]
        _check_same(be.accumulate(geo, data["spec"], len(data["params"]), CUT, False), data["ref"])
    assert cluster.status.name == "closed"
    for bad in ("local:0", "local:x"):
        with pytest.raises(InputError, match="local:N"):
            backend_from_arg(bad, geo, data["paths"], FitOptions(), None)


def test_importing_the_module_does_not_import_dask():
    code = "import sys, kfalign.distributed, kfalign.align; assert 'distributed' not in sys.modules and 'dask' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
