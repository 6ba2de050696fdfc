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
//!
//! Files: this one (the tracks' reference states, the update of their residuals),
//! `fit.rs` (the vertex fit: Billoir's form, or dense with a mass constraint).

use nalgebra::{DMatrix, DVector, SMatrix};

use crate::fit::{momentum_of, FitConfig, Workspace};
use crate::geometry::{cross_uv, Detector};
use crate::kalman::{spd_solve, Matd, Vecd};
use crate::propagation::{highland_theta0, propagate, slope_noise};

mod fit;
pub use fit::{fit_vertex, jacobian, linearised_model, mass_constraint};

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
    let (b, cr0k) = cross_to_reference(ws, r);
    // Extrapolate to z0 through the material in between (kinks as noise).
    let mut x = ws.sm.x[r];
    let mut c = ws.state_covariance(r);
    let mut f_tot = Matd::<D>::identity();
    let mats = material_to(det, ws, r, &x, z0, cfg);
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

/// B_k = C_{r,k} for every site k and C_{r,0} K (the prior's part): the cross
/// covariances of the reference site r with every site, without the seed prior.
fn cross_to_reference<const D: usize>(ws: &Workspace<D>, r: usize) -> (Vec<Matd<D>>, Matd<D>) {
    let n = ws.sites.len();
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
    (b, c0r.transpose() * ws.sm.prior.k)
}

/// The material planes between reference site r (state x) and z0, in the order the
/// extrapolation crosses them: (z, plane).
fn material_to<const D: usize>(det: &Detector, ws: &Workspace<D>, r: usize, x: &Vecd<D>, z0: f64, cfg: &FitConfig) -> Vec<(f64, usize)> {
    let zr = ws.sites[r].z;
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
    mats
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

/// The vertex's pull on a track's reference state, u = F^T C_in^-1 dp (dp = p' - p, the
/// reference state's change in the vertex fit), and the track's states after the
/// vertex update, x_s' = x_s + C'_{s,r} u for every site (theory section 6): by vector
/// recursions through the smoother gains, the seed prior removed (C' = C + C_{.,0} K
/// C_{0,.}, as in `cross_to_reference`). None if C_in is singular.
pub fn updated_states<const D: usize>(ws: &Workspace<D>, r: &TrackRef<D>, dp: &Vecd<D>) -> Option<(Vec<Vecd<D>>, Vecd<D>)> {
    let u = r.f_tot.tr_mul(&spd_solve(&r.cin, dp)?);
    let (sm, n, k) = (&ws.sm, ws.sites.len(), r.site);
    // C_{s,k} u = A_s C_{s+1,k} u below k, C_s A_{s-1}^T .. A_k^T u above
    let mut v = vec![Vecd::<D>::zeros(); n];
    v[k] = sm.c[k] * u;
    for s in (0..k).rev() {
        v[s] = sm.a[s] * v[s + 1];
    }
    let mut mu = u;
    for s in k + 1..n {
        mu = sm.a[s - 1].tr_mul(&mu);
        v[s] = sm.c[s] * mu;
    }
    let mut xs = sm.x.clone();
    if sm.prior.removed {
        // the prior's part C_{s,0} K C_{0,k} u = C_s (A_{s-1}^T .. A_0^T) K v_0
        let mut mu = sm.prior.k * v[0];
        for s in 0..n {
            if s > 0 {
                mu = sm.a[s - 1].tr_mul(&mu);
            }
            v[s] += sm.c[s] * mu;
        }
    }
    for (x, d) in xs.iter_mut().zip(&v) {
        *x += d;
    }
    Some((xs, u))
}

/// What the vertex adds to the information on a track's reference state x_r: the
/// track's states after the vertex have the covariance C'_st - C'_sr W C'_rt, with
/// W = F^T C_in^-1 (C_in - C_p') C_in^-1 F (C_p' the covariance of the track's p in the
/// vertex fit, `updated_cov`; F = dp/dx_r). None if C_in is singular.
pub fn state_information<const D: usize>(r: &TrackRef<D>, c_p: &Matd<D>) -> Option<Matd<D>> {
    let g = spd_solve(&r.cin, &r.f_tot)?; // C_in^-1 F
    Some(g.transpose() * (r.cin - c_p) * g)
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
