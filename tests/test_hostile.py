"""Hostile inputs and faults (issue 13): every case answers with a clear InputError (rc 2 from the
shell) or a correct result; no traceback, no silent damage, no input replaced by an output."""
import json
import os

import numpy as np
import pytest

import kfalign
from kfalign import io as kio
from kfalign import mille, moves
from kfalign import simulate as S
from kfalign.align import AlignConfig, align, setup_run
from kfalign.cli import main
from kfalign.errors import InputError
from kfalign.fit import FitOptions, prepare
from kfalign.io import Hits, read_geometry, write_constants, write_geometry, write_hits


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 300, seed=5)
    write_geometry(geo, d / "g.yaml")
    write_hits(hits, d / "h.parquet")
    (d / "fix.yaml").write_text("constraints: {fix: [mod00, mod05]}\n")
    return d, geo, hits


FIX = AlignConfig(fix=["mod00", "mod05"])


def _cli(args, capsys):
    rc = main(args)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _align_args(d, out, *extra):
    return ["align", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out", str(out),
            "--dofs", "Tx,Ty", "--iterations", "1", "--no-progress", *extra] + \
        ([] if "--config" in extra else ["--config", str(d / "fix.yaml")])


# ------------------------------------------------------------------------------------------
# outputs never destroy inputs


def test_out_equal_to_hits_is_refused(small, capsys):
    d, _, _ = small
    before = (d / "h.parquet").read_bytes()
    rc, _, err = _cli(_align_args(d, d / "h.parquet"), capsys)
    assert rc == 2 and "same file as --hits" in err
    assert (d / "h.parquet").read_bytes() == before
    # through a symlink too, and for --aligned-geometry onto the geometry
    os.symlink(d / "h.parquet", d / "link.json")
    rc, _, err = _cli(_align_args(d, d / "link.json"), capsys)
    assert rc == 2 and "same file as --hits" in err
    rc, _, err = _cli(_align_args(d, d / "c.json", "--aligned-geometry", str(d / "g.yaml")), capsys)
    assert rc == 2 and "same file as --geometry" in err
    assert (d / "h.parquet").read_bytes() == before


def test_unrelated_out_needs_force(small, capsys, tmp_path):
    d, _, _ = small
    other = tmp_path / "notes.json"
    other.write_text('{"my": "notes"}')
    rc, _, err = _cli(_align_args(d, other), capsys)
    assert rc == 2 and "is not alignment constants" in err and "--force" in err
    assert other.read_text() == '{"my": "notes"}'
    rc, _, _ = _cli(_align_args(d, other, "--force"), capsys)
    assert rc == 0 and json.loads(other.read_text())["format"] == "alignment-constants/1"
    # a kfalign constants file of the same kind is replaced without --force
    rc, _, _ = _cli(_align_args(d, other), capsys)
    assert rc == 0


def test_out_folder_checked_before_any_work(small, capsys, tmp_path):
    d, _, _ = small
    rc, out, err = _cli(_align_args(d, tmp_path / "missing" / "c.json"), capsys)
    assert rc == 2 and "does not exist" in err and "iteration 1" not in out
    f = tmp_path / "afile"
    f.write_text("x")
    rc, out, err = _cli(_align_args(d, f / "c.json"), capsys)
    assert rc == 2 and "does not exist" in err and "iteration 1" not in out
    with pytest.raises(InputError, match="does not exist"):
        align(read_geometry(d / "g.yaml"), kio.read_hits(d / "h.parquet"), dofs=["Tx"], out=str(f / "c.json"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folders(small, capsys, tmp_path):
    d, _, _ = small
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        for args in (_align_args(d, ro / "c.json"),
                     ["fit", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out", str(ro / "f"),
                      "--no-progress"],
                     ["mille", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out",
                      str(ro / "mp2.bin")]):
            rc, _, err = _cli(args, capsys)
            assert rc == 2 and "cannot" in err
    finally:
        ro.chmod(0o700)


def test_fit_out_onto_a_file_and_mille_into_a_missing_folder(small, capsys, tmp_path):
    d, geo, hits = small
    f = tmp_path / "file.txt"
    f.write_text("keep")
    rc, _, err = _cli(["fit", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out", str(f),
                       "--no-progress"], capsys)
    assert rc == 2 and "not a folder" in err and f.read_text() == "keep"
    with pytest.raises(InputError, match="not a folder"):
        kfalign.fit(geo, hits).write(f)
    rc, _, err = _cli(["mille", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out",
                       str(f / "mp2.bin")], capsys)
    assert rc == 2 and "does not exist" in err
    rc, _, err = _cli(["mille", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out",
                       str(d / "h.parquet")], capsys)
    assert rc == 2 and "same file as --hits" in err


def test_resume_refuses_another_geometry_and_a_corrupt_sidecar(small, capsys, tmp_path):
    d, geo, hits = small
    out = tmp_path / "c.json"
    other = S.telescope(n_planes=6, spacing=25.0)
    align(other, S.simulate_tracks(other, 200, seed=1)[0], dofs=["Tx", "Ty"], iterations=1, out=str(out), config=FIX)
    before = out.read_text()
    rc, out_text, err = _cli(_align_args(d, out, "--resume"), capsys)
    assert rc == 2 and "another geometry" in err and "resuming" not in out_text
    assert out.read_text() == before
    # constants of other alignables, without a geometry key
    write_constants(out, {"A": {"delta": [0] * 6}})
    with pytest.raises(InputError, match="alignables are not this run's"):
        align(geo, hits, dofs=["Tx"], out=str(out), resume=True)
    # the same problem resumes; a corrupt sidecar is a clear error
    out.unlink()
    align(geo, hits, dofs=["Tx", "Ty"], iterations=1, out=str(out), config=FIX)
    (tmp_path / "c.json.history.json").write_text("{not json")
    rc, _, err = _cli(_align_args(d, out, "--resume"), capsys)
    assert rc == 2 and "corrupt history sidecar" in err
    (tmp_path / "c.json.history.json").write_text('{"history": 3}')
    rc, _, err = _cli(_align_args(d, out, "--resume"), capsys)
    assert rc == 2 and "corrupt history sidecar" in err


# ------------------------------------------------------------------------------------------
# the hits: duplicates, API casts, vertices, long tracks


def test_duplicate_rows_fail_their_track_naming_both_rows(small):
    _, geo, hits = small
    c = hits.columns()
    k = 7
    dup = {n: np.insert(v, k + 1, v[k]) for n, v in c.items()}
    dup["u"][k + 1] += 0.5  # conflicting u
    h = Hits(**dup, source="dup.parquet")
    prep = prepare(geo, h, FitOptions())
    bad = [b for b in prep.bad if b is not None]
    assert len(bad) == 1 and f"row {k + 1}" in bad[0] and f"same event, track and module as row {k}" in bad[0]
    with pytest.raises(InputError, match="duplicate hit"):
        prepare(geo, h, FitOptions(), on_bad="raise")
    res = align(geo, h, dofs=["Tx", "Ty"], iterations=1, config=FIX)
    assert res.track_status.get("bad input") == 1


@pytest.mark.parametrize("col,value,msg", [
    ("module", 2**32 + 5, "does not fit int32"),
    ("q", 257, "does not fit int8"),
    ("q", 0.5, "must hold integers"),
    ("event", np.nan, "must hold integers"),
    ("u", 1 + 2j, "must be real"),
])
def test_api_columns_are_never_cast_silently(small, col, value, msg):
    _, _, hits = small
    c = hits.columns()
    arr = np.asarray(c[col]).astype(np.result_type(np.asarray(c[col]).dtype, np.asarray(value).dtype))
    arr[0] = value
    c[col] = arr
    with pytest.raises(InputError, match=f"column '{col}'.*{msg}|column '{col}' {msg}"):
        Hits(**c)


def test_api_wrong_shapes_and_types(small):
    _, geo, hits = small
    c = hits.columns()
    c["u"] = np.stack([c["u"], c["u"]], 1)
    with pytest.raises(InputError, match="column 'u' must be one-dimensional"):
        Hits(**c)
    for bad in (None, {"event": [1]}, "hits.parquet"):
        with pytest.raises(InputError, match="hits must be a kfalign Hits table"):
            kfalign.fit(geo, bad)


def test_vertex_constraint_needs_vertex_ids(small, capsys):
    d, geo, hits = small
    rc, _, err = _cli(_align_args(d, d / "cv.json", "--vertex-constraint"), capsys)
    assert rc == 2 and "vertex column" in err
    with pytest.raises(InputError, match="vertex column"):
        align(geo, hits, dofs=["Tx"], vertex_constraint=True)


def test_track_with_too_many_hits_is_bad_input_before_the_core():
    geo = S.telescope(n_planes=1200)
    n = 1200
    h = Hits(event=np.zeros(n, int), track=np.zeros(n, int), module=np.arange(n), u=np.zeros(n), v=np.zeros(n))
    prep = prepare(geo, h, FitOptions())
    assert prep.bad[0].startswith("too many hits") and "1200 hits" in prep.bad[0]
    assert prepare(geo, h, FitOptions(max_hits_per_track=2000)).bad[0] is None
    with pytest.raises(InputError, match="max_hits_per_track = 1000"):
        kfalign.fit(geo, h, on_bad="raise")


def test_hit_problems_run_the_checks_once(small, monkeypatch):
    """prepare words one message per bad track without rescanning the table per track."""
    _, geo, _ = small
    nt = 400
    ev = np.repeat(np.arange(nt), 6)
    mod = np.tile(np.arange(6), nt)
    mod[::6] = 99
    h = Hits(event=ev, track=np.zeros_like(ev), module=mod, u=np.zeros(len(ev)), v=np.zeros(len(ev)))
    calls = []
    real = kio._hit_checks
    monkeypatch.setattr(kio, "_hit_checks", lambda *a: calls.append(1) or real(*a))
    prep = prepare(geo, h, FitOptions())
    assert len(calls) <= 2
    assert all("module 99 is not in the geometry" in b for b in prep.bad)


# ------------------------------------------------------------------------------------------
# the geometry and the config


def test_duplicate_module_names(tmp_path):
    geo = S.telescope(n_planes=3)
    geo.modules[2].name = geo.modules[0].name
    from kfalign.io import geometry_to_dict

    d = geometry_to_dict(geo)
    d.pop("alignables")
    (tmp_path / "g.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"modules\[2\] \(id 2\): duplicate module name 'mod00'"):
        read_geometry(tmp_path / "g.json")


def test_yaml_loader_is_libyaml_and_reads_1e_3_as_a_number(tmp_path):
    import yaml

    if hasattr(yaml, "CSafeLoader"):
        assert issubclass(kio._Loader, yaml.CSafeLoader)
    (tmp_path / "a.yaml").write_text("convergence:\n  delta_chi2_per_dof: 1e-3\n  max_iterations: 3\n"
                                     "constraints:\n  fix: mod00\n")
    c = AlignConfig.from_yaml(tmp_path / "a.yaml")
    assert c.delta_chi2_per_dof == 0.001 and c.max_iterations == 3 and c.fix == ["mod00"]


@pytest.mark.parametrize("text,msg", [
    ("convergence: {max_iterations: three}", "convergence.max_iterations must be an integer, got string 'three'"),
    ("cuts: {min_hits: many}", "cuts.min_hits must be an integer, got string 'many'"),
    ("fit: {momentum: fast}", "fit.momentum must be a number, got string 'fast'"),
    ("fit: {momentum: -1}", "fit.momentum must be a number > 0"),
    ("convergence: {max_iterations: 2.5}", "convergence.max_iterations must be an integer"),
    ("solver: {sparse: maybe}", "solver.sparse must be true or false"),
    ("constraints: {fix: [1, 2]}", r"constraints.fix\[0\] must be a string"),
    ("constraints: {survey: [{alignables: all, sigma: -1}]}", r"constraints.survey\[0\].sigma must be a number > 0"),
    ("vertex: {beam_spot: {x: 0, y: 0, sigma_x: 0, sigma_y: 1}}", "vertex.beam_spot.sigma_x must be a number > 0"),
    ("alignables: [{name: A, modules: [0, x]}]", r"alignables\[0\].modules\[1\] must be an integer"),
    ("cuts: {track_chi2: 3}", "unknown key 'track_chi2' in cuts; known: track_chi2_ndf"),
    ("- 1", "the top level must be a mapping"),
])
def test_config_values_of_the_wrong_type(tmp_path, text, msg):
    p = tmp_path / "align.yaml"
    p.write_text(text + "\n")
    with pytest.raises(InputError, match=f"align.yaml: {msg}"):
        AlignConfig.from_yaml(p)


def test_bad_config_fails_before_any_work(small, capsys, tmp_path):
    d, _, _ = small
    (tmp_path / "a.yaml").write_text("convergence: {max_iterations: 2}\nfit: {tol_chi2: tiny}\n")
    rc, out, err = _cli(_align_args(d, tmp_path / "c.json", "--config", str(tmp_path / "a.yaml")), capsys)
    assert rc == 2 and "fit.tol_chi2 must be a number" in err and "iteration" not in out
    assert not (tmp_path / "c.json").exists()
    # a constraint selecting nothing is found before the first iteration
    (tmp_path / "b.yaml").write_text("constraints: {lagrange: [{alignables: 'zz*', modes: [Tx]}]}\n")
    rc, out, err = _cli(_align_args(d, tmp_path / "c.json", "--config", str(tmp_path / "b.yaml")), capsys)
    assert rc == 2 and "zz*" in err and "iteration" not in out


def test_fix_as_one_name_in_the_api(small):
    _, geo, _ = small
    *_, fix, _, _ = setup_run(geo, AlignConfig(fix="mod00"))
    assert fix == ["mod00"]


def test_setup_run_frames_without_a_scan_per_alignable(monkeypatch):
    geo = S.telescope(n_planes=300)
    monkeypatch.setattr(moves, "alignable_frame", lambda *a: pytest.fail("alignable_frame scans every module"))
    _, _, names, _, frames, _ = setup_run(geo, AlignConfig())
    assert len(frames) == 300
    monkeypatch.undo()
    for n in ("mod00", "mod150"):
        o, q = moves.alignable_frame(geo, n)
        np.testing.assert_array_equal(frames[n][0], o)
        np.testing.assert_array_equal(frames[n][1], q)


# ------------------------------------------------------------------------------------------
# misleading answers


def test_threads_are_bounded(small, capsys):
    d, geo, hits = small
    for bad in ("-1", "100000", "x"):
        with pytest.raises(SystemExit) as e:
            main(_align_args(d, d / "t.json", "--threads", bad))
        assert e.value.code == 2
        assert "--threads" in capsys.readouterr().err
    with pytest.raises(InputError, match="threads must be between 1 and"):
        kfalign.fit(geo, hits, threads=100000)
    with pytest.raises(InputError, match="threads must be between 1 and"):
        align(geo, hits, dofs=["Tx"], threads=-1)


def test_garbage_tracks_are_not_aligned_and_the_reason_is_said(small, tmp_path):
    _, geo, hits = small
    c = hits.columns()
    rng = np.random.default_rng(1)
    c["u"] = rng.uniform(-10, 10, len(c["u"]))
    c["v"] = rng.uniform(-5, 5, len(c["v"]))
    with pytest.raises(InputError) as e:
        align(geo, Hits(**c), dofs=["Tx", "Ty"], iterations=1)
    msg = str(e.value)
    assert "nothing to align" in msg and "tracks: 300" in msg and "outlier (chi2/ndf above 1e+04)" in msg
    with pytest.raises(InputError, match=r"nothing to align.*outlier \(chi2/ndf above 1e\+04\): 300"):
        mille.write_mille(geo, Hits(**c), tmp_path / "mp2.bin", dofs=["Tx", "Ty"])
    # all tracks bad input: the message says so
    c = hits.columns()
    c["module"] = np.full(len(c["module"]), 99, np.int32)
    with pytest.raises(InputError, match="bad input: 300; the first bad input: .*module 99 is not in the geometry"):
        align(geo, Hits(**c), dofs=["Tx", "Ty"], iterations=1)


# ------------------------------------------------------------------------------------------
# Millepede files


def _c_records(path):
    """The raw C-format records of a file: [bytes of each record]."""
    data = open(path, "rb").read()
    out, pos = [], 0
    while pos < len(data):
        nw = int(np.frombuffer(data[pos:pos + 4], np.int32)[0])
        n = abs(nw) // 2
        size = 4 + n * (8 if nw < 0 else 4) + n * 4
        out.append(data[pos:pos + size])
        pos += size
    return out


@pytest.mark.parametrize("double", [False, True])
def test_read_mille_reads_the_fortran_format(small, tmp_path, double):
    _, geo, hits = small
    c = tmp_path / "mp2.bin"
    mille.write_mille(geo, hits, c, dofs=["Tx", "Ty"], double=double, steering=False)
    recs = _c_records(c)
    f = tmp_path / "fortran.bin"
    with open(f, "wb") as fh:  # mille.f: WRITE(lun) 2n, reals, ints, framed by the record length
        for r in recs:
            m = np.array([len(r)], np.int32).tobytes()
            fh.write(m + r + m)
    a = list(mille.read_mille(c, with_format=True))
    b = list(mille.read_mille(f, with_format=True))
    assert len(a) == len(b) == len(recs) > 0
    for (ra, da), (rb, db) in zip(a, b):
        assert da == db == double
        assert len(ra) == len(rb)
        for x, y in zip(ra, rb):
            assert x.residual == y.residual and x.sigma == y.sigma
            np.testing.assert_array_equal(x.global_labels, y.global_labels)
    # a damaged trailer is named
    data = bytearray(f.read_bytes())
    data[-1] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(InputError, match="record markers disagree"):
        list(mille.read_mille(f))


def test_read_mille_rejects_sigma_not_positive(tmp_path):
    p = tmp_path / "s.bin"
    with mille.MilleWriter(p) as w:
        w.add(0.2, 0.01, [1], [0.5], [10], [1.0])
        w.end()
        # the writer refuses sigma <= 0: a foreign file's record, encoded as it would be
        w.add_encoded(np.array([0.2, 0.5, -0.01, 1.0]), np.array([0, 1, 0, 10]))
        w.end()
    with pytest.raises(InputError, match="record 2: measurement 1 .*sigma must be > 0"):
        list(mille.read_mille(p))


def test_config_built_in_python_is_checked_like_a_file(small):
    _, geo, hits = small
    for cfg, msg in [(AlignConfig(max_iterations="three"), "AlignConfig: convergence.max_iterations must be an integer"),
                     (AlignConfig(min_hits=-1), "AlignConfig: cuts.min_hits must be a number >= 0"),
                     (AlignConfig(gradient="exact"), "AlignConfig: solver.gradient must be one of"),
                     (AlignConfig(fit=FitOptions(momentum=float("nan"))), "AlignConfig: fit.momentum must be a number > 0, got number nan")]:
        with pytest.raises(InputError, match=msg):
            align(geo, hits, dofs=["Tx"], config=cfg)
    with pytest.raises(InputError, match="iterations must be an integer"):
        align(geo, hits, dofs=["Tx"], iterations="2")
    # numpy integers are integers
    AlignConfig(min_hits=np.int64(5), max_iterations=np.int32(2)).check()


def _fit_in_child(args, q):
    det, batch = args
    q.put(int(det.fit(batch, threads=1)["status"][0]))


def test_one_thread_core_calls_work_after_a_fork():
    """The one-thread entries keep a pool per thread; a fork copies it without its worker
    thread, so the child must build its own (a call there must not hang)."""
    import multiprocessing as mp
    from kfalign.fit import build_detector, track_batch

    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 5, seed=1)
    prep = prepare(geo, hits, FitOptions())
    det = build_detector(geo)
    batch = track_batch(prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q)
    want = int(det.fit(batch, threads=1)["status"][0])  # the parent's pool exists now
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    child = ctx.Process(target=_fit_in_child, args=((det, batch), q))
    child.start()
    child.join(60)
    hung = child.is_alive()
    if hung:
        child.kill()
    assert not hung, "a one-thread core call hung in a forked child"
    assert q.get(timeout=5) == want
