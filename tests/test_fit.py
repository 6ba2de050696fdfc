"""The track fit on a detector, against the simulation's truth and the numpy reference smoother."""
import numpy as np
import pytest
from scipy import stats

from kfalign import simulate as S
from kfalign.errors import InputError
from kfalign.fit import FitOptions, fit
from kfalign.io import Hits
from kfalign.kalman import smooth


def _first_site_truth(truth):
    """Index of each track's lowest-z hit (the fit's first site)."""
    order = np.lexsort((truth.z, truth.hit_track))
    first = np.ones(len(order), bool)
    first[1:] = truth.hit_track[order][1:] != truth.hit_track[order][:-1]
    return order[first]


def _param_pulls(res, truth):
    first = _first_site_truth(truth)
    st, cv, zf = res.tracks["state"], res.tracks["covariance"], res.tracks["z"]
    d = st.shape[1]
    dz = truth.z[first] - zf
    fitted = st.copy()
    fitted[:, 0] += st[:, 2] * dz
    fitted[:, 1] += st[:, 3] * dz
    true = truth.state[first][:, :d]
    return (fitted - true) / np.sqrt(np.einsum("nii->ni", cv))


CASES = {
    "pixel": (lambda: S.telescope(), dict(), 4000),
    "strip-tilted": (lambda: S.telescope(measurement="strip", tilt=(0.25, -0.15)), dict(), 4000),
    "velo-rphi": (lambda: S.velo(), dict(kind="vertex"), 4000),
    "pixel-field": (lambda: S.telescope(field=[0.0, 1.0, 0.3]), dict(momentum=(1.0, 5.0)), 4000),
    "velo-field": (lambda: S.velo(field=[0.0, 0.5, 0.0]), dict(kind="vertex", backward_fraction=0.0), 4000),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def fitted(request):
    make, kw, n = CASES[request.param]
    geo = make()
    hits, truth = S.simulate_tracks(geo, n, seed=7, **kw)
    return request.param, geo, hits, truth, fit(geo, hits)


def test_all_tracks_fitted(fitted):
    name, geo, hits, truth, res = fitted
    assert res.ok.all(), set(res.tracks["status"])
    assert len(res.tracks["event"]) == truth.n_tracks


def test_residual_pulls_unit_width_per_measurement_type(fitted):
    name, geo, hits, truth, res = fitted
    s = res.summary()
    assert s["pull_rms"], s
    for kind, rms in s["pull_rms"].items():
        assert abs(rms - 1) < 0.05, (name, kind, rms)
    for col in ("pull_u", "pull_v"):
        p = res.hits[col][np.isfinite(res.hits[col])]
        if len(p):
            assert abs(np.mean(p)) < 0.05, (name, col, np.mean(p))


def test_parameter_pulls_against_truth(fitted):
    name, geo, hits, truth, res = fitted
    pulls = _param_pulls(res, truth)
    for i in range(pulls.shape[1]):
        assert abs(np.std(pulls[:, i]) - 1) < 0.05, (name, i, np.std(pulls[:, i]))
        assert abs(np.mean(pulls[:, i])) < 0.1, (name, i, np.mean(pulls[:, i]))


def test_chi2_probability_flat(fitted):
    name, geo, hits, truth, res = fitted
    prob = stats.chi2.sf(res.tracks["chi2"], res.tracks["ndf"])
    assert stats.kstest(prob, "uniform").pvalue > 1e-3, name
    assert abs(res.summary()["mean_chi2_ndf"] - 1) < 0.03


def test_results_independent_of_threads():
    geo = S.velo()
    hits, _ = S.simulate_tracks(geo, 1500, seed=3, kind="vertex")
    a, b = fit(geo, hits, threads=1), fit(geo, hits, threads=2)
    np.testing.assert_array_equal(a.tracks["state"], b.tracks["state"])
    np.testing.assert_array_equal(a.hits["pull_u"], b.hits["pull_u"])


# --- residual covariance R --------------------------------------------------------------

def test_R_projector_without_scattering():
    """Q = 0: R V^-1 is idempotent with trace n_meas - n_par, and R V^-1 r = r."""
    geo = S.velo(x_over_x0=0.0)
    hits, _ = S.simulate_tracks(geo, 50, seed=5, kind="vertex")
    res = fit(geo, hits)
    for t in range(10):
        rc = res.residual_covariance(res.tracks["event"][t], res.tracks["track"][t])
        P = rc.R / rc.V[None, :]
        n = len(rc.V)
        # the seed prior's information is removed from the covariances: exact projector
        # (to the rounding of the automatic prior widths, about 2e-10 here; 1e-8 with 10 mm)
        np.testing.assert_allclose(P @ P, P, atol=2e-9)
        assert abs(np.trace(P) - (n - 4)) < 1e-8
        np.testing.assert_allclose(P @ rc.residuals, rc.residuals, atol=1e-7 * np.abs(rc.residuals).max())


def test_R_bounds_with_scattering():
    geo = S.velo()
    hits, _ = S.simulate_tracks(geo, 50, seed=6, kind="vertex")
    res = fit(geo, hits)
    for t in range(10):
        rc = res.residual_covariance(res.tracks["event"][t], res.tracks["track"][t])
        ratio = 1 - np.diag(rc.R) / rc.V  # (H C H^T)_kk / V_k
        assert np.all(ratio >= -1e-12) and np.all(ratio <= 1 + 1e-12)
        assert np.linalg.eigvalsh(rc.R).min() > -1e-10 * rc.V.max()
        # the batch fit's pulls use the diagonal of the same R
        rows = rc.rows[rc.coords == 0]
        np.testing.assert_allclose(res.hits["pull_u"][rows], rc.residuals[rc.coords == 0] / np.sqrt(np.diag(rc.R)[rc.coords == 0]), rtol=1e-9)


def test_R_equals_numpy_reference_smoother():
    """The Rust fit's states and full R with scattering equal the numpy smoother on the same linear model."""
    geo = S.telescope(n_planes=9)
    hits, _ = S.simulate_tracks(geo, 5, seed=8, momentum=1.0)
    res = fit(geo, hits)
    for t in range(5):
        ev, tr = res.tracks["event"][t], res.tracks["track"][t]
        sel = np.flatnonzero((hits.event == ev) & (hits.track == tr))
        mods = [geo.module(int(m)) for m in hits.module[sel]]
        order = np.argsort([m.position[2] for m in mods])
        sel, mods = sel[order], [mods[i] for i in order]
        z = np.array([m.position[2] for m in mods])
        u, v = hits.u[sel], hits.v[sel]
        sig = np.array([m.resolution for m in mods])
        # the seed: the weighted straight-line fit to the hits, at the first plane
        A = np.column_stack([np.ones_like(z), z - z[0]])
        w = 1 / sig[:, 0] ** 2
        sx = np.linalg.solve(A.T @ (A * w[:, None]), A.T @ (w * u))
        sy = np.linalg.solve(A.T @ (A * w[:, None]), A.T @ (w * v))
        tx, ty = sx[1], sy[1]
        n = len(z)
        F = np.zeros((n - 1, 4, 4))
        Q = np.zeros((n - 1, 4, 4))
        p = hits.p[sel][0]
        for k in range(n - 1):
            dz = z[k + 1] - z[k]
            F[k] = np.eye(4)
            F[k][0, 2] = F[k][1, 3] = dz
            x = mods[k].x_over_x0 * np.sqrt(1 + tx**2 + ty**2)
            th = S.highland_theta0(p, x)
            n2 = 1 + tx**2 + ty**2
            qs = th**2 * n2 * np.array([[1 + tx**2, tx * ty], [tx * ty, 1 + ty**2]])
            G = F[k][:, 2:]
            Q[k] = G @ qs @ G.T
        H = np.zeros((n, 2, 4))
        H[:, 0, 0] = H[:, 1, 1] = 1
        V = np.array([np.diag(s**2) for s in sig])
        m = np.column_stack([u, v])
        x0 = np.array([sx[0], sy[0], tx, ty])
        C0 = np.diag([100.0, 100.0, 0.01, 0.01])
        ref = smooth(F, Q, H, V, m, x0, C0)
        rc = res.residual_covariance(ev, tr)
        # kfalign removes the seed prior's information (Woodbury on the global covariance):
        # C' = C + C[:, 0] K C[0, :], x' = x + C[:, 0] K (x_0 - x0), K = (C0 - C_00)^-1
        Cg = ref.global_covariance()
        K = np.linalg.inv(C0 - Cg[:4, :4])
        states = ref.states + (Cg[:, :4] @ K @ (ref.states[0] - x0)).reshape(n, 4)
        np.testing.assert_allclose(rc.site_states, states, rtol=0, atol=1e-9)
        Cg = Cg + Cg[:, :4] @ K @ Cg[:4, :]
        Hg = np.zeros((2 * n, 4 * n))
        for k in range(n):
            Hg[2 * k: 2 * k + 2, 4 * k: 4 * k + 4] = H[k]
        Rref = np.kron(np.eye(n), np.zeros((2, 2))) + np.diag(np.concatenate([np.diag(v) for v in V])) - Hg @ Cg @ Hg.T
        # rows: Rust orders rows by site then coordinate, like the reference
        # precision relative to the measurement variances (R = V - HCH^T cancels)
        np.testing.assert_allclose(rc.R, Rref, rtol=0, atol=1e-9 * rc.V.max())
        # chi2 of hits and kinks alone at the prior-free solution
        r = np.concatenate([m[k] - H[k] @ states[k] for k in range(n)])
        w = np.array([states[k + 1] - F[k] @ states[k] for k in range(n - 1)])
        chi2 = np.sum(r**2 / np.concatenate([np.diag(v) for v in V]))
        chi2 += sum(wk @ np.linalg.pinv(Qk, rcond=1e-12) @ wk for wk, Qk in zip(w, Q))
        assert abs(rc.chi2 - chi2) < 1e-7 * max(1, chi2), (rc.chi2, chi2)


# --- bad input ----------------------------------------------------------------------------

def _small():
    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 20, seed=1)
    return geo, hits


def _with(hits, **cols):
    d = {c: getattr(hits, c).copy() for c in ("event", "track", "module", "u", "v", "sigma_u", "sigma_v", "p", "q", "vertex")}
    for k, f in cols.items():
        f(d[k])
    return Hits(**d, source="hits.parquet")


@pytest.mark.parametrize("what, edit, needle", [
    ("unknown module", dict(module=lambda a: a.__setitem__(3, 999)), "module 999 is not in the geometry"),
    ("nan u", dict(u=lambda a: a.__setitem__(3, np.nan)), "u must be finite"),
    ("inf v", dict(v=lambda a: a.__setitem__(3, np.inf)), "v must be finite"),
    ("negative sigma", dict(sigma_u=lambda a: a.__setitem__(3, -0.01)), "sigma_u must be > 0"),
    ("zero momentum", dict(p=lambda a: a.__setitem__(slice(0, 6), 0.0)), "p must be > 0"),
])
def test_bad_rows_fail_their_track_only(what, edit, needle):
    geo, hits = _small()
    bad = _with(hits, **edit)
    res = fit(geo, bad)
    st = res.tracks["status"]
    row = "row 0 (event" if what == "zero momentum" else "row 3 (event"
    assert st[0].startswith("bad input: hits.parquet: " + row) and needle in st[0], st[0]
    assert (st[1:] == "ok").all()
    assert np.isnan(res.tracks["chi2"][0]) and np.all(np.isfinite(res.tracks["chi2"][1:]))
    with pytest.raises(InputError, match=needle):
        fit(geo, bad, on_bad="raise")


def test_inconsistent_momentum_within_track():
    geo, hits = _small()
    bad = _with(hits, p=lambda a: a.__setitem__(2, a[2] * 2))
    res = fit(geo, bad)
    assert "p differs between the hits of the track" in res.tracks["status"][0]
    assert (res.tracks["status"][1:] == "ok").all()


def test_too_few_measurements():
    geo, hits = _small()
    keep = ~((hits.event == hits.event[0]) & (hits.track == hits.track[0])) | (np.arange(len(hits)) < 2)
    few = Hits(**{c: getattr(hits, c)[keep] for c in ("event", "track", "module", "u", "v", "sigma_u", "sigma_v", "p", "q", "vertex")})
    res = fit(geo, few)
    assert res.tracks["status"][0].startswith("too few measurements")
    assert "4 measured coordinates" in res.tracks["status"][0]
    assert (res.tracks["status"][1:] == "ok").all()
    with pytest.raises(InputError, match="too few|4 measured"):
        fit(geo, few, on_bad="raise")


def test_bad_options():
    geo, hits = _small()
    with pytest.raises(InputError, match="momentum"):
        fit(geo, hits, momentum=-1.0)
    with pytest.raises(TypeError):
        fit(geo, hits, no_such_option=1)


def test_empty_hits():
    geo, hits = _small()
    empty = Hits(**{c: getattr(hits, c)[:0] for c in ("event", "track", "module", "u", "v")})
    res = fit(geo, empty)
    assert len(res.tracks["event"]) == 0
    assert res.summary()["tracks"] == 0


def test_detector_rejects_bad_shapes():
    from kfalign import _core
    with pytest.raises(ValueError):
        _core.Detector(np.zeros((2, 3)), np.zeros((2, 3, 3)), np.zeros(3, np.int32), np.ones((2, 2)),
                       np.zeros(2), np.zeros(2, np.int32), np.zeros((2, 4)))


def test_results_do_not_depend_on_the_seed_prior():
    """The prior is removed exactly: any widths give the same fit (to rounding), on a
    linear telescope and on the non-linear R/phi VELO with scattering; bad widths are
    named."""
    for geo, kw in [(S.telescope(n_planes=8), {}), (S.velo(), dict(kind="vertex"))]:
        hits, _ = S.simulate_tracks(geo, 200, seed=9, **kw)
        # converged tightly: the non-linear fit's answer then no longer depends on its path
        auto = fit(geo, hits, options=FitOptions(tol_chi2=1e-9))
        # a 10 mm prior (the old default) loses digits in R_kk where R_kk << V (a hit that
        # nearly fixes its own track: one here has R_kk = 6e-10 V), hence its looser pulls
        for ss, pull_tol in [((10.0, 0.1, 1.0), 1e-3), ((0.3, 0.003, 1.0), 1e-5)]:
            other = fit(geo, hits, options=FitOptions(seed_sigma=ss, tol_chi2=1e-9))
            ca, cb = np.asarray(auto.tracks["chi2"], float), np.asarray(other.tracks["chi2"], float)
            both = np.isfinite(ca) & np.isfinite(cb)
            assert both.mean() > 0.95  # a few may stop at max_iterations before 1e-9
            np.testing.assert_allclose(cb[both], ca[both], rtol=1e-7, atol=1e-8)
            for k in ("pull_u", "pull_v"):
                a, b = np.asarray(auto.hits[k], float), np.asarray(other.hits[k], float)
                m = np.isfinite(a) & np.isfinite(b)
                np.testing.assert_allclose(b[m], a[m], atol=pull_tol)
    with pytest.raises(InputError, match="seed_sigma"):
        fit(S.telescope(n_planes=4), S.simulate_tracks(S.telescope(n_planes=4), 2, seed=1)[0],
            options=FitOptions(seed_sigma=(1.0, 0.0, 1.0)))


def test_fit_options_reach_the_core_and_pickle():
    """FitOptions become one core FitConfig object (picklable: Dask ships it to the
    workers); its settings change the fit."""
    import pickle
    geo = S.telescope(n_planes=8)
    hits, _ = S.simulate_tracks(geo, 50, seed=3)
    cfg = FitOptions(material=False, max_iterations=3).core_kwargs()["fit"]
    again = pickle.loads(pickle.dumps(cfg))
    assert repr(again) == repr(cfg) and "material=false" in repr(cfg)
    with_mat = fit(geo, hits).tracks["chi2"]
    no_mat = fit(geo, hits, options=FitOptions(material=False)).tracks["chi2"]
    assert np.all(no_mat >= with_mat - 1e-9) and np.mean(no_mat) > 1.2 * np.mean(with_mat)


def _tilted_telescope(seed=3, sigma=1e-4):
    geo = S.telescope(n_planes=12)
    rng = np.random.default_rng(seed)
    for m in geo.modules:
        a, b = rng.normal(0.0, sigma, 2)
        m.rotation = S.rot_y(b) @ S.rot_x(a) @ m.rotation
    return geo


STOP_CASES = {
    # (geometry, simulation keywords, passes the default fit may take at most)
    "tilted-0.1mrad": (lambda: _tilted_telescope(), dict(), 1),
    "field-2T-known-p": (lambda: S.telescope(n_planes=12, field=(0.0, 2.0, 0.0)), dict(), 1),
    "field-tilted-strips": (lambda: S.telescope(measurement="strip", tilt=(0.25, -0.15), field=[0.0, 1.0, 0.3]),
                            dict(momentum=(1.0, 5.0)), 3),
    "velo-rphi": (lambda: S.velo(), dict(kind="vertex"), 3),
}


@pytest.mark.parametrize("case", sorted(STOP_CASES))
def test_stopping_rule_is_the_fixed_point(case):
    """The fit stops when the next Gauss-Newton pass could not move the chi2 by
    tol_chi2 (`next_change`, from the exact model at the pass's solution), and its
    measurement derivatives did not move (the alignment's zero modes): the answer is the
    one iterated to the fixed point to far below the errors, in fewer passes (one for
    slightly tilted planes and for bent tracks of known momentum from the curved seed)."""
    make, kw, max_passes = STOP_CASES[case]
    geo = make()
    hits, _ = S.simulate_tracks(geo, 400, seed=5, **kw)
    tol = FitOptions().tol_chi2
    quick = fit(geo, hits, threads=1)
    fixed = fit(geo, hits, threads=1, options=FitOptions(tol_chi2=1e-11, max_iterations=30))
    ok = (quick.tracks["status"] == "ok") & (fixed.tracks["status"] == "ok")
    assert ok.mean() > 0.97
    assert quick.tracks["niter"][ok].max() <= max_passes, np.bincount(quick.tracks["niter"][ok])
    # a looser rule (the old one: two passes that agree) takes more passes
    assert fixed.tracks["niter"][ok].mean() > quick.tracks["niter"][ok].mean()
    dchi2 = np.abs(quick.tracks["chi2"][ok] - fixed.tracks["chi2"][ok])
    assert dchi2.max() < tol, dchi2.max()
    err = np.sqrt(np.einsum("nii->ni", fixed.tracks["covariance"][ok]))
    dstate = np.abs(quick.tracks["state"][ok] - fixed.tracks["state"][ok]) / err
    assert dstate.max() < 1e-3, dstate.max(axis=0)
    for k in ("pull_u", "pull_v"):
        a, b = np.asarray(quick.hits[k], float), np.asarray(fixed.hits[k], float)
        m = np.isfinite(a) & np.isfinite(b)
        assert np.abs(a[m] - b[m]).max(initial=0.0) < 1e-3


def test_field_scattering_uses_the_tracks_momentum():
    """In a field the kinks' widths come from the track's p where the hits give one (the
    contract's p, 'for the multiple-scattering noise'), not from the fitted q/p: the
    same hits with p scaled by 2 are fitted with half the kink widths, so a track's
    chi2 changes; with p missing the fitted q/p sets them."""
    geo = S.telescope(n_planes=10, field=(0.0, 1.0, 0.0), x_over_x0=0.03)
    hits, _ = S.simulate_tracks(geo, 300, seed=2, momentum=2.0)
    base = fit(geo, hits, threads=1)
    assert (base.tracks["status"] == "ok").all()
    scaled = Hits(event=hits.event, track=hits.track, module=hits.module, u=hits.u, v=hits.v, p=hits.p * 2.0, q=hits.q)
    other = fit(geo, scaled, threads=1)
    # the fitted momentum is the data's: the same to well within its error
    qop, qop2 = base.tracks["state"][:, 4], other.tracks["state"][:, 4]
    assert np.median(np.abs(qop2 / qop - 1)) < 0.05
    # narrower kinks: a larger chi2 (the scattering is under-estimated)
    assert np.mean(other.tracks["chi2"]) > 1.5 * np.mean(base.tracks["chi2"])
    no_p = Hits(event=hits.event, track=hits.track, module=hits.module, u=hits.u, v=hits.v,
                p=np.full(len(hits), np.nan), q=hits.q)
    free = fit(geo, no_p, threads=1)
    ok = free.tracks["status"] == "ok"
    assert ok.mean() > 0.95
    # with p missing the widths follow the fitted q/p, close to the true momentum
    np.testing.assert_allclose(np.mean(free.tracks["chi2"][ok]), np.mean(base.tracks["chi2"][ok]), rtol=0.1)


def test_a_shuffled_table_is_fitted_as_the_sorted_one():
    """The grouping by track (the core's `group_hits`: a linear pass for a sorted table,
    one sort otherwise) gives the same tracks, results in the input's row order, and the
    same duplicate found, whatever the order of the rows."""
    from kfalign.io import _duplicate_rows

    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 300, seed=4)
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(hits))
    cols = {k: getattr(hits, k)[perm] for k in ("event", "track", "module", "u", "v", "p", "q")}
    shuffled = Hits(**cols)
    a, b = fit(geo, hits, threads=1), fit(geo, shuffled, threads=1)
    # the same to rounding (a track's hits come in another order)
    np.testing.assert_array_equal(a.tracks["ndf"], b.tracks["ndf"])
    for k in ("chi2", "state"):
        np.testing.assert_allclose(a.tracks[k], b.tracks[k], rtol=1e-9, atol=1e-12)
    for k in ("res_u", "pull_v"):
        np.testing.assert_allclose(a.hits[k][perm], b.hits[k], rtol=1e-7, atol=1e-12)
    # a duplicate: its earlier row named in both orders
    cols = {k: np.append(v, v[:1]) for k, v in ((k, getattr(hits, k)) for k in cols)}
    dup = Hits(**cols)
    mask, first = _duplicate_rows(dup)
    assert list(np.flatnonzero(mask)) == [len(hits)] and first[len(hits)] == 0
    perm2 = rng.permutation(len(dup))
    mask2, first2 = _duplicate_rows(Hits(**{k: v[perm2] for k, v in cols.items()}))
    (i, j), = [(int(np.flatnonzero(perm2 == 0)[0]), int(np.flatnonzero(perm2 == len(hits))[0]))]
    later, earlier = max(i, j), min(i, j)
    assert list(np.flatnonzero(mask2)) == [later] and first2[later] == earlier


def test_local_backend_keeps_the_tracks_in_its_batch_only():
    """LocalBackend lets the prepared per-hit columns go once the batch holds them; hit_args
    gives them back from the batch, equal to the prepared arrays of the good tracks."""
    from kfalign.align import LocalBackend
    from kfalign.fit import hit_ranges, prepare

    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 300, seed=4)
    hits.u[5] = np.nan  # one track with bad input: not in the batch
    prep = prepare(geo, hits, FitOptions(), on_bad="fail")
    good = np.flatnonzero([b is None for b in prep.bad])
    lens = prep.offsets[good + 1] - prep.offsets[good]
    rows = hit_ranges(prep.offsets[good], lens)
    be = LocalBackend(geo, hits, FitOptions())
    assert be.prep.m is None and be.prep.plane is None and be.n_bad_input == 1
    plane, m, sigma, off, p, q = be.hit_args
    np.testing.assert_array_equal(plane, prep.plane[rows])
    np.testing.assert_array_equal(m, prep.m[rows])
    np.testing.assert_array_equal(sigma, prep.sigma[rows])
    np.testing.assert_array_equal(off, np.concatenate([[0], np.cumsum(lens)]))
    np.testing.assert_array_equal(p, prep.p[good])
    np.testing.assert_array_equal(q, prep.q[good])
    assert m.shape == (len(plane), 2) and len(be.batch) == len(good)
