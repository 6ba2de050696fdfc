//! One linearisation of the track model around the reference states: the
//! measurement rows of each site and the transports (with their multiple
//! scattering) between sites, into the workspace's `Chain`.

use super::sites::Shape;
use super::{FitConfig, Hit, Site, Status, Workspace};
use crate::geometry::{cross, measure, wrap_angle, Detector, MeasKind, Plane};
use crate::kalman::{Chain, Matd, Row, Vecd};
use crate::propagation::{highland_theta0, propagate, propagate_state, slope_noise, slope_noise_var};

/// The momentum that sets the scattering: the track's p where the hits give one (the
/// contract's p, "for the multiple-scattering noise"), else |1/(q/p)| of the state where
/// it has one, else the configured default. With p given the kinks' widths do not move
/// with the fitted q/p, so a track in a field is fitted in one pass from a good
/// reference (`seed::curved_line`, `next_change`).
pub(crate) fn momentum_of<const D: usize>(x: &Vecd<D>, p_track: f64, cfg: &FitConfig) -> f64 {
    if p_track.is_finite() && p_track > 0.0 {
        return p_track;
    }
    if D == 5 {
        let qop = x[4].abs();
        if qop > 1e-6 {
            return (1.0 / qop).clamp(0.01, 1e5);
        }
    }
    cfg.default_p
}

/// Highland's kink covariance is a log and square roots: reused while its inputs
/// repeat (a straight reference crossing parallel planes of equal thickness).
struct HighlandCache {
    key: [f64; 7],
    q: [[f64; 2]; 2],
}

impl HighlandCache {
    fn kink(&mut self, pl: &Plane, xr_slopes: (f64, f64), p: f64, mass: f64) -> [[f64; 2]; 2] {
        let nrm = pl.normal();
        let (tx, ty) = xr_slopes;
        let key = [p, pl.x_over_x0, tx, ty, nrm.x, nrm.y, nrm.z];
        if key != self.key {
            self.key = key;
            let d = nalgebra::Vector3::new(tx, ty, 1.0);
            let cosi = nrm.dot(&d).abs() / d.norm();
            self.q = slope_noise(tx, ty, highland_theta0(p, mass, pl.x_over_x0 / cosi.max(1e-6)));
        }
        self.q
    }
}

/// The chain around `ws.xref`, with prior (x0 = the reference at site 0, c0).
pub(super) fn build_chain<const D: usize>(det: &Detector, hits: &[Hit], p: f64, cfg: &FitConfig, shape: &Shape, c0: &Matd<D>, ws: &mut Workspace<D>) -> Result<(), Status> {
    let mut hl = HighlandCache { key: [f64::NAN; 7], q: [[0.0; 2]; 2] };
    let n = ws.sites.len();
    let ch = &mut ws.chain;
    ch.clear();
    ws.kink_q.clear();
    for (si, s) in ws.sites.iter().enumerate() {
        let xr = &ws.xref[si];
        let pl = &det.planes[s.plane];
        let start = ch.rows.len() as u32;
        if s.hit >= 0 {
            ws.hit_row[s.hit as usize] = start as i32;
            measurement_rows(pl, &hits[s.hit as usize], s, xr, shape.iso, ch)?;
        }
        ch.site_rows.push((start, ch.rows.len() as u32));
        if si + 1 < n {
            let qt = if cfg.material && s.material && pl.x_over_x0 > 0.0 { hl.kink(pl, (xr[2], xr[3]), momentum_of(xr, p, cfg), cfg.mass) } else { [[0.0; 2]; 2] };
            ws.kink_q.push(qt);
            transport(det, xr, s.z, ws.sites[si + 1].z, qt, ch);
        }
    }
    ch.x0 = ws.xref[0];
    ch.c0 = *c0;
    ch.class = shape.class;
    // `propagate`'s Jacobians in the (homogeneous) field have the block form
    ch.f_block = D == 5 && det.field.is_some();
    Ok(())
}

/// The rows of one hit, linearised at the reference xr: m - h(xr) + H xr = H x.
fn measurement_rows<const D: usize>(pl: &Plane, hit: &Hit, s: &Site, xr: &Vecd<D>, iso: bool, ch: &mut Chain<D>) -> Result<(), Status> {
    if iso {
        // (u, v) = R^T (x - o) is linear in (x, y): rows (R_xk, R_yk, 0, 0)
        let r = &pl.rot;
        for k in 0..2 {
            let mut h = Vecd::<D>::zeros();
            h[0] = r[(0, k)];
            h[1] = r[(1, k)];
            ch.rows.push(Row::new(h, hit.sigma[k] * hit.sigma[k], hit.m[k] + r[(0, k)] * pl.origin.x + r[(1, k)] * pl.origin.y));
        }
        return Ok(());
    }
    let kind = pl.kind.ok_or(Status::Numerical)?;
    let c = cross(pl, xr[0], xr[1], s.z, xr[2], xr[3]).ok_or(Status::ParallelPlane)?;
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
    Ok(())
}

/// The transport z0 -> z1 around the reference xr, with the kink covariance qt of the
/// plane at z0.
fn transport<const D: usize>(det: &Detector, xr: &Vecd<D>, z0: f64, z1: f64, qt: [[f64; 2]; 2], ch: &mut Chain<D>) {
    let Some(field) = det.field.as_ref() else {
        // the straight line: F from dz, b = 0 exactly, Q = (F G) Q_t (F G)^T from Q_t
        // (the chain leaves F and Q out, `Chain::transport`)
        ch.b.push(Vecd::<D>::zeros());
        ch.straight_dz.push(z1 - z0);
        ch.qt.push([qt[0][0], qt[0][1], qt[1][1]]);
        return;
    };
    let (xp, f) = propagate(xr, z0, z1, Some(field));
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

/// How much one more Gauss-Newton pass could change the chi2, from the pass just made
/// and without making another (theory.md 9.4a).
///
/// The pass minimised the chi2 of the model linearised at the reference. Take its
/// solution as it is: the start state x_0 and the fitted kinks theta_s. Followed
/// through the exact model (exact transports, each kink at the plane's true crossing,
/// the measurement at that crossing, Highland's widths at the new slopes and
/// momentum), it predicts the hits differently by d_k, and weighs the kinks
/// differently by dq. The next pass minimises the model linearised there, whose
/// residuals are r + d (r the pass's residuals, orthogonal to the model's range), so
/// its chi2 lies in [chi2 + 2 r.d + |d|^2 - |P d|^2, chi2 + 2 r.d + |d|^2] (weights
/// V^-1, P the projection onto the range): it moves by at most 2 |r.d| + |d|^2 + |dq|,
/// to first order in the kinks' reweighting. Infinite when a crossing fails.
///
/// The alignment needs more: its derivatives, taken at the fitted states, must be
/// those of the model the fit linearised (a move of the whole detector is then an
/// exact zero mode of every track). So a pass also counts as the last only when no
/// measurement row's derivative moved by more than `ROW_CHANGE` of its size (the slope
/// columns over the track's length; R and phi
/// hits from a straight seed take a second pass, tilted planes and bent tracks from a
/// good reference do not); else infinite.
pub(super) fn next_change<const D: usize>(det: &Detector, hits: &[Hit], p: f64, cfg: &FitConfig, ws: &Workspace<D>) -> f64 {
    let field = det.field.as_ref();
    let (ch, sm) = (&ws.chain, &ws.sm);
    let n = ws.sites.len();
    let mut hl = HighlandCache { key: [f64::NAN; 7], q: [[0.0; 2]; 2] };
    let (mut rd, mut dd, mut dq) = (0.0, 0.0, 0.0);
    let span = (ws.sites[n - 1].z - ws.sites[0].z).abs().max(1.0);
    // the exact trajectory, as a state at the current site's z
    let mut xt = sm.x[0];
    for (si, s) in ws.sites.iter().enumerate() {
        let pl = &det.planes[s.plane];
        let x = &sm.x[si];
        let Some(c0) = cross(pl, xt[0], xt[1], s.z, xt[2], xt[3]) else {
            return f64::INFINITY;
        };
        let c = c0;
        // the exact trajectory where it crosses this plane
        let zc = s.z + c.dz;
        // (in a field a crossing within 1 um of the site is reached on the tangent: the
        // bending's part is below 1e-10 mm there)
        let (xc, c) = if field.is_some() && c0.dz.abs() > 1e-3 {
            let xc = propagate_state(&xt, s.z, zc, field);
            match cross(pl, xc[0], xc[1], zc, xc[2], xc[3]) {
                Some(c) => (xc, c),
                None => return f64::INFINITY,
            }
        } else {
            let mut xc = xt;
            xc[0] += xt[2] * c.dz;
            xc[1] += xt[3] * c.dz;
            (xc, c)
        };
        if s.hit >= 0 {
            let hit = &hits[s.hit as usize];
            let Some(kind) = pl.kind else {
                return f64::INFINITY;
            };
            let mut hv = [0.0; 2];
            let mut dh = [[0.0; 4]; 2];
            // the rows' derivatives where the next pass would take them (at this site's z)
            measure(kind, &c0, &mut hv, &mut dh);
            let (a, b) = ch.site_rows[si];
            for (k, row) in ch.rows[a as usize..b as usize].iter().enumerate() {
                // slope columns over the track's length: a move of the detector shifts a
                // track by up to its length times the change of its slopes
                let (mut dmax, mut hmax) = (0.0f64, 0.0f64);
                for i in 0..4 {
                    let scale = if i < 2 { 1.0 } else { 1.0 / span };
                    dmax = dmax.max((dh[k][i] - row.h[i]).abs() * scale);
                    hmax = hmax.max(row.h[i].abs() * scale);
                }
                if !(dmax <= ROW_CHANGE * hmax) {
                    return f64::INFINITY;
                }
            }
            if field.is_some() && c0.dz.abs() > 1e-3 {
                measure(kind, &c, &mut hv, &mut dh);
            }
            for (k, row) in ch.rows[a as usize..b as usize].iter().enumerate() {
                let r_lin = row.m - row.dot(x);
                let mut r_true = hit.m[k] - hv[k];
                if kind == MeasKind::Azimuthal {
                    r_true = wrap_angle(r_true);
                }
                let d = r_true - r_lin;
                rd += r_lin * d / row.v;
                dd += d * d / row.v;
            }
        }
        if si + 1 < n {
            let mut y = xc;
            if cfg.material && s.material && pl.x_over_x0 > 0.0 {
                // the pass's kink: w = x_{s+1} - F x_s - b = F G theta (G the slope columns;
                // a straight transport's slope block is I)
                let th = if ch.straight_dz.get(si).is_some_and(|d| d.is_finite()) {
                    [sm.x[si + 1][2] - x[2], sm.x[si + 1][3] - x[3]]
                } else {
                    let f = &ch.f[si];
                    let w = sm.x[si + 1] - f * x - ch.b[si];
                    let (a, b, cc, dd_) = (f[(2, 2)], f[(2, 3)], f[(3, 2)], f[(3, 3)]);
                    let det2 = a * dd_ - b * cc;
                    [(dd_ * w[2] - b * w[3]) / det2, (a * w[3] - cc * w[2]) / det2]
                };
                y[2] += th[0];
                y[3] += th[1];
                let xr = &ws.xref[si];
                let q_old = ws.kink_q[si];
                let (p_old, p_new) = (momentum_of(xr, p, cfg), momentum_of(&xc, p, cfg));
                let q_new = match (p_old == p_new).then(|| rescaled_kink(pl, &q_old, (xr[2], xr[3]), (xc[2], xc[3]), p_old, cfg.mass)).flatten() {
                    Some(q) => q,
                    None => hl.kink(pl, (xc[2], xc[3]), p_new, cfg.mass),
                };
                dq += kink_chi2(&q_new, &th) - kink_chi2(&q_old, &th);
            }
            let z1 = ws.sites[si + 1].z;
            xt = if field.is_some() {
                propagate_state(&y, zc, z1, field)
            } else {
                let mut o = y;
                o[0] += y[2] * (z1 - zc);
                o[1] += y[3] * (z1 - zc);
                o
            };
        }
    }
    let out = 2.0 * rd.abs() + dd + dq.abs();
    if out.is_finite() {
        out
    } else {
        f64::INFINITY
    }
}

/// The largest change of a row's derivative, relative to the row, that `next_change`
/// lets pass: a zero mode of the alignment then keeps an eigenvalue of order 1e-12 of M's
/// (the solver calls a mode unconstrained below 1e-9)
const ROW_CHANGE: f64 = 1e-6;

/// Highland's kink covariance at new slopes t1 from the one at t0 (`q0`), the momentum
/// the same: only the path length x / cos(incidence) and Q_t's slope factors move, and
/// theta0^2 ~ x (1 + 0.038 ln x)^2 moves by r (1 + 0.038 ln r / g)^2 with r the ratio
/// of the paths and g = 1 + 0.038 ln x read back from q0 (no logarithm: ln r by its
/// series, |r - 1| < 1e-3). None where that does not hold or q0 is degenerate.
fn rescaled_kink(pl: &Plane, q0: &[[f64; 2]; 2], t0: (f64, f64), t1: (f64, f64), p: f64, mass: f64) -> Option<[[f64; 2]; 2]> {
    let nrm = pl.normal();
    let cosi = |t: (f64, f64)| {
        let d2 = 1.0 + t.0 * t.0 + t.1 * t.1;
        ((nrm.x * t.0 + nrm.y * t.1 + nrm.z).abs() / d2.sqrt(), d2)
    };
    let ((c0, n0), (c1, _)) = (cosi(t0), cosi(t1));
    if !(c0 > 1e-6 && c1 > 1e-6) {
        return None;
    }
    let r = c0 / c1; // x1 / x0
    let u = r - 1.0;
    if !(u.abs() < 1e-3) {
        return None;
    }
    let ln_r = u * (1.0 - u * (0.5 - u * (1.0 / 3.0 - u * 0.25)));
    // theta0^2 at t0, and g = theta0 beta p / (13.6e-3 sqrt(x0)) (one square root)
    let th2 = q0[0][0] / ((1.0 + t0.0 * t0.0) * n0);
    let x0 = pl.x_over_x0 / c0;
    let p2 = p * p;
    let beta_p2 = p2 * p2 / (p2 + mass * mass);
    let g = (th2 * beta_p2 / (13.6e-3 * 13.6e-3 * x0)).sqrt();
    if !(th2 > 0.0 && g > 0.05) {
        return None;
    }
    let f = 1.0 + 0.038 * ln_r / g;
    Some(slope_noise_var(t1.0, t1.1, th2 * r * f * f))
}

/// theta^T Q^-1 theta of a 2x2 kink covariance.
fn kink_chi2(q: &[[f64; 2]; 2], th: &[f64; 2]) -> f64 {
    let det = q[0][0] * q[1][1] - q[0][1] * q[1][0];
    (q[1][1] * th[0] * th[0] - 2.0 * q[0][1] * th[0] * th[1] + q[0][0] * th[1] * th[1]) / det
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Bounds;

    #[test]
    fn rescaled_kink_is_highlands_at_the_new_slopes() {
        let rot = nalgebra::Rotation3::from_euler_angles(0.21, -0.13, 0.4).into_inner();
        for (xx0, p) in [(0.0032, 5.0), (0.03, 0.4), (1e-4, 120.0)] {
            let pl = Plane { origin: nalgebra::Vector3::new(1.0, 2.0, 30.0), rot, kind: Some(MeasKind::Pixel), sigma: [0.01, 0.01], x_over_x0: xx0, bounds: Bounds::None };
            let mass = 0.13957;
            let t0 = (0.05, -0.02);
            let t1 = (0.05 + 3e-4, -0.02 - 2e-4);
            let mut hl = HighlandCache { key: [f64::NAN; 7], q: [[0.0; 2]; 2] };
            let q0 = hl.kink(&pl, t0, p, mass);
            let want = hl.kink(&pl, t1, p, mass);
            let got = rescaled_kink(&pl, &q0, t0, t1, p, mass).unwrap();
            for a in 0..2 {
                for b in 0..2 {
                    assert!((got[a][b] - want[a][b]).abs() < 1e-12 * want[0][0].abs(), "{xx0} {p}: {got:?} {want:?}");
                }
            }
        }
    }
}
