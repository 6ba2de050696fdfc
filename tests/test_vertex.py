"""Vertex constraints without refitting the tracks, against one joint
least-squares fit of all the vertex's tracks with a common vertex."""
import numpy as np
import pytest

from kfalign import simulate as S
from kfalign.fit import FitOptions, build_detector, prepare


def _vertex_event(n_tracks=4, seed=1, x_over_x0=0.0032, backward=False):
    """A vertex upstream of a telescope (forward tracks), or downstream (backward tracks)."""
    geo = S.telescope(n_planes=7, half_size=(40.0, 40.0), x_over_x0=x_over_x0)
    zc = 180.0 if backward else -60.0
    hits, truth = S.simulate_tracks(geo, n_tracks, seed=seed, kind="vertex", beam_spot_center=(0.5, -0.3, zc),
                                    beam_spot=(0.05, 0.05, 1.0), tracks_per_vertex=(n_tracks, n_tracks),
                                    eta_range=(2.6, 3.4), backward_fraction=1.0 if backward else 0.0,
                                    momentum=(1.0, 3.0))
    return geo, hits


def _joint_fit(geo, hits, prep, vz0=-60.0):
    """Gauss-Newton fit of vertex (3), per-track slopes at the vertex (2) and kinks
    (2 per plane with material that the particle crosses before its last hit) to all
    hits, with the trajectory anchored at the vertex: the independent truth."""
    z = np.array([m.position[2] for m in geo.modules])
    npl = len(z)
    nt = len(prep.event)
    sig = geo.modules[0].resolution[0]
    # scattering noise as the fit evaluates it: Highland at the seed line's slopes
    qinv = []
    meas = []
    for t in range(nt):
        a, b = prep.offsets[t], prep.offsets[t + 1]
        pl = prep.plane[a:b]
        order = np.argsort(z[pl])
        u, v = prep.m[a:b][order, 0], prep.m[a:b][order, 1]
        zt = z[pl][order]
        A = np.column_stack([np.ones_like(zt), zt - zt[0]])
        tx, ty = np.linalg.lstsq(A, u, rcond=None)[0][1], np.linalg.lstsq(A, v, rcond=None)[0][1]
        n2 = 1 + tx**2 + ty**2
        th = S.highland_theta0(prep.p[t], geo.modules[0].x_over_x0 * np.sqrt(n2))
        qs = th**2 * n2 * np.array([[1 + tx**2, tx * ty], [tx * ty, 1 + ty**2]])
        qinv.append(np.linalg.inv(qs) if th > 0 else None)
        meas.append((zt, u, v, tx, ty))
    nk = 2 * (npl - 1) if qinv[0] is not None else 0
    npar = 3 + nt * (2 + nk)

    def residuals(par):
        vx, vy, vz = par[:3]
        res, jac = [], []
        for t in range(nt):
            zt, u, v, _, _ = meas[t]
            o = 3 + t * (2 + nk)
            tx, ty = par[o], par[o + 1]
            kinks = par[o + 2: o + 2 + nk].reshape(-1, 2) if nk else np.zeros((0, 2))
            nz = len(zt)
            back = vz0 > zt.max()
            # kink slot j sits at plane js[j]: forward tracks scatter in planes 0..n-2 before
            # reaching the higher ones, backward tracks in planes n-1..1 before the lower ones
            js = list(range(1, nz)) if back else list(range(nz - 1))
            for k in range(nz):
                before = [jj for jj, pj in enumerate(js) if (pj > k if back else pj < k)] if len(kinks) else []
                for c, (mv, vv, sl) in enumerate(((u[k], vx, tx), (v[k], vy, ty))):
                    pred = vv + sl * (zt[k] - vz) + sum(kinks[jj, c] * (zt[k] - zt[js[jj]]) for jj in before)
                    row = np.zeros(npar)
                    row[c] = 1
                    row[2] = -sl
                    row[o + c] = zt[k] - vz
                    for jj in before:
                        row[o + 2 + 2 * jj + c] = zt[k] - zt[js[jj]]
                    res.append((mv - pred) / sig)
                    jac.append(row / sig)
            if nk:
                L = np.linalg.cholesky(qinv[t])  # w^T Qinv w = |L^T w|^2
                for j in range(npl - 1):
                    for c in range(2):
                        row = np.zeros(npar)
                        row[o + 2 + 2 * j: o + 4 + 2 * j] = L[:, c]
                        res.append(-(L[:, c] @ kinks[j]))
                        jac.append(row)
        return np.array(res), np.array(jac)

    par = np.zeros(npar)
    par[2] = vz0
    for t in range(nt):
        par[3 + t * (2 + nk)] = meas[t][3]
        par[3 + t * (2 + nk) + 1] = meas[t][4]
    for _ in range(30):
        r, J = residuals(par)
        step = np.linalg.lstsq(J, r, rcond=None)[0]
        par += step
        if np.abs(step).max() < 1e-13:
            break
    r, J = residuals(par)
    cov = np.linalg.inv(J.T @ J)
    nrow_hits = sum(2 * len(m[0]) for m in meas)
    # the hit rows of J (whitened): H = -J * sig over the hit rows
    hit_rows = []
    k = 0
    for t in range(nt):
        nh = 2 * len(meas[t][0])
        hit_rows.extend(range(k, k + nh))
        k += nh + (2 * (npl - 1) if nk else 0)
    Hh = J[hit_rows] * sig
    return r[hit_rows] * sig, Hh @ cov @ Hh.T, float(r @ r), par


@pytest.mark.parametrize("x_over_x0, backward", [(0.0, False), (0.0032, False), (0.0032, True)])
def test_no_refit_vertex_equals_joint_fit(x_over_x0, backward):
    geo, hits = _vertex_event(n_tracks=4, seed=3, x_over_x0=x_over_x0, backward=backward)
    prep = prepare(geo, hits, FitOptions())
    assert len(prep.event) == 4
    det = build_detector(geo)
    out = det.vertex_fit(prep.plane, prep.m, prep.sigma, prep.offsets, prep.p, prep.q)
    r_j, hch_j, chi2_j, par = _joint_fit(geo, hits, prep, vz0=180.0 if backward else -60.0)
    np.testing.assert_allclose(out["vertex"], par[:3], rtol=0, atol=1e-8)
    np.testing.assert_allclose(out["residual"], r_j, rtol=0, atol=1e-8 * np.abs(r_j).max())
    np.testing.assert_allclose(out["HCH"], hch_j, rtol=0, atol=1e-8 * np.abs(hch_j).max())
    chi2 = out["chi2_tracks"].sum() + out["chi2_vertex"]
    assert abs(chi2 - chi2_j) < 1e-8 * chi2_j
    assert out["ndf_vertex"] == 2 * 4 - 3
    # the blocks between tracks are really there
    rt = out["row_track"]
    assert np.abs(out["HCH"][np.ix_(rt == 0, rt == 1)]).max() > 1e-3 * np.abs(out["HCH"]).max()


def _vertex_sample(n_vertices=12, x_over_x0=0.0032, seed=5):
    geo = S.telescope(n_planes=7, half_size=(40.0, 40.0), x_over_x0=x_over_x0)
    hits, _ = S.simulate_tracks(geo, 4 * n_vertices, seed=seed, kind="vertex", beam_spot_center=(0.5, -0.3, -60.0),
                                beam_spot=(0.05, 0.05, 1.0), tracks_per_vertex=(4, 4), eta_range=(2.6, 3.4),
                                backward_fraction=0.0, momentum=(1.0, 3.0))
    return geo, hits


def _acc(geo, hits, params, deltas=None, vertex=True, **kw):
    from kfalign import moves
    from kfalign.align import LocalBackend, VertexOptions, _spec_arrays
    frames = {a.name: moves.alignable_frame(geo, a) for a in geo.alignables}
    cur = moves.apply_deltas(geo, deltas or {}, frames=frames)
    vo = VertexOptions(max_chi2_ndf=1e9, **kw) if vertex else None
    be = LocalBackend(geo, hits, FitOptions(), vertex=vo)
    return be.accumulate(cur, _spec_arrays(cur, geo.alignables, frames, params), len(params), np.inf, False)


@pytest.mark.parametrize("x_over_x0, tol", [(0.0, 1e-8), (0.0032, 3e-5)])
def test_vertex_accumulation_matches_finite_differences(x_over_x0, tol):
    """b and M of the vertex-constrained objects against finite differences of the
    refitted total chi2 (tracks + vertices) under small plane moves. With material the
    scattering noise, evaluated at the seed's slopes, moves with the planes too (a
    ~1e-5 effect the derivatives do not follow)."""
    from kfalign.geometry import DOFS
    geo, hits = _vertex_sample(x_over_x0=x_over_x0)
    params = [(f"mod{i:02d}", d) for i in (1, 2, 4, 5) for d in ("Tx", "Ty")]
    base = _acc(geo, hits, params)
    assert (base["vertex_status"] == 0).sum() >= 10
    n = len(params)
    g_fd, h_fd = np.zeros(n), np.zeros((n, n))
    eps = 1e-5
    for i in range(n):
        up = {params[i][0]: np.eye(6)[DOFS.index(params[i][1])] * eps}
        dn = {params[i][0]: -np.eye(6)[DOFS.index(params[i][1])] * eps}
        a, b = _acc(geo, hits, params, up), _acc(geo, hits, params, dn)
        g_fd[i] = (a["chi2"] - b["chi2"]) / (2 * eps)
        h_fd[:, i] = (a["b"] - b["b"]) / (2 * eps)
    np.testing.assert_allclose(g_fd, 2 * base["b"], rtol=0, atol=tol * np.abs(2 * base["b"]).max())
    np.testing.assert_allclose(h_fd, base["M"], rtol=0, atol=max(tol, 1e-6) * np.abs(base["M"]).max())
    # with scattering (tracks of different momenta weigh their hits differently) the
    # vertex adds information: M differs from the single-track M. (Without it, a plane
    # move shifts every track of the vertex by the same line, which keeps the vertex.)
    if x_over_x0 > 0:
        single = _acc(geo, hits, params, vertex=False)
        assert np.abs(base["M"] - single["M"]).max() > 1e-4 * np.abs(single["M"]).max()
