"""Millepede-II records: the binary layout, round trips, and pede's normal equations
rebuilt from the records read back against kfalign's accumulated b and M.

Track records carry the measurement derivatives and, unless the gradient is fixed,
the kinks that move with their sensors (theory 8.1): pede's system is then kfalign's
with `gradient: profile`; vertex records carry the measurement derivatives only."""
import argparse
import json
import struct

import numpy as np
import pytest

from kfalign import mille, moves, scenarios
from kfalign import simulate as S
from kfalign.align import AlignConfig, LocalBackend, VertexOptions, spec_arrays, align
from kfalign.errors import InputError
from kfalign import _core
from kfalign.fit import FitOptions, build_detector, prepare, track_batch
from kfalign.io import write_geometry, write_hits


# --------------------------------------------------------------------------------------
# the format
# --------------------------------------------------------------------------------------

def test_tiny_record_bytes_follow_the_mille_layout(tmp_path):
    # one measurement: rMeas 0.5, local derivatives (1, 0, 2) -> the zero is suppressed,
    # sigma 0.25, global derivative -3 with label 7; a second record: two measurements
    p = tmp_path / "t.bin"
    with mille.MilleWriter(p) as w:
        w.mille([1.0, 0.0, 2.0], [-3.0], [7], residual=0.5, sigma=0.25)
        w.end()
        w.end()  # nothing stored: no record (as Mille::end)
        w.mille([0.0, 4.0], [], [], residual=-1.5, sigma=2.0)
        w.mille([1.0], [0.5, 0.0], [3, 9], residual=0.0, sigma=1.0)
        w.end()
    # pairs of record 1: (0,0) (0.5,0) (1,1) (2,3) (0.25,0) (-3,7): 6 pairs, 12 words
    r1 = struct.pack("<i", 12) + struct.pack("<6f", 0.0, 0.5, 1.0, 2.0, 0.25, -3.0) + struct.pack("<6i", 0, 0, 1, 3, 0, 7)
    # record 2: (0,0) (-1.5,0) (4,2) (2,0) | (0,0) (1,1) (1,0) (0.5,3): 8 pairs
    r2 = (struct.pack("<i", 16) + struct.pack("<8f", 0.0, -1.5, 4.0, 2.0, 0.0, 1.0, 1.0, 0.5)
          + struct.pack("<8i", 0, 0, 2, 0, 0, 1, 0, 3))
    assert p.read_bytes() == r1 + r2
    # double variant: negative word count, float64 reals, int32 labels
    q = tmp_path / "d.bin"
    with mille.MilleWriter(q, double=True) as w:
        w.mille([1.0, 0.0, 2.0], [-3.0], [7], residual=0.5, sigma=0.25)
        w.end()
    d1 = struct.pack("<i", -12) + struct.pack("<6d", 0.0, 0.5, 1.0, 2.0, 0.25, -3.0) + struct.pack("<6i", 0, 0, 1, 3, 0, 7)
    assert q.read_bytes() == d1
    recs = list(mille.read_mille(p))
    assert len(recs) == 2 and len(recs[0]) == 1 and len(recs[1]) == 2
    m = recs[1][1]
    assert (m.residual, m.sigma) == (0.0, 1.0)
    assert list(m.local_labels) == [1] and list(m.global_labels) == [3] and list(m.global_derivatives) == [0.5]


def test_writer_rejects_bad_input(tmp_path):
    with mille.MilleWriter(tmp_path / "x.bin") as w:
        with pytest.raises(ValueError):
            w.mille([1.0], [1.0], [0], residual=0.1, sigma=1.0)  # label 0
        with pytest.raises(ValueError):
            w.mille([1.0], [], [], residual=0.1, sigma=0.0)
        with pytest.raises(ValueError):
            w.mille([np.nan], [], [], residual=0.1, sigma=1.0)
    with pytest.raises(InputError):
        mille.write_mille(S.telescope(n_planes=6), None, tmp_path / "x.txt")


def _random_records(rng, n_rec, n_meas, n_loc, n_glob):
    recs = []
    for _ in range(n_rec):
        rec = []
        for _ in range(n_meas):
            loc = rng.normal(size=n_loc) * (rng.random(n_loc) < 0.6)
            ng = int(rng.integers(0, 5))
            lab = rng.choice(np.arange(1, n_glob + 1), size=ng, replace=False)
            gder = rng.normal(size=ng) * 10.0 ** rng.integers(-6, 3, size=ng)
            rec.append((loc, gder, lab, rng.normal() * 1e-2, rng.uniform(1e-3, 1.0)))
        recs.append(rec)
    return recs


@pytest.mark.parametrize("double", [False, True])
def test_round_trip_many_measurements(tmp_path, double):
    rng = np.random.default_rng(1)
    recs = _random_records(rng, 20, 300, 40, 5000)
    p = tmp_path / "r.bin"
    with mille.MilleWriter(p, double=double) as w:
        for k, rec in enumerate(recs):
            for loc, gder, lab, r, s in rec:
                w.mille(loc, gder, lab, residual=r, sigma=s)
            if k == 3:
                w.special([1.5, -2.0], [4, 0])  # skipped by the reader
            w.end()
    cast = (lambda x: np.asarray(x, float)) if double else (lambda x: np.asarray(x, np.float32).astype(float))
    back = list(mille.read_mille(p, with_format=True))
    assert len(back) == len(recs)
    for rec, (got, dbl) in zip(recs, back):
        assert dbl == double
        assert len(got) == len(rec)
        for (loc, gder, lab, r, s), m in zip(rec, got):
            assert m.residual == cast(r) and m.sigma == cast(s)
            nz = np.flatnonzero(cast(loc))
            assert np.array_equal(m.local_labels, nz + 1)
            assert np.array_equal(m.local_derivatives, cast(loc)[nz])
            np.testing.assert_array_equal(m.dense_local(len(loc)), cast(loc))
            keep = cast(gder) != 0
            assert np.array_equal(m.global_labels, lab[keep])
            assert np.array_equal(m.global_derivatives, cast(gder)[keep])


def test_truncated_file_is_an_input_error(tmp_path):
    p = tmp_path / "r.bin"
    with mille.MilleWriter(p) as w:
        w.mille([1.0, 2.0], [1.0], [5], residual=0.1, sigma=1.0)
        w.end()
    data = p.read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[:-3])
    with pytest.raises(InputError, match="truncated"):
        list(mille.read_mille(tmp_path / "cut.bin"))


# --------------------------------------------------------------------------------------
# pede's normal equations from the records (the independent truth)
# --------------------------------------------------------------------------------------

def _pede_system(path, n_par):
    """The global system C p = g that pede builds: per record the local least-squares
    fit, then C_gg - C_gl C_ll^-1 C_lg and g_g - C_gl C_ll^-1 g_l, summed over records."""
    C = np.zeros((n_par, n_par))
    g = np.zeros(n_par)
    chi2 = []
    corr = []
    for rec in mille.read_mille(path):
        nl = max(int(m.local_labels.max()) for m in rec if len(m.local_labels))
        Al = np.zeros((len(rec), nl))
        Ag = np.zeros((len(rec), n_par))
        z = np.array([m.residual for m in rec])
        w = np.array([1.0 / m.sigma ** 2 for m in rec])
        for i, m in enumerate(rec):
            Al[i, m.local_labels - 1] = m.local_derivatives
            np.add.at(Ag[i], m.global_labels - 1, m.global_derivatives)
        Cll = Al.T @ (w[:, None] * Al)
        Clg = Al.T @ (w[:, None] * Ag)
        X = np.linalg.solve(Cll, np.column_stack([Clg, Al.T @ (w * z)]))
        C += Ag.T @ (w[:, None] * Ag) - Clg.T @ X[:, :n_par]
        g += Ag.T @ (w * z) - Clg.T @ X[:, n_par]
        corr.append(np.abs(X[:, n_par]).max())
        chi2.append(float(np.sum(w * z * z)))
    return C, g, np.array(chi2), np.array(corr)


def _parse_constraints(path, n_par):
    """Constraint blocks (rows, values) and Measurement blocks (rows, values, sigmas)."""
    cons, meas = [], []
    cur = None
    for ln in open(path):
        s = ln.split("!")[0].split()
        if not s:
            continue
        if s[0].lower() == "constraint":
            cur = [np.zeros(n_par), float(s[1])]
            cons.append(cur)
        elif s[0].lower() == "measurement":
            cur = [np.zeros(n_par), float(s[1]), float(s[2])]
            meas.append(cur)
        else:
            cur[0][int(s[0]) - 1] += float(s[1])
    return cons, meas


def _cases(name):
    if name == "telescope":
        geo = S.telescope(n_planes=8)
        truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03, "Rz": 1e-3}, seed=5, exclude=("mod00", "mod07"))
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 300, seed=6, momentum=1.0)
        cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty", "Rz"], fix=["mod00", "mod07"])
    elif name == "tilted":
        # tilted pixels, all six dofs, scattering: Lagrange constraints on global modes, a survey penalty
        geo = S.telescope(n_planes=7, tilt=(0.2, -0.1))
        truth = moves.random_misalignment(geo, {"Tx": 0.02, "Ty": 0.02, "Rz": 1e-3}, seed=5, exclude=("mod00", "mod06"))
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 300, seed=6, momentum=2.0, divergence=0.05)
        cfg = AlignConfig(gradient="fixed", fix=["mod00", "mod06"], lagrange=[{"alignables": "all", "modes": ["Tz", "Rx", "Ry", "Szz"]}],
                          survey=[{"alignables": "mod03", "dofs": ["Tx"], "value": 0.01, "sigma": 0.05}])
    elif name == "velo":
        # R and phi sensors (non-linear measurements, iterated fits) in module alignables
        geo = scenarios.with_alignables(S.velo(n_stations=5), "modules")
        truth = moves.random_misalignment(geo, {"Tx": 0.01, "Ty": 0.01}, seed=5)
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 1500, seed=6, kind="vertex")
        cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty", "Rz"],
                          lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Rz", "Szx", "Szy"]}])
    elif name == "field":
        geo = S.telescope(n_planes=8, field=(0.0, 1.0, 0.0))
        truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03}, seed=5, exclude=("mod00", "mod07"))
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 300, seed=6, momentum=2.0)
        cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty"], fix=["mod00", "mod03", "mod07"])
    elif name == "velo_field":
        # R/phi sensors in a field, 0.5-5 GeV: the most non-linear fits (q/p, curved crossings)
        geo = scenarios.with_alignables(S.velo(n_stations=7, field=(0.0, 0.3, 0.0)), "modules")
        truth = moves.random_misalignment(geo, {"Tx": 0.01, "Ty": 0.01}, seed=5)
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 1500, seed=6, kind="vertex", momentum=(0.5, 5.0))
        cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty", "Rz"],
                          lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Rz", "Szx", "Szy"]}])
    elif name == "velo_six":
        # modules of an R and a phi sensor, all six dofs: a module's own rows and the kink
        # of its other sensor share its labels (one entry per label in a row)
        geo = scenarios.with_alignables(S.velo(n_stations=5), "modules")
        names = [a.name for a in geo.alignables]
        truth = moves.random_misalignment(geo, {"Tx": 0.01, "Ty": 0.01, "Tz": 0.05}, seed=5, exclude=(names[0], names[-1]))
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 1500, seed=6, kind="vertex")
        cfg = AlignConfig(gradient="fixed", fix=[names[0], names[-1]],
                          lagrange=[{"alignables": "all", "modes": ["Rz", "Szz"]}])
    elif name == "field_six":
        # a field and all six dofs: the moved kink's shift through curved transports
        geo = S.telescope(n_planes=8, field=(0.0, 1.0, 0.0))
        truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03, "Tz": 0.1}, seed=5, exclude=("mod00", "mod07"))
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 300, seed=6, momentum=2.0, divergence=0.05)
        cfg = AlignConfig(gradient="fixed", fix=["mod00", "mod03", "mod07"])
    return geo, hits, cfg


@pytest.mark.parametrize("case,gradient", [(c, "fixed") for c in ("telescope", "tilted", "velo", "field", "velo_field")]
                         + [(c, "profile") for c in ("tilted", "velo_six", "field_six")])
def test_pede_normal_equations_equal_kfalign_accumulation(tmp_path, case, gradient):
    """pede's system from the records equals kfalign's, and its solution kfalign's step
    to 1e-6 of an error; with gradient profile the hit rows carry the kinks that move with
    their sensors (theory 8.1), so pede solves the profile gradient with its M."""
    geo, hits, cfg = _cases(case)
    cfg.gradient = gradient
    # tilted: records written at start deltas (constraint and survey values shift to the corrections)
    start = {"mod02": [0.004, -0.003, 0.01, 2e-4, -1e-4, 3e-4], "mod04": [-0.002, 0.0, 0.0, 0.0, 0.0, 1e-4]} \
        if case == "tilted" else None
    path = tmp_path / "mp2.bin"
    res = mille.write_mille(geo, hits, path, config=cfg, double=True, start=start)
    params = res.parameters
    n = len(params)
    assert res.n_records > 50
    # kfalign's normal equations on the same tracks (same cut)
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    cur = moves.apply_deltas(geo, start or {}, frames=frames)
    acc = LocalBackend(geo, hits, cfg.fit).accumulate(cur, spec_arrays(cur, geo.alignables, frames, params), n,
                                                       res.chi2_ndf_cut, False, gradient=gradient)
    assert acc["tracks"] == res.tracks_used
    assert not any("pede solves" in nt for nt in res.notes)
    C, g, chi2, corr = _pede_system(path, n)
    # the local fit of every record at the written (fitted) track: no correction (in a
    # field too: the record is the last linearisation, whose minimum the fit's states are)
    assert corr.max() < 1e-7
    scale_M, scale_b = np.abs(acc["M"]).max(), np.abs(acc["b"]).max()
    assert np.abs(C - acc["M"]).max() < 1e-8 * scale_M
    assert np.abs(g + acc["b"]).max() < 1e-8 * scale_b  # pede: C p = g with g = -b
    if res.tracks_used == res.n_records:  # every track has derivatives: chi2 of hits and kinks
        assert abs(chi2.sum() - acc["chi2"]) < 1e-8 * acc["chi2"]

    # solving pede's system with the written constraints and survey gives kfalign's step
    files = res.files
    cons, meas = _parse_constraints(files["constraints"], n) if "constraints" in files else ([], [])
    for row, y, s in meas:
        C = C + np.outer(row, row) / s ** 2
        g = g + row * y / s ** 2
    k = len(cons)
    K = np.zeros((n + k, n + k))
    K[:n, :n] = C
    rhs = np.concatenate([g, [v for _, v in cons]])
    for j, (row, _) in enumerate(cons):
        K[n + j, :n] = row
        K[:n, n + j] = row
    p = np.linalg.solve(K, rhs)[:n]
    ref = align(geo, hits, config=cfg, iterations=1, start=start)
    assert ref.parameters == params
    got = mille.pede_deltas({i + 1: (v, 0.0) for i, v in enumerate(p)}, params, start=start)
    want = moves.params_from_deltas(params, ref.deltas)
    # the same step to 1e-6 of an error (1e-11 to 1e-10 measured; velo_field 2e-7, where a
    # weak mode amplifies the filter's rounding: 7e-6 before the passes after the first
    # took a prior 100 errors wide instead of the seed's 10 mm, 0.1, 1/GeV)
    diff = np.abs(moves.params_from_deltas(params, got) - want)
    print(f"{case}: pede - kfalign step, largest in errors {np.max(diff / ref.errors):.1e}")
    assert np.all(diff < 1e-6 * ref.errors)


def test_record_chi2_and_zero_local_correction_per_track():
    # strong scattering, tilted pixels: each record's chi2 at the fitted track is the
    # track's chi2 (hits + kinks) and the local normal equations vanish there
    geo = S.telescope(n_planes=9, tilt=(0.15, 0.1), x_over_x0=0.02)
    hits, _ = S.simulate_tracks(geo, 40, seed=3, momentum=0.5)
    params = [(a.name, d) for a in geo.alignables[1:] for d in ("Tx", "Ty", "Rz")]
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = spec_arrays(geo, geo.alignables, frames, params)
    prep = prepare(geo, hits, FitOptions())
    det = build_detector(geo)
    n_done = 0
    batch = track_batch(prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q)
    spec_core = _core.AlignSpec(*spec, len(params), gradient="fixed")
    for t in range(len(prep.event)):
        mdl = det.track_model(batch, spec_core, track=t, **FitOptions().core_kwargs())
        if mdl["status"] != 0:
            continue
        rec = mille.track_record(mdl)
        n_site = len(mdl["site_z"])
        assert rec.n_kinks == n_site - 1  # every plane scatters
        assert rec.n_local == 4 + 2 * rec.n_kinks
        assert abs(rec.chi2 - mdl["chi2"]) < 1e-9 * max(mdl["chi2"], 1.0)
        w = 1.0 / rec.sigma ** 2
        gl = rec.local.T @ (w * rec.residual)
        Cll = rec.local.T @ (w[:, None] * rec.local)
        dq = np.linalg.solve(Cll, gl)
        assert np.abs(dq).max() < 1e-8
        # the measurements as written (sparse) are those of the arrays
        ms = rec.measurements()
        assert sum(m.local_labels.size for m in ms) == np.count_nonzero(rec.local)
        n_done += 1
    assert n_done > 30


def test_float_records_give_the_normal_equations_to_float_precision(tmp_path):
    geo, hits, cfg = _cases("telescope")
    rd = mille.write_mille(geo, hits, tmp_path / "d.bin", config=cfg, double=True, steering=False)
    rf = mille.write_mille(geo, hits, tmp_path / "f.bin", config=cfg, double=False, steering=False)
    assert rf.files == {} and not (tmp_path / "f_steer.txt").exists()
    n = len(rd.parameters)
    Cd, gd, _, _ = _pede_system(tmp_path / "d.bin", n)
    Cf, gf, _, _ = _pede_system(tmp_path / "f.bin", n)
    assert np.abs(Cf - Cd).max() < 1e-4 * np.abs(Cd).max()
    assert np.abs(gf - gd).max() < 1e-3 * np.abs(gd).max()
    assert (tmp_path / "f.bin").stat().st_size < (tmp_path / "d.bin").stat().st_size


# --------------------------------------------------------------------------------------
# steering, parameter and constraint files; pede results; the CLI
# --------------------------------------------------------------------------------------

def test_steering_parameter_and_constraint_files(tmp_path):
    geo, hits, cfg = _cases("tilted")
    res = mille.write_mille(geo, hits, tmp_path / "mp2.bin", config=cfg, start={"mod02": [0.01, 0, 0, 0, 0, 0]})
    params = res.parameters
    n = len(params)
    # labels: 1-based over the free parameters in kfalign.align's order; fixed ones absent
    names = [a.name for a in geo.alignables if a.name not in ("mod00", "mod06")]
    assert params == [(nm, d) for nm in names for d in ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz")]
    lines = [ln for ln in open(res.files["parameters"]) if ln.strip()]
    assert lines[0].split()[0] == "Parameter"
    rows = [ln.split("!") for ln in lines[1:]]
    assert [int(r[0].split()[0]) for r in rows] == list(range(1, n + 1))
    assert all([float(x) for x in r[0].split()[1:3]] == [0.0, 0.0] for r in rows)
    assert [r[1].strip() for r in rows] == [f"{a}.{d}" for a, d in params]
    steer = open(res.files["steering"]).read().split("\n")
    assert steer[1:5] == ["Cfiles", "mp2.bin", "mp2_parameters.txt", "mp2_constraints.txt"]
    assert "method inversion 1 0.001" in steer and "end" in steer
    assert any(ln.split("!")[0].split() == ["entries", "1", "1"] for ln in steer)
    # the Lagrange rows are those of kfalign.moves.mode_constraints on the total deltas, on
    # the corrections through the start's Jacobian (mod02 moved by 0.01 in x: a rotation
    # correction about its frame origin moves its Ty and Tz); values on the corrections
    mnames, G = moves.mode_constraints(geo, names, params, ["Tz", "Rx", "Ry", "Szz"])
    cons, meas = _parse_constraints(res.files["constraints"], n)
    assert len(cons) == len(mnames) == len(res.constraints)
    alpha0 = np.zeros(n)
    alpha0[params.index(("mod02", "Tx"))] = 0.01
    J = np.eye(n)
    i0 = params.index(("mod02", "Tx"))
    J[i0:i0 + 6, i0:i0 + 6] = moves.compose_jacobian([0.01, 0, 0, 0, 0, 0])
    assert J[i0 + 1, i0 + 5] == 0.01 and J[i0 + 2, i0 + 4] == -0.01
    for (row, val), grow in zip(cons, G):
        np.testing.assert_allclose(row, grow @ J, rtol=1e-15, atol=1e-18)
        assert val == pytest.approx(-grow @ alpha0, abs=1e-15)
    assert len(meas) == 1
    row, y, s = meas[0]
    assert np.flatnonzero(row).tolist() == [params.index(("mod03", "Tx"))] and row.max() == 1.0
    assert (y, s) == (0.01, 0.05)
    lab = json.load(open(res.files["labels"]))
    assert lab["parameters"] == [f"{a}.{d}" for a, d in params] and lab["start"]["mod02"][0] == 0.01


def test_pede_result_to_deltas(tmp_path):
    params = [("mod01", "Tx"), ("mod01", "Rz"), ("mod02", "Ty")]
    (tmp_path / "millepede.res").write_text(
        " Parameter   ! first 3 elements per line are significant (if used as input)\n"
        "          1  0.12000000E-01  0.0000     0.12000000E-01  0.10000000E-02\n"
        "          2 -0.50000000E-03  0.0000    -0.50000000E-03  0.20000000E-04\n"
        "          3  0.30000000E-02 -1.0000\n")
    r = mille.read_pede_result(tmp_path / "millepede.res")
    assert r[1] == (0.012, 0.001) and np.isnan(r[3][1])
    d = mille.pede_deltas(tmp_path / "millepede.res", params, start={"mod01": [0.001, 0, 0, 0, 0, 0]})
    np.testing.assert_allclose(d["mod01"], moves.compose([0.001, 0, 0, 0, 0, 0], [0.012, 0, 0, 0, 0, -5e-4]))
    np.testing.assert_allclose(d["mod02"], [0, 0.003, 0, 0, 0, 0])


def test_cli_run(tmp_path, capsys):
    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 200, seed=2)
    write_geometry(geo, tmp_path / "g.yaml")
    write_hits(hits, tmp_path / "h.parquet")
    (tmp_path / "align.yaml").write_text(
        "constraints:\n  fix: [mod00, mod05]\n  lagrange:\n    - {alignables: all, modes: [Rz]}\n")
    parser = argparse.ArgumentParser()
    mille.add_arguments(parser)
    args = parser.parse_args(["--geometry", str(tmp_path / "g.yaml"), "--hits", str(tmp_path / "h.parquet"),
                              "--out", str(tmp_path / "mp2.bin"),
                              "--config", str(tmp_path / "align.yaml"), "--dofs", "Tx,Ty,Rz", "--double"])
    assert mille.run(args) == 0
    text = capsys.readouterr().out
    assert "200 records" in text and "12 global labels" in text and "pede mp2_steer.txt" in text
    recs = list(mille.read_mille(tmp_path / "mp2.bin", with_format=True))
    assert len(recs) == 200 and all(dbl for _, dbl in recs)
    labels = {int(x) for rec, _ in recs for m in rec for x in m.global_labels}
    assert labels == set(range(1, 13))
    cons, _ = _parse_constraints(tmp_path / "mp2_constraints.txt", 12)
    assert len(cons) == 1


def test_alignables_with_too_few_hits_are_fixed_as_in_align(tmp_path):
    from kfalign.io import Hits

    geo = S.telescope(n_planes=7)
    hits, _ = S.simulate_tracks(geo, 300, seed=4)
    # mod03 keeps the hits of 5 tracks only
    keep = (hits.module != 3) | (hits.event < 5)
    cols = {c: getattr(hits, c)[keep] for c in ("event", "track", "module", "u", "v", "sigma_u", "sigma_v", "p", "q",
                                                 "vertex")}
    hits = Hits(**cols)
    cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty"], fix=["mod00", "mod06"])
    res = mille.write_mille(geo, hits, tmp_path / "mp2.bin", config=cfg, double=True)
    ref = align(geo, hits, config=cfg, iterations=1)
    assert res.fixed_low_hits == ref.fixed_low_hits == ["mod03"]
    assert res.parameters == ref.parameters and ("mod03", "Tx") not in res.parameters
    assert "mod03" not in open(res.files["parameters"]).read()
    n = len(res.parameters)
    C, g, _, _ = _pede_system(tmp_path / "mp2.bin", n)
    p = np.linalg.solve(C, g)
    step = moves.params_from_deltas(ref.parameters, ref.deltas)
    assert np.abs(p - step).max() < 1e-6 * np.abs(step).max()


# --------------------------------------------------------------------------------------
# vertex records: one record per accepted vertex
# --------------------------------------------------------------------------------------

JPSI = {"mother": 3.0969, "daughters": [0.10566, 0.10566]}


def _vertex_case(name):
    """Geometry, hits and a config with a vertex constraint. VELO events have forward and
    backward tracks (reference site first or last) and R/phi sensors; the field cases fit
    q/p (D = 5)."""
    from kfalign.align import VertexOptions
    if name.startswith("velo"):
        field = (0.0, 0.3, 0.0) if name == "velo_field" else None
        geo = scenarios.with_alignables(S.velo(n_stations=7, field=field), "modules")
        truth = moves.random_misalignment(geo, {"Tx": 0.01, "Ty": 0.01}, seed=5)
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 700, seed=6, kind="vertex",
                                    tracks_per_vertex=(2, 12))
        bs = {"x": 0.0, "y": 0.0, "sigma_x": 0.03, "sigma_y": 0.05} if name == "velo_beamspot" else None
        cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty", "Rz"], vertex=VertexOptions(max_chi2_ndf=1e6, beam_spot=bs))
    elif name == "telescope_field_backward":
        # vertices downstream of a telescope in a field: backward tracks, reference site last
        geo = S.telescope(n_planes=7, half_size=(40.0, 40.0), field=(0.0, 1.0, 0.0))
        hits, _ = S.simulate_tracks(geo, 200, seed=3, kind="vertex", beam_spot_center=(0.5, -0.3, 180.0),
                                    beam_spot=(0.05, 0.05, 1.0), tracks_per_vertex=(2, 5), eta_range=(2.6, 3.4),
                                    backward_fraction=1.0, momentum=(1.0, 3.0))
        cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty"], fix=["mod00"],
                          vertex=VertexOptions(max_chi2_ndf=1e6, beam_spot={"x": 0.5, "y": -0.3, "sigma_x": 0.05,
                                                                             "sigma_y": 0.05}))
    elif name == "decay_mass":
        geo = S.telescope(n_planes=10, spacing=50.0, half_size=(80.0, 80.0), field=[0.0, 1.0, 0.0])
        hits, _ = S.simulate_tracks(geo, 400, seed=2, kind="decay", beam_spot_center=(0, 0, -150),
                                    eta_range=(2.5, 3.2), momentum=(20, 60))
        # fitted to their fixed point (the default tolerance stops a pass earlier, off it by
        # a step far below the errors, which the two constructions compared here treat
        # differently at 1e-9: q/p known to tens of percent moves the transports)
        cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty", "Rz"], fix=["mod00"], vertex=VertexOptions(max_chi2_ndf=1e6, mass=JPSI),
                          fit=FitOptions(tol_chi2=1e-9))
    elif name == "decay_mass_low_ndf":
        # tracks of 3-10 hits (ndf 1-15): q/p of some known to tens of percent, where a
        # Gauss-Newton with the constraint linearised cycled off the mass surface
        geo = S.telescope(n_planes=10, spacing=50.0, half_size=(80.0, 80.0), field=[0.0, 1.0, 0.0])
        hits, _ = S.simulate_tracks(geo, 7000, seed=3, kind="decay", beam_spot_center=(0, 0, -150),
                                    eta_range=(2.5, 3.2), momentum=(20, 60), efficiency=0.35, min_hits=3)
        # fitted to their fixed point (the default tolerance stops a pass earlier, off it by
        # a step far below the errors, which the two constructions compared here treat
        # differently at 1e-9: q/p known to tens of percent moves the transports)
        cfg = AlignConfig(gradient="fixed", dofs=["Tx", "Ty", "Rz"], fix=["mod00"], vertex=VertexOptions(max_chi2_ndf=1e6, mass=JPSI),
                          fit=FitOptions(tol_chi2=1e-9))
    return geo, hits, cfg


def _kfalign_vertex_acc(geo, hits, cfg, res):
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    be = LocalBackend(geo, hits, cfg.fit, vertex=cfg.vertex)
    return be.accumulate(geo, spec_arrays(geo, geo.alignables, frames, res.parameters), len(res.parameters),
                         res.chi2_ndf_cut, False, gradient="fixed")


# M of vertex records against kfalign's (see test_vertex_records_give_kfalign_vertex_normal_equations)
VERTEX_M_RTOL = 3e-5


@pytest.mark.parametrize("case", ["velo", "velo_beamspot", "velo_field", "telescope_field_backward", "decay_mass",
                                  "decay_mass_low_ndf"])
def test_vertex_records_give_kfalign_vertex_normal_equations(tmp_path, case):
    """pede's reduced system from the vertex records (all local parameters of each record
    eliminated) is kfalign's vertex-constrained b, and its M to 3e-5."""
    from kfalign.align import VERTEX_STATUS
    geo, hits, cfg = _vertex_case(case)
    path = tmp_path / "mp2.bin"
    res = mille.write_mille(geo, hits, path, config=cfg, double=True)
    n = len(res.parameters)
    acc = _kfalign_vertex_acc(geo, hits, cfg, res)
    vs = np.bincount(acc["vertex_status"], minlength=4)
    assert res.vertex_status.get("used", 0) == vs[0] == res.vertex_records >= 15
    assert {k: v for k, v in res.vertex_status.items() if k in VERTEX_STATUS} == \
        {VERTEX_STATUS[k]: int(c) for k, c in enumerate(vs) if c}
    assert acc["tracks"] == res.tracks_used
    # single-track records for the tracks outside vertices; one record per vertex
    assert res.n_records == res.vertex_records + (res.tracks_used - int(acc["vertex_ntracks"][acc["vertex_status"] == 0].sum()))
    C, g, chi2, corr = _pede_system(path, n)
    assert corr.max() < 1e-6  # written at the vertex-constrained solution
    dM = np.abs(C - acc["M"]).max() / np.abs(acc["M"]).max()
    db = np.abs(g + acc["b"]).max() / np.abs(acc["b"]).max()
    print(f"{case}: max relative difference M {dM:.2e}, b {db:.2e}")
    # b exactly; M to the difference of the derivatives' points: a record carries one set,
    # at its written point (the vertex-updated states, where b is taken), while kfalign's
    # M takes them at the tracks' own states (with the track model: rigid moves of
    # everything stay exactly in its null space)
    assert db < 1e-9 and dM < VERTEX_M_RTOL
    # chi2 of the records: the tracks' and the vertices' (beam spot included)
    assert abs(chi2.sum() - acc["chi2"]) < 1e-8 * acc["chi2"]
    assert res.ndf == acc["ndf"]
    # the vertex adds information: the single-track system differs
    single = LocalBackend(geo, hits, cfg.fit).accumulate(
        geo, spec_arrays(geo, geo.alignables, {a.name: moves.alignable_frame(geo, a) for a in geo.alignables},
                          res.parameters), n, res.chi2_ndf_cut, False, gradient="fixed")
    assert np.abs(single["b"] - acc["b"]).max() > 1e-6 * np.abs(acc["b"]).max()


def _groups(geo, hits, cfg, params):
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    be = LocalBackend(geo, hits, cfg.fit, vertex=cfg.vertex)
    spec = spec_arrays(geo, geo.alignables, frames, params)
    plane, m, s, off, p, q = be.hit_args
    G = be.groups
    for g in range(len(G) - 1):
        t0, t1 = G[g], G[g + 1]
        if t1 - t0 < 2:
            continue
        a, b = off[t0], off[t1]
        yield (plane[a:b], m[a:b], s[a:b], off[t0:t1 + 1] - a, p[t0:t1], q[t0:t1]), spec


@pytest.mark.parametrize("case", ["velo_beamspot", "telescope_field_backward"])
def test_vertex_record_is_the_constrained_fit_of_its_tracks(case):
    """Per vertex: the record's hit residuals are the constrained residuals r' of
    det.vertex_fit, its local fit's covariance of the hit predictions is H C' H^T
    (blocks between tracks included), and its chi2 is the tracks' plus the vertex's."""
    geo, hits, cfg = _vertex_case(case)
    bs = cfg.vertex.core_kwargs(geo)["beamspot"]
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty")]
    det = build_detector(geo)
    core = cfg.fit.core_kwargs()
    n_done, sites, n_mat_total = 0, set(), 0
    for args, spec in _groups(geo, hits, cfg, params):
        vm = det.vertex_model(track_batch(*args), _core.AlignSpec(*spec, len(params), gradient="fixed"),
                              _core.VertexOptions(beamspot=bs), **core)
        if vm["vertex_status"] != 0 or len(vm["vertex_tracks"]) != len(args[4]):
            continue
        rec = mille.vertex_record(vm, beamspot=bs)
        out = det.vertex_fit(track_batch(*args), _core.VertexOptions(beamspot=bs), **core)
        r = rec.residual[rec.is_hit]
        np.testing.assert_allclose(r, out["residual"], rtol=0, atol=1e-9 * np.abs(r).max())
        w = 1.0 / rec.sigma ** 2
        Cll = rec.local.T @ (w[:, None] * rec.local)
        Ah = rec.local[rec.is_hit]
        hch = Ah @ np.linalg.solve(Cll, Ah.T)
        np.testing.assert_allclose(hch, out["HCH"], rtol=0, atol=1e-9 * np.abs(out["HCH"]).max())
        assert abs(rec.chi2 - (out["chi2_tracks"].sum() + out["chi2_vertex"])) < 1e-9 * rec.chi2
        assert rec.local_correction < 10.0  # the fitted tracks were a sensible start
        # one vertex (3), per track its directions, material kinks and own kinks
        D = vm["F_tot"].shape[1]
        n_own = sum(mille.track_record(t).n_local - D for t in vm["tracks"])
        n_mat = sum(mille._kink_factor(Q).shape[1] for Q in vm["kink_Q"])
        assert rec.n_local == 3 + (D - 2) * len(args[4]) + n_mat + n_own
        for t, s in zip(vm["tracks"], vm["ref_site"]):
            sites.add("first" if s == 0 else "last" if s == len(t["site_z"]) - 1 else "middle")
        n_mat_total += n_mat
        n_done += 1
    assert n_done >= 10
    # forward tracks start at the vertex (x_0 = x_ref); backward ones end there (x_0 through
    # the track's own transports); material between the reference site and the vertex
    assert sites == ({"last"} if case == "telescope_field_backward" else {"first", "last"})
    assert n_mat_total > 0


def test_rejected_vertices_release_their_tracks(tmp_path):
    """A tight vertex cut rejects some vertices: their tracks are written as single-track
    records, and the counts are kfalign's vertex statistics."""
    from kfalign.align import VertexOptions
    geo, hits, cfg = _vertex_case("velo")
    cfg.vertex = VertexOptions(max_chi2_ndf=1.2)
    res = mille.write_mille(geo, hits, tmp_path / "mp2.bin", config=cfg, double=True)
    acc = _kfalign_vertex_acc(geo, hits, cfg, res)
    vs = np.bincount(acc["vertex_status"], minlength=4)
    assert vs[0] >= 5 and vs[2] >= 5  # used and rejected for chi2
    assert res.vertex_status["used"] == vs[0] and res.vertex_status["vertex chi2/ndf above the cut"] == vs[2]
    in_vertex = int(acc["vertex_ntracks"][acc["vertex_status"] == 0].sum())
    recs = list(mille.read_mille(tmp_path / "mp2.bin"))
    assert len(recs) == res.n_records == vs[0] + res.tracks_used - in_vertex
    # a single-track record has x_0 and kinks, a vertex record several tracks' worth
    n = len(res.parameters)
    C, g, _, _ = _pede_system(tmp_path / "mp2.bin", n)
    assert np.abs(C - acc["M"]).max() < VERTEX_M_RTOL * np.abs(acc["M"]).max()  # see above
    assert np.abs(g + acc["b"]).max() < 1e-9 * np.abs(acc["b"]).max()
    # a looser cut accepts more vertices: fewer records
    cfg.vertex = VertexOptions(max_chi2_ndf=1e6)
    loose = mille.write_mille(geo, hits, tmp_path / "l.bin", config=cfg, steering=False)
    assert loose.vertex_records > res.vertex_records and loose.n_records < res.n_records


@pytest.mark.parametrize("double", [False, True])
def test_vertex_records_round_trip(tmp_path, double):
    geo, hits, cfg = _vertex_case("velo_beamspot")
    bs = cfg.vertex.core_kwargs(geo)["beamspot"]
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty", "Rz")]
    det = build_detector(geo)
    cast = (lambda x: np.asarray(x, float)) if double else (lambda x: np.asarray(x, np.float32).astype(float))
    recs = []
    for args, spec in _groups(geo, hits, cfg, params):
        vm = det.vertex_model(track_batch(*args), _core.AlignSpec(*spec, len(params), gradient="fixed"),
                              _core.VertexOptions(beamspot=bs), **cfg.fit.core_kwargs())
        if vm["vertex_status"] == 0:
            recs.append(mille.vertex_record(vm, beamspot=bs))
        if len(recs) == 5:
            break
    p = tmp_path / "v.bin"
    with mille.MilleWriter(p, double=double) as w:
        for rec in recs:
            w.add_encoded(*rec.encoded(double))
            w.end()
    back = list(mille.read_mille(p, with_format=True))
    assert len(back) == len(recs)
    for rec, (got, dbl) in zip(recs, back):
        assert dbl == double
        want = rec.measurements()
        assert len(got) == len(want) == len(rec.residual)
        for a, b in zip(want, got):
            keep_l = cast(a.local_derivatives) != 0
            keep_g = cast(a.global_derivatives) != 0
            assert b.residual == cast(a.residual) and b.sigma == cast(a.sigma)
            np.testing.assert_array_equal(b.local_labels, a.local_labels[keep_l])
            np.testing.assert_array_equal(b.local_derivatives, cast(a.local_derivatives)[keep_l])
            np.testing.assert_array_equal(b.global_labels, a.global_labels[keep_g])
            np.testing.assert_array_equal(b.global_derivatives, cast(a.global_derivatives)[keep_g])
    # float records: the same normal equations to float precision
    if not double:
        rd = mille.write_mille(geo, hits, tmp_path / "d.bin", config=cfg, double=True, steering=False)
        rf = mille.write_mille(geo, hits, tmp_path / "f.bin", config=cfg, double=False, steering=False)
        Cd, gd, _, _ = _pede_system(tmp_path / "d.bin", len(rd.parameters))
        Cf, gf, _, _ = _pede_system(tmp_path / "f.bin", len(rf.parameters))
        assert np.abs(Cf - Cd).max() < 1e-4 * np.abs(Cd).max()
        assert np.abs(gf - gd).max() < 1e-3 * np.abs(gd).max()


def test_vertex_mass_constraint_needs_a_field_and_vertex_cli(tmp_path, capsys):
    from kfalign.align import VertexOptions
    geo, hits, cfg = _vertex_case("velo")
    cfg.vertex = VertexOptions(mass=JPSI)
    with pytest.raises(InputError, match="mass constraint: needs a magnetic field"):
        mille.write_mille(geo, hits, tmp_path / "x.bin", config=cfg)
    assert not (tmp_path / "x.bin").exists()
    # the CLI: --vertex-constraint writes vertex records and says so
    write_geometry(geo, tmp_path / "g.yaml")
    write_hits(hits, tmp_path / "h.parquet")
    parser = argparse.ArgumentParser()
    mille.add_arguments(parser)
    args = parser.parse_args(["--geometry", str(tmp_path / "g.yaml"), "--hits", str(tmp_path / "h.parquet"),
                              "--out", str(tmp_path / "mp2.bin"), "--dofs", "Tx,Ty", "--vertex-constraint"])
    assert mille.run(args) == 0
    text = capsys.readouterr().out
    assert "vertices:" in text and "used:" in text
    nv = int(text.split("vertices: ")[1].split(" records")[0])
    assert nv >= 15


def test_beamspot_whitening():
    c, W = mille._beamspot_whitening((0.1, -0.2, 0.03, 0.05))
    np.testing.assert_array_equal(c, [0.1, -0.2])
    np.testing.assert_allclose(W, np.diag([1 / 0.03, 1 / 0.05]), rtol=1e-15)
    # a correlated spot: the rows W (b - v) give chi2 = (b - v)^T cov^-1 (b - v)
    cov = np.array([[9e-4, 6e-4], [6e-4, 2.5e-3]])
    c, W = mille._beamspot_whitening(((0.1, -0.2), cov))
    d = np.array([0.02, -0.07])
    assert abs(np.sum((W @ d) ** 2) - d @ np.linalg.solve(cov, d)) < 1e-12 * (d @ np.linalg.solve(cov, d))
    with pytest.raises(ValueError, match="not positive definite"):
        mille._beamspot_whitening(((0.0, 0.0), [[1e-3, 2e-3], [2e-3, 1e-3]]))


def test_records_say_which_gradient_pede_solves(tmp_path):
    """Track records carry the moving kinks: pede solves profile (the default marginal
    gradient's correction has no place in a record: a note says so); vertex records carry
    the measurement derivatives (pede solves fixed); gradient fixed or profile: no note."""
    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 200, seed=4)
    kw = dict(dofs=["Tx", "Ty", "Tz"], fix=["mod00", "mod05"])
    res = mille.write_mille(geo, hits, tmp_path / "m.bin", config=AlignConfig(**kw))
    assert any("pede solves solver.gradient profile, not 'marginal'" in n for n in res.notes)
    for g in ("fixed", "profile"):
        res = mille.write_mille(geo, hits, tmp_path / f"{g}.bin", config=AlignConfig(gradient=g, **kw))
        assert not any("pede solves" in n for n in res.notes)
    geo = S.velo(n_stations=4)
    hits, _ = S.simulate_tracks(geo, 600, seed=4, kind="vertex")
    res = mille.write_mille(geo, hits, tmp_path / "v.bin", config=AlignConfig(gradient="profile", vertex=VertexOptions(),
                                                                             dofs=["Tx", "Ty"]))
    assert any("vertex records carry the measurement derivatives: pede solves solver.gradient fixed" in n for n in res.notes)


@pytest.mark.parametrize("case", ["velo_beamspot", "velo_field", "telescope_field_backward", "decay_mass_low_ndf"])
def test_rust_vertex_records_are_the_python_reference(tmp_path, case):
    """Per vertex, the record `Detector.vertex_record` builds (what write_mille writes)
    and the Python reference (`mille.vertex_record` of `det.vertex_model`) give pede the
    same reduced system and chi2 (kink columns may differ in sign or rotation: the
    comparison is of what pede derives from a record). The Rust record is written at
    its minimum without a local solve (from the vertex fit and the tracks' global
    covariance): the local fit moves it by nothing, and its chi2 is the tracks' and the
    vertex's (the minimum of the joint chi2 is the vertex fit's)."""
    geo, hits, cfg = _vertex_case(case)
    vkw = cfg.vertex.core_kwargs(geo)
    bs = vkw.get("beamspot")
    bs_rust = None
    if bs is not None:
        c, w = mille._beamspot_whitening(bs)
        bs_rust = [c[0], c[1]] + list(np.ravel(w))
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty")]
    det = build_detector(geo)
    core = cfg.fit.core_kwargs()
    vcore = _core.VertexOptions(**vkw)
    n, corrections = 0, []
    with open(tmp_path / "rust.bin", "wb") as fr, open(tmp_path / "py.bin", "wb") as fp, \
            mille.MilleWriter(fr, double=True) as wr, mille.MilleWriter(fp, double=True) as wp:
        for args, spec in _groups(geo, hits, cfg, params):
            sc = _core.AlignSpec(*spec, len(params), gradient="fixed")
            vr = det.vertex_record(track_batch(*args), sc, vcore, 1e6, beamspot=bs_rust, double=True, check=True,
                                   **core)
            if "reals" not in vr or not vr["has_derivatives"]:
                continue
            corrections.append(vr["local_correction"])
            vt = np.asarray(vr["vertex_tracks"])
            joint = float(np.sum(vr["track_chi2"][vt])) + float(vr["vertex_chi2"])
            assert abs(vr["record_chi2"] - joint) < 1e-7 * max(1.0, joint)
            vm = det.vertex_model(track_batch(*args), sc, vcore, max_chi2_ndf=1e6, **core)
            rec = mille.vertex_record(vm, beamspot=bs)
            assert abs(vr["record_chi2"] - rec.chi2) < 1e-9 * max(1.0, rec.chi2)
            wr.add_encoded(vr["reals"], vr["ints"])
            wr.end()
            wp.add_encoded(*rec.encoded(True))
            wp.end()
            n += 1
            if n == 40:
                break
    assert n >= 10
    print(f"{case}: {n} vertices, largest local correction {max(corrections):.1e}")
    assert max(corrections) < 1e-7
    Cr, gr, chi2r, corr = _pede_system(tmp_path / "rust.bin", len(params))
    Cp, gp, chi2p, _ = _pede_system(tmp_path / "py.bin", len(params))
    assert corr.max() < 1e-6  # written at the local minimum
    np.testing.assert_allclose(chi2r, chi2p, rtol=1e-9)
    assert np.abs(Cr - Cp).max() < 1e-9 * np.abs(Cp).max()
    assert np.abs(gr - gp).max() < 1e-9 * np.abs(gp).max()


@pytest.mark.parametrize("case", ["velo_beamspot", "decay_mass_low_ndf"])
def test_all_vertex_records_at_once_are_the_per_vertex_records(case):
    """`Detector.vertex_records` (what write_mille calls: every group at once, in
    parallel) gives per group the outcomes and, byte for byte, the record that
    `Detector.vertex_record` gives for that group alone; the same with 1 and 2 threads."""
    geo, hits, cfg = _vertex_case(case)
    vkw = cfg.vertex.core_kwargs(geo)
    bs = None
    if vkw.get("beamspot") is not None:
        c, w = mille._beamspot_whitening(vkw["beamspot"])
        bs = [c[0], c[1]] + list(np.ravel(w))
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty")]
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = _core.AlignSpec(*spec_arrays(geo, geo.alignables, frames, params), len(params), gradient="fixed")
    be = LocalBackend(geo, hits, cfg.fit, vertex=cfg.vertex)
    det, core, vcore = build_detector(geo), cfg.fit.core_kwargs(), _core.VertexOptions(**vkw)
    plane, m, s, off, p, q = be.hit_args
    G = np.asarray(be.groups, np.int64)
    cut = 25.0  # some tracks are outliers
    for double in (False, True):
        one = det.vertex_records(track_batch(*be.hit_args), G, spec, vcore, cut, beamspot=bs, double=double,
                                 threads=1, **core)
        two = det.vertex_records(track_batch(*be.hit_args), G, spec, vcore, cut, beamspot=bs, double=double,
                                 threads=2, **core)
        for k in one:
            np.testing.assert_array_equal(one[k], two[k], err_msg=k)
        n_rec, po, bo = 0, one["track_planes_offsets"], one["bytes_offsets"]
        for g in range(len(G) - 1):
            t0, t1 = int(G[g]), int(G[g + 1])
            if t1 - t0 < 2:
                assert not one["has_record"][g]
                continue
            a, b = off[t0], off[t1]
            vr = det.vertex_record(track_batch(plane[a:b], m[a:b], s[a:b], off[t0:t1 + 1] - a, p[t0:t1], q[t0:t1]),
                                   spec, vcore, cut, beamspot=bs, double=double, **core)
            assert one["vertex_status"][g] == vr["vertex_status"]
            np.testing.assert_array_equal(one["track_status"][t0:t1], vr["track_status"])
            np.testing.assert_array_equal(one["track_chi2"][t0:t1], vr["track_chi2"])
            np.testing.assert_array_equal(np.flatnonzero(one["in_vertex"][t0:t1]), vr["vertex_tracks"])
            np.testing.assert_array_equal(one["track_planes"][po[t0]:po[t1]], vr["track_planes"])
            assert bool(one["has_record"][g]) == ("reals" in vr)
            if "reals" in vr and vr["has_derivatives"]:
                reals = np.concatenate([[0.0], vr["reals"]])
                ints = np.concatenate([[0], vr["ints"]]).astype(np.int32)
                assert bytes(one["bytes"][bo[g]:bo[g + 1]]) == mille._encode(reals, ints, double)
                assert one["measurements"][g] == np.sum(vr["ints"] == 0) // 2
                n_rec += 1
            else:
                assert bo[g] == bo[g + 1]
        assert n_rec >= 10


def test_all_vertex_records_refuse_bad_groups():
    """Group offsets that do not rise strictly from 0 to the number of tracks are a
    clear error, as for the accumulation."""
    geo, hits, cfg = _vertex_case("velo_beamspot")
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty")]
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = _core.AlignSpec(*spec_arrays(geo, geo.alignables, frames, params), len(params), gradient="fixed")
    be = LocalBackend(geo, hits, cfg.fit, vertex=cfg.vertex)
    det, vcore = build_detector(geo), _core.VertexOptions(**cfg.vertex.core_kwargs(geo))
    nt = len(be.hit_args[3]) - 1
    for bad in ([0, 5, 3, nt], [1, nt], [0, nt - 1], [0, 2, 2, nt]):
        with pytest.raises(ValueError, match="groups must rise strictly from 0 to the number of tracks"):
            det.vertex_records(track_batch(*be.hit_args), np.asarray(bad, np.int64), spec, vcore, 25.0)
