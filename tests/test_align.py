"""Closed-form alignment: derivatives, normal equations, solve and iterations,
against finite differences, a dense joint least-squares fit and simulation truth."""

import numpy as np
import pytest

from kfalign import moves
from kfalign import simulate as S
from kfalign.align import AlignConfig, align, spec_arrays
from kfalign.errors import InputError
from kfalign import _core
from kfalign.fit import FitOptions, build_detector, prepare, track_batch
from kfalign.geometry import DOFS
from kfalign.solve import UnconstrainedModesError


def _accumulate(geo, hits, params, deltas=None, local=False, threads=0):
    """b, M and the total chi2 of all tracks refitted in geo moved by deltas."""
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    cur = moves.apply_deltas(geo, deltas or {}, frames=frames)
    prep = prepare(geo, hits, FitOptions())
    det = build_detector(cur)
    spec = spec_arrays(cur, geo.alignables, frames, params)
    out = det.accumulate(track_batch(prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q),
                         _core.AlignSpec(*spec, len(params)), local=local, threads=threads)
    return out


def _vec_to_deltas(params, x):
    d = {}
    for (n, dof), v in zip(params, x):
        d.setdefault(n, np.zeros(6))[DOFS.index(dof)] += v
    return d


@pytest.mark.parametrize("case", ["linear", "tilted-rotations"])
def test_gradient_and_hessian_match_finite_differences(case):
    if case == "linear":
        geo = S.telescope(n_planes=6)
        params = [(f"mod{i:02d}", d) for i in (1, 2, 3, 4) for d in ("Tx", "Ty")]
        rt_g, rt_h = 1e-6, 1e-5
    else:
        # no material: the scattering noise depends on the crossing angle, hence on the
        # plane orientation, which the Gauss-Newton derivatives (fixed Q) do not follow
        geo = S.telescope(n_planes=6, tilt=(0.2, -0.1), x_over_x0=0.0)
        params = [(f"mod{i:02d}", d) for i in (1, 3, 4) for d in ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz")]
        rt_g, rt_h = 1e-4, 0.03
    truth = moves.random_misalignment(geo, {"Tx": 0.02, "Ty": 0.02}, seed=3, exclude=("mod00", "mod05"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 300, seed=4, divergence=0.05)
    base = _accumulate(geo, hits, params)
    b, M = base["b"], base["M"]
    n = len(params)
    eps = np.array([1e-5 if d.startswith("T") else 1e-6 for _, d in params])
    grad_fd = np.zeros(n)
    hess_fd = np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps[i]
        up = _accumulate(geo, hits, params, _vec_to_deltas(params, e))
        dn = _accumulate(geo, hits, params, _vec_to_deltas(params, -e))
        grad_fd[i] = (up["chi2"] - dn["chi2"]) / (2 * eps[i])
        hess_fd[:, i] = (up["b"] - dn["b"]) / (2 * eps[i])  # d(b)/d alpha = (1/2) d2chi2
    scale = np.abs(2 * b).max()
    assert np.abs(grad_fd - 2 * b).max() < rt_g * scale + 1e-6, (grad_fd, 2 * b)
    assert np.abs(hess_fd - M).max() < rt_h * np.abs(M).max()


def test_linear_model_one_step_zeroes_gradient():
    geo = S.telescope(n_planes=8)
    geo.constraints = {"fix": ["mod00", "mod07"]}
    truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03}, seed=5, exclude=("mod00", "mod07"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 2000, seed=6)
    res = align(geo, hits, dofs=["Tx", "Ty"], iterations=1)
    params = res.parameters
    before = _accumulate(geo, hits, params)
    after = _accumulate(geo, hits, params, res.deltas)
    assert np.abs(after["b"]).max() < 1e-7 * np.abs(before["b"]).max()
    # the expected chi2 decrease is what the refit gives
    assert abs((before["chi2"] - after["chi2"]) - res.history[0]["delta_chi2"]) < 1e-6 * before["chi2"]


def test_solution_equals_dense_joint_least_squares():
    """One step on a linear model equals a single least-squares fit of all track
    parameters (states and kinks) and alignment parameters together."""
    geo = S.telescope(n_planes=6)
    geo.constraints = {"fix": ["mod00", "mod05"]}
    truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03}, seed=7, exclude=("mod00", "mod05"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 40, seed=8, momentum=2.0)
    res = align(geo, hits, dofs=["Tx", "Ty"], iterations=1, config=AlignConfig(min_hits=1))
    params = res.parameters
    z = np.array([m.position[2] for m in geo.modules])
    npl = len(z)
    apos = {p: i for i, p in enumerate(params)}
    rows, rhs = [], []
    events = np.unique(np.stack([hits.event, hits.track], 1), axis=0)
    ntp = 4 + 2 * (npl - 1)  # x0 and one kink (dtx, dty) after each of the first npl - 1 planes
    nx = len(events) * ntp + len(params)
    for t, (ev, tr) in enumerate(events):
        sel = np.flatnonzero((hits.event == ev) & (hits.track == tr))
        sel = sel[np.argsort(hits.module[sel])]
        u, v = hits.u[sel], hits.v[sel]
        sig = geo.modules[0].resolution[0]
        p = hits.p[sel][0]
        # the fit's seed (a straight line through the hits) sets the scattering angles;
        # its prior counts out (kfalign removes its information), so none here
        A = np.column_stack([np.ones(npl), z - z[0]])
        sx, sy = np.linalg.lstsq(A, u, rcond=None)[0], np.linalg.lstsq(A, v, rcond=None)[0]
        tx, ty = sx[1], sy[1]
        o = t * ntp
        n2 = 1 + tx**2 + ty**2
        for k in range(npl - 1):
            th = S.highland_theta0(p, geo.modules[k].x_over_x0 * np.sqrt(n2))
            qs = th**2 * n2 * np.array([[1 + tx**2, tx * ty], [tx * ty, 1 + ty**2]])
            L = np.linalg.cholesky(qs)
            Li = np.linalg.inv(L)
            for j in range(2):  # whitened kink prior: Li w ~ N(0, 1)
                r = np.zeros(nx)
                r[o + 4 + 2 * k: o + 6 + 2 * k] = Li[j]
                rows.append(r)
                rhs.append(0.0)
        for k in range(npl):
            # position at plane k: x0 + tx0 dz + sum_{j<k} kink_j (z_k - z_j); u = x - Tx
            for c, meas in ((0, u[k]), (1, v[k])):
                r = np.zeros(nx)
                r[o + c] = 1
                r[o + 2 + c] = z[k] - z[0]
                for j in range(k):
                    r[o + 4 + 2 * j + c] = z[k] - z[j]
                key = (f"mod{k:02d}", "Tx" if c == 0 else "Ty")
                if key in apos:
                    r[len(events) * ntp + apos[key]] = -1
                rows.append(r / sig)
                rhs.append(meas / sig)
    A = np.array(rows)
    y = np.array(rhs)
    sol, *_ = np.linalg.lstsq(A, y, rcond=None)
    cov = np.linalg.inv(A.T @ A)[-len(params):, -len(params):]
    est = np.array([res.deltas[n][DOFS.index(d)] for n, d in params])
    np.testing.assert_allclose(est, sol[-len(params):], rtol=0, atol=1e-8 * np.abs(sol[-len(params):]).max())
    np.testing.assert_allclose(res.covariance, cov, rtol=1e-6, atol=1e-8 * np.abs(cov).max())


def _chi2_est_truth(res, truth):
    t = np.array([truth.get(n, np.zeros(6))[DOFS.index(d)] for n, d in res.parameters])
    e = np.array([res.deltas[n][DOFS.index(d)] for n, d in res.parameters])
    diff = e - t
    return float(diff @ np.linalg.solve(res.covariance, diff)), diff / res.errors


def test_misaligned_telescope_recovered_with_correct_errors():
    chi2, ndf, pulls = 0.0, 0, {}
    for seed in range(4):
        geo = S.telescope(n_planes=10)
        fixed = ("mod00", "mod09")
        geo.constraints = {"fix": list(fixed)}
        truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03, "Tz": 0.05, "Rx": 3e-4, "Ry": 3e-4, "Rz": 5e-4},
                                          seed=10 + seed, exclude=fixed)
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 8000, seed=20 + seed, divergence=0.08,
                                    spot_shape="uniform")
        res = align(geo, hits)
        assert res.converged
        c, p = _chi2_est_truth(res, truth)
        chi2 += c
        ndf += len(res.parameters)
        for (n, d), x in zip(res.parameters, p):
            pulls.setdefault(d, []).append(x)
    assert 0.8 <= chi2 / ndf <= 1.25, chi2 / ndf
    for d, x in pulls.items():
        assert abs(np.mean(x)) < 4 / np.sqrt(len(x)), (d, np.mean(x))


def velo_modules(geo):
    """One alignable per VELO module (its R and phi sensor together), global frame."""
    from kfalign.scenarios import with_alignables
    return with_alignables(geo, "modules")


def test_misaligned_velo_recovered_with_correct_errors():
    chi2, ndf, pulls = 0.0, 0, {}
    for seed in range(3):
        geo = velo_modules(S.velo())
        dofs = ["Tx", "Ty", "Rz"]
        truth = moves.random_misalignment(geo, {"Tx": 0.02, "Ty": 0.02, "Rz": 2e-4}, seed=30 + seed)
        left = [a.name for a in geo.alignables if a.name.startswith("L")]
        truth = moves.add_deltas(truth, moves.rigid_set_motion(geo, left, T=(0.05, -0.03, 0.0)))
        hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 30000, seed=40 + seed, kind="vertex")
        cfg = AlignConfig(lagrange=[{"alignables": "all", "modes": ["Tx", "Ty", "Rz", "Szx", "Szy"]}])
        res = align(geo, hits, dofs=dofs, config=cfg)
        assert res.converged
        # the constrained global modes are not measurable: compare with the truth minus them
        params = res.parameters
        t = np.array([truth[n][DOFS.index(d)] for n, d in params])
        names, G = moves.mode_constraints(geo, [a.name for a in geo.alignables], params, ["Tx", "Ty", "Rz", "Szx", "Szy"])
        mv = moves.mode_vectors(geo, [a.name for a in geo.alignables], params)
        Vm = np.column_stack([mv[n] for n in names])
        t_c = t - Vm @ np.linalg.solve(G @ Vm, G @ t)
        e = np.array([res.deltas[n][DOFS.index(d)] for n, d in params])
        # constraints hold on the linearised parameters; composing finite rotations leaves O(w t)
        np.testing.assert_allclose(G @ e, 0, atol=1e-6)
        diff = e - t_c
        chi2 += float(diff @ np.linalg.pinv(res.covariance, rcond=1e-10, hermitian=True) @ diff)
        ndf += len(params) - len(names)
        for (n, d), x in zip(params, diff / res.errors):
            pulls.setdefault(d, []).append(x)
    assert 0.8 <= chi2 / ndf <= 1.25, chi2 / ndf
    for d, x in pulls.items():
        assert abs(np.mean(x)) < 4 / np.sqrt(len(x)), (d, np.mean(x))


def test_free_rigid_telescope_has_nine_zero_modes_named():
    # without material: with scattering, a global rotation also rotates the tracks'
    # kink covariance, which the derivatives (at fixed noise) do not follow, so the
    # rotations are only nearly free
    geo = S.telescope(n_planes=8, x_over_x0=0.0)
    hits, _ = S.simulate_tracks(geo, 3000, seed=9, divergence=0.05)
    with pytest.raises(UnconstrainedModesError) as e:
        align(geo, hits, iterations=1)
    msg = str(e.value)
    assert "9" in msg
    # the nine eigenvectors are an arbitrary basis of a degenerate space; the space itself
    # contains each named global mode
    span = next(line for line in msg.splitlines() if line.startswith("Together they contain"))
    for mode in ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz", "Szx", "Szy", "Szz"):
        assert f"{mode} (1.00)" in span, (mode, msg)
    assert "fix" in msg and "lagrange" in msg
    # the spectrum: exactly nine (near-)zero eigenvalues
    res = align(geo, hits, iterations=1, config=AlignConfig(eigenvalue_cut=1e-9))
    w = res.solution.eigenvalues
    assert np.sum(w < 1e-9 * w.max()) == 9


def test_lagrange_constraints_make_solution_unique():
    geo = S.telescope(n_planes=8)
    truth = moves.random_misalignment(geo, {"Tx": 0.02, "Ty": 0.02, "Rz": 3e-4}, seed=11)
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 3000, seed=12, divergence=0.05)
    modes = ["Tx", "Ty", "Rz", "Szx", "Szy"]
    cfg = AlignConfig(lagrange=[{"alignables": "all", "modes": modes}])
    res = align(geo, hits, dofs=["Tx", "Ty", "Rz"], config=cfg)
    names, G = moves.mode_constraints(geo, [a.name for a in geo.alignables], res.parameters, modes)
    e = np.array([res.deltas[n][DOFS.index(d)] for n, d in res.parameters])
    np.testing.assert_allclose(G @ e, 0, atol=1e-10)
    assert np.all(np.isfinite(res.covariance))
    # the covariance has exactly the constrained directions as null space
    w = np.linalg.eigvalsh(res.covariance)
    assert np.sum(w < 1e-12 * w.max()) == len(modes)


def test_cross_terms_matter():
    """Without the global covariance's cross terms (the 'local' method) the same number
    of iterations leaves the alignment far from the truth."""
    geo = S.telescope(n_planes=10)
    geo.constraints = {"fix": ["mod00", "mod09"]}
    truth = moves.random_misalignment(geo, {"Tx": 0.05, "Ty": 0.05}, seed=13, exclude=("mod00", "mod09"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 5000, seed=14)
    g = align(geo, hits, dofs=["Tx", "Ty"], iterations=2)
    loc = align(geo, hits, dofs=["Tx", "Ty"], iterations=2, config=AlignConfig(local=True))
    cg, _ = _chi2_est_truth(g, truth)
    dl = np.array([loc.deltas[n][DOFS.index(d)] - truth[n][DOFS.index(d)] for n, d in loc.parameters])
    dg = np.array([g.deltas[n][DOFS.index(d)] - truth[n][DOFS.index(d)] for n, d in g.parameters])
    assert cg / len(g.parameters) < 2
    assert np.sqrt(np.mean(dl**2)) > 5 * np.sqrt(np.mean(dg**2))


def test_accumulation_independent_of_threads():
    geo = velo_modules(S.velo())
    hits, _ = S.simulate_tracks(geo, 3000, seed=15, kind="vertex")
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty", "Rz")]
    a = _accumulate(geo, hits, params, threads=1)
    b = _accumulate(geo, hits, params, threads=2)
    np.testing.assert_array_equal(a["M"], b["M"])
    np.testing.assert_array_equal(a["b"], b["b"])


def test_resume_continues_from_the_last_iteration(tmp_path):
    geo = S.telescope(n_planes=8)
    geo.constraints = {"fix": ["mod00", "mod07"]}
    truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03, "Rz": 1e-3}, seed=16, exclude=("mod00", "mod07"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 2000, seed=17)
    out = tmp_path / "c.json"
    full = align(geo, hits, dofs=["Tx", "Ty", "Rz"], iterations=2,
                 config=AlignConfig(delta_chi2_per_dof=0.0))
    align(geo, hits, dofs=["Tx", "Ty", "Rz"], iterations=1, out=str(out), config=AlignConfig(delta_chi2_per_dof=0.0))
    res = align(geo, hits, dofs=["Tx", "Ty", "Rz"], iterations=1, out=str(out), resume=True,
                config=AlignConfig(delta_chi2_per_dof=0.0))
    assert len(res.history) == 2
    for n in full.deltas:
        np.testing.assert_allclose(res.deltas[n], full.deltas[n], atol=1e-12)


def test_bad_inputs():
    geo = S.telescope(n_planes=6)
    hits, _ = S.simulate_tracks(geo, 200, seed=18)
    with pytest.raises(InputError, match="unknown dof"):
        align(geo, hits, dofs=["Tx", "Tw"])
    with pytest.raises(InputError, match="nosuch"):
        align(geo, hits, config=AlignConfig(fix=["nosuch"]))
    with pytest.raises(InputError, match="zz\\*"):
        align(geo, hits, config=AlignConfig(lagrange=[{"alignables": "zz*", "modes": ["Tx"]}]))
    with pytest.raises(InputError, match="contradict"):
        align(geo, hits, dofs=["Tx"], config=AlignConfig(fix=["mod00"], lagrange=[
            {"alignables": "all", "modes": ["Tx"], "value": 0.0},
            {"alignables": "all", "modes": ["Tx"], "value": 1.0}]))
    with pytest.raises(InputError, match="unknown key"):
        AlignConfig.from_dict({"constraint": {}}, "align.yaml")


def test_gradient_and_convergence_keys_are_checked():
    """solver.gradient and the new convergence keys (theory section 8) take only what
    they mean; the error names the key."""
    for d, msg in [({"solver": {"gradient": "exact"}}, "solver.gradient must be one of marginal, profile, fixed"),
                   ({"convergence": {"accelerate": "no"}}, "convergence.accelerate must be true or false"),
                   ({"convergence": {"max_step_sigma": "one"}}, "convergence.max_step_sigma must be a number"),
                   ({"convergence": {"max_mode_chi2": -1}}, "convergence.max_mode_chi2 must be a number >= 0")]:
        with pytest.raises(InputError, match=msg):
            AlignConfig.from_dict(d, "cfg.yaml")
    c = AlignConfig.from_dict({"solver": {"gradient": "profile"}, "convergence": {"accelerate": False}})
    assert (c.gradient, c.accelerate) == ("profile", False)


def test_tracks_from_is_checked_and_reaches_the_core():
    """solver.tracks_from takes upstream or beam_line (the error names the key). On a
    VELO with forward tracks only the two rules take every track from its lowest z (the
    same b to the bit); with backward tracks beam_line takes those from their top plane,
    which changes the marginal gradient's expectation and nothing else (M, fixed b)."""
    with pytest.raises(InputError, match="solver.tracks_from must be one of upstream, beam_line"):
        AlignConfig.from_dict({"solver": {"tracks_from": "vertex"}}, "cfg.yaml")
    with pytest.raises(InputError, match="solver.tracks_from must be one of upstream, beam_line"):
        AlignConfig(tracks_from="downstream").check_errors()
    assert AlignConfig.from_dict({"solver": {"tracks_from": "beam_line"}}).tracks_from == "beam_line"
    geo = S.velo(n_stations=8)
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty", "Tz")]
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = spec_arrays(geo, geo.alignables, frames, params)
    det = build_detector(geo)
    for backward in (0.0, 0.5):
        hits, _ = S.simulate_tracks(geo, 400, seed=4, kind="vertex", backward_fraction=backward, momentum=3.0)
        prep = prepare(geo, hits, FitOptions())
        batch = track_batch(prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q)
        out = {(g, tf): det.accumulate(batch, _core.AlignSpec(*spec, len(params), gradient=g, tracks_from=tf))
               for g in ("fixed", "marginal") for tf in ("upstream", "beam_line")}
        np.testing.assert_array_equal(out["fixed", "beam_line"]["b"], out["fixed", "upstream"]["b"])
        np.testing.assert_array_equal(out["marginal", "beam_line"]["M"], out["marginal", "upstream"]["M"])
        # in units of each parameter's error per unit b, sqrt(M_ii)
        diff = np.abs(out["marginal", "beam_line"]["b"] - out["marginal", "upstream"]["b"])
        diff /= np.sqrt(np.diag(out["marginal", "upstream"]["M"])) + 1e-300  # (no hits: 0)
        if backward == 0.0:
            assert diff.max() == 0.0
        else:  # the kinks' part of the states changes (B) and (C), largest on the Tz
            assert diff.max() > 1e-3
            assert params[int(np.argmax(diff))][1] == "Tz"
    with pytest.raises(ValueError, match="tracks_from"):
        _core.AlignSpec(*spec, len(params), tracks_from="x")


def test_gradients_agree_without_scattering():
    """Without material there are no kinks: the three gradients are the same b (and M)."""
    geo = S.telescope(n_planes=6, x_over_x0=0.0)
    hits, _ = S.simulate_tracks(geo, 300, seed=3)
    params = [(a.name, d) for a in geo.alignables for d in ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz")]
    prep = prepare(geo, hits, FitOptions())
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    spec = spec_arrays(geo, geo.alignables, frames, params)
    det = build_detector(geo)
    batch = track_batch(prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q)
    out = {g: det.accumulate(batch, _core.AlignSpec(*spec, len(params), gradient=g))
           for g in ("fixed", "profile", "marginal")}
    for g in ("profile", "marginal"):
        np.testing.assert_allclose(out[g]["b"], out["fixed"]["b"], rtol=0, atol=1e-9 * np.abs(out["fixed"]["b"]).max())
        np.testing.assert_array_equal(out[g]["M"], out["fixed"]["M"])
    with pytest.raises(ValueError, match="gradient"):
        _core.AlignSpec(*spec, len(params), gradient="x")


def test_constants_covariance_does_not_depend_on_the_frame_origin():
    """One problem in two parametrisations: the nominal frames with start deltas that move
    the planes (off their nominal z), and the moved geometry taken as nominal. Between their
    constants the map is a shift by the start translation (Jacobian 1), so the step and the
    covariance must be the same. A step's rotation about the nominal origin also moves a
    translated centre (moves.compose_jacobian); the solve in the total deltas accounts for
    it. Without that, the Tx, Ty errors of planes with free tilts are wrong by
    Tz x sigma(Ry) (the telescope's best-measured Tx, Ty modes came out 10 errors off)."""
    geo = S.telescope(n_planes=8, x_over_x0=0.01)
    names = [a.name for a in geo.alignables]
    start = moves.random_misalignment(geo, {"Tx": 0.02, "Ty": 0.02, "Tz": 0.05}, seed=3, alignables=names[1:-1])
    moved = moves.apply_deltas(geo, start)
    hits, _ = S.simulate_tracks(moved, 3000, seed=4, kind="beam", momentum=2.0, divergence=0.01)
    cfg = AlignConfig(fix=[names[0], names[-1]])
    a = align(geo, hits, dofs=list(DOFS), config=cfg, iterations=1, start=start)
    b = align(moved, hits, dofs=list(DOFS), config=cfg, iterations=1)
    assert a.parameters == b.parameters
    Ca, Cb = a.covariance, b.covariance
    s = np.sqrt(np.diag(Cb))
    assert np.max(np.abs(Ca - Cb) / np.outer(s, s)) < 1e-6
    # the steps: the same in the total deltas, up to the step's second order (its tilts are
    # up to 9 mrad here, the weak modes of 3000 tracks: w^2 / 2 x 50 um is 3e-3 of Tz's error)
    pa = moves.params_from_deltas(a.parameters, {n: a.deltas[n] - start.get(n, 0.0) for n in a.deltas})
    pb = moves.params_from_deltas(b.parameters, b.deltas)
    assert np.max(np.abs(pa - pb) / s) < 1e-2
    # the tilts' errors are mrad here: composed about the nominal origin, they move the
    # translations of planes 50 um off their z by far more than the translations' errors
    err = dict(zip(b.parameters, s))
    mix = max(abs(start[n][2]) * err[(n, "Ry")] / err[(n, "Tx")] for n in names[1:-1])
    assert mix > 1.0


def test_sparse_solve_in_the_total_deltas_is_the_dense_one():
    """With the step's Jacobian not 1 (translated planes, Rz free), the sparse system is
    transformed as the dense one: the same step and errors."""
    geo = S.telescope(n_planes=8, x_over_x0=0.01)
    names = [a.name for a in geo.alignables]
    start = moves.random_misalignment(geo, {"Tx": 0.02, "Ty": 0.02, "Tz": 0.05, "Rz": 1e-3}, seed=3, alignables=names[1:-1])
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, start), 3000, seed=4, kind="beam", momentum=2.0, divergence=0.01)
    out = {}
    for sp in (False, True):
        cfg = AlignConfig(fix=[names[0], names[-1]], sparse=sp, errors="all" if sp else None, dofs=["Tx", "Ty", "Tz", "Rz"])
        r = align(geo, hits, config=cfg, iterations=1, start=start, log=lambda *_: None)
        out[sp] = (moves.params_from_deltas(r.parameters, r.deltas), r.errors)
    assert np.max(np.abs(out[True][0] - out[False][0]) / out[False][1]) < 1e-9
    assert np.max(np.abs(out[True][1] / out[False][1] - 1)) < 1e-9
