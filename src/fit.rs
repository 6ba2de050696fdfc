//! The track fit on a detector: seed, sites (hits and material), iterated
//! Kalman fit around a reference trajectory, residuals and their covariance.
//!
//! Sites are ordered along z. The state at a site is on the lower-z side of the
//! plane's material: the kink of plane s enters the transport s -> s+1, so
//! Q_s = F_s G Q_theta G^T F_s^T with G the slope columns. Each iteration
//! linearises transport and measurement around the previous smoothed states
//! (Gauss-Newton on the full chi2 of hits and kinks) and moves every site to
//! the z where the reference crosses its plane.

use crate::geometry::{cross, measure, wrap_angle, Detector, MeasKind};
use crate::kalman::{hch, smooth, Chain, Matd, Row, Smoothed, Vecd};
use crate::propagation::{highland_theta0, propagate, slope_noise};

#[derive(Clone, Debug)]
pub struct FitConfig {
    /// mass hypothesis for beta in Highland [GeV]
    pub mass: f64,
    /// momentum used for the scattering when a track has none [GeV]
    pub default_p: f64,
    pub max_iter: usize,
    /// converged when the chi2 changes by less than this between iterations
    pub tol_chi2: f64,
    /// prior widths of the seed: position [mm], slope, q/p [1/GeV]; NaN: automatic
    /// (`seed_sigma`)
    pub seed_sigma: [f64; 3],
    pub material: bool,
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig { mass: 0.13957, default_p: 10.0, max_iter: 10, tol_chi2: 1e-3, seed_sigma: [f64::NAN; 3], material: true }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub plane: usize,
    pub m: [f64; 2],
    pub sigma: [f64; 2],
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(i32)]
pub enum Status {
    Ok = 0,
    TooFewMeasurements = 1,
    NotConverged = 2,
    Numerical = 3,
    SeedFailed = 4,
    ParallelPlane = 5,
}

#[derive(Clone, Copy, Debug)]
pub struct Site {
    pub plane: usize,
    pub z: f64,
    /// index of the hit in the track's hit slice, or -1 for a material site
    pub hit: i32,
    /// whether this site carries its plane's material (once per plane)
    pub material: bool,
}

#[derive(Clone, Debug)]
pub struct Workspace<const D: usize> {
    pub sites: Vec<Site>,
    pub chain: Chain<D>,
    pub sm: Smoothed<D>,
    pub xref: Vec<Vecd<D>>,
    pub hch: Vec<f64>,
    hch_buf: Vec<Vecd<D>>,
    /// first chain row of each hit (in hit order), -1 if the hit is not in the fit
    pub hit_row: Vec<i32>,
    /// Removal of the seed prior from the covariances (see `remove_prior`):
    /// per row g_a = C_{0,s} h_a, and K = (C0 - C_00^n)^-1.
    pub prior_g: Vec<Vecd<D>>,
    pub prior_k: Matd<D>,
    /// per plane: the number of the last track that crossed it (`stamp`)
    plane_stamp: Vec<u32>,
    stamp: u32,
    /// buffers of the moving-scatterer gradient (`scatterers`)
    pub ms: crate::scatterers::Scratch<D>,
}

impl<const D: usize> Default for Workspace<D> {
    fn default() -> Self {
        Workspace {
            sites: Vec::new(),
            chain: Chain::default(),
            sm: Smoothed::default(),
            xref: Vec::new(),
            hch: Vec::new(),
            hch_buf: Vec::new(),
            hit_row: Vec::new(),
            prior_g: Vec::new(),
            prior_k: Matd::<D>::zeros(),
            plane_stamp: Vec::new(),
            stamp: 0,
            ms: Default::default(),
        }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct TrackResult {
    pub status: Status,
    pub chi2: f64,
    pub ndf: i32,
    pub niter: u32,
}

/// Straight-line seed (x, y, tx, ty at z_ref) by Gauss-Newton on the hits.
/// `linear`: the hits measure linear functions of the line (untilted pixel/strip
/// planes), so one Gauss-Newton step from anywhere is the exact solution.
fn seed_line(det: &Detector, hits: &[Hit], zref: f64, linear: bool) -> Option<[f64; 4]> {
    // Start: a line through the space points we can form (pixels; radial + azimuthal pairs).
    let mut pts: Vec<(f64, f64, f64)> = Vec::with_capacity(if linear { 0 } else { hits.len() });
    for h in hits.iter().filter(|_| !linear) {
        let pl = &det.planes[h.plane];
        match pl.kind {
            Some(MeasKind::Pixel) => {
                let g = pl.origin + pl.rot.column(0) * h.m[0] + pl.rot.column(1) * h.m[1];
                pts.push((g.x, g.y, g.z));
            }
            Some(MeasKind::Azimuthal) => {
                // pair with the radial hit nearest in z
                let mut best: Option<(f64, f64)> = None;
                for o in hits {
                    let po = &det.planes[o.plane];
                    if po.kind == Some(MeasKind::Radial) {
                        let d = (po.origin.z - pl.origin.z).abs();
                        if best.map_or(true, |b| d < b.0) {
                            best = Some((d, o.m[0]));
                        }
                    }
                }
                if let Some((_, r)) = best {
                    let (s, c) = h.m[0].sin_cos();
                    let g = pl.origin + pl.rot.column(0) * (r * c) + pl.rot.column(1) * (r * s);
                    pts.push((g.x, g.y, g.z));
                }
            }
            _ => {}
        }
    }
    let mut par = [0.0; 4];
    if pts.len() >= 2 {
        // least squares x = a + t (z - zref) in x and y separately
        let n = pts.len() as f64;
        let (mut sz, mut szz, mut sx, mut sxz, mut sy, mut syz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for &(x, y, z) in &pts {
            let dz = z - zref;
            sz += dz;
            szz += dz * dz;
            sx += x;
            sxz += x * dz;
            sy += y;
            syz += y * dz;
        }
        let det_ = n * szz - sz * sz;
        if det_.abs() > 1e-9 * n * szz.max(1.0) {
            par = [(sx * szz - sz * sxz) / det_, (sy * szz - sz * syz) / det_, (n * sxz - sz * sx) / det_, (n * syz - sz * sy) / det_];
        } else {
            par = [sx / n, sy / n, 0.0, 0.0];
        }
    } else if pts.len() == 1 {
        par = [pts[0].0, pts[0].1, 0.0, 0.0];
    }
    // Gauss-Newton on the measurement model itself.
    for _ in 0..10 {
        let mut a = nalgebra::Matrix4::<f64>::zeros();
        let mut g = nalgebra::Vector4::<f64>::zeros();
        for hit in hits {
            let pl = &det.planes[hit.plane];
            let kind = pl.kind?;
            let c = cross(pl, par[0], par[1], zref, par[2], par[3])?;
            let mut hv = [0.0; 2];
            let mut dh = [[0.0; 4]; 2];
            let k = measure(kind, &c, &mut hv, &mut dh);
            for r in 0..k {
                let mut res = hit.m[r] - hv[r];
                if kind == MeasKind::Azimuthal {
                    res = wrap_angle(res);
                }
                let w = 1.0 / (hit.sigma[r] * hit.sigma[r]);
                let d = nalgebra::Vector4::new(dh[r][0], dh[r][1], dh[r][2], dh[r][3]);
                a += d * d.transpose() * w;
                g += d * (res * w);
            }
        }
        let step = crate::kalman::spd_solve(&a, &g)?;
        for i in 0..4 {
            par[i] += step[i];
        }
        // the seed only has to be close: the Kalman iterations converge from there
        if linear || step.iter().all(|s| s.abs() < 1e-4) {
            break;
        }
    }
    if par.iter().all(|p| p.is_finite()) {
        Some(par)
    } else {
        None
    }
}

/// The seed line (x, y, tx, ty at z_ref) from isotropic pixel hits on planes normal
/// to z (`Detector::pixel_xy`): each hit is a point (x, y) = o + R m with covariance
/// sigma^2 I, so the least-squares line (the exact solution that `seed_line`'s
/// Gauss-Newton step finds) is a weighted straight-line fit in x and in y.
fn seed_iso(det: &Detector, hits: &[Hit], zref: f64) -> Option<[f64; 4]> {
    let (mut sw, mut sz, mut szz) = (0.0, 0.0, 0.0);
    let (mut sx, mut sxz, mut sy, mut syz) = (0.0, 0.0, 0.0, 0.0);
    for h in hits {
        let pl = &det.planes[h.plane];
        let r = &pl.rot;
        let x = pl.origin.x + r[(0, 0)] * h.m[0] + r[(0, 1)] * h.m[1];
        let y = pl.origin.y + r[(1, 0)] * h.m[0] + r[(1, 1)] * h.m[1];
        let w = 1.0 / (h.sigma[0] * h.sigma[0]);
        let dz = pl.origin.z - zref;
        sw += w;
        sz += w * dz;
        szz += w * dz * dz;
        sx += w * x;
        sxz += w * x * dz;
        sy += w * y;
        syz += w * y * dz;
    }
    // the variance of the hits' z times their weight: zero if all lie in one plane
    let d = sw * szz - sz * sz;
    if !(d > 1e-12 * sw * szz) {
        return None;
    }
    let line = [(sx * szz - sz * sxz) / d, (sy * szz - sz * syz) / d, (sw * sxz - sz * sx) / d, (sw * syz - sz * sy) / d];
    line.iter().all(|p| p.is_finite()).then_some(line)
}

/// The seed prior's widths. Its information is removed exactly after the fit
/// (`remove_prior`), so the widths matter only for rounding, which grows like their
/// square (the filter subtracts prior-sized numbers): automatic widths are as tight
/// as is safe. Without a field the seed line is the fitted line up to the kinks
/// (far below 1 mm and 0.01); in a field the seed is a straight line that misses
/// the bending, so the prior stays wide.
pub fn seed_sigma(cfg: &FitConfig, field: bool) -> [f64; 3] {
    if cfg.seed_sigma.iter().all(|s| s.is_finite() && *s > 0.0) {
        cfg.seed_sigma
    } else if field {
        [10.0, 0.1, 1.0]
    } else {
        [1.0, 0.01, 1.0]
    }
}

pub(crate) fn momentum_of<const D: usize>(x: &Vecd<D>, p_track: f64, cfg: &FitConfig) -> f64 {
    if D == 5 {
        let qop = x[4].abs();
        if qop > 1e-6 {
            return (1.0 / qop).clamp(0.01, 1e5);
        }
        return if p_track.is_finite() && p_track > 0.0 { p_track } else { cfg.default_p };
    }
    if p_track.is_finite() && p_track > 0.0 {
        p_track
    } else {
        cfg.default_p
    }
}

/// Fit one track. `p` [GeV] (NaN: unknown) and `q` (0: unknown) seed the
/// momentum; without field p sets the multiple scattering.
pub fn fit_track<const D: usize>(det: &Detector, hits: &[Hit], p: f64, q: f64, cfg: &FitConfig, ws: &mut Workspace<D>) -> TrackResult {
    let fail = |status| TrackResult { status, chi2: 0.0, ndf: 0, niter: 0 };
    ws.hit_row.clear();
    ws.hit_row.resize(hits.len(), -1);
    let nmeas: usize = hits.iter().map(|h| det.planes[h.plane].kind.map_or(0, |k| k.dim())).sum();
    if nmeas < D + 1 {
        return fail(Status::TooFewMeasurements);
    }
    let zref = hits.iter().map(|h| det.planes[h.plane].origin.z).fold(f64::INFINITY, f64::min);
    let untilted_linear = |plane: usize| {
        let pl = &det.planes[plane];
        let nrm = pl.normal();
        nrm.x.abs() < 1e-14 && nrm.y.abs() < 1e-14 && matches!(pl.kind, None | Some(MeasKind::Pixel) | Some(MeasKind::Strip))
    };
    let field = det.field.as_ref();
    // Isotropic pixel hits on planes normal to z without a field: the hits are linear in
    // the line, and the fit falls apart into projections if the material planes are
    // normal to z too (`kalman::split_basis`).
    let iso = D == 4 && field.is_none() && hits.iter().all(|h| h.sigma[0] == h.sigma[1] && det.pixel_xy(h.plane));
    let linear_hits = iso || (D == 4 && hits.iter().all(|h| untilted_linear(h.plane)));
    let seed = if iso { seed_iso(det, hits, zref) } else { seed_line(det, hits, zref, linear_hits) };
    let Some(line) = seed else {
        return fail(Status::SeedFailed);
    };
    let qop0 = if D == 5 && q != 0.0 && p.is_finite() && p > 0.0 { q / p } else { 0.0 };
    let seed_at = |z: f64| -> Vecd<D> {
        let mut x = Vecd::<D>::zeros();
        x[0] = line[0] + line[2] * (z - zref);
        x[1] = line[1] + line[3] * (z - zref);
        x[2] = line[2];
        x[3] = line[3];
        if D == 5 {
            x[4] = qop0;
        }
        x
    };
    let crossing_z = |plane: usize| -> Option<(f64, [f64; 2])> {
        let (z, u, v) = crate::geometry::cross_uv(&det.planes[plane], line[0], line[1], zref, line[2], line[3])?;
        Some((z, [u, v]))
    };

    // Sites: every hit, plus material planes between the first and last hit that the seed crosses.
    ws.sites.clear();
    // planes seen by this track: stamped with the track's number
    ws.stamp = ws.stamp.wrapping_add(1);
    if ws.stamp == 0 || ws.plane_stamp.len() != det.planes.len() {
        ws.plane_stamp.clear();
        ws.plane_stamp.resize(det.planes.len(), 0);
        ws.stamp = 1;
    }
    for (i, h) in hits.iter().enumerate() {
        // a plane normal to z is crossed at its origin's z
        let z = if iso {
            det.planes[h.plane].origin.z
        } else {
            let Some((z, _)) = crossing_z(h.plane) else {
                return fail(Status::ParallelPlane);
            };
            z
        };
        let first = ws.plane_stamp[h.plane] != ws.stamp;
        ws.plane_stamp[h.plane] = ws.stamp;
        ws.sites.push(Site { plane: h.plane, z, hit: i as i32, material: first });
    }
    let (zlo, zhi) = ws.sites.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| (a.min(s.z), b.max(s.z)));
    if cfg.material {
        for (ip, pl) in det.material_between(zlo, zhi) {
            if ws.plane_stamp[ip] != ws.stamp {
                if let Some((z, uv)) = crossing_z(ip) {
                    if z > zlo && z < zhi && pl.bounds.contains(uv[0], uv[1]) {
                        ws.sites.push(Site { plane: ip, z, hit: -1, material: true });
                    }
                }
            }
        }
    }
    ws.sites.sort_by(|a, b| a.z.partial_cmp(&b.z).unwrap_or(std::cmp::Ordering::Equal));
    let n = ws.sites.len();

    // A straight track through planes perpendicular to z measuring u, v is linear: one pass.
    let linear = linear_hits && ws.sites.iter().all(|s| untilted_linear(s.plane));

    let split = linear && iso;
    ws.xref.clear();
    for s in &ws.sites {
        ws.xref.push(seed_at(s.z));
    }
    let mut c0 = Matd::<D>::zeros();
    let ss = seed_sigma(cfg, det.field.is_some());
    for i in 0..D {
        let s = if i < 2 { ss[0] } else if i < 4 { ss[1] } else { ss[2] };
        c0[(i, i)] = s * s;
    }

    let mut prev_chi2 = f64::INFINITY;
    let mut niter = 0u32;
    let mut converged = false;
    for it in 0..cfg.max_iter.max(1) {
        niter = it as u32 + 1;
        // Linearise around the reference.
        let mut hl_key = [f64::NAN; 7];
        let mut hl_q = [[0.0; 2]; 2];
        let ch = &mut ws.chain;
        ch.clear();
        for (si, s) in ws.sites.iter().enumerate() {
            let xr = &ws.xref[si];
            let pl = &det.planes[s.plane];
            let start = ch.rows.len() as u32;
            if s.hit >= 0 {
                let hit = &hits[s.hit as usize];
                ws.hit_row[s.hit as usize] = start as i32;
                if iso {
                    // (u, v) = R^T (x - o) is linear in (x, y): rows (R_xk, R_yk, 0, 0)
                    let r = &pl.rot;
                    for k in 0..2 {
                        let mut h = Vecd::<D>::zeros();
                        h[0] = r[(0, k)];
                        h[1] = r[(1, k)];
                        ch.rows.push(Row::new(h, hit.sigma[k] * hit.sigma[k], hit.m[k] + r[(0, k)] * pl.origin.x + r[(1, k)] * pl.origin.y));
                    }
                } else {
                    let kind = pl.kind.expect("hit on a measuring plane");
                    let Some(c) = cross(pl, xr[0], xr[1], s.z, xr[2], xr[3]) else {
                        return fail(Status::ParallelPlane);
                    };
                    let mut hv = [0.0; 2];
                    let mut dh = [[0.0; 4]; 2];
                    let k = measure(kind, &c, &mut hv, &mut dh);
                    for r in 0..k {
                        let mut h = Vecd::<D>::zeros();
                        for i in 0..4 {
                            h[i] = dh[r][i];
                        }
                        let mut res = hit.m[r] - hv[r];
                        if kind == MeasKind::Azimuthal {
                            res = wrap_angle(res);
                        }
                        ch.rows.push(Row::new(h, hit.sigma[r] * hit.sigma[r], res + h.dot(xr)));
                    }
                }
            }
            ch.site_rows.push((start, ch.rows.len() as u32));
            if si + 1 < n {
                let z1 = ws.sites[si + 1].z;
                let mut qt = [[0.0; 2]; 2];
                if cfg.material && s.material && pl.x_over_x0 > 0.0 {
                    // Highland costs a log and square roots: reuse it while its inputs repeat
                    // (a straight reference crossing parallel planes of equal thickness)
                    let nrm = pl.normal();
                    let key = [momentum_of(xr, p, cfg), pl.x_over_x0, xr[2], xr[3], nrm.x, nrm.y, nrm.z];
                    if key != hl_key {
                        hl_key = key;
                        let d = nalgebra::Vector3::new(xr[2], xr[3], 1.0);
                        let cosi = nrm.dot(&d).abs() / d.norm();
                        hl_q = slope_noise(xr[2], xr[3], highland_theta0(key[0], cfg.mass, pl.x_over_x0 / cosi.max(1e-6)));
                    }
                    qt = hl_q;
                }
                if field.is_none() {
                    // the straight line: F from dz, b = 0 exactly, Q = (F G) Q_t (F G)^T
                    // from Q_t (the chain leaves F and Q out, `Chain::transport`)
                    ch.b.push(Vecd::<D>::zeros());
                    ch.straight_dz.push(z1 - s.z);
                    ch.qt.push([qt[0][0], qt[0][1], qt[1][1]]);
                } else {
                    let (xp, f) = propagate(xr, s.z, z1, field);
                    ch.b.push(xp - f * xr);
                    // Q = (F G) Q_theta (F G)^T, G the slope columns
                    let mut q = Matd::<D>::zeros();
                    for r in 0..D {
                        for c in 0..D {
                            let mut acc = 0.0;
                            for a in 0..2 {
                                for b in 0..2 {
                                    acc += f[(r, 2 + a)] * qt[a][b] * f[(c, 2 + b)];
                                }
                            }
                            q[(r, c)] = acc;
                        }
                    }
                    ch.f.push(f);
                    ch.q.push(q);
                }
            }
        }
        ch.x0 = ws.xref[0];
        ch.c0 = c0;
        // A straight track through planes normal to z with isotropic pixel hits falls apart
        // into two projections along the axes of the kinks, which the reference's common
        // slope t sets: Q_t ~ I + t t^T (`kalman::split_basis`); the prior is isotropic.
        if split {
            let (tx, ty) = (line[2], line[3]);
            let tn = (tx * tx + ty * ty).sqrt();
            ch.split = Some(if tn > 0.0 { (tx / tn, ty / tn) } else { (1.0, 0.0) });
        }
        if smooth(&ws.chain, &mut ws.sm).is_err() {
            return fail(Status::Numerical);
        }
        let chi2 = ws.sm.chi2;
        if !chi2.is_finite() {
            return fail(Status::Numerical);
        }
        if linear || (it > 0 && (chi2 - prev_chi2).abs() < cfg.tol_chi2) {
            converged = true;
            break;
        }
        prev_chi2 = chi2;
        if it + 1 == cfg.max_iter.max(1) {
            break;
        }
        // New reference: the smoothed states, moved to where they cross their planes.
        for (si, s) in ws.sites.iter_mut().enumerate() {
            let x = ws.sm.x[si];
            let pl = &det.planes[s.plane];
            match cross(pl, x[0], x[1], s.z, x[2], x[3]) {
                Some(c) if c.dz.is_finite() => {
                    let (xn, _) = propagate(&x, s.z, s.z + c.dz, field);
                    ws.xref[si] = xn;
                    s.z += c.dz;
                }
                _ => return fail(Status::ParallelPlane),
            }
        }
    }
    if ws.remove_prior().is_none() {
        return fail(Status::Numerical);
    }
    let ndf = ws.chain.rows.len() as i32 - D as i32;
    TrackResult { status: if converged { Status::Ok } else { Status::NotConverged }, chi2: ws.sm.chi2, ndf, niter }
}

impl<const D: usize> Workspace<D> {
    /// Residual r = m - h(x^n) and R_kk = V - H C^n H^T of one chain row.
    pub fn residual(&self, row: usize, site: usize) -> (f64, f64) {
        let r = &self.chain.rows[row];
        let x = &self.sm.x[site];
        let res = r.m - r.dot(x);
        let hch = self.sm.split_row_hch(&r.h, site).unwrap_or_else(|| {
            let g = &self.prior_g[row];
            r.dot(&r.c_h(&self.sm.c[site])) + g.dot(&(self.prior_k * g))
        });
        (res, r.v - hch)
    }

    /// The seed prior (x0, C0) at site 0 only starts the filter: its information is
    /// removed exactly (Woodbury, a rank-D downdate of the global information
    /// matrix): C'_ij = C_ij + C_i0 K C_0j and x'_i = x_i + C_i0 K (x_0 - x0),
    /// K = (C0 - C_00)^-1. So states, covariances, R and the alignment derivatives
    /// are those of the hits and kinks alone (the seed's parameters count out of
    /// the ndf, and global detector moves are exact zero modes).
    fn remove_prior(&mut self) -> Option<()> {
        if self.sm.is_split() {
            self.prior_k = crate::kalman::remove_prior_split(&self.chain, &mut self.sm, &mut self.prior_g)?;
            return Some(());
        }
        let n = self.sites.len();
        let diff = self.chain.c0 - self.sm.c[0];
        self.prior_k = crate::kalman::spd_solve(&diff, &Matd::<D>::identity())?;
        let d0 = self.prior_k * (self.sm.x[0] - self.chain.x0);
        self.prior_g.clear();
        // C_{0,s} = Pi_s C_s with Pi_s = A_0 ... A_{s-1}: g_a = Pi_s (C_s h_a), and the
        // state correction C_{s,0} d0 = C_s u_s with u_s = Pi_s^T d0 (a vector recursion)
        let mut pi = Matd::<D>::identity();
        let mut u = d0;
        for s in 0..n {
            if s > 0 {
                let a = &self.sm.a[s - 1];
                pi = crate::kalman::mat_mul(&pi, a);
                u = a.tr_mul(&u);
            }
            let c = &self.sm.c[s];
            let (ra, rb) = self.chain.site_rows[s];
            for r in ra..rb {
                self.prior_g.push(crate::kalman::mat_vec(&pi, &self.chain.rows[r as usize].c_h(c)));
            }
            let dx = crate::kalman::mat_vec(c, &u);
            self.sm.x[s] += dx;
        }
        // chi2 of the hits and kinks alone: the prior acted as one more measurement of
        // x_0, which added r^T (C0 + C'_00)^-1 r with r = x'_0 - x0 (x', C' without it)
        let c00 = self.sm.c[0] + self.sm.c[0] * self.prior_k * self.sm.c[0];
        let r0 = self.sm.x[0] - self.chain.x0;
        let wr0 = crate::kalman::spd_solve(&(self.chain.c0 + c00), &r0)?;
        self.sm.chi2 -= r0.dot(&wr0);
        Some(())
    }

    /// Covariance of the smoothed state at site s, the seed prior removed.
    pub fn state_covariance(&self, s: usize) -> Matd<D> {
        if s == 0 {
            if let Some(c) = self.sm.split_c00() {
                return c;
            }
        }
        let mut pi = Matd::<D>::identity();
        for k in 0..s {
            pi *= self.sm.a[k];
        }
        let c0s = pi * self.sm.c[s];
        self.sm.c[s] + c0s.transpose() * self.prior_k * c0s
    }

    /// The site of every chain row.
    pub fn row_sites(&self) -> Vec<usize> {
        let mut out = vec![0; self.chain.rows.len()];
        for (s, &(a, b)) in self.chain.site_rows.iter().enumerate() {
            for r in a..b {
                out[r as usize] = s;
            }
        }
        out
    }

    /// H C H^T over all rows from the global covariance (into self.hch).
    pub fn compute_hch(&mut self) {
        if self.sm.is_split() {
            // the prior's term included, per projection
            crate::kalman::hch_split(&self.chain, &self.sm, &mut self.hch, &mut self.hch_buf);
            return;
        }
        hch(&self.chain, &self.sm, &mut self.hch, &mut self.hch_buf);
        let nr = self.chain.rows.len();
        for a in 0..nr {
            let kg = self.prior_k * self.prior_g[a];
            for b in a..nr {
                let v = self.prior_g[b].dot(&kg);
                self.hch[a * nr + b] += v;
                if b != a {
                    self.hch[b * nr + a] += v;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Bounds, Plane};
    use nalgebra::Vector3;

    fn telescope(n: usize, kind: MeasKind, tilt: f64) -> Detector {
        let planes = (0..n)
            .map(|i| {
                let rz = if kind == MeasKind::Strip { (i % 2) as f64 * std::f64::consts::FRAC_PI_2 } else { 0.0 };
                let rot = nalgebra::Rotation3::from_euler_angles(tilt, 0.5 * tilt, rz).into_inner();
                Plane { origin: Vector3::new(0.0, 0.0, 20.0 * i as f64), rot, kind: Some(kind), sigma: [0.004, 0.004], x_over_x0: 0.003, bounds: Bounds::None }
            })
            .collect();
        Detector::new(planes, None)
    }

    fn hits_of(det: &Detector, line: [f64; 4]) -> Vec<Hit> {
        det.planes
            .iter()
            .enumerate()
            .map(|(i, pl)| {
                let c = cross(pl, line[0], line[1], 0.0, line[2], line[3]).unwrap();
                let mut h = [0.0; 2];
                let mut dh = [[0.0; 4]; 2];
                measure(pl.kind.unwrap(), &c, &mut h, &mut dh);
                Hit { plane: i, m: h, sigma: pl.sigma }
            })
            .collect()
    }

    /// Noise-free hits of a straight line are fitted exactly (chi2 ~ 0, state = truth) for
    /// tilted planes of every kind (non-linear models need the iterations).
    #[test]
    fn exact_line_recovered() {
        let line = [1.5, -2.0, 0.01, 0.02];
        for kind in [MeasKind::Pixel, MeasKind::Strip] {
            for tilt in [0.0, 0.2] {
                let det = telescope(8, kind, tilt);
                let hits = hits_of(&det, line);
                let mut ws = Workspace::<4>::default();
                let r = fit_track(&det, &hits, 5.0, 1.0, &FitConfig::default(), &mut ws);
                assert_eq!(r.status, Status::Ok, "{kind:?} {tilt}");
                assert!(r.chi2 < 1e-12, "{kind:?} {tilt}: chi2 {}", r.chi2);
                let x = ws.sm.x[0];
                let z0 = ws.sites[0].z;
                assert!((x[0] - (line[0] + line[2] * z0)).abs() < 1e-9);
                assert!((x[3] - line[3]).abs() < 1e-10);
            }
        }
    }

    /// A straight pixel telescope normal to z (planes turned about z, isotropic hits)
    /// falls apart into projections: the fit sets `Chain::split` along the slope, as
    /// `kalman::split_basis` finds from the chain itself, and smoothing the chain with
    /// and without the split agrees. Anisotropic hits or a tilted plane keep it whole.
    #[test]
    fn split_projections_used_and_exact() {
        let planes: Vec<Plane> = (0..9)
            .map(|i| {
                let rot = nalgebra::Rotation3::from_euler_angles(0.0, 0.0, 0.7 * i as f64).into_inner();
                Plane { origin: Vector3::new(0.0, 0.0, 25.0 * i as f64), rot, kind: Some(MeasKind::Pixel), sigma: [0.005, 0.005], x_over_x0: 0.004 * (1 + i % 3) as f64, bounds: Bounds::None }
            })
            .collect();
        let det = Detector::new(planes, None);
        let mut hits = hits_of(&det, [0.4, -0.3, 0.03, -0.05]);
        for (k, h) in hits.iter_mut().enumerate() {
            h.m[0] += 0.004 * ((k * 7 % 5) as f64 - 2.0);
            h.m[1] -= 0.003 * ((k * 3 % 4) as f64 - 1.5);
        }
        let mut ws = Workspace::<4>::default();
        let r = fit_track(&det, &hits, 3.0, 1.0, &FitConfig::default(), &mut ws);
        assert_eq!(r.status, Status::Ok);
        let (c, s) = ws.chain.split.expect("the telescope's chain falls apart");
        let (bc, bs) = crate::kalman::split_basis(&ws.chain).expect("split_basis agrees");
        assert!((c * bs - s * bc).abs() < 1e-12, "axes ({c}, {s}) vs ({bc}, {bs})");
        let mut whole = ws.chain.clone();
        whole.split = None;
        let (mut a, mut b) = (crate::kalman::Smoothed::<4>::default(), crate::kalman::Smoothed::<4>::default());
        smooth(&ws.chain, &mut a).unwrap();
        smooth(&whole, &mut b).unwrap();
        let cmax = b.c.iter().map(|m| m.amax()).fold(0.0, f64::max);
        for k in 0..ws.sites.len() {
            assert!((a.x[k] - b.x[k]).amax() < 1e-12 * b.x[k].amax().max(1.0), "x {k}");
            assert!((a.c[k] - b.c[k]).amax() < 1e-10 * cmax, "C {k}");
            if k + 1 < ws.sites.len() {
                assert!((a.a[k] - b.a[k]).amax() < 1e-9, "A {k}");
            }
        }
        assert!((a.chi2 - b.chi2).abs() < 1e-10 * b.chi2, "chi2 {} vs {}", a.chi2, b.chi2);
        // the prior's removal per projection against the D = 4 form
        let mut ws4 = ws.clone();
        ws4.chain.split = None;
        smooth(&ws4.chain, &mut ws4.sm).unwrap();
        assert!(!ws4.sm.is_split());
        ws4.remove_prior().unwrap();
        assert!(ws.sm.is_split());
        let kmax = ws4.prior_k.amax();
        assert!((ws.prior_k - ws4.prior_k).amax() < 1e-9 * kmax, "K {} vs {}", ws.prior_k, ws4.prior_k);
        let gmax = ws4.prior_g.iter().map(|g| g.amax()).fold(0.0, f64::max);
        for (g, g4) in ws.prior_g.iter().zip(&ws4.prior_g) {
            assert!((g - g4).amax() < 1e-10 * gmax, "g {g} vs {g4}");
        }
        for k in 0..ws.sites.len() {
            assert!((ws.sm.x[k] - ws4.sm.x[k]).amax() < 1e-12 * ws4.sm.x[k].amax().max(1.0), "x {k}");
        }
        assert!((ws.sm.chi2 - ws4.sm.chi2).abs() < 1e-9 * ws4.sm.chi2, "chi2 {} vs {}", ws.sm.chi2, ws4.sm.chi2);
        assert!((ws.sm.chi2 - r.chi2).abs() == 0.0);
        // residuals and R_kk from the projections against the D = 4 form
        for (row, &site) in ws4.row_sites().iter().enumerate() {
            let ((r, rkk), (r4, rkk4)) = (ws.residual(row, site), ws4.residual(row, site));
            assert!((r - r4).abs() < 1e-9 * 0.005 && (rkk - rkk4).abs() < 1e-9 * rkk4, "row {row}: ({r}, {rkk}) vs ({r4}, {rkk4})");
            assert!(rkk > 0.0 && rkk < ws.chain.rows[row].v);
        }
        let c4 = ws4.state_covariance(0);
        assert!((ws.state_covariance(0) - c4).amax() < 1e-10 * c4.amax(), "C'_00");
        // H C H^T with the prior removed, per projection against the D = 4 form
        ws.compute_hch();
        ws4.compute_hch();
        let hmax = ws4.hch.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(hmax > 0.0 && ws.hch.len() == ws4.hch.len());
        for (k, (x, y)) in ws.hch.iter().zip(&ws4.hch).enumerate() {
            assert!((x - y).abs() < 1e-9 * hmax, "HCH[{k}] {x} vs {y}");
        }
        // anisotropic hits, or one plane tilted: no split
        let mut aniso = hits.clone();
        aniso[3].sigma[1] *= 2.0;
        fit_track(&det, &aniso, 3.0, 1.0, &FitConfig::default(), &mut ws);
        assert!(ws.chain.split.is_none());
        let mut planes = det.planes.clone();
        planes[4].rot = nalgebra::Rotation3::from_euler_angles(0.1, 0.0, 0.0).into_inner();
        let tilted = Detector::new(planes, None);
        let r = fit_track(&tilted, &hits_of(&tilted, [0.4, -0.3, 0.03, -0.05]), 3.0, 1.0, &FitConfig::default(), &mut ws);
        assert_eq!(r.status, Status::Ok);
        assert!(ws.chain.split.is_none());
    }

    #[test]
    fn too_few_measurements() {
        let det = telescope(2, MeasKind::Pixel, 0.0);
        let hits = hits_of(&det, [0.0, 0.0, 0.0, 0.0]);
        let mut ws = Workspace::<4>::default();
        let r = fit_track(&det, &hits, 5.0, 1.0, &FitConfig::default(), &mut ws);
        assert_eq!(r.status, Status::TooFewMeasurements);
    }

    #[test]
    fn field_track_recovered() {
        let det = telescope(10, MeasKind::Pixel, 0.1);
        let det = Detector::new(det.planes, Some(Vector3::new(0.0, 1.0, 0.2)));
        // truth: propagate a state with RK4 through the planes (noise-free, no scattering)
        let x0 = Vecd::<5>::new(1.0, 2.0, 0.02, -0.01, 1.0 / 2.0);
        let mut hits = Vec::new();
        for (i, pl) in det.planes.iter().enumerate() {
            // iterate to the crossing z
            let mut z = pl.origin.z;
            let mut x = x0;
            for _ in 0..20 {
                x = propagate(&x0, 0.0, z, det.field.as_ref()).0;
                let c = cross(pl, x[0], x[1], z, x[2], x[3]).unwrap();
                z += c.dz;
            }
            let c = cross(pl, x[0], x[1], z, x[2], x[3]).unwrap();
            hits.push(Hit { plane: i, m: c.uv, sigma: pl.sigma });
        }
        let mut ws = Workspace::<5>::default();
        let r = fit_track(&det, &hits, f64::NAN, 0.0, &FitConfig::default(), &mut ws);
        assert_eq!(r.status, Status::Ok);
        assert!(r.chi2 < 1e-8, "chi2 {}", r.chi2);
        assert!((ws.sm.x[0][4] - 0.5).abs() < 1e-6, "qop {}", ws.sm.x[0][4]);
    }
}
