//! The profile gradient against finite differences of the refitted chi2, the marginal
//! correction against a numerical d log det.

use super::*;
use crate::alignment::{accumulate_track, Accum, RowDerivs};
use crate::alignment::derivative::tests::{moved, rot};
use crate::fit::{fit_track, FitConfig, Hit, Status};
use crate::geometry::{cross, measure, Bounds, Detector, MeasKind};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// Tilted planes of every measurement kind, each with material.
fn detector(tilt: f64) -> Detector {
    let kinds = [MeasKind::Pixel, MeasKind::Strip, MeasKind::Radial, MeasKind::Azimuthal, MeasKind::Strip, MeasKind::Pixel];
    let planes = kinds
        .iter()
        .enumerate()
        .map(|(i, &k)| {
            let rz = if k == MeasKind::Strip { 0.3 + 1.2 * i as f64 } else { 0.2 * i as f64 };
            let r = rot(tilt * (i as f64 - 2.5), -0.8 * tilt * (i % 3) as f64, rz);
            let sigma = match k {
                MeasKind::Azimuthal => [0.0005, 0.0005],
                _ => [0.01, 0.012],
            };
            Plane::new(Vector3::new(0.3 * i as f64, -0.2, 30.0 * i as f64), r, Some(k), sigma, 0.01 + 0.004 * i as f64, Bounds::None)
        })
        .collect();
    Detector::new(planes, None)
}

/// The measured coordinates of a broken line (x, y, tx, ty at z0, then one kink per
/// plane but the last, applied where the line crosses its plane) on `planes`.
fn predict(planes: &[Plane], z0: f64, p: &[f64]) -> Option<Vec<f64>> {
    let (mut x, mut y, mut z, mut tx, mut ty) = (p[0], p[1], z0, p[2], p[3]);
    let mut out = Vec::new();
    for (k, pl) in planes.iter().enumerate() {
        let c = cross(pl, x, y, z, tx, ty)?;
        let mut h = [0.0; 2];
        let mut dh = [[0.0; 4]; 2];
        let nr = measure(pl.kind?, &c, &mut h, &mut dh);
        out.extend_from_slice(&h[..nr]);
        (x, y, z) = (c.point.x, c.point.y, c.point.z);
        if k + 1 < planes.len() {
            tx += p[4 + 2 * k];
            ty += p[5 + 2 * k];
        }
    }
    Some(out)
}

/// The dense model of one track: measurements, their variances, the kink
/// covariances (held fixed) and the prior weights of the parameters.
struct Dense {
    z0: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    qinv: Vec<nalgebra::Matrix2<f64>>,
}

impl Dense {
    fn jac(&self, planes: &[Plane], p: &[f64]) -> DMatrix<f64> {
        let np = p.len();
        let nr = self.m.len();
        let mut j = DMatrix::zeros(nr, np);
        for c in 0..np {
            let h = if c < 2 { 1e-4 } else { 1e-6 };
            let (mut pp, mut pm) = (p.to_vec(), p.to_vec());
            pp[c] += h;
            pm[c] -= h;
            let (a, b) = (predict(planes, self.z0, &pp).unwrap(), predict(planes, self.z0, &pm).unwrap());
            for r in 0..nr {
                j[(r, c)] = (a[r] - b[r]) / (2.0 * h);
            }
        }
        j
    }
    fn prior(&self, np: usize) -> DMatrix<f64> {
        let mut pr = DMatrix::zeros(np, np);
        for (k, qi) in self.qinv.iter().enumerate() {
            for a in 0..2 {
                for b in 0..2 {
                    pr[(4 + 2 * k + a, 4 + 2 * k + b)] = qi[(a, b)];
                }
            }
        }
        pr
    }
    fn chi2(&self, planes: &[Plane], p: &[f64]) -> f64 {
        let h = predict(planes, self.z0, p).unwrap();
        let mut c = 0.0;
        for r in 0..h.len() {
            let mut d = self.m[r] - h[r];
            if d.abs() > 3.0 {
                d -= std::f64::consts::TAU * (d / std::f64::consts::TAU).round();
            }
            c += d * d / self.v[r];
        }
        for (k, qi) in self.qinv.iter().enumerate() {
            let t = nalgebra::Vector2::new(p[4 + 2 * k], p[5 + 2 * k]);
            c += t.dot(&(qi * t));
        }
        c
    }
    /// The minimum chi2 over the track's parameters (Gauss-Newton from p).
    fn min_chi2(&self, planes: &[Plane], p: &[f64]) -> f64 {
        self.minimum(planes, p).0
    }
    fn minimum(&self, planes: &[Plane], p: &[f64]) -> (f64, Vec<f64>) {
        let mut p = DVector::from_column_slice(p);
        let np = p.len();
        let pr = self.prior(np);
        for _ in 0..6 {
            let j = self.jac(planes, p.as_slice());
            let h = predict(planes, self.z0, p.as_slice()).unwrap();
            let w = DMatrix::from_diagonal(&DVector::from_iterator(self.v.len(), self.v.iter().map(|v| 1.0 / v)));
            let r = DVector::from_iterator(h.len(), (0..h.len()).map(|i| self.m[i] - h[i]));
            let a = j.transpose() * &w * &j + &pr;
            let g = j.transpose() * &w * r - &pr * &p;
            let step = a.cholesky().unwrap().solve(&g);
            p += &step;
            if step.amax() < 1e-13 {
                break;
            }
        }
        (self.chi2(planes, p.as_slice()), p.as_slice().to_vec())
    }
}

/// (f(plane al moved by +eps in dof k) - f(moved by -eps)) / (2 eps), the other planes
/// where they are.
fn central_difference(det: &Detector, spec: &AlignSpec, al: usize, k: usize, eps: f64, f: impl Fn(&[Plane]) -> f64) -> f64 {
    let mut v = [0.0; 2];
    for (si, sgn) in [1.0, -1.0].into_iter().enumerate() {
        let mut d = [0.0; 6];
        d[k] = sgn * eps;
        let mut planes = det.planes.clone();
        planes[al] = moved(&det.planes[al], &spec.frame_origin[al], &spec.frame_axes[al], &d);
        v[si] = f(&planes);
    }
    (v[0] - v[1]) / (2.0 * eps)
}

fn spec_for(det: &Detector, gradient: Gradient) -> AlignSpec {
    let n = det.planes.len();
    AlignSpec {
        plane_alignable: (0..n as i32).collect(),
        frame_origin: det.planes.iter().map(|p| p.origin).collect(),
        frame_axes: det.planes.iter().map(|p| p.rot).collect(),
        par_index: (0..n).map(|a| std::array::from_fn(|k| (NDOF * a + k) as i32)).collect(),
        n_par: NDOF * n,
        gradient,
        tracks_from: Default::default(),
    }
}

/// A simulated track (true kinks from the fit's own scattering model) and its fit.
struct Track {
    dense: Dense,
    p_hat: Vec<f64>,
}

/// `noise` scales the true kinks and the hit noise (0: a straight line measured exactly).
fn simulate(det: &Detector, rng: &mut rand::rngs::StdRng, cfg: &FitConfig, noise: f64) -> Option<(Track, crate::fit::Workspace<4>)> {
    let n = det.planes.len();
    let mut p = vec![8.0 + rng.random::<f64>() * 6.0, 10.0 + rng.random::<f64>() * 6.0, 0.05 + 0.1 * rng.random::<f64>(), 0.08 + 0.1 * rng.random::<f64>()];
    for _ in 0..n - 1 {
        p.push(noise * 0.002 * rng.sample::<f64, _>(StandardNormal));
        p.push(noise * 0.002 * rng.sample::<f64, _>(StandardNormal));
    }
    let truth = predict(&det.planes, -10.0, &p)?;
    let mut hits = Vec::new();
    let mut r = 0;
    for (i, pl) in det.planes.iter().enumerate() {
        let mut m = [0.0; 2];
        for k in 0..pl.kind.unwrap().dim() {
            m[k] = truth[r] + noise * pl.sigma[k] * rng.sample::<f64, _>(StandardNormal);
            r += 1;
        }
        hits.push(Hit { plane: i, m, sigma: pl.sigma });
    }
    let mut ws = crate::fit::Workspace::<4>::default();
    let res = fit_track(det, &hits, 2.0, 1.0, cfg, &mut ws);
    if res.status != Status::Ok && !(cfg.tol_chi2 < 1e-20 && res.status == Status::NotConverged) {
        return None;
    }
    let z0 = ws.sites[0].z;
    let x = ws.sm.x.clone();
    let mut p_hat = vec![x[0][0], x[0][1], x[0][2], x[0][3]];
    let mut qinv = Vec::new();
    for s in 0..n - 1 {
        p_hat.push(x[s + 1][2] - x[s][2]);
        p_hat.push(x[s + 1][3] - x[s][3]);
        let q = ws.chain.qt[s];
        qinv.push(nalgebra::Matrix2::new(q[0], q[1], q[1], q[2]).try_inverse().unwrap());
    }
    let (mut m, mut v) = (Vec::new(), Vec::new());
    for h in &hits {
        for k in 0..det.planes[h.plane].kind.unwrap().dim() {
            m.push(h.m[k]);
            v.push(h.sigma[k] * h.sigma[k]);
        }
    }
    Some((Track { dense: Dense { z0, m, v, qinv }, p_hat }, ws))
}

fn tight() -> FitConfig {
    FitConfig { tol_chi2: 1e-30, max_iter: 30, ..FitConfig::default() }
}

/// The profile gradient is the gradient of the refitted total chi2 when each sensor
/// moves together with its material (the kinks' variances held): finite differences
/// of the dense least-squares minimum, summed over tracks, for every dof of every
/// plane of every measurement kind on tilted planes. The fixed-scattering gradient
/// of earlier versions misses it.
#[test]
fn profile_gradient_is_the_refitted_chi2_gradient() {
    let det = detector(std::env::var("TILT").map(|v| v.parse().unwrap()).unwrap_or(0.002));
    let cfg = tight();
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let tracks: Vec<_> = (0..1000).filter_map(|_| simulate(&det, &mut rng, &cfg, 1.0)).collect();
    assert!(tracks.len() > 990);
    let npar = NDOF * det.planes.len();
    let mut b = [vec![0.0; npar], vec![0.0; npar]];
    // The fit holds each kink at its site's z within a linearisation, so on tilted
    // planes its fixed point misses the exact minimum by O(kink x tilt): the
    // gradient is taken at the exact minimum (the states of the dense minimiser at
    // the sites' z), where the envelope theorem holds.
    let exact: Vec<_> = tracks
        .iter()
        .map(|(t, ws)| {
            let (_, p) = t.dense.minimum(&det.planes, &t.p_hat);
            let mut ws = ws.clone();
            let (mut x, mut y, mut z, mut tx, mut ty) = (p[0], p[1], t.dense.z0, p[2], p[3]);
            for (s, site) in ws.sites.clone().iter().enumerate() {
                let c = cross(&det.planes[site.plane], x, y, z, tx, ty).unwrap();
                (x, y, z) = (c.point.x, c.point.y, c.point.z);
                let st = &mut ws.sm.x[s];
                (st[0], st[1], st[2], st[3]) = (x + tx * (site.z - z), y + ty * (site.z - z), tx, ty);
                if s + 1 < ws.sites.len() {
                    tx += p[4 + 2 * s];
                    ty += p[5 + 2 * s];
                }
            }
            ws
        })
        .collect();
    for (gi, g) in [Gradient::Profile, Gradient::Fixed].into_iter().enumerate() {
        let spec = spec_for(&det, g);
        let mut acc = Accum::new(npar, det.planes.len());
        let mut scratch = RowDerivs::default();
        for ws in &exact {
            let mut ws = ws.clone();
            assert!(accumulate_track(&det, &spec, &mut ws, false, &mut scratch, &mut acc));
        }
        b[gi] = acc.b.clone();
    }
    let spec = spec_for(&det, Gradient::Profile);
    let mut fds = vec![0.0; npar];
    for al in 0..det.planes.len() {
        for k in 0..NDOF {
            let eps = if k < 3 { 1e-5 } else { 3e-6 };
            let total = |planes: &[Plane]| tracks.iter().map(|(t, _)| t.dense.min_chi2(planes, &t.p_hat)).sum::<f64>();
            // b = (1/2) dchi2/dalpha
            fds[NDOF * al + k] = 0.5 * central_difference(&det, &spec, al, k, eps, total);
        }
    }
    // relative to each component, or to 1e-4 of the largest for those that vanish by
    // symmetry (a strip does not see its own direction)
    let gmax = fds.iter().fold(0.0f64, |m, f| m.max(f.abs()));
    let (mut worst_profile, mut worst_fixed) = (0.0f64, 0.0f64);
    for (p, &fd) in fds.iter().enumerate() {
        let scale = fd.abs().max(1e-4 * gmax);
        worst_profile = worst_profile.max((b[0][p] - fd).abs() / scale);
        worst_fixed = worst_fixed.max((b[1][p] - fd).abs() / scale);
        assert!(std::env::var("TILT").is_ok() || (b[0][p] - fd).abs() < 1e-6 * scale, "plane {} dof {}: analytic {} vs finite differences {fd} (fixed-scattering gradient {})", p / NDOF, p % NDOF, b[0][p], b[1][p]);
    }
    eprintln!("profile gradient: worst relative deviation {worst_profile:.2e}; fixed-scattering gradient {worst_fixed:.2e}");
    assert!(worst_fixed > 1e-2, "the fixed-scattering gradient agrees too: {worst_fixed} (profile {worst_profile})");
}

/// The marginal correction is E[b] = -(1/2) d log det(C^-1) / dalpha with only the
/// kink columns of H moved (theory section 8), C^-1 = H^T V^-1 H + P the information
/// of the track's parameters (x_0 flat, the kinks with their prior): numerically,
/// from the dense model on moved (tilted) planes of every kind, for every dof.
#[test]
fn marginal_correction_is_the_kink_log_det_derivative() {
    let det = detector(0.05);
    let cfg = tight();
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let spec = spec_for(&det, Gradient::Marginal);
    let npar = spec.n_par;
    for _ in 0..3 {
        // a straight track measured exactly: the fitted kinks vanish, so H at the fit
        // is the model's Jacobian without the terms of the fitted kinks (zero-mean
        // fluctuations that the expectation leaves out)
        let Some((t, mut ws)) = simulate(&det, &mut rng, &cfg, 0.0) else { continue };
        let nr = ws.chain.rows.len();
        let res: Vec<f64> = {
            let sites = ws.row_sites();
            (0..nr).map(|a| ws.residual(a, sites[a]).0).collect()
        };
        let mut expect = vec![0.0; npar];
        assert!(gradient_terms(&det.planes, None, &spec, &mut ws, &res, Gradient::Marginal, None, &mut |p, _, e| expect[p] += e));
        let np = t.p_hat.len();
        let w = DMatrix::from_diagonal(&DVector::from_iterator(nr, t.dense.v.iter().map(|v| 1.0 / v)));
        let pr = t.dense.prior(np);
        let j0 = t.dense.jac(&det.planes, &t.p_hat);
        let logdet = |planes: &[Plane]| {
            let mut j = t.dense.jac(planes, &t.p_hat);
            j.columns_mut(0, 4).copy_from(&j0.columns(0, 4));
            let info = j.transpose() * &w * &j + &pr;
            2.0 * info.cholesky().unwrap().l().diagonal().iter().map(|d| d.ln()).sum::<f64>()
        };
        let mut worst = 0.0f64;
        let scale = expect.iter().fold(0.0f64, |m, e| m.max(e.abs()));
        assert!(scale > 0.0);
        for al in 0..det.planes.len() {
            for k in 0..NDOF {
                let eps = if k < 3 { 1e-4 } else { 1e-5 };
                let num = -0.5 * central_difference(&det, &spec, al, k, eps, &logdet);
                let p = NDOF * al + k;
                worst = worst.max((expect[p] - num).abs() / scale);
                assert!((expect[p] - num).abs() < 1e-4 * scale.max(num.abs()), "plane {al} dof {k}: analytic {} vs numerical {num}", expect[p]);
            }
        }
        eprintln!("marginal correction: worst deviation {worst:.2e} of the largest ({scale:.3e})");
    }
}


/// A Monte Carlo of the fit's own model at the truth (true kinks drawn from the fit's
/// Highland covariances, Gaussian hit noise) on a VELO-like half of R and phi sensors
/// (R at z, phi 2 mm behind, at the VELO's 21 station z, each sensor its own
/// alignable): tracks from a beam spot 50 mm long in z, eta in [2, 5], a fraction
/// `backward` flying to -z, momentum `p` (None: log-uniform in 2-100 GeV). Returns the
/// pulls of the Newton step from the truth, -M^-1 b (b and M summed over the tracks,
/// the first and last two stations fixed), along the common Tz, the z-scale, the
/// common Tx, the x-shearing and the common Rx, for the fixed and the marginal
/// gradient, and the number of tracks. For an unbiased gradient each pull is one draw
/// of unit variance.
fn rphi_pulls_at_truth(n_generated: usize, backward: f64, p: Option<f64>, seed: u64, only_r_tz: bool, physical_backward: bool) -> ([[f64; 5]; 3], usize) {
    let det = rphi_half(false, false);
    let n = det.planes.len();
    let npar = NDOF * n;
    let cfg = FitConfig::default();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut accs: Vec<Accum> = (0..3).map(|_| Accum::new(npar, n)).collect();
    let mut beam = spec_for(&det, Gradient::Marginal);
    beam.tracks_from = TracksFrom::BeamLine;
    let specs = [spec_for(&det, Gradient::Fixed), spec_for(&det, Gradient::Marginal), beam];
    let mut scratch = RowDerivs::default();
    let mut ws = crate::fit::Workspace::<4>::default();
    let mut tracks = 0;
    for _ in 0..n_generated {
        let zv = 50.0 * rng.sample::<f64, _>(StandardNormal);
        let (xv, yv) = (0.05 * rng.sample::<f64, _>(StandardNormal), 0.05 * rng.sample::<f64, _>(StandardNormal));
        let bwd = rng.random::<f64>() < backward;
        if own_model_track(&det, &mut rng, &cfg, [xv, yv, zv], bwd, p, physical_backward, &mut ws).is_none() {
            continue;
        }
        for (acc, spec) in accs.iter_mut().zip(&specs) {
            let mut w = ws.clone();
            assert!(accumulate_track(&det, spec, &mut w, false, &mut scratch, acc));
        }
        tracks += 1;
    }
    let pulls = rphi_pulls(&det, &accs, only_r_tz, false);
    ([pulls[0], pulls[1], pulls[2]], tracks)
}

/// A VELO-like half of R and phi sensors (R at z, phi 2 mm behind, at the VELO's 21
/// station z, each sensor its own alignable); `bounded`: each sensor's material only
/// at r in [8, 42] mm, where the tracks of `own_model_track` have their hits (a vertex
/// fit extrapolates through the material it crosses); `strips`: an x strip and a y strip
/// in place of R and phi (linear measurements: no curvature, (C) = 0).
fn rphi_half(bounded: bool, strips: bool) -> Detector {
    let b = if bounded { Bounds::Polar { r: [8.0, 42.0], phi: [-std::f64::consts::PI, std::f64::consts::PI] } } else { Bounds::None };
    let zs: Vec<f64> = (0..16).map(|i| -175.0 + 30.0 * i as f64).chain([435.0, 585.0, 635.0, 685.0, 735.0]).collect();
    let mut planes = Vec::new();
    for &z in &zs {
        if strips {
            // the study's linear variant: an x strip and a y strip (no curvature, (C) = 0)
            planes.push(Plane::new(Vector3::new(0.0, 0.0, z), nalgebra::Matrix3::identity(), Some(MeasKind::Strip), [0.01, 0.01], 0.0032, b));
            planes.push(Plane::new(Vector3::new(0.0, 0.0, z + 2.0), rot(0.0, 0.0, std::f64::consts::FRAC_PI_2), Some(MeasKind::Strip), [0.01, 0.01], 0.0032, b));
            continue;
        }
        planes.push(Plane::new(Vector3::new(0.0, 0.0, z), nalgebra::Matrix3::identity(), Some(MeasKind::Radial), [0.01, 0.01], 0.0032, b));
        planes.push(Plane::new(Vector3::new(0.0, 0.0, z + 2.0), nalgebra::Matrix3::identity(), Some(MeasKind::Azimuthal), [4e-4, 4e-4], 0.0032, b));
    }
    Detector::new(planes, None)
}

/// One track of the fit's own model from the vertex v (eta in [2, 5], uniform azimuth,
/// to -z if `bwd`, momentum `p` or log-uniform in 2-100 GeV): the planes ahead of the
/// vertex that its line crosses at r in [8, 42] mm (at least 6), true kinks drawn from
/// the fit's Highland covariances, Gaussian hit noise; fitted into `ws`. Returns its
/// truth (a forward track's: per site in z order the true and the nominal, kink-free,
/// states and the true kinks), None if the track has too few planes or its fit fails.
#[allow(clippy::too_many_arguments)]
fn own_model_track(det: &Detector, rng: &mut rand::rngs::StdRng, cfg: &FitConfig, v: [f64; 3], bwd: bool, p: Option<f64>, physical_backward: bool, ws: &mut crate::fit::Workspace<4>) -> Option<TrackTruth> {
    let n = det.planes.len();
    let [xv, yv, zv] = v;
    let phi = rng.random::<f64>() * std::f64::consts::TAU;
    let eta = 2.0 + 3.0 * rng.random::<f64>();
    let t = (2.0 * (-eta).exp().atan()).tan();
    let mom = p.unwrap_or_else(|| 2.0 * 50f64.powf(rng.random::<f64>()));
    let sel: Vec<usize> = (0..n)
        .filter(|&k| {
            let dz = det.planes[k].origin.z - zv;
            (if bwd { dz < 0.0 } else { dz > 0.0 }) && (8.0..42.0).contains(&(t * dz.abs()))
        })
        .collect();
    if sel.len() < 6 {
        return None;
    }
    let sub: Vec<Plane> = sel.iter().map(|&k| det.planes[k].clone()).collect();
    // the broken line in z order from z0 below its planes (for a backward track the
    // same line, flown the other way): x, y, tx, ty at z0, one kink per plane but the last
    let (tx, ty) = (t * phi.cos(), t * phi.sin());
    let sgn = if bwd { -1.0 } else { 1.0 };
    let z0 = sub[0].origin.z - 1.0;
    let mut par = vec![xv + sgn * tx * (z0 - zv), yv + sgn * ty * (z0 - zv), sgn * tx, sgn * ty];
    par.extend(std::iter::repeat_n(0.0, 2 * (sub.len() - 1)));
    let hits_of = |truth: &[f64], rng: &mut rand::rngs::StdRng, noise: f64| -> Vec<Hit> {
        sel.iter()
            .zip(truth)
            .map(|(&k, &m)| Hit { plane: k, m: [m + noise * det.planes[k].sigma[0] * rng.sample::<f64, _>(StandardNormal), 0.0], sigma: det.planes[k].sigma })
            .collect()
    };
    // the fit's own kink covariances, from a fit of the line measured exactly
    let exact = hits_of(&predict(&sub, z0, &par).unwrap(), rng, 0.0);
    if fit_track(det, &exact, mom, 1.0, cfg, ws).status != Status::Ok {
        return None;
    }
    for k in 0..sub.len() - 1 {
        let q = ws.chain.qt[k];
        let a = q[0].sqrt();
        let (b, c) = (q[1] / a, (q[2] - q[1] * q[1] / q[0]).max(0.0).sqrt());
        let (g1, g2): (f64, f64) = (rng.sample(StandardNormal), rng.sample(StandardNormal));
        par[4 + 2 * k] = a * g1;
        par[5 + 2 * k] = b * g1 + c * g2;
    }
    if bwd && physical_backward {
        // a backward track begins at its top plane: there it is the nominal line,
        // and the kinks act below (at the planes in flight order)
        let ztop = sub[sub.len() - 1].origin.z;
        let (mut dpx, mut dpy, mut dtx, mut dty) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..sub.len() - 1 {
            let lever = ztop - sub[k].origin.z;
            dpx += par[4 + 2 * k] * lever;
            dpy += par[5 + 2 * k] * lever;
            dtx += par[4 + 2 * k];
            dty += par[5 + 2 * k];
        }
        par[0] += -dpx + dtx * (ztop - z0);
        par[1] += -dpy + dty * (ztop - z0);
        par[2] -= dtx;
        par[3] -= dty;
    }
    let hits = hits_of(&predict(&sub, z0, &par).unwrap(), rng, 1.0);
    let st = fit_track(det, &hits, mom, 1.0, cfg, ws).status;
    // the true states at the sites (planes normal to z), and the line of the first without kinks
    let (mut xt, mut z) = ([par[0], par[1], par[2], par[3]], z0);
    let mut states = Vec::new();
    for (k, pl) in sub.iter().enumerate() {
        let dz = pl.origin.z - z;
        xt = [xt[0] + xt[2] * dz, xt[1] + xt[3] * dz, xt[2], xt[3]];
        z = pl.origin.z;
        states.push(xt);
        if k + 1 < sub.len() {
            xt[2] += par[4 + 2 * k];
            xt[3] += par[5 + 2 * k];
        }
    }
    let s0 = states[0];
    let nominal: Vec<[f64; 4]> = sub.iter().map(|pl| {
        let dz = pl.origin.z - sub[0].origin.z;
        [s0[0] + s0[2] * dz, s0[1] + s0[3] * dz, s0[2], s0[3]]
    }).collect();
    let kinks = (0..sub.len() - 1).map(|k| [par[4 + 2 * k], par[5 + 2 * k]]).collect();
    (st == Status::Ok || st == Status::NotConverged).then_some((states, nominal, kinks))
}

/// `own_model_track`'s truth: per site the true and the nominal states, the true kinks.
type TrackTruth = (Vec<[f64; 4]>, Vec<[f64; 4]>, Vec<[f64; 2]>);

/// The pulls of the Newton step from the truth, -M^-1 b (M of the first), along the
/// modes `RPHI_MODES`, per accumulation: free all but the first and the last two
/// stations of `rphi_half` and those with fewer than 50 hits; an R sensor has no Rz
/// (only_r_tz: the R sensors' Tz alone). `modules`: each station's R and phi sensor one
/// alignable (`module_spec`).
fn rphi_pulls(det: &Detector, accs: &[Accum], only_r_tz: bool, modules: bool) -> Vec<[f64; 5]> {
    let n = det.planes.len();
    let nal = if modules { n / 2 } else { n };
    let npar = NDOF * nal;
    let mut m0 = accs[0].clone();
    m0.finish();
    // per alignable: its z (a module's: the mean of its sensors') and whether it is an R sensor alone
    let al_z = |a: usize| if modules { 0.5 * (det.planes[2 * a].origin.z + det.planes[2 * a + 1].origin.z) } else { det.planes[a].origin.z };
    let radial = |i: usize| !modules && det.planes[i / NDOF].kind == Some(MeasKind::Radial);
    let ends = if modules { 2 } else { 4 };
    // (and alignables with 50 hits at least, as kfalign's min_hits)
    let free: Vec<usize> = (0..npar).filter(|&i| (ends..nal - ends).contains(&(i / NDOF)) && m0.hits[i / NDOF] >= 50 && if only_r_tz { radial(i) && i % NDOF == 2 } else { !(radial(i) && i % NDOF == 5) }).collect();
    let nf = free.len();
    let cov = DMatrix::from_fn(nf, nf, |i, j| m0.m[free[i] * npar + free[j]]).try_inverse().unwrap();
    let z: Vec<f64> = free.iter().map(|&i| al_z(i / NDOF)).collect();
    let zm = z.iter().sum::<f64>() / nf as f64;
    let mode = |dof: usize, scale: bool| DVector::from_fn(nf, |i, _| if free[i] % NDOF == dof { if scale { z[i] - zm } else { 1.0 } } else { 0.0 });
    let modes = [mode(2, false), mode(2, true), mode(0, false), mode(0, true), mode(3, false)];
    accs.iter()
        .map(|acc| {
            let step = -(&cov * DVector::from_fn(nf, |i, _| acc.b[free[i]]));
            std::array::from_fn(|k| if modes[k].norm() == 0.0 { 0.0 } else { modes[k].dot(&step) / modes[k].dot(&(&cov * &modes[k])).sqrt() })
        })
        .collect()
}

/// `spec_for` with each pair of planes (2k, 2k + 1) one alignable, its frame at their
/// mid-point (a VELO module of an R and a phi sensor).
fn module_spec(det: &Detector, gradient: Gradient) -> AlignSpec {
    let n = det.planes.len() / 2;
    AlignSpec {
        plane_alignable: (0..2 * n as i32).map(|k| k / 2).collect(),
        frame_origin: (0..n).map(|a| 0.5 * (det.planes[2 * a].origin + det.planes[2 * a + 1].origin)).collect(),
        frame_axes: (0..n).map(|a| det.planes[2 * a].rot).collect(),
        par_index: (0..n).map(|a| std::array::from_fn(|k| (NDOF * a + k) as i32)).collect(),
        n_par: NDOF * n,
        gradient,
        tracks_from: Default::default(),
    }
}

/// What `vertex_pulls_at_truth` measures: per mode of `RPHI_MODES`, the pulls of the
/// Newton step from the truth (-M^-1 b, M of the fixed gradient) of each b.
struct VertexPulls {
    tracks: usize,
    fixed: [f64; 5],
    profile: [f64; 5],
    marginal: [f64; 5],
    /// each expectation of the marginal gradient (profile minus the marginal with it
    /// alone subtracted, `TERMS`)
    e_a: [f64; 5],
    e_b: [f64; 5],
    e_c: [f64; 5],
    /// the biases they remove, from the true states: the moving kinks' term at the true
    /// kinks; the measurement term r' D split at the true and the nominal (kink-free)
    /// states into r' (D(x) - D(x_nominal)) (what (B) predicts), r' D(x_nominal) ((C)) and
    /// r' (D(x^') - D(x)) (zero mean); and of r' D(x_nominal) the track's own r D(x_nominal)
    k_true: [f64; 5],
    d_b: [f64; 5],
    d_c: [f64; 5],
    d_rest: [f64; 5],
    d_c_own: [f64; 5],
}

/// `rphi_pulls_at_truth` with primary vertices: events of `per_vertex` forward tracks
/// from one vertex, accumulated with the vertex constraint as kfalign accumulates an
/// accepted vertex (`vertex`: false, the same tracks alone), the sensors bounded to the
/// r range of the hits (the vertex fit extrapolates through what it crosses). `modules`:
/// each station's two sensors one alignable (`module_spec`); `strips`: an x and a y strip
/// instead of R and phi (no curvature).
fn vertex_pulls_at_truth(n_events: usize, per_vertex: usize, seed: u64, modules: bool, strips: bool, vertex: bool) -> VertexPulls {
    use crate::alignment::group::{choose_vertex, VertexChoice};
    let det = rphi_half(true, strips);
    let n = det.planes.len();
    let nal = if modules { n / 2 } else { n };
    let npar = NDOF * nal;
    let cfg = FitConfig::default();
    let vo = crate::alignment::VertexOptions { fit: crate::vertex::VertexConfig::default(), max_chi2_ndf: 1e9 };
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    // fixed, profile, marginal, and the marginal with only (A), (B) or (C) subtracted
    let masks = [7u8, 7, 7, 1, 2, 4];
    let specs = [Gradient::Fixed, Gradient::Profile, Gradient::Marginal, Gradient::Marginal, Gradient::Marginal, Gradient::Marginal].map(|g| {
        let mut s = if modules { module_spec(&det, g) } else { spec_for(&det, g) };
        s.tracks_from = TracksFrom::BeamLine;
        s
    });
    let mut accs: Vec<Accum> = (0..masks.len()).map(|_| Accum::new(npar, nal)).collect();
    // b of the moving kinks' term at the true kinks, and of the split measurement term
    let mut split = vec![vec![0.0; npar]; 5];
    let mut scratch = RowDerivs::default();
    let mut slot = vec![-1i32; npar];
    let mut tracks = 0;
    let mut add = |accs: &mut [Accum], wss: &mut [crate::fit::Workspace<4>], choice: Option<(&crate::vertex::VertexFit<4>, &[crate::vertex::TrackRef<4>])>| {
        for ((acc, spec), &mask) in accs.iter_mut().zip(&specs).zip(&masks) {
            TERMS.with(|c| c.set(mask));
            let mut w = wss.to_vec();
            match choice {
                Some((vf, refs)) => assert!(crate::alignment::accumulate_vertex(&det, spec, &mut w, refs, vf, false, &mut scratch, &mut slot, acc)),
                None => w.iter_mut().for_each(|w| assert!(accumulate_track(&det, spec, w, false, &mut scratch, acc))),
            }
        }
        TERMS.with(|c| c.set(7));
    };
    for _ in 0..n_events {
        let v = [0.05 * rng.sample::<f64, _>(StandardNormal), 0.05 * rng.sample::<f64, _>(StandardNormal), 50.0 * rng.sample::<f64, _>(StandardNormal)];
        let mut wss = Vec::new();
        let mut truth = Vec::new();
        for _ in 0..per_vertex {
            let mut ws = crate::fit::Workspace::<4>::default();
            if let Some(t) = own_model_track(&det, &mut rng, &cfg, v, false, None, true, &mut ws) {
                wss.push(ws);
                truth.push(t);
            }
        }
        let good: Vec<usize> = (0..wss.len()).collect();
        // (the momenta only seed the vertex fit's z; each track's own is in its fit)
        let pg = vec![10.0; wss.len()];
        let (vf, refs) = if vertex {
            match choose_vertex(&det, &mut wss, &good, &pg, &cfg, &vo) {
                VertexChoice::Accepted(vf, refs) => (Some(vf), refs),
                VertexChoice::Rejected(_) => continue,
            }
        } else {
            (None, Vec::new())
        };
        add(&mut accs, &mut wss, vf.as_ref().map(|vf| (vf, &refs[..])));
        tracks += wss.len();
        for (i, ws) in wss.iter().enumerate() {
            // the states and residuals b takes: after the vertex update, r' = r - h (x' - x)
            let xs = match &vf {
                Some(vf) => crate::vertex::updated_states(ws, &refs[i], &(vf.p_new[i] - refs[i].p)).unwrap().0,
                None => ws.sm.x.clone(),
            };
            let sites = ws.row_sites();
            let own: Vec<f64> = (0..ws.chain.rows.len()).map(|a| ws.residual(a, sites[a]).0).collect();
            let res: Vec<f64> = own.iter().enumerate().map(|(a, r)| r - ws.chain.rows[a].dot(&(xs[sites[a]] - ws.sm.x[sites[a]]))).collect();
            let (states, nominal, kinks) = &truth[i];
            let mut sc = Scratch::<4>::default();
            assert!(moving_kinks(&det.planes, None, &specs[1], ws, &xs, true, &mut sc).is_some());
            for (sh, k) in sc.shift.iter_mut().zip(kinks) {
                *sh = Vecd::<4>::new(-k[0], -k[1], 0.0, 0.0);
            }
            profile_term(&specs[1], ws, &res, None, &sc, &mut |q, e, _| split[0][q] += e);
            let dd = |s: usize, x: &[f64; 4]| specs[0].site_derivative(&det, ws.sites[s].plane, ws.sites[s].z, &Vecd::<4>::new(x[0], x[1], x[2], x[3])).unwrap().map(|d| d.1);
            for (s, site) in ws.sites.iter().enumerate() {
                let (ra, rb) = ws.chain.site_rows[s];
                let xh = [xs[s][0], xs[s][1], xs[s][2], xs[s][3]];
                let (Some(dh), Some(dt), Some(dn)) = (dd(s, &xh), dd(s, &states[s]), dd(s, &nominal[s])) else { continue };
                let al = specs[0].plane_alignable[site.plane] as usize;
                for (c, a) in (ra as usize..rb as usize).enumerate() {
                    let (w, wo) = (res[a] / ws.chain.rows[a].v, own[a] / ws.chain.rows[a].v);
                    for k in (0..NDOF).filter(|&k| specs[0].par_index[al][k] >= 0) {
                        let q = specs[0].par_index[al][k] as usize;
                        split[1][q] += (dt[c][k] - dn[c][k]) * w;
                        split[2][q] += dn[c][k] * w;
                        split[3][q] += (dh[c][k] - dt[c][k]) * w;
                        split[4][q] += dn[c][k] * wo;
                    }
                }
            }
        }
    }
    for b in split {
        let mut e = Accum::new(npar, nal);
        e.b = b;
        accs.push(e);
    }
    let p = rphi_pulls(&det, &accs, false, modules);
    let diff = |j: usize| std::array::from_fn(|k| p[1][k] - p[j][k]);
    VertexPulls { tracks, fixed: p[0], profile: p[1], marginal: p[2], e_a: diff(3), e_b: diff(4), e_c: diff(5), k_true: p[6], d_b: p[7], d_c: p[8], d_rest: p[9], d_c_own: p[10] }
}

fn print_vertex_pulls(what: &str, r: &VertexPulls) {
    eprintln!("{what}, {} tracks:", r.tracks);
    for (k, name) in RPHI_MODES.iter().enumerate() {
        eprintln!("  {name:8}: fixed {:+7.2} profile {:+7.2} marginal {:+7.2} | (A) {:+7.2} vs {:+7.2} at the true kinks | (B) {:+7.2} vs {:+7.2} | (C) {:+7.2} vs {:+7.2} (own r: {:+7.2}) | rest {:+6.2}",
            r.fixed[k], r.profile[k], r.marginal[k], r.e_a[k], r.k_true[k], r.e_b[k], r.d_b[k], r.e_c[k], r.d_c[k], r.d_c_own[k], r.d_rest[k]);
    }
}

/// In vertices of 20 tracks of the fit's own model, each expectation of the marginal
/// gradient against the bias it removes: (A) and (B) equal theirs with the vertex
/// constraint, module alignables included; on linear strips (where (C) vanishes) the
/// marginal gradient is unbiased at the truth, and on R and phi sensors (C) with the
/// vertex (the track's own C' in X, the vertex's L W L^T in X and T, the other tracks'
/// terms) equals r' D(x_nominal), and the marginal gradient with the vertex is the same
/// tracks' alone to within the noise (before, +4.3 and +0.8 errors apart along the common
/// Tz without the vertex's L W L^T in X and without the other tracks).
#[test]
fn vertex_marginal_terms_remove_their_biases_in_the_fit_model() {
    let alone = vertex_pulls_at_truth(3500, 20, 3, true, false, false);
    print_vertex_pulls("R and phi, the same tracks without their vertices", &alone);
    for strips in [true, false] {
        let r = vertex_pulls_at_truth(3500, 20, 3, true, strips, true);
        print_vertex_pulls(if strips { "strips" } else { "R and phi" }, &r);
        assert!(r.tracks > 20_000, "{} tracks", r.tracks);
        for k in 0..2 {
            let name = RPHI_MODES[k];
            assert!((r.e_a[k] - r.k_true[k]).abs() < 0.05 * r.k_true[k].abs() + 0.3, "{name}: (A) {} against {}", r.e_a[k], r.k_true[k]);
            assert!((r.e_b[k] - r.d_b[k]).abs() < 0.1 * r.d_b[k].abs() + 0.5, "{name}: (B) {} against {}", r.e_b[k], r.d_b[k]);
            assert!(r.d_rest[k].abs() < 0.5, "{name}: r' (D(x^') - D(x)) {}", r.d_rest[k]);
            assert!(r.k_true[k].abs() > 3.0, "{name}: the moving kinks' term is unbiased: {}", r.k_true[k]);
        }
        if strips {
            assert!(r.marginal.iter().all(|m| m.abs() < 4.0), "strips: the marginal gradient is biased at the truth: {:?}", r.marginal);
        } else {
            assert_eq!(r.tracks, alone.tracks);
            for k in 0..2 {
                let name = RPHI_MODES[k];
                assert!((r.e_c[k] - r.d_c[k]).abs() < 0.1 * r.d_c[k].abs() + 1.5, "{name}: (C) {} against {}", r.e_c[k], r.d_c[k]);
                assert!(r.marginal[k].abs() < 2.5, "{name}: the marginal gradient is biased at the truth in vertices: {}", r.marginal[k]);
                assert!((r.marginal[k] - alone.marginal[k]).abs() < 1.0, "{name}: the marginal gradient {} in vertices, {} alone", r.marginal[k], alone.marginal[k]);
            }
        }
    }
}

/// A vertex of `rphi_half` for the vertex tests: its tracks (fitted), its fit and references.
type RphiVertex = (Vec<crate::fit::Workspace<4>>, crate::vertex::VertexFit<4>, Vec<crate::vertex::TrackRef<4>>);

/// `events` candidate vertices of `per_vertex` forward tracks of the fit's own model at
/// 1.5 GeV through `rphi_half` (bounded R and phi sensors) from one point, those the
/// vertex selection accepts.
fn rphi_vertices(det: &Detector, events: usize, per_vertex: usize, seed: u64) -> Vec<RphiVertex> {
    use crate::alignment::group::{choose_vertex, VertexChoice};
    let cfg = FitConfig::default();
    let vo = crate::alignment::VertexOptions { fit: crate::vertex::VertexConfig::default(), max_chi2_ndf: 1e9 };
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut out = Vec::new();
    for _ in 0..events {
        let mut wss = Vec::new();
        for _ in 0..per_vertex {
            let mut ws = crate::fit::Workspace::<4>::default();
            if own_model_track(det, &mut rng, &cfg, [0.02, -0.03, 5.0], false, Some(1.5), true, &mut ws).is_some() {
                wss.push(ws);
            }
        }
        let (good, pg): (Vec<usize>, Vec<f64>) = (0..wss.len()).map(|i| (i, 1.5)).unzip();
        if let VertexChoice::Accepted(vf, refs) = choose_vertex(det, &mut wss, &good, &pg, &cfg, &vo) {
            out.push((wss, vf, refs));
        }
    }
    out
}

/// A vertex accumulated as kfalign accumulates an accepted one (on copies of its tracks).
fn vertex_accumulated(det: &Detector, spec: &AlignSpec, nal: usize, wss: &[crate::fit::Workspace<4>], refs: &[crate::vertex::TrackRef<4>], vf: &crate::vertex::VertexFit<4>) -> Accum {
    let (mut acc, mut w) = (Accum::new(spec.n_par, nal), wss.to_vec());
    let (mut scratch, mut slot) = (RowDerivs::default(), vec![-1i32; spec.n_par]);
    assert!(crate::alignment::accumulate_vertex(det, spec, &mut w, refs, vf, false, &mut scratch, &mut slot, &mut acc));
    acc.finish();
    acc
}

/// The other tracks' (C) terms in a vertex (`alignment::vertex::Cross`) take
/// sum_{j != i} C_p'(i, j) G_j xi_j from Billoir's blocks, U_i C_v U_j^T, or (with a mass
/// constraint) from J_i cov J_j^T: on the same vertex of R and phi tracks both paths give
/// the same b and M, and the cross terms' part of b, which is not zero.
#[test]
fn vertex_cross_terms_are_the_same_from_billoirs_blocks_and_the_dense_covariance() {
    use crate::alignment::vertex::CROSS_TERMS;
    let det = rphi_half(true, false);
    let mut spec = module_spec(&det, Gradient::Marginal);
    spec.tracks_from = TracksFrom::BeamLine;
    // Tx, Ty, Rz: no kink moves, so (C) is the whole marginal correction
    let nal = det.planes.len() / 2;
    spec.par_index = (0..nal).map(|a| [3 * a as i32, 3 * a as i32 + 1, -1, -1, -1, 3 * a as i32 + 2]).collect();
    spec.n_par = 3 * nal;
    let npar = spec.n_par;
    let vertices = rphi_vertices(&det, 20, 12, 5);
    for (wss, vf, refs) in &vertices {
        assert!(vf.blocks.is_some());
        let mut dense = vf.clone();
        dense.blocks = None;
        let run = |vf: &crate::vertex::VertexFit<4>, cross: bool| {
            CROSS_TERMS.with(|c| c.set(cross));
            let acc = vertex_accumulated(&det, &spec, nal, wss, refs, vf);
            CROSS_TERMS.with(|c| c.set(true));
            acc
        };
        let (bil, den, bil0, den0) = (run(vf, true), run(&dense, true), run(vf, false), run(&dense, false));
        let scale = bil.b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let cross: Vec<f64> = bil.b.iter().zip(&bil0.b).map(|(a, b)| a - b).collect();
        let cscale = cross.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        // against the whole marginal correction (b of the profile gradient less b)
        let mut prof = spec.clone();
        prof.gradient = Gradient::Profile;
        let acc = vertex_accumulated(&det, &prof, nal, wss, refs, vf);
        let escale = acc.b.iter().zip(&bil.b).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(cscale > 1e-2 * escale, "the cross terms vanish: {cscale:e} of the correction's {escale:e}");
        for p in 0..npar {
            assert!((bil.b[p] - den.b[p]).abs() <= 1e-9 * scale, "b[{p}]: Billoir {:e}, dense {:e}", bil.b[p], den.b[p]);
            let dc = den.b[p] - den0.b[p];
            assert!((cross[p] - dc).abs() <= 1e-7 * cscale, "cross b[{p}]: Billoir {:e}, dense {dc:e}", cross[p]);
        }
        let mscale = bil.m.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let md = bil.m.iter().zip(&den.m).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(md <= 1e-9 * mscale, "M: Billoir and dense {md:e} apart of {mscale:e}");
    }
    assert!(vertices.len() >= 10, "{} vertices", vertices.len());
}

/// In a vertex M is the Gauss-Newton matrix of the vertex-constrained profile chi2 with
/// the moving kinks (theory 8.1 and 6): (D + K)^T V^-1 R' V^-1 (D + K) over all rows of
/// the vertex's tracks, R' = V - H C H^T' from `vertex::constrained`, by Billoir's blocks
/// and by the dense covariance (the mass-constraint path), to 1e-9 of its largest entry
/// (before, the vertex's part left out K: 2e-5 apart).
#[test]
fn vertex_m_is_the_gauss_newton_matrix_with_the_moving_kinks() {
    let det = rphi_half(true, false);
    let mut spec = module_spec(&det, Gradient::Profile);
    spec.tracks_from = TracksFrom::BeamLine;
    let (npar, nal) = (spec.n_par, det.planes.len() / 2);
    let vertices = rphi_vertices(&det, 5, 6, 5);
    for (wss, vf, refs) in &vertices {
        // the dense reference: (D + K)^T V^-1 R' V^-1 (D + K), R' = V - H C H^T' of the vertex
        let mut w2 = wss.clone();
        let (_, hch, offs) = crate::vertex::constrained(&mut w2, refs, vf).unwrap();
        let nr = *offs.last().unwrap();
        let mut dk = DMatrix::<f64>::zeros(nr, npar);
        let mut v = vec![0.0; nr];
        for (i, ws) in w2.iter().enumerate() {
            let sites = ws.row_sites();
            for a in 0..ws.chain.rows.len() {
                v[offs[i] + a] = ws.chain.rows[a].v;
                let s = sites[a];
                if let Some((al, d)) = spec.site_derivative(&det, ws.sites[s].plane, ws.sites[s].z, &ws.sm.x[s]).unwrap() {
                    let c = a - ws.chain.site_rows[s].0 as usize;
                    for k in 0..NDOF {
                        let p = spec.par_index[al][k];
                        if p >= 0 { dk[(offs[i] + a, p as usize)] += d[c][k]; }
                    }
                }
            }
            for kr in moving_kink_rows(&det.planes, None, &spec, ws).unwrap() {
                for a in 0..ws.chain.rows.len() {
                    for j in 0..kr.l {
                        dk[(offs[i] + a, kr.par[j] as usize)] += kr.kappa[a] * kr.dz[j];
                    }
                }
            }
        }
        let r = DMatrix::from_fn(nr, nr, |a, b| (if a == b { v[a] } else { 0.0 } - hch[(a, b)]) / (v[a] * v[b]));
        let mref = dk.transpose() * r * &dk;
        for dense in [false, true] {
            let mut vf2 = vf.clone();
            if dense { vf2.blocks = None; }
            let acc = vertex_accumulated(&det, &spec, nal, wss, refs, &vf2);
            let scale = mref.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let md = (0..npar).flat_map(|i| (0..npar).map(move |j| (i, j))).fold(0.0f64, |m, (i, j)| m.max((acc.m[i * npar + j] - mref[(i, j)]).abs()));
            assert!(md <= 1e-9 * scale, "dense {dense}: M {md:e} from the Gauss-Newton matrix (largest entry {scale:e})");
        }
    }
    assert!(vertices.len() >= 3, "{} vertices", vertices.len());
}

/// The study (cargo test --profile rtest vertex_pulls_study -- --ignored --nocapture):
/// R and phi sensors in modules, vertices of 20 tracks, 320k tracks, with and without
/// the vertex; see theory 8.6 on the vertex's (C).
#[test]
#[ignore]
fn vertex_pulls_study() {
    for vertex in [true, false] {
        let r = vertex_pulls_at_truth(16_000, 20, 3, true, false, vertex);
        print_vertex_pulls(if vertex { "R and phi modules, vertices of 20" } else { "the same tracks alone" }, &r);
    }
}

const RPHI_MODES: [&str; 5] = ["Tz", "z-scale", "Tx", "Szx", "Rx"];

/// The marginal gradient has zero mean at the truth on R and phi sensors, backward
/// tracks included, where the fixed-scattering gradient is biased along the common Tz
/// and the z-scale by tens of its errors (`rphi_pulls_at_truth`).
#[test]
fn marginal_gradient_has_zero_mean_at_the_truth_on_rphi_sensors() {
    let ([fixed, marginal, _], tracks) = rphi_pulls_at_truth(70_000, 0.25, None, 5, false, false);
    assert!(tracks > 45_000, "{tracks} tracks");
    for (k, name) in RPHI_MODES.iter().enumerate() {
        eprintln!("{name}: pull of the step from the truth, fixed {:+8.2}, marginal {:+6.2}", fixed[k], marginal[k]);
        assert!(marginal[k].abs() < 4.0, "{name}: the marginal gradient is biased at the truth by {:.2} errors ({tracks} tracks)", marginal[k]);
    }
    assert!(fixed[0].abs() > 20.0 && fixed[1].abs() > 20.0, "the fixed-scattering gradient is unbiased too: {fixed:?}");
}

/// Backward tracks begin at their top plane: there the state is independent of the
/// scattering, and the kinks act below it. The marginal correction takes the kinks' part
/// of each state relative to where the track begins (`TracksFrom`): with half the tracks
/// backward and the reference at the lowest z for all of them the step from the truth
/// is off by tens of errors along the common Tz (-20 at 700k tracks); with
/// `TracksFrom::BeamLine` it is unbiased.
#[test]
fn marginal_gradient_takes_backward_tracks_from_their_top_plane() {
    let ([fixed, upstream, beam], tracks) = rphi_pulls_at_truth(250_000, 0.5, None, 11, false, true);
    for (k, name) in RPHI_MODES.iter().enumerate() {
        eprintln!("{name}: pull of the step from the truth, fixed {:+8.2}, marginal upstream {:+6.2}, beam_line {:+6.2} ({tracks} tracks)", fixed[k], upstream[k], beam[k]);
        assert!(beam[k].abs() < 4.0, "{name}: the marginal gradient (beam_line) is biased at the truth by {:.2} errors", beam[k]);
    }
    assert!(upstream[0].abs() > 6.0, "every track taken from its lowest z is unbiased too: {upstream:?}");
}

/// The hits of a straight line (x, y, tx, ty at z = 0) on every plane of `det`, each
/// coordinate with Gaussian noise of its plane's resolution.
fn measured_line(det: &Detector, rng: &mut rand::rngs::StdRng, line: [f64; 4]) -> Vec<Hit> {
    let mut p = line.to_vec();
    p.resize(4 + 2 * (det.planes.len() - 1), 0.0);
    let truth = predict(&det.planes, 0.0, &p).unwrap();
    let mut rows = truth.iter();
    det.planes
        .iter()
        .enumerate()
        .map(|(k, pl)| {
            let mut m = [0.0; 2];
            for (j, mj) in m.iter_mut().enumerate().take(pl.kind.unwrap().dim()) {
                *mj = rows.next().unwrap() + pl.sigma[j] * rng.sample::<f64, _>(StandardNormal);
            }
            Hit { plane: k, m, sigma: pl.sigma }
        })
        .collect()
}

/// (C)'s fast path for R and phi sensors near normal to z (products with the crossing's
/// two directions) equals the general one (a dual-number pass of dh/dx with the 4 x 4
/// covariances), forward and backward, on planes normal to z and tilted by 0.5 mrad
/// (where the fast path leaves out the crossing's second derivatives: 3e-4 of the largest
/// term there).
#[test]
fn curvature_fast_path_equals_the_general_one() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for tilt in [0.0, 5e-4] {
        let mut planes = Vec::new();
        for i in 0..8 {
            let z = 30.0 * i as f64;
            let r = rot(tilt * (i as f64 - 3.5), -tilt * (i % 3) as f64, 0.1 * i as f64);
            planes.push(Plane::new(Vector3::new(0.0, 0.0, z), r, Some(MeasKind::Radial), [0.01, 0.01], 0.0032, Bounds::None));
            planes.push(Plane::new(Vector3::new(0.0, 0.0, z + 2.0), r, Some(MeasKind::Azimuthal), [4e-4, 4e-4], 0.0032, Bounds::None));
        }
        let det = Detector::new(planes, None);
        let cfg = FitConfig::default();
        let mut ws = crate::fit::Workspace::<4>::default();
        for tr in 0..20 {
            let (tx, ty) = (0.05 + 0.1 * rng.random::<f64>(), 0.04 + 0.1 * rng.random::<f64>());
            let (x0, y0) = (5.0 + rng.random::<f64>(), 4.0 + rng.random::<f64>());
            let hits = measured_line(&det, &mut rng, [x0, y0, tx, ty]);
            assert_eq!(fit_track(&det, &hits, 2.0, 1.0, &cfg, &mut ws).status, Status::Ok);
            let mut sc = Scratch::<4>::default();
            sc.top = tr % 2 == 1;
            assert!(forward_products(&ws, true, &mut sc));
            assert!(curvature_expectation(&det.planes, &ws, true, false, &mut sc));
            let general = sc.eres.clone();
            assert!(curvature_expectation(&det.planes, &ws, true, true, &mut sc));
            let scale = general.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 0.0);
            for (a, (f, g)) in sc.eres.iter().zip(&general).enumerate() {
                let tol = if tilt == 0.0 { 1e-9 } else { 1e-3 };
                assert!((f - g).abs() <= tol * scale, "tilt {tilt}, track {tr}, row {a}: fast {f:e}, general {g:e} (largest {scale:e})");
            }
        }
    }
}

/// In a vertex the marginal correction takes the track's covariances after the vertex,
/// C' - L W L^T (`vertex_columns`, `vertex::state_information`): projected on the
/// measurements they equal the vertex-constrained H C H^T of `vertex::constrained`,
/// forward and backward tracks, with material.
#[test]
fn vertex_updated_covariance_is_the_constrained_one() {
    use crate::vertex::{constrained, fit_group, state_information, VertexConfig};
    let det = detector(0.0);
    let cfg = FitConfig::default();
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    for backward in [false, true] {
        let v = if backward { Vector3::new(0.4, -0.3, 200.0) } else { Vector3::new(0.4, -0.3, -40.0) };
        let mut wss = Vec::new();
        for _ in 0..3 {
            let (tx, ty) = (0.05 + 0.05 * rng.random::<f64>(), 0.06 + 0.05 * rng.random::<f64>());
            let hits = measured_line(&det, &mut rng, [v.x - tx * v.z, v.y - ty * v.z, tx, ty]);
            let mut ws = crate::fit::Workspace::<4>::default();
            assert_eq!(fit_track(&det, &hits, 2.0, 1.0, &cfg, &mut ws).status, Status::Ok);
            wss.push(ws);
        }
        let (vf, refs) = fit_group(&det, &wss, &[2.0; 3], &cfg, &VertexConfig::default()).unwrap();
        assert!(refs.iter().all(|r| r.site == if backward { wss[0].sites.len() - 1 } else { 0 }));
        let (_, hch, offs) = constrained(&mut wss, &refs, &vf).unwrap();
        for (i, ws) in wss.iter_mut().enumerate() {
            let w = state_information(&refs[i], &crate::vertex::updated_cov(&vf, i, i)).unwrap();
            let mut sc = Scratch::<4>::default();
            assert!(forward_products(ws, ws.chain.is_straight(), &mut sc));
            vertex_columns(ws, Some(refs[i].site), Some(&w), &mut sc);
            ws.compute_hch();
            let sites = ws.row_sites();
            let m = ws.chain.rows.len();
            let scale = (0..m).fold(0.0f64, |acc, a| acc.max(ws.hch[a * m + a].abs()));
            for a in 0..m {
                for b in 0..m {
                    let (ha, hb) = (&ws.chain.rows[a].h, &ws.chain.rows[b].h);
                    let mine = ws.hch[a * m + b] - ha.dot(&(sc.lv[sites[a]] * w * sc.lv[sites[b]].transpose() * hb));
                    let theirs = hch[(offs[i] + a, offs[i] + b)];
                    assert!((mine - theirs).abs() < 1e-9 * scale, "backward {backward}, track {i}, rows {a} {b}: {mine:e} against {theirs:e}");
                }
            }
        }
    }
}

/// At low momentum the residuals of curved measurements are biased at the truth (8.2,
/// (C)): with only the R sensors' Tz free, at 2 GeV, the step from the truth was +23
/// errors along the common Tz and -21 along the z-scale at 200k tracks with (A) and (B)
/// alone (fixed-scattering gradient: +85, -75). The bias needs the phi sensors: their
/// d2phi/dr dt carries the kinks' covariance with the tangential position into the
/// radial fit, so the R residuals' mean along D = -(radial slope) is not zero.
#[test]
fn marginal_gradient_has_zero_mean_on_r_sensors_at_low_momentum() {
    let ([fixed, marginal, _], tracks) = rphi_pulls_at_truth(200_000, 0.0, Some(2.0), 5, true, false);
    for k in 0..2 {
        eprintln!("{}: pull of the step from the truth, fixed {:+8.2}, marginal {:+6.2} ({tracks} tracks)", RPHI_MODES[k], fixed[k], marginal[k]);
        assert!(marginal[k].abs() < 4.0, "{}: the marginal gradient is biased at the truth by {:.2} errors", RPHI_MODES[k], marginal[k]);
        assert!(fixed[k].abs() > 20.0, "{}: the fixed-scattering gradient is unbiased too ({:.2})", RPHI_MODES[k], fixed[k]);
    }
}

/// The same at 2 GeV with every dof free, 1.5M forward tracks (about 60 s, not run by
/// default): marginal +0.43 along the common Tz, -0.92 along the z-scale, -0.18, +0.31,
/// -1.83 along Tx, Szx, Rx (fixed-scattering gradient: -284, -7.4, -5.5, +9.8, -1.0).
/// Without the curvature term (C) it was +12.1 and -7.2 along Tz and the z-scale. For
/// studies the environment sets NGEN (tracks generated), BACK (share of backward
/// tracks), MOM (GeV; 0: the 2-100 GeV spectrum), SEED and ONLYR (1: the R sensors' Tz
/// alone).
#[test]
#[ignore]
fn marginal_gradient_has_zero_mean_at_low_momentum_on_rphi_sensors() {
    let env = |k: &str, d: f64| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let mom = env("MOM", 2.0);
    let ([fixed, marginal, beam], tracks) = rphi_pulls_at_truth(env("NGEN", 1.5e6) as usize, env("BACK", 0.0), if mom > 0.0 { Some(mom) } else { None }, env("SEED", 5.0) as u64, env("ONLYR", 0.0) > 0.0, env("PHYS", 0.0) > 0.0);
    for (k, name) in RPHI_MODES.iter().enumerate() {
        eprintln!("{name}: marginal with tracks_from beam_line {:+6.2}", beam[k]);
    }
    for (k, name) in RPHI_MODES.iter().enumerate() {
        eprintln!("{name}: pull of the step from the truth, fixed {:+8.2}, marginal {:+6.2} ({tracks} tracks)", fixed[k], marginal[k]);
    }
    for (k, name) in RPHI_MODES.iter().enumerate() {
        assert!(marginal[k].abs() < 4.0, "{name}: the marginal gradient is biased at the truth by {:.2} errors ({tracks} tracks)", marginal[k]);
    }
}

/// With the kinks moving with their sensors, M is the Gauss-Newton matrix of the
/// profile chi2 (8.1): for the dense broken line, J_a^T W J_a - J_a^T W J_p (J_p^T W J_p
/// + P)^-1 J_p^T W J_a, with J_a = d(predictions)/d(alpha) by central differences of the
/// moved planes, the track's parameters held (its kinks then act at the moved
/// crossings), J_p its Jacobian and P the kinks' prior. Summed over tracks, every dof
/// of planes of every measurement kind, in a rotated frame each (normal planes: the
/// Kalman fit's fixed point is the dense minimum). The fixed gradient's M misses it.
#[test]
fn profile_m_is_the_dense_gauss_newton_matrix() {
    let det = detector(0.0);
    let n = det.planes.len();
    let npar = NDOF * n;
    let cfg = tight();
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let tracks: Vec<_> = (0..200).filter_map(|_| simulate(&det, &mut rng, &cfg, 1.0)).collect();
    assert!(tracks.len() > 190);
    let spec = spec_for(&det, Gradient::Profile);
    let mut ms = Vec::new();
    // the fast paths, the reference ones (general products, each kink's blocks on its
    // own), and no moving kinks (fixed)
    for (g, separate) in [(Gradient::Profile, false), (Gradient::Profile, true), (Gradient::Fixed, false)] {
        REFERENCE_PATHS.with(|c| c.set(separate));
        let spec = spec_for(&det, g);
        let mut acc = Accum::new(npar, n);
        let mut scratch = RowDerivs::default();
        for (_, ws) in &tracks {
            assert!(accumulate_track(&det, &spec, &mut ws.clone(), false, &mut scratch, &mut acc));
        }
        REFERENCE_PATHS.with(|c| c.set(false));
        acc.finish();
        ms.push(DMatrix::from_row_slice(npar, npar, &acc.m));
    }
    let mut dense = DMatrix::<f64>::zeros(npar, npar);
    for (t, _) in &tracks {
        let p = &t.p_hat;
        let nr = t.dense.m.len();
        let jp = t.dense.jac(&det.planes, p);
        let mut ja = DMatrix::<f64>::zeros(nr, npar);
        for al in 0..n {
            for k in 0..NDOF {
                let eps = 1e-6;
                let mut col = [vec![], vec![]];
                for (si, sgn) in [1.0, -1.0].into_iter().enumerate() {
                    let mut d = [0.0; 6];
                    d[k] = sgn * eps;
                    let mut planes = det.planes.clone();
                    planes[al] = moved(&det.planes[al], &spec.frame_origin[al], &spec.frame_axes[al], &d);
                    col[si] = predict(&planes, t.dense.z0, p).unwrap();
                }
                for r in 0..nr {
                    ja[(r, NDOF * al + k)] = (col[0][r] - col[1][r]) / (2.0 * eps);
                }
            }
        }
        let w = DMatrix::from_diagonal(&DVector::from_iterator(nr, t.dense.v.iter().map(|v| 1.0 / v)));
        let a = jp.transpose() * &w * &jp + t.dense.prior(p.len());
        let wja = &w * &ja;
        let x = a.cholesky().unwrap().solve(&(jp.transpose() * &wja));
        dense += ja.transpose() * &wja - (jp.transpose() * &wja).transpose() * x;
    }
    let scale = dense.amax();
    let err = (&ms[0] - &dense).amax() / scale;
    let err_separate = (&ms[1] - &dense).amax() / scale;
    let err_fixed = (&ms[2] - &dense).amax() / scale;
    println!("profile M - dense: {err:.1e} (reference paths {err_separate:.1e}), fixed M - dense: {err_fixed:.1e} of the largest entry");
    assert!(err < 1e-6, "{err}");
    assert!(err_separate < 1e-6, "{err_separate}");
    assert!(err_fixed > 1e-5, "{err_fixed}");
}

