//! One linearisation of the track model around the reference states: the
//! measurement rows of each site and the transports (with their multiple
//! scattering) between sites, into the workspace's `Chain`.

use super::sites::Shape;
use super::{FitConfig, Hit, Site, Status, Workspace};
use crate::geometry::{cross, measure, wrap_angle, Detector, MeasKind, Plane};
use crate::kalman::{Chain, Matd, Row, Vecd};
use crate::propagation::{highland_theta0, propagate, slope_noise};

/// The momentum that sets the scattering: |1/(q/p)| of the state where it has one,
/// else the track's, else the configured default.
pub(crate) fn momentum_of<const D: usize>(x: &Vecd<D>, p_track: f64, cfg: &FitConfig) -> f64 {
    if D == 5 {
        let qop = x[4].abs();
        if qop > 1e-6 {
            return (1.0 / qop).clamp(0.01, 1e5);
        }
    }
    if p_track.is_finite() && p_track > 0.0 {
        p_track
    } else {
        cfg.default_p
    }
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
            transport(det, xr, s.z, ws.sites[si + 1].z, qt, ch);
        }
    }
    ch.x0 = ws.xref[0];
    ch.c0 = *c0;
    ch.class = shape.class;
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
