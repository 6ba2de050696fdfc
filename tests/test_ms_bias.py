"""The collective modes under multiple scattering (theory section 8): a reduced
version of the study benchmarks/ms_bias.py. On a scattering-dominated telescope
with all six dofs free (two planes fixed), the fixed-scattering gradient biases
the mean Tz of the free planes by tens of its errors; the marginal gradient does
not."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import ms_bias  # noqa: E402


def test_marginal_gradient_removes_the_collective_mode_bias():
    res = ms_bias.study("telescope", seeds=[0, 1], n_tracks=6000, gradients=("fixed", "marginal"), log=None)
    print(ms_bias.table("telescope", res))
    fixed, marg = res["fixed"], res["marginal"]
    # the old gradient: the common Tz of the free planes many sigma off, every seed
    assert np.all(np.abs(fixed["Tz"]) > 10), fixed["Tz"]
    # the marginal gradient: every collective mode within a few of its errors
    for mode, pulls in marg.items():
        if mode != "chi2/ndf":
            assert np.all(np.abs(pulls) < 3.5), (mode, pulls)
    assert np.all(marg["chi2/ndf"] < 0.1 * fixed["chi2/ndf"])


def _dense_moving_kink_system(geo, params, spec, backend, det, spec_core):
    """M and b of the profile chi2 built densely from each track's linear model (the
    Millepede-style record of mille._track_linear: hits and whitened kinks as local
    parameters), the rows' derivatives extended by the kinks that move (K): plane s moved
    by dz along the track moves every later state by -theta_s dz (a straight track), so a
    row at a later site gets K = +h_pos . theta_s times dz/dalpha, with dz/dalpha = (0, 0,
    1, l_y, -l_x, 0) for a plane normal to z in an unrotated frame (l: the crossing from
    the frame's origin). The independent construction of what kfalign accumulates."""
    from kfalign import mille
    n = len(params)
    plane_al = np.asarray(spec[0])
    origin = np.asarray(spec[1]).reshape(-1, 3)
    par_index = np.asarray(spec[3]).reshape(-1, 6)
    M, g = np.zeros((n, n)), np.zeros(n)
    plane, mm, sg, off, pp, qq = backend.hit_args
    from kfalign.fit import track_batch
    batch = track_batch(plane, mm, sg, off, pp, qq)
    for t in range(len(off) - 1):
        mdl = det.track_model(batch, spec_core, track=t)
        assert int(mdl["status"]) == 0
        rec, _ = mille._track_linear(mdl)
        x = np.asarray(mdl["states"])
        ns = len(x)
        F = np.asarray(mdl["F"]).reshape(ns - 1, 4, 4)
        w = x[1:] - np.einsum("sij,sj->si", F, x[:-1]) - np.asarray(mdl["b"]).reshape(ns - 1, 4)
        splane, h, site = np.asarray(mdl["site_plane"]), np.asarray(mdl["h"]), np.asarray(mdl["row_site"])
        Ag = np.zeros((len(rec.residual), n))
        for i in range(len(rec.residual)):
            for lab, dv in zip(rec.global_labels[i], rec.global_derivatives[i]):
                if lab > 0:
                    Ag[i, lab - 1] += dv
        for i, a in zip(np.flatnonzero(rec.is_hit), range(len(site))):
            for s in range(site[a]):
                al = plane_al[splane[s]]
                lx, ly = x[s, 0] - origin[al, 0], x[s, 1] - origin[al, 1]
                dz = [0.0, 0.0, 1.0, ly, -lx, 0.0]
                k = -(h[a, 0] * w[s, 2] + h[a, 1] * w[s, 3])  # the record's sign: d(model)/dalpha
                for d in range(6):
                    if par_index[al, d] >= 0:
                        Ag[i, par_index[al, d]] += k * dz[d]
        wt, Al, z = 1.0 / rec.sigma ** 2, rec.local, rec.residual
        Cll = Al.T @ (wt[:, None] * Al)
        Clg = Al.T @ (wt[:, None] * Ag)
        X = np.linalg.solve(Cll, np.column_stack([Clg, Al.T @ (wt * z)]))
        M += Ag.T @ (wt[:, None] * Ag) - Clg.T @ X[:, :n]
        g += Ag.T @ (wt * z) - Clg.T @ X[:, n]
    return M, g


def test_profile_M_is_the_gauss_newton_matrix_of_the_moving_kinks():
    """With the kinks moving with their sensors (profile and marginal), M is (D + K)^T
    V^-1 R V^-1 (D + K), of which the profile gradient is the linear term: equal to the
    dense construction from the tracks' models; a common z move of every plane stays in
    M's null space; and along the telescope's weak common Tz, M is markedly below the
    fixed gradient's (where a Newton step with the fixed M overshoots the response of
    the gradient by about 20%, theory 8.5)."""
    from kfalign import _core as core
    from kfalign import simulate as S
    from kfalign.align import AlignConfig, LocalBackend, setup_run, spec_arrays
    from kfalign.fit import FitOptions, build_detector
    from kfalign.geometry import DOFS

    geo = S.telescope(n_planes=12, x_over_x0=0.01)
    alignables, geo_al, _, _, frames, _ = setup_run(geo, AlignConfig())
    params = [(al.name, d) for al in alignables for d in DOFS]
    n = len(params)
    spec = spec_arrays(geo_al, alignables, frames, params)
    hits, _ = S.simulate_tracks(geo, 400, seed=11, kind="beam", momentum=2.0, divergence=0.01)
    backend = LocalBackend(geo, hits, FitOptions(), threads=1)
    det = build_detector(geo_al)
    Md, gd = _dense_moving_kink_system(geo, params, spec, backend, det, core.AlignSpec(*spec, n, gradient="fixed"))
    acc = {g: backend.accumulate(geo_al, spec, n, 1e9, False, gradient=g, tracks_from="upstream")
           for g in ("fixed", "profile", "marginal")}
    M = {g: np.asarray(a["M"]).reshape(n, n) for g, a in acc.items()}
    scale = np.abs(Md).max()
    assert np.abs(M["profile"] - Md).max() < 1e-10 * scale
    assert np.abs(M["marginal"] - Md).max() < 1e-10 * scale
    # pede's g is -b
    assert np.abs(np.asarray(acc["profile"]["b"]) + gd).max() < 1e-10 * np.abs(gd).max()
    tz = np.array([1.0 if d == "Tz" else 0.0 for _, d in params])
    assert np.linalg.norm(M["profile"] @ tz) < 1e-9 * scale * np.linalg.norm(tz)
    # the weak mode: the inner planes' mean Tz with the two outer planes fixed; its
    # variance from the fixed gradient's M is too small by about a fifth
    keep = np.array([nm not in (params[0][0], params[-1][0]) for nm, _ in params])
    v = np.array([1.0 if d == "Tz" else 0.0 for _, d in params])[keep]
    var = {g: v @ np.linalg.solve(M[g][np.ix_(keep, keep)], v) for g in ("fixed", "profile")}
    print(var)
    assert var["fixed"] < 0.9 * var["profile"]
