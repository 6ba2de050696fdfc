//! The vertex fit of the tracks' reference states p_i = h_i(v, q_i): Billoir's
//! form without a mass constraint (3 x 3 for the vertex, the tracks eliminated);
//! with the exact mass constraint, dense normal equations minimised on the surface
//! m^2 = M^2 (a beam spot in either).

use nalgebra::{Cholesky, DMatrix, DVector, Dyn, SMatrix};

use super::{BeamSpot, MassHypothesis, TrackRef, VertexConfig, VertexFit};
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
            let small = match &cfg.mass {
                None => {
                    let (small, b) = billoir_iteration(&mut theta, &refs, &g, z0, cfg, &mut cov)?;
                    blocks = Some(b);
                    small
                }
                Some(mh) => mass_iteration(&mut theta, &refs, &g, z0, cfg, mh, &mut cov)?,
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

/// The dense normal equations N, b of the vertex chi2 at theta (the beam spot included).
fn dense_normal<const D: usize>(theta: &DVector<f64>, refs: &[TrackRef<D>], g: &[Matd<D>], z0: f64, cfg: &VertexConfig) -> (DMatrix<f64>, DVector<f64>) {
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
    (nm, b)
}

/// C_theta of the mass-constrained linearised model at theta: the top-left block of
/// [[N, g], [g^T, 0]]^-1 (the Gauss-Newton N: the covariance of the linear model the
/// alignment and the Millepede records use).
fn constrained_cov(nm: &DMatrix<f64>, grad: &DVector<f64>) -> Option<DMatrix<f64>> {
    let m = nm.nrows();
    let inv = bordered(nm, grad).lu().try_inverse()?;
    Some(inv.view((0, 0), (m, m)).into_owned())
}

/// [[w, g], [g^T, 0]]: the normal equations bordered by the constraint's gradient.
fn bordered(w: &DMatrix<f64>, grad: &DVector<f64>) -> DMatrix<f64> {
    let m = w.nrows();
    let mut big = DMatrix::<f64>::zeros(m + 1, m + 1);
    big.view_mut((0, 0), (m, m)).copy_from(w);
    for c in 0..m {
        big[(c, m)] = grad[c];
        big[(m, c)] = grad[c];
    }
    big
}

/// The Hessian of m^2(theta) by central differences of its analytic gradient. It only
/// sets the Newton steps' rate: the fit's fixed point (b = lambda grad, m^2 = M^2) is
/// that of the analytic gradient.
fn mass2_hessian(theta: &DVector<f64>, masses: &[f64]) -> DMatrix<f64> {
    let m = theta.len();
    let mut h = DMatrix::<f64>::zeros(m, m);
    let mut t = theta.clone();
    for j in 3..m {
        let e = 1e-6 * (theta[j].abs() + 1e-3);
        t[j] = theta[j] + e;
        let (_, gp) = mass2(&t, masses);
        t[j] = theta[j] - e;
        let (_, gm) = mass2(&t, masses);
        t[j] = theta[j];
        h.set_column(j, &((gp - gm) / (2.0 * e)));
    }
    (&h + h.transpose()) * 0.5
}

/// The largest fraction (at most 1) of `step` that changes no q/p by more than half of
/// itself: a track's charge is not the fit's to change (m^2 sees only |q/p|, and a flipped
/// track lies on another branch of the surface, with its own local minimum).
fn qop_limit(theta: &DVector<f64>, step: &DVector<f64>) -> f64 {
    let mut t: f64 = 1.0;
    for q in (5..theta.len()).step_by(3) {
        if step[q].abs() > 0.5 * theta[q].abs() {
            t = t.min(0.5 * theta[q].abs() / step[q].abs());
        }
    }
    t
}

/// Whether m^2 meets M^2 (m^2 = E^2 - |P|^2 cancels: its rounding is a few 1e-16 E^2).
fn on_mass(m2: f64, mh: &MassHypothesis) -> bool {
    (m2 - mh.mother * mh.mother).abs() <= 1e-11 * mh.mother * mh.mother
}

/// Move theta onto m^2(theta) = M^2 by the least change in the chi2's metric N:
/// Newton steps -c N^-1 g / (g^T N^-1 g), each limited by `qop_limit` and halved until
/// |c| falls. None if the constraint cannot be met.
fn onto_mass(theta: &mut DVector<f64>, nm: &Cholesky<f64, Dyn>, mh: &MassHypothesis) -> Option<()> {
    let target = mh.mother * mh.mother;
    let (mut m2, mut grad) = mass2(theta, &mh.daughters);
    for _ in 0..60 {
        let c = m2 - target;
        if on_mass(m2, mh) {
            return Some(());
        }
        let dir = nm.solve(&grad);
        let slope = grad.dot(&dir);
        if !(slope > 0.0 && slope.is_finite()) {
            return None;
        }
        let step = dir * (-c / slope);
        let mut t = qop_limit(theta, &step);
        let mut moved = false;
        for _ in 0..30 {
            let trial = &*theta + &step * t;
            let (m2t, gt) = mass2(&trial, &mh.daughters);
            if (m2t - target).abs() < c.abs() {
                (*theta, m2, grad, moved) = (trial, m2t, gt, true);
                break;
            }
            t *= 0.5;
        }
        if !moved {
            return None;
        }
    }
    None
}

/// One step of the mass-constrained fit: minimise the vertex chi2 on the surface
/// m^2(theta) = M^2. Gauss-Newton with the constraint linearised (the step of
/// [[N, g], [g^T, 0]]) ignores the surface's curvature and can cycle between two
/// points that both miss the constraint (low-ndf tracks, where q/p is known to tens
/// of percent); here every iterate lies on the surface (moved onto it along N^-1 g, the
/// least change in the chi2's metric), the Newton step uses the Lagrangian's
/// curvature N + lambda d2m^2 (lambda the least-squares multiplier b = lambda g), and a
/// step is halved until the chi2 decreases. Returns whether the step was negligible.
fn mass_iteration<const D: usize>(theta: &mut DVector<f64>, refs: &[TrackRef<D>], g: &[Matd<D>], z0: f64, cfg: &VertexConfig, mh: &MassHypothesis, cov: &mut DMatrix<f64>) -> Option<bool> {
    let m = theta.len();
    if !on_mass(mass2(theta, &mh.daughters).0, mh) {
        let (nm, _) = dense_normal(theta, refs, g, z0, cfg);
        onto_mass(theta, &nm.cholesky()?, mh)?;
    }
    let (nm, b) = dense_normal(theta, refs, g, z0, cfg);
    let (m2, grad) = mass2(theta, &mh.daughters);
    let ch = nm.clone().cholesky()?;
    let (ninv_g, ninv_b) = (ch.solve(&grad), ch.solve(&b));
    let lambda = grad.dot(&ninv_b) / grad.dot(&ninv_g);
    *cov = constrained_cov(&nm, &grad)?;
    let kkt_step = |w: &DMatrix<f64>| -> Option<DVector<f64>> {
        let big = bordered(w, &grad);
        let mut rr = DVector::<f64>::zeros(m + 1);
        rr.rows_mut(0, m).copy_from(&b);
        rr[m] = mh.mother * mh.mother - m2;
        Some(big.lu().solve(&rr)?.rows(0, m).into_owned())
    };
    let w = &nm + mass2_hessian(theta, &mh.daughters) * lambda;
    let mut step = kkt_step(&w)?;
    if step.dot(&(&w * &step)) <= 0.0 {
        step = kkt_step(&nm)?; // the curvature is not positive along the step: Gauss-Newton
    }
    // Near the minimum (a step below 1e-4 of an error) Newton's step is taken whole: a line
    // search there compares chi2 values that differ by their rounding and would stall.
    let size = step.dot(&(&nm * &step));
    if size < 1e-8 {
        let mut last = &*theta + &step;
        onto_mass(&mut last, &ch, mh)?;
        *theta = last;
        return Some(size < 1e-24);
    }
    let chi0 = vertex_chi2(theta, refs, g, z0, cfg).0;
    let mut alpha = qop_limit(theta, &step);
    for _ in 0..40 {
        let mut trial = &*theta + &step * alpha;
        if onto_mass(&mut trial, &ch, mh).is_some() {
            let chi = vertex_chi2(&trial, refs, g, z0, cfg).0;
            if chi <= chi0 + 1e-13 * (1.0 + chi0) {
                let small = (&trial - &*theta).iter().enumerate().all(|(c, s)| s.abs() <= 1e-12 * (1.0 + trial[c].abs()));
                *theta = trial;
                return Some(small);
            }
        }
        alpha *= 0.5;
    }
    Some(true) // no step lowers the chi2: at its minimum to rounding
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

