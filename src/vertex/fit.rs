//! The vertex fit of the tracks' reference states p_i = h_i(v, q_i): Billoir's
//! form without a mass constraint (3 x 3 for the vertex, the tracks eliminated),
//! dense normal equations with a beam spot and the exact mass constraint by a
//! Lagrange multiplier.

use nalgebra::{DMatrix, DVector, SMatrix};

use super::{BeamSpot, TrackRef, VertexConfig, VertexFit};
use crate::kalman::{spd_solve, Matd, Vecd};

type M3 = nalgebra::Matrix3<f64>;

/// One Gauss-Newton step of the vertex fit in Billoir's form: the per-track
/// parameters are eliminated, leaving a 3x3 system for the vertex (O(N), not
/// O(N^3)). Returns the step, C_v and per track (W_i, K_i, A_i, B_i).
#[allow(clippy::type_complexity)]
fn billoir_step<const D: usize>(
    theta: &DVector<f64>,
    refs: &[TrackRef<D>],
    g: &[Matd<D>],
    z0: f64,
    bs: Option<&BeamSpot>,
) -> Option<(DVector<f64>, M3, Vec<(M3, M3, SMatrix<f64, D, 3>, SMatrix<f64, D, 3>)>)> {
    let k = nq(D);
    let mut s = M3::zeros();
    let mut gv = nalgebra::Vector3::<f64>::zeros();
    let mut per = Vec::with_capacity(refs.len());
    let mut bqs = Vec::with_capacity(refs.len());
    for (i, r) in refs.iter().enumerate() {
        let (p, jv, jq) = model::<D>(theta, i, z0);
        let a = SMatrix::<f64, D, 3>::from_fn(|x, c| jv[x][c]);
        let b = SMatrix::<f64, D, 3>::from_fn(|x, c| jq[x][c]);
        let res = r.p - p;
        let ga = g[i] * a;
        let gb = g[i] * b;
        let dm = a.transpose() * ga;
        let em = a.transpose() * gb;
        let mut fm = b.transpose() * gb;
        if k == 2 {
            fm[(2, 2)] = 1.0; // no q/p without a field: a decoupled dummy
        }
        let w = fm.try_inverse()?;
        let av = ga.transpose() * res;
        let bq = gb.transpose() * res;
        s += dm - em * w * em.transpose();
        gv += av - em * w * bq;
        per.push((w, w * em.transpose(), a, b));
        bqs.push(bq);
    }
    if let Some(bs) = bs {
        for c in 0..2 {
            let wgt = 1.0 / (bs.sigma[c] * bs.sigma[c]);
            s[(c, c)] += wgt;
            gv[c] += wgt * (bs.xy[c] - theta[c]);
        }
    }
    let cv = s.try_inverse()?;
    let dv = cv * gv;
    let mut step = DVector::<f64>::zeros(theta.len());
    for c in 0..3 {
        step[c] = dv[c];
    }
    for (i, (w, _kk, _, _)) in per.iter().enumerate() {
        let em_t_dv = {
            // E_i^T dv = (B^T G A) dv
            let (_, _, a, b) = &per[i];
            let gi = &g[i];
            (b.transpose() * gi * a) * dv
        };
        let dq = w * (bqs[i] - em_t_dv);
        for c in 0..k {
            step[3 + k * i + c] = dq[c];
        }
    }
    Some((step, cv, per))
}

/// k = D - 2 track parameters at the vertex: slopes (and q/p).
const fn nq(d: usize) -> usize {
    d - 2
}

/// p_i(theta) and its Jacobian columns: dv (D x 3) and dq (D x k), at z0.
fn model<const D: usize>(theta: &DVector<f64>, i: usize, z0: f64) -> (Vecd<D>, [[f64; 3]; D], [[f64; 3]; D]) {
    let k = nq(D);
    let (vx, vy, vz) = (theta[0], theta[1], theta[2]);
    let q = 3 + k * i;
    let (tx, ty) = (theta[q], theta[q + 1]);
    let dz = z0 - vz;
    let mut p = Vecd::<D>::zeros();
    p[0] = vx + tx * dz;
    p[1] = vy + ty * dz;
    p[2] = tx;
    p[3] = ty;
    let mut jv = [[0.0; 3]; D];
    let mut jq = [[0.0; 3]; D];
    jv[0] = [1.0, 0.0, -tx];
    jv[1] = [0.0, 1.0, -ty];
    jq[0][0] = dz;
    jq[1][1] = dz;
    jq[2][0] = 1.0;
    jq[3][1] = 1.0;
    if D == 5 {
        p[4] = theta[q + 2];
        jq[4][2] = 1.0;
    }
    (p, jv, jq)
}

/// The vertex model of track i linearised at theta: p_i = h_i(v, q_i) and its Jacobians
/// dp/dv (D x 3) and dp/dq_i (D x (D - 2)), at z0.
pub fn linearised_model<const D: usize>(theta: &DVector<f64>, i: usize, z0: f64) -> (Vecd<D>, DMatrix<f64>, DMatrix<f64>) {
    let k = nq(D);
    let (p, jv, jq) = model::<D>(theta, i, z0);
    (p, DMatrix::from_fn(D, 3, |r, c| jv[r][c]), DMatrix::from_fn(D, k, |r, c| jq[r][c]))
}

/// The mass constraint's function m^2(theta) and its gradient over theta (D = 5).
pub fn mass_constraint(theta: &DVector<f64>, masses: &[f64]) -> (f64, DVector<f64>) {
    mass2(theta, masses)
}

/// J_i as a dense D x m matrix.
pub fn jacobian<const D: usize>(theta: &DVector<f64>, i: usize, z0: f64) -> DMatrix<f64> {
    let k = nq(D);
    let (_, jv, jq) = model::<D>(theta, i, z0);
    let mut j = DMatrix::zeros(D, theta.len());
    for r in 0..D {
        for c in 0..3 {
            j[(r, c)] = jv[r][c];
        }
        for c in 0..k {
            j[(r, 3 + k * i + c)] = jq[r][c];
        }
    }
    j
}

/// Invariant mass squared of the daughters (forward tracks, q/p states) and its gradient.
fn mass2(theta: &DVector<f64>, masses: &[f64]) -> (f64, DVector<f64>) {
    let k = 3;
    let n = masses.len();
    let mut e = 0.0;
    let mut ptot = nalgebra::Vector3::zeros();
    let mut de: Vec<[f64; 3]> = Vec::with_capacity(n);
    let mut dp: Vec<[nalgebra::Vector3<f64>; 3]> = Vec::with_capacity(n);
    for i in 0..n {
        let q = 3 + k * i;
        let (tx, ty, qop) = (theta[q], theta[q + 1], theta[q + 2]);
        let d = nalgebra::Vector3::new(tx, ty, 1.0);
        let dn = d.norm();
        let u = d / dn;
        let pm = 1.0 / qop.abs();
        let ei = (pm * pm + masses[i] * masses[i]).sqrt();
        e += ei;
        ptot += u * pm;
        let dpm = -qop.signum() / (qop * qop);
        let dudtx = (nalgebra::Vector3::x() - u * u.x) / dn;
        let dudty = (nalgebra::Vector3::y() - u * u.y) / dn;
        de.push([0.0, 0.0, pm * dpm / ei]);
        dp.push([dudtx * pm, dudty * pm, u * dpm]);
    }
    let m2 = e * e - ptot.norm_squared();
    let mut g = DVector::zeros(3 + k * n);
    for i in 0..n {
        for c in 0..3 {
            g[3 + k * i + c] = 2.0 * e * de[i][c] - 2.0 * ptot.dot(&dp[i][c]);
        }
    }
    (m2, g)
}

/// Fit a vertex to the tracks' reference states. `refs` are re-made at the
/// current vertex z by `remake(z0)` between outer iterations.
pub fn fit_vertex<const D: usize>(
    mut refs: Vec<TrackRef<D>>,
    cfg: &VertexConfig,
    mut remake: impl FnMut(f64) -> Option<Vec<TrackRef<D>>>,
) -> Option<(VertexFit<D>, Vec<TrackRef<D>>)> {
    let n = refs.len();
    let k = nq(D);
    let m = 3 + k * n;
    if n < 2 {
        return None;
    }
    if let Some(mh) = &cfg.mass {
        if D != 5 || mh.daughters.len() != n {
            return None;
        }
    }
    let mut theta = start_theta(&refs)?;
    let mut outer = 0;
    loop {
        outer += 1;
        let z0 = refs[0].z0;
        let g: Vec<Matd<D>> = refs.iter().map(|r| spd_solve(&r.cin, &Matd::<D>::identity())).collect::<Option<_>>()?;
        let mut cov = DMatrix::<f64>::zeros(m, m);
        let mut blocks = None;
        for _inner in 0..cfg.max_inner {
            let small = if cfg.mass.is_none() {
                let (small, b) = billoir_iteration(&mut theta, &refs, &g, z0, cfg, &mut cov)?;
                blocks = Some(b);
                small
            } else {
                dense_iteration(&mut theta, &refs, &g, z0, cfg, &mut cov)?
            };
            if small {
                break;
            }
        }
        let (chi2, p_new) = vertex_chi2(&theta, &refs, &g, z0, cfg);
        let vz = theta[2];
        // Straight tracks: the extrapolation to z0 and the vertex model are linear, so z0 need
        // not move to the vertex (unless far, where the material crossed could differ).
        // In a field the curvature between z0 and the vertex needs z0 -> vz.
        let done = if D == 4 { (vz - z0).abs() < 1.0 } else { (vz - z0).abs() < 1e-7 };
        if done || outer >= cfg.max_outer {
            if !chi2.is_finite() || cov.iter().any(|x| !x.is_finite()) {
                return None;
            }
            let ndf = 2 * n as i32 - 3 + if cfg.beamspot.is_some() { 2 } else { 0 } + if cfg.mass.is_some() { 1 } else { 0 };
            return Some((VertexFit { z0, theta, cov, p_new, chi2, ndf, outer_iterations: outer, blocks }, refs));
        }
        // re-make the reference states at the vertex z: the model is then exact there
        refs = remake(vz)?;
        // keep the direction parameters; they refer to the same tracks
    }
}

/// The starting vertex parameters: the point closest to all track lines, and the
/// tracks' own slopes (and q/p).
fn start_theta<const D: usize>(refs: &[TrackRef<D>]) -> Option<DVector<f64>> {
    let (n, k) = (refs.len(), nq(D));
    // start: the point closest to all track lines, and the tracks' own slopes
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut rhs = nalgebra::Vector3::<f64>::zeros();
    for r in refs {
        let d = nalgebra::Vector3::new(r.p[2], r.p[3], 1.0).normalize();
        let proj = nalgebra::Matrix3::identity() - d * d.transpose();
        a += proj;
        rhs += proj * nalgebra::Vector3::new(r.p[0], r.p[1], r.z0);
    }
    // weak pull to z0 for (nearly) parallel tracks
    a[(2, 2)] += 1e-6;
    rhs[2] += 1e-6 * refs[0].z0;
    let v0 = a.try_inverse()? * rhs;
    let mut theta = DVector::<f64>::zeros(3 + k * n);
    theta[0] = v0.x;
    theta[1] = v0.y;
    theta[2] = v0.z;
    for (i, r) in refs.iter().enumerate() {
        for c in 0..k {
            theta[3 + k * i + c] = r.p[2 + c];
        }
    }
    Some(theta)
}

/// The Billoir blocks of C' (see `VertexFit::blocks`).
type Blocks<const D: usize> = (M3, Vec<(SMatrix<f64, D, 3>, Matd<D>)>);

/// One Billoir step (no mass constraint): theta moved, C_theta and the blocks from
/// the per-track pieces. Returns whether the step was negligible.
fn billoir_iteration<const D: usize>(theta: &mut DVector<f64>, refs: &[TrackRef<D>], g: &[Matd<D>], z0: f64, cfg: &VertexConfig, cov: &mut DMatrix<f64>) -> Option<(bool, Blocks<D>)> {
    let (n, k) = (refs.len(), nq(D));
    let (step, cv, per) = billoir_step(theta, &refs, &g, z0, cfg.beamspot.as_ref())?;
    *theta += &step;
    let small = step.iter().enumerate().all(|(c, s)| s.abs() <= 1e-12 * (1.0 + theta[c].abs()));
    // C_theta from the blocks: cov(v) = C_v, cov(q_i, v) = -K_i C_v,
    // cov(q_i, q_j) = delta_ij W_i + K_i C_v K_j^T
    for a in 0..3 {
        for b in 0..3 {
            cov[(a, b)] = cv[(a, b)];
        }
    }
    let kcv: Vec<M3> = per.iter().map(|(_, kk, _, _)| kk * cv).collect();
    for i in 0..n {
        for a in 0..k {
            for b in 0..3 {
                cov[(3 + k * i + a, b)] = -kcv[i][(a, b)];
                cov[(b, 3 + k * i + a)] = -kcv[i][(a, b)];
            }
        }
        for j in 0..n {
            let c = kcv[i] * per[j].1.transpose();
            for a in 0..k {
                for b in 0..k {
                    let w = if i == j { per[i].0[(a, b)] } else { 0.0 };
                    cov[(3 + k * i + a, 3 + k * j + b)] = c[(a, b)] + w;
                }
            }
        }
    }
    let ub: Vec<(SMatrix<f64, D, 3>, Matd<D>)> = per
        .iter()
        .map(|(w, kk, a, b)| (a - b * kk, b * w * b.transpose()))
        .collect();
    Some((small, (cv, ub)))
}

/// One Gauss-Newton step on the dense normal equations (with a beam spot, and with the
/// mass constraint m^2 = M^2 by a Lagrange multiplier): theta moved, C_theta. Returns
/// whether the step was negligible.
fn dense_iteration<const D: usize>(theta: &mut DVector<f64>, refs: &[TrackRef<D>], g: &[Matd<D>], z0: f64, cfg: &VertexConfig, cov: &mut DMatrix<f64>) -> Option<bool> {
    let m = theta.len();
    let mut nm = DMatrix::<f64>::zeros(m, m);
    let mut b = DVector::<f64>::zeros(m);
    for (i, r) in refs.iter().enumerate() {
        let (p, _, _) = model::<D>(theta, i, z0);
        let res = r.p - p;
        let j = jacobian::<D>(theta, i, z0);
        let gd = DMatrix::from_fn(D, D, |a, c| g[i][(a, c)]);
        let jt_g = j.transpose() * &gd;
        nm += &jt_g * &j;
        b += &jt_g * DVector::from_column_slice(res.as_slice());
    }
    if let Some(bs) = &cfg.beamspot {
        for c in 0..2 {
            let w = 1.0 / (bs.sigma[c] * bs.sigma[c]);
            nm[(c, c)] += w;
            b[c] += w * (bs.xy[c] - theta[c]);
        }
    }
    let step;
    if let Some(mh) = &cfg.mass {
        // exact constraint m^2 = M^2 with a Lagrange multiplier: [[N, g], [g^T, 0]]
        let (m2, grad) = mass2(theta, &mh.daughters);
        let mut big = DMatrix::<f64>::zeros(m + 1, m + 1);
        big.view_mut((0, 0), (m, m)).copy_from(&nm);
        for c in 0..m {
            big[(c, m)] = grad[c];
            big[(m, c)] = grad[c];
        }
        let mut rr = DVector::<f64>::zeros(m + 1);
        rr.rows_mut(0, m).copy_from(&b);
        rr[m] = mh.mother * mh.mother - m2;
        let lu = big.clone().lu();
        let sol = lu.solve(&rr)?;
        step = sol.rows(0, m).into_owned();
        let inv = lu.try_inverse()?;
        *cov = inv.view((0, 0), (m, m)).into_owned();
    } else {
        let ch = nm.clone().cholesky()?;
        step = ch.solve(&b);
        *cov = ch.inverse();
    }
    *theta += &step;
    Some(step.iter().enumerate().all(|(c, s)| s.abs() <= 1e-12 * (1.0 + theta[c].abs())))
}

/// The vertex chi2 at theta and the fitted reference states p'.
fn vertex_chi2<const D: usize>(theta: &DVector<f64>, refs: &[TrackRef<D>], g: &[Matd<D>], z0: f64, cfg: &VertexConfig) -> (f64, Vec<Vecd<D>>) {
    let n = refs.len();
    let mut chi2 = 0.0;
    let mut p_new = Vec::with_capacity(n);
    for (i, r) in refs.iter().enumerate() {
        let (p, _, _) = model::<D>(theta, i, z0);
        let res = r.p - p;
        chi2 += res.dot(&(g[i] * res));
        p_new.push(p);
    }
    if let Some(bs) = &cfg.beamspot {
        for c in 0..2 {
            let res = bs.xy[c] - theta[c];
            chi2 += res * res / (bs.sigma[c] * bs.sigma[c]);
        }
    }
    (chi2, p_new)
}

