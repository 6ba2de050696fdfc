//! The seed of the fit: a straight line through the hits, and the prior that
//! starts the filter (removed again after the fit, `kalman::Smoothed::remove_prior`).

use super::{FitConfig, Hit};
use crate::geometry::{cross, measure, wrap_angle, Crossing, Detector, MeasKind};
use crate::kalman::{spd_solve, Matd};
use crate::propagation::propagate_state;

/// Straight-line seed (x, y, tx, ty at z_ref) by Gauss-Newton on the hits.
/// `linear`: the hits measure linear functions of the line (untilted pixel/strip
/// planes), so one Gauss-Newton step from anywhere is the exact solution.
pub(super) fn seed_line(det: &Detector, hits: &[Hit], zref: f64, linear: bool) -> Option<[f64; 4]> {
    let start = if linear { [0.0; 4] } else { line_through(&space_points(det, hits), zref) };
    refine(det, hits, zref, linear, start)
}

/// In a field, with the track's q/p known: the line (x, y, tx, ty at z_ref) whose
/// trajectory (the line's state with that q/p, transported through the field) passes
/// through the hits. Gauss-Newton from the straight seed `line`, with the straight
/// line's derivatives: the bending's dependence on the line is of second order, so
/// two steps bring the reference within far less than an error of the hits, and the
/// first Kalman pass is already at the solution (`linearise::next_change`).
///
/// Also the variances of (x, y, tx, ty, q/p) that the hits alone would give (no
/// scattering; the q/p column is the bending itself, h(curved) - h(straight) over q/p):
/// the first pass's prior on q/p is then 100 of those errors wide (`narrowed_prior`),
/// not the wide field prior whose rounding costs 1e-10 of M (theory.md 9.4). None where
/// the hits do not measure all five.
pub(super) fn curved_line(det: &Detector, hits: &[Hit], zref: f64, qop: f64, mut line: [f64; 4]) -> Option<([f64; 4], Option<[f64; 5]>)> {
    let field = det.field.as_ref()?;
    let mut var = None;
    // the hits in the order the line crosses their planes: the trajectory is carried
    // from one to the next (a transport per gap, not one from z_ref per hit)
    let mut order: Vec<(Crossing, usize)> = Vec::with_capacity(hits.len());
    for _ in 0..2 {
        let x0 = nalgebra::Vector5::new(line[0], line[1], line[2], line[3], qop);
        let mut a = nalgebra::Matrix5::<f64>::zeros();
        let mut g = nalgebra::Vector4::<f64>::zeros();
        order.clear();
        for (i, hit) in hits.iter().enumerate() {
            order.push((cross(&det.planes[hit.plane], line[0], line[1], zref, line[2], line[3])?, i));
        }
        order.sort_by(|a, b| a.0.dz.partial_cmp(&b.0.dz).unwrap_or(std::cmp::Ordering::Equal));
        let (mut xt, mut zt) = (x0, zref);
        for &(straight, i) in &order {
            let hit = &hits[i];
            let pl = &det.planes[hit.plane];
            let kind = pl.kind?;
            let zc = zref + straight.dz;
            let xc = propagate_state(&xt, zt, zc, Some(field));
            (xt, zt) = (xc, zc);
            let c = cross(pl, xc[0], xc[1], zc, xc[2], xc[3])?;
            let (mut hs, mut hv, mut dh, mut dh_c) = ([0.0; 2], [0.0; 2], [[0.0; 4]; 2], [[0.0; 4]; 2]);
            let k = measure(kind, &straight, &mut hs, &mut dh);
            measure(kind, &c, &mut hv, &mut dh_c);
            for r in 0..k {
                let mut res = hit.m[r] - hv[r];
                let mut bend = hv[r] - hs[r];
                if kind == MeasKind::Azimuthal {
                    res = wrap_angle(res);
                    bend = wrap_angle(bend);
                }
                let w = 1.0 / (hit.sigma[r] * hit.sigma[r]);
                let d = nalgebra::Vector5::new(dh[r][0], dh[r][1], dh[r][2], dh[r][3], bend / qop);
                a += d * d.transpose() * w;
                g += d.fixed_rows::<4>(0) * (res * w);
            }
        }
        let a4: nalgebra::Matrix4<f64> = a.fixed_view::<4, 4>(0, 0).into_owned();
        let step = spd_solve(&a4, &g)?;
        for i in 0..4 {
            line[i] += step[i];
        }
        var = a.cholesky().map(|ch| {
            let inv = ch.inverse();
            [inv[(0, 0)], inv[(1, 1)], inv[(2, 2)], inv[(3, 3)], inv[(4, 4)]]
        });
    }
    let var = var.filter(|v| v.iter().all(|x| x.is_finite() && *x > 0.0));
    line.iter().all(|p| p.is_finite()).then_some((line, var))
}

/// The space points a track's hits give directly: pixels, and azimuthal hits paired
/// with the radial hit nearest in z.
fn space_points(det: &Detector, hits: &[Hit]) -> Vec<(f64, f64, f64)> {
    let mut pts: Vec<(f64, f64, f64)> = Vec::with_capacity(hits.len());
    for h in hits {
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
    pts
}

/// The least-squares line x = a + t (z - zref) through space points, in x and y
/// separately (a constant for one point, zero for none).
fn line_through(pts: &[(f64, f64, f64)], zref: f64) -> [f64; 4] {
    let mut par = [0.0; 4];
    if pts.len() >= 2 {
        // least squares x = a + t (z - zref) in x and y separately
        let n = pts.len() as f64;
        let (mut sz, mut szz, mut sx, mut sxz, mut sy, mut syz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for &(x, y, z) in pts {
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
    par
}

/// Gauss-Newton on the measurement model itself, from `par`.
fn refine(det: &Detector, hits: &[Hit], zref: f64, linear: bool, mut par: [f64; 4]) -> Option<[f64; 4]> {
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
        let step = spd_solve(&a, &g)?;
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
pub(super) fn seed_iso(det: &Detector, hits: &[Hit], zref: f64) -> Option<[f64; 4]> {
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

/// The prior of the passes after the first: each diagonal element at most 10^4 times
/// the first pass's variance at site 0 (100 errors wide), never wider than the seed's.
/// The prior is removed exactly (`Smoothed::remove_prior`), so its width only sets the
/// filter's precision: a gain near 1 against a prior (sigma_prior / sigma)^2 times the
/// data's variance cancels to eps times that ratio (1e-10 of kfalign's M with the field
/// prior of 1/GeV on a q/p known to 1e-3), 1e-12 with this one.
pub(super) fn narrowed_prior<const D: usize>(c0: &Matd<D>, c00: &Matd<D>) -> Matd<D> {
    let mut out = *c0;
    for i in 0..D {
        let v = 1e4 * c00[(i, i)];
        if v.is_finite() && v > 0.0 && v < out[(i, i)] {
            out[(i, i)] = v;
        }
    }
    out
}

/// The prior covariance of the seed: diagonal, from `seed_sigma`.
pub(super) fn prior_covariance<const D: usize>(cfg: &FitConfig, field: bool) -> Matd<D> {
    let mut c0 = Matd::<D>::zeros();
    let ss = seed_sigma(cfg, field);
    for i in 0..D {
        let s = if i < 2 { ss[0] } else if i < 4 { ss[1] } else { ss[2] };
        c0[(i, i)] = s * s;
    }
    c0
}
