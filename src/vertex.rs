//! Vertex (and mass) constraints inside the alignment without refitting the
//! tracks (theory.md section 6).
//!
//! Each fitted track contributes its reference state p_i: the smoothed state at
//! the site nearest the vertex, extrapolated to z0 (near the vertex) with the
//! material crossed on the way: p_i = F x_ref, C_in = F C_ref F^T + Q. A
//! Billoir-Fruhwirth-Regler fit of p_i = h_i(v, q_i) (vertex v, per-track
//! direction and q/p q_i) gives updated states p_i' and their covariance C'_ij
//! (correlated between tracks). Hit residuals and H C H^T follow linearly
//! through the global covariance: with D_k = dr_k/dp_i = -H_k C_{k,ref} F^T C_in^-1,
//!   r_k' = r_k + D_k (p_i' - p_i),
//!   (HCH)'_kl = (HCH)_kl + D_k (C'_ii - C_in) D_l^T   (same track),
//!   (HCH)'_kl = D_k C'_ij D_l^T                       (k on i, l on j).

use nalgebra::{DMatrix, DVector, SMatrix};

use crate::fit::{momentum_of, FitConfig, Workspace};
use crate::geometry::{cross_uv, Detector};
use crate::kalman::{spd_solve, Matd, Vecd};
use crate::propagation::{highland_theta0, propagate, slope_noise};

/// A track's input to the vertex fit.
#[derive(Clone, Debug)]
pub struct TrackRef<const D: usize> {
    pub site: usize,
    pub z0: f64,
    pub p: Vecd<D>,
    pub cin: Matd<D>,
    /// per chain row a: y_a = cov(p, h_a . x_k) = F C'_{ref,k} h_a, so D_a = -y_a^T C_in^-1
    pub y: Vec<Vecd<D>>,
    /// F = dp/dx_ref, the transport from the reference site to z0
    pub f_tot: Matd<D>,
    /// With `track_reference_kinks`: the material between the reference site and z0,
    /// (G_m, Q_m) in the order crossed: the kink w_m ~ N(0, Q_m) at plane m moves p by
    /// G_m w_m (G_m the transport from m to z0), so p = F x_ref + sum_m G_m w_m + const
    /// and C_in = F C_ref F^T + sum_m G_m Q_m G_m^T. Empty otherwise.
    pub kinks: Vec<(Matd<D>, Matd<D>)>,
    /// The same material kinks, always recorded, for the moving-scatterer gradient
    /// (`scatterers::vertex_kink_terms`): plane, the state before the kink and its z, the
    /// transport of the kink to z0 (G_m) and its covariance Q_m (state space).
    pub ext: Vec<ExtKink<D>>,
}

/// A material kink between a track's reference site and its vertex.
#[derive(Clone, Debug)]
pub struct ExtKink<const D: usize> {
    pub plane: usize,
    pub x: Vecd<D>,
    pub z: f64,
    pub g: Matd<D>,
    pub q: Matd<D>,
}

/// Extrapolate the fitted track in `ws` to z0 (see module docs).
pub fn track_reference<const D: usize>(det: &Detector, ws: &Workspace<D>, z0: f64, p_track: f64, cfg: &FitConfig) -> Option<TrackRef<D>> {
    reference_impl(det, ws, z0, p_track, cfg, false)
}

/// `track_reference` that also records the material kinks crossed on the way to z0
/// (`TrackRef::kinks`), for exporting the vertex's linear model (Millepede records).
pub fn track_reference_kinks<const D: usize>(det: &Detector, ws: &Workspace<D>, z0: f64, p_track: f64, cfg: &FitConfig) -> Option<TrackRef<D>> {
    reference_impl(det, ws, z0, p_track, cfg, true)
}

fn reference_impl<const D: usize>(det: &Detector, ws: &Workspace<D>, z0: f64, p_track: f64, cfg: &FitConfig, record: bool) -> Option<TrackRef<D>> {
    let n = ws.sites.len();
    // the site nearest z0 (sites are ordered in z): the first or the last
    let r = if (ws.sites[0].z - z0).abs() <= (ws.sites[n - 1].z - z0).abs() { 0 } else { n - 1 };
    let zr = ws.sites[r].z;
    // B_k = C_{r,k} for every site (theory section 3), without the seed prior:
    // C'_{r,k} = C_{r,k} + C_{r,0} K C_{0,k}; C_{0,k} h_a is prior_g[a].
    let mut b = vec![Matd::<D>::zeros(); n];
    b[r] = ws.sm.c[r];
    let mut prod = Matd::<D>::identity();
    for k in r + 1..n {
        prod *= ws.sm.a[k - 1];
        b[k] = prod * ws.sm.c[k];
    }
    for k in (0..r).rev() {
        b[k] = b[k + 1] * ws.sm.a[k].transpose();
    }
    // C_{r,0} = (A_0 ... A_{r-1} C_r)^T
    let mut c0r = ws.sm.c[r];
    for k in (0..r).rev() {
        c0r = ws.sm.a[k] * c0r;
    }
    let cr0k = c0r.transpose() * ws.sm.prior.k;
    // Extrapolate to z0 through the material in between (kinks as noise).
    let mut x = ws.sm.x[r];
    let mut c = ws.state_covariance(r);
    let mut f_tot = Matd::<D>::identity();
    let up = z0 > zr;
    let mut mats: Vec<(f64, usize)> = Vec::new();
    if cfg.material {
        for (ip, pl) in det.material_between(zr, z0) {
            let is_ref_plane = ip == ws.sites[r].plane;
            if let Some((zc, u, v)) = cross_uv(pl, x[0], x[1], zr, x[2], x[3]) {
                // the state at a site is on the lower-z side of its plane: going up, the
                // reference plane's own material lies between it and the vertex
                let between = if up { (zc > zr && zc < z0) || (is_ref_plane && ws.sites[r].material) } else { zc < zr && zc > z0 && !is_ref_plane };
                if between && pl.bounds.contains(u, v) {
                    mats.push((if is_ref_plane { zr } else { zc }, ip));
                }
            }
        }
    }
    mats.sort_by(|a, b| if up { a.0.partial_cmp(&b.0) } else { b.0.partial_cmp(&a.0) }.unwrap_or(std::cmp::Ordering::Equal));
    let field = det.field.as_ref();
    let mut z = zr;
    // the noise is evaluated on the reference trajectory, as in the track fit's chain
    let mut xr = ws.xref[r];
    let mut kinks: Vec<(Matd<D>, Matd<D>)> = Vec::new();
    let mut ext: Vec<ExtKink<D>> = Vec::new();
    for (zm, ip) in mats {
        let (xn, f) = propagate(&x, z, zm, field);
        x = xn;
        xr = propagate(&xr, z, zm, field).0;
        c = f * c * f.transpose();
        f_tot = f * f_tot;
        for k in kinks.iter_mut() {
            k.0 = f * k.0;
        }
        for k in ext.iter_mut() {
            k.g = f * k.g;
        }
        z = zm;
        let pl = &det.planes[ip];
        let nrm = pl.normal();
        let d = nalgebra::Vector3::new(xr[2], xr[3], 1.0);
        let cosi = (nrm.dot(&d).abs() / d.norm()).max(1e-6);
        let theta0 = highland_theta0(momentum_of(&xr, p_track, cfg), cfg.mass, pl.x_over_x0 / cosi);
        let qt = slope_noise(xr[2], xr[3], theta0);
        let mut qm = Matd::<D>::zeros();
        for i in 0..2 {
            for j in 0..2 {
                c[(2 + i, 2 + j)] += qt[i][j];
                qm[(2 + i, 2 + j)] = qt[i][j];
            }
        }
        if record {
            kinks.push((Matd::<D>::identity(), qm));
        }
        ext.push(ExtKink { plane: ip, x, z: zm, g: Matd::<D>::identity(), q: qm });
    }
    let (xn, f) = propagate(&x, z, z0, field);
    x = xn;
    c = f * c * f.transpose();
    f_tot = f * f_tot;
    for k in kinks.iter_mut() {
        k.0 = f * k.0;
    }
    for k in ext.iter_mut() {
        k.g = f * k.g;
    }
    // y_a for every chain row
    let mut y = Vec::with_capacity(ws.chain.rows.len());
    for (k, &(ra, rb)) in ws.chain.site_rows.iter().enumerate() {
        for row in ra..rb {
            let h = ws.chain.rows[row as usize].h;
            y.push(f_tot * (b[k] * h + cr0k * ws.sm.prior.g[row as usize]));
        }
    }
    for i in 0..D {
        for j in 0..i {
            let a = 0.5 * (c[(i, j)] + c[(j, i)]);
            c[(i, j)] = a;
            c[(j, i)] = a;
        }
    }
    Some(TrackRef { site: r, z0, p: x, cin: c, y, f_tot, kinks, ext })
}

#[derive(Clone, Debug)]
pub struct BeamSpot {
    pub xy: [f64; 2],
    pub sigma: [f64; 2],
}

#[derive(Clone, Debug)]
pub struct MassHypothesis {
    pub mother: f64,
    pub daughters: Vec<f64>,
}

#[derive(Clone, Debug)]
pub struct VertexConfig {
    pub beamspot: Option<BeamSpot>,
    pub mass: Option<MassHypothesis>,
    pub max_outer: usize,
    pub max_inner: usize,
}

impl Default for VertexConfig {
    fn default() -> Self {
        VertexConfig { beamspot: None, mass: None, max_outer: 6, max_inner: 30 }
    }
}

/// The vertex fit's result: parameters theta = (v, q_1..q_N), their covariance,
/// the updated states p_i' and the chi2 of the vertex.
#[derive(Clone, Debug)]
pub struct VertexFit<const D: usize> {
    pub z0: f64,
    pub theta: DVector<f64>,
    pub cov: DMatrix<f64>,
    pub p_new: Vec<Vecd<D>>,
    pub chi2: f64,
    pub ndf: i32,
    pub outer_iterations: usize,
    /// Without a mass constraint, the structure of C' (Billoir):
    /// C'_ij = U_i C_v U_j^T + delta_ij P_i, with U_i = A_i - B_i K_i, P_i = B_i W_i B_i^T.
    pub blocks: Option<(nalgebra::Matrix3<f64>, Vec<(SMatrix<f64, D, 3>, Matd<D>)>)>,
}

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
    // start: the point closest to all track lines, and the tracks' own slopes
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut rhs = nalgebra::Vector3::<f64>::zeros();
    for r in &refs {
        let d = nalgebra::Vector3::new(r.p[2], r.p[3], 1.0).normalize();
        let proj = nalgebra::Matrix3::identity() - d * d.transpose();
        a += proj;
        rhs += proj * nalgebra::Vector3::new(r.p[0], r.p[1], r.z0);
    }
    // weak pull to z0 for (nearly) parallel tracks
    a[(2, 2)] += 1e-6;
    rhs[2] += 1e-6 * refs[0].z0;
    let v0 = a.try_inverse()? * rhs;
    let mut theta = DVector::<f64>::zeros(m);
    theta[0] = v0.x;
    theta[1] = v0.y;
    theta[2] = v0.z;
    for (i, r) in refs.iter().enumerate() {
        for c in 0..k {
            theta[3 + k * i + c] = r.p[2 + c];
        }
    }
    let mut outer = 0;
    loop {
        outer += 1;
        let z0 = refs[0].z0;
        let g: Vec<Matd<D>> = refs.iter().map(|r| spd_solve(&r.cin, &Matd::<D>::identity())).collect::<Option<_>>()?;
        let mut cov = DMatrix::<f64>::zeros(m, m);
        let mut blocks = None;
        for _inner in 0..cfg.max_inner {
            if cfg.mass.is_none() {
                let (step, cv, per) = billoir_step(&theta, &refs, &g, z0, cfg.beamspot.as_ref())?;
                theta += &step;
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
                blocks = Some((cv, ub));
                if small {
                    break;
                }
                continue;
            }
            let mut nm = DMatrix::<f64>::zeros(m, m);
            let mut b = DVector::<f64>::zeros(m);
            for (i, r) in refs.iter().enumerate() {
                let (p, _, _) = model::<D>(&theta, i, z0);
                let res = r.p - p;
                let j = jacobian::<D>(&theta, i, z0);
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
                let (m2, grad) = mass2(&theta, &mh.daughters);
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
                cov = inv.view((0, 0), (m, m)).into_owned();
            } else {
                let ch = nm.clone().cholesky()?;
                step = ch.solve(&b);
                cov = ch.inverse();
            }
            theta += &step;
            let small = step.iter().enumerate().all(|(c, s)| s.abs() <= 1e-12 * (1.0 + theta[c].abs()));
            if small {
                break;
            }
        }
        // chi2 at the final theta
        let mut chi2 = 0.0;
        let mut p_new = Vec::with_capacity(n);
        for (i, r) in refs.iter().enumerate() {
            let (p, _, _) = model::<D>(&theta, i, z0);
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

/// C'_ij = J_i cov J_j^T (D x D).
pub fn updated_cov<const D: usize>(vf: &VertexFit<D>, i: usize, j: usize) -> Matd<D> {
    let ji = jacobian::<D>(&vf.theta, i, vf.z0);
    let jj = jacobian::<D>(&vf.theta, j, vf.z0);
    let c = ji * &vf.cov * jj.transpose();
    Matd::<D>::from_fn(|a, b| c[(a, b)])
}

/// Fit a vertex to the fitted tracks in `wss` (all converged).
pub fn fit_group<const D: usize>(det: &Detector, wss: &[Workspace<D>], p_tracks: &[f64], fcfg: &FitConfig, vcfg: &VertexConfig) -> Option<(VertexFit<D>, Vec<TrackRef<D>>)> {
    // starting z: the point closest to the tracks' lines (from their first sites)
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut rhs = nalgebra::Vector3::<f64>::zeros();
    let mut zmean = 0.0;
    for ws in wss {
        let x = ws.sm.x[0];
        let d = nalgebra::Vector3::new(x[2], x[3], 1.0).normalize();
        let proj = nalgebra::Matrix3::identity() - d * d.transpose();
        a += proj;
        rhs += proj * nalgebra::Vector3::new(x[0], x[1], ws.sites[0].z);
        zmean += ws.sites[0].z / wss.len() as f64;
    }
    a[(2, 2)] += 1e-6;
    rhs[2] += 1e-6 * zmean;
    let z0 = (a.try_inverse()? * rhs).z;
    let make = |z: f64| -> Option<Vec<TrackRef<D>>> {
        wss.iter().zip(p_tracks).map(|(ws, &p)| track_reference(det, ws, z, p, fcfg)).collect()
    };
    let refs = make(z0)?;
    fit_vertex(refs, vcfg, make)
}

/// dr_a/dp_i = -y_a^T C_in^-1 for every row of a track.
pub fn residual_derivs<const D: usize>(r: &TrackRef<D>) -> Option<Vec<Vecd<D>>> {
    let ginv = spd_solve(&r.cin, &Matd::<D>::identity())?;
    Some(r.y.iter().map(|y| -(ginv * y)).collect())
}

/// The constrained residuals r' and H C H^T' over all rows of all tracks of a
/// vertex (tracks in order, rows in chain order), as a dense matrix.
pub fn constrained<const D: usize>(wss: &mut [Workspace<D>], refs: &[TrackRef<D>], vf: &VertexFit<D>) -> Option<(Vec<f64>, DMatrix<f64>, Vec<usize>)> {
    let n = wss.len();
    let mut offs = vec![0usize];
    for ws in wss.iter() {
        offs.push(offs.last().unwrap() + ws.chain.rows.len());
    }
    let nr = offs[n];
    let mut r = vec![0.0; nr];
    let mut hch = DMatrix::<f64>::zeros(nr, nr);
    let mut ds = Vec::with_capacity(n);
    for (i, ws) in wss.iter_mut().enumerate() {
        let d = residual_derivs(&refs[i])?;
        let dp = vf.p_new[i] - refs[i].p;
        let sites = ws.row_sites();
        for a in 0..ws.chain.rows.len() {
            r[offs[i] + a] = ws.residual(a, sites[a]).0 + d[a].dot(&dp);
        }
        ws.compute_hch();
        let m = ws.chain.rows.len();
        let dc = updated_cov(vf, i, i) - refs[i].cin;
        for a in 0..m {
            for b in 0..m {
                hch[(offs[i] + a, offs[i] + b)] = ws.hch[a * m + b] + d[a].dot(&(dc * d[b]));
            }
        }
        ds.push(d);
    }
    for i in 0..n {
        for j in 0..n {
            if i == j {
                continue;
            }
            let cij = updated_cov(vf, i, j);
            for (a, da) in ds[i].iter().enumerate() {
                let t = cij.transpose() * da;
                for (b, db) in ds[j].iter().enumerate() {
                    hch[(offs[i] + a, offs[j] + b)] = t.dot(db);
                }
            }
        }
    }
    Some((r, hch, offs))
}
