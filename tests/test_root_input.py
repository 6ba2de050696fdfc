"""Hits from ROOT files (TTree or RNTuple, through uproot): the same table, checks and
messages as the Parquet reader."""
import numpy as np
import pytest

uproot = pytest.importorskip("uproot")

import kfalign  # noqa: E402
from kfalign import simulate as S  # noqa: E402
from kfalign.errors import InputError  # noqa: E402
from kfalign.io import Hits, read_hits, write_hits  # noqa: E402


def _branches(hits: Hits) -> dict:
    return {c: getattr(hits, c) for c in Hits.COLUMNS}


def _same(a: Hits, b: Hits) -> None:
    for c in Hits.COLUMNS:
        x, y = getattr(a, c), getattr(b, c)
        assert x.dtype == y.dtype, c
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), c


@pytest.fixture(scope="module")
def sim():
    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 200, seed=3, momentum=(2.0, 20.0))
    hits.q[:] = 1
    hits.sigma_u[::7] = 0.005
    hits.vertex[:] = hits.event // 4
    return geo, hits


def test_ttree_reads_as_the_parquet_table(sim, tmp_path):
    geo, hits = sim
    with uproot.recreate(tmp_path / "h.root") as f:
        f.mktree("hits", _branches(hits))
    write_hits(hits, tmp_path / "h.parquet")
    r = read_hits(str(tmp_path / "h.root"))
    p = read_hits(tmp_path / "h.parquet")
    _same(r, p)
    _same(r, hits)
    assert r.source == str(tmp_path / "h.root")
    # and it fits the same
    a, b = kfalign.fit(geo, r), kfalign.fit(geo, p)
    assert np.array_equal(a.tracks["chi2"], b.tracks["chi2"])


def test_narrow_types_only_required_branches_and_rntuple(sim, tmp_path):
    _, hits = sim
    small = {"event": hits.event.astype(np.int32), "track": hits.track.astype(np.int16),
             "module": hits.module.astype(np.int64), "u": hits.u.astype(np.float32), "v": hits.v}
    with uproot.recreate(tmp_path / "n.root") as f:
        f.mktree("t", small)
    r = read_hits(tmp_path / "n.root")  # a pathlib.Path works too
    assert r.event.dtype == np.int64 and r.module.dtype == np.int32
    assert np.array_equal(r.event, hits.event) and np.array_equal(r.u, hits.u.astype(np.float32).astype(np.float64))
    assert np.isnan(r.p).all() and (r.q == 0).all() and (r.vertex == -1).all()
    # uproot >= 5.7 writes an RNTuple by dict assignment: read the same way
    with uproot.recreate(tmp_path / "nt.root") as f:
        f["hits"] = _branches(hits)
    _same(read_hits(str(tmp_path / "nt.root")), hits)


def test_tree_selection(sim, tmp_path):
    _, hits = sim
    path = str(tmp_path / "two.root")
    with uproot.recreate(path) as f:
        f.mktree("hits", _branches(hits))
        f.mktree("calib/hits2", {k: v[:10] for k, v in _branches(hits).items()})
    with pytest.raises(InputError, match=r"two\.root: 2 TTrees/RNTuples \(calib/hits2, hits\); name one as .*two\.root:NAME"):
        read_hits(path)
    assert len(read_hits(path + ":hits")) == len(hits)
    assert len(read_hits(path + ":calib/hits2")) == 10
    with pytest.raises(InputError, match=r"two\.root: no TTree or RNTuple named 'nope'; those in the file: calib/hits2, hits"):
        read_hits(path + ":nope")


def test_errors_name_the_file_and_branch(sim, tmp_path):
    geo, hits = sim
    b = _branches(hits)
    cases = {
        "missing": ({k: v for k, v in b.items() if k != "u"}, r"missing required column 'u' \(not a branch of TTree 'hits'\)"),
        "float-event": ({**b, "event": b["event"].astype(float)},
                        r"column 'event' must have an integer type \(the contract's int64\), found double"),
        "bool-u": ({**b, "u": b["u"] > 0}, r"column 'u' must have a floating-point \(float64\) or integer type, found bool"),
        "too-big": ({**b, "module": np.full(len(hits), 2**40, np.int64)},
                    r"column 'module': value 1099511627776 at row 0 does not fit int32"),
    }
    for name, (branches, msg) in cases.items():
        path = str(tmp_path / f"{name}.root")
        with uproot.recreate(path) as f:
            f.mktree("hits", branches)
        with pytest.raises(InputError, match=rf"^{path}: {msg}"):
            read_hits(path)
    # a jagged branch is not one number per entry
    import awkward as ak

    path = str(tmp_path / "jagged.root")
    with uproot.recreate(path) as f:
        f.mktree("hits", {**{k: v[:3] for k, v in b.items() if k != "v"}, "v": ak.Array([[1.0], [], [2.0, 3.0]])})
    with pytest.raises(InputError, match=rf"^{path}: column 'v' \(branch of TTree 'hits'\) must hold one number per entry"):
        read_hits(path)
    # not a ROOT file, no file, no tree
    txt = tmp_path / "text.root"
    txt.write_text("hello, not ROOT")
    with pytest.raises(InputError, match=rf"^{txt}: not a readable ROOT file"):
        read_hits(str(txt))
    with pytest.raises(InputError, match=r"absent\.root: file not found"):
        read_hits(str(tmp_path / "absent.root"))
    with pytest.raises(InputError, match=r"absent\.root: file not found"):
        read_hits(str(tmp_path / "absent.root") + ":hits")
    empty = str(tmp_path / "empty.root")
    with uproot.recreate(empty):
        pass
    with pytest.raises(InputError, match=r"empty\.root: no TTree or RNTuple"):
        read_hits(empty)
    # strict: the value checks name the file and row, as for Parquet
    bad = {**b, "sigma_u": np.where(np.arange(len(hits)) == 4, -1.0, b["sigma_u"])}
    path = str(tmp_path / "bad.root")
    with uproot.recreate(path) as f:
        f.mktree("hits", bad)
    with pytest.raises(InputError, match=rf"^{path}: row 4 \(event .*\): sigma_u must be > 0"):
        read_hits(path, geometry=geo, strict=True)
