//! The sites of a track (its hits and the material planes its seed crosses, ordered
//! along z), what the track's form allows the fit (`Shape`), and the move of the
//! reference to where it crosses its planes between iterations.

use super::{Hit, Site, Status, Workspace};
use crate::geometry::{cross, cross_uv, Detector, MeasKind};
use crate::kalman::{TrackClass, Vecd};
use crate::propagation::propagate;

/// What a track's form allows the fit, decided once per track.
#[derive(Clone, Copy, Debug)]
pub(super) struct Shape {
    /// isotropic pixel hits on planes normal to z, no field: the hits are linear in
    /// (x, y) and their planes are crossed at their origins' z
    pub iso: bool,
    /// every hit measures a linear function of the line (a straight state, untilted
    /// pixel or strip planes)
    pub linear_hits: bool,
    /// the whole track is linear (its material planes untilted too): one pass
    pub linear: bool,
    /// the Kalman path (`kalman::smooth`)
    pub class: TrackClass,
}

fn untilted_linear(det: &Detector, plane: usize) -> bool {
    let pl = &det.planes[plane];
    let nrm = pl.normal();
    nrm.x.abs() < 1e-14 && nrm.y.abs() < 1e-14 && matches!(pl.kind, None | Some(MeasKind::Pixel) | Some(MeasKind::Strip))
}

impl Shape {
    /// From the hits alone (before the sites are known).
    pub fn of_hits<const D: usize>(det: &Detector, hits: &[Hit]) -> Shape {
        let iso = D == 4 && det.field.is_none() && hits.iter().all(|h| h.sigma[0] == h.sigma[1] && det.pixel_xy(h.plane));
        let linear_hits = iso || (D == 4 && hits.iter().all(|h| untilted_linear(det, h.plane)));
        let class = if det.field.is_none() { TrackClass::Straight } else { TrackClass::General };
        Shape { iso, linear_hits, linear: false, class }
    }

    /// Completed from the sites and the seed line: a linear track of isotropic pixels
    /// falls apart into two projections along the axes of the kinks, which the
    /// reference's common slope t sets: Q_t ~ I + t t^T (`kalman::split_basis`).
    pub fn with_sites(mut self, det: &Detector, sites: &[Site], line: &[f64; 4]) -> Shape {
        self.linear = self.linear_hits && sites.iter().all(|s| untilted_linear(det, s.plane));
        if self.linear && self.iso {
            let (tx, ty) = (line[2], line[3]);
            let tn = (tx * tx + ty * ty).sqrt();
            self.class = TrackClass::Split(if tn > 0.0 { (tx / tn, ty / tn) } else { (1.0, 0.0) });
        }
        self
    }
}

/// The sites: every hit, plus the material planes between the first and last hit
/// that the seed line crosses within their bounds, ordered along z.
pub(super) fn build<const D: usize>(det: &Detector, hits: &[Hit], material: bool, line: &[f64; 4], zref: f64, iso: bool, ws: &mut Workspace<D>) -> Result<(), Status> {
    let crossing = |plane: usize| cross_uv(&det.planes[plane], line[0], line[1], zref, line[2], line[3]);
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
        let z = if iso { det.planes[h.plane].origin.z } else { crossing(h.plane).ok_or(Status::ParallelPlane)?.0 };
        let first = ws.plane_stamp[h.plane] != ws.stamp;
        ws.plane_stamp[h.plane] = ws.stamp;
        ws.sites.push(Site { plane: h.plane, z, hit: i as i32, material: first });
    }
    let (zlo, zhi) = ws.sites.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| (a.min(s.z), b.max(s.z)));
    if material {
        for (ip, pl) in det.material_between(zlo, zhi) {
            if ws.plane_stamp[ip] != ws.stamp {
                if let Some((z, u, v)) = crossing(ip) {
                    if z > zlo && z < zhi && pl.bounds.contains(u, v) {
                        ws.sites.push(Site { plane: ip, z, hit: -1, material: true });
                    }
                }
            }
        }
    }
    ws.sites.sort_by(|a, b| a.z.partial_cmp(&b.z).unwrap_or(std::cmp::Ordering::Equal));
    Ok(())
}

/// The seed line's state at z (q/p = qop0 when the state has it).
pub(super) fn seed_state<const D: usize>(line: &[f64; 4], zref: f64, qop0: f64, z: f64) -> Vecd<D> {
    let mut x = Vecd::<D>::zeros();
    x[0] = line[0] + line[2] * (z - zref);
    x[1] = line[1] + line[3] * (z - zref);
    x[2] = line[2];
    x[3] = line[3];
    if D == 5 {
        x[4] = qop0;
    }
    x
}

/// The new reference: the smoothed states, moved to where they cross their planes.
pub(super) fn move_reference<const D: usize>(det: &Detector, ws: &mut Workspace<D>) -> Result<(), Status> {
    let field = det.field.as_ref();
    for (si, s) in ws.sites.iter_mut().enumerate() {
        let x = ws.sm.x[si];
        let pl = &det.planes[s.plane];
        match cross(pl, x[0], x[1], s.z, x[2], x[3]) {
            Some(c) if c.dz.is_finite() => {
                let (xn, _) = propagate(&x, s.z, s.z + c.dz, field);
                ws.xref[si] = xn;
                s.z += c.dz;
            }
            _ => return Err(Status::ParallelPlane),
        }
    }
    Ok(())
}
