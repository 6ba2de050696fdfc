//! The fit on small telescopes: exact lines, the split path, fields.

use super::*;
use crate::geometry::{cross, measure, MeasKind};
use crate::kalman::{smooth, TrackClass};
use crate::propagation::propagate;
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
/// falls apart into projections: the fit classes it `TrackClass::Split` along the slope, as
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
    let TrackClass::Split((c, s)) = ws.sm.path() else { panic!("the telescope's chain falls apart") };
    let (bc, bs) = crate::kalman::split_basis(&ws.chain).expect("split_basis agrees");
    assert!((c * bs - s * bc).abs() < 1e-12, "axes ({c}, {s}) vs ({bc}, {bs})");
    let mut whole = ws.chain.clone();
    whole.class = TrackClass::Straight;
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
    ws4.chain.class = TrackClass::Straight;
    smooth(&ws4.chain, &mut ws4.sm).unwrap();
    assert_eq!(ws4.sm.path(), TrackClass::Straight);
    ws4.sm.remove_prior(&ws4.chain).unwrap();
    assert!(matches!(ws.sm.path(), TrackClass::Split(_)));
    let (pk, pk4) = (ws.sm.prior.k, ws4.sm.prior.k);
    assert!((pk - pk4).amax() < 1e-9 * pk4.amax(), "K {pk} vs {pk4}");
    let gmax = ws4.sm.prior.g.iter().map(|g| g.amax()).fold(0.0, f64::max);
    for (g, g4) in ws.sm.prior.g.iter().zip(&ws4.sm.prior.g) {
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
    assert!(!matches!(ws.sm.path(), TrackClass::Split(_)));
    let mut planes = det.planes.clone();
    planes[4].rot = nalgebra::Rotation3::from_euler_angles(0.1, 0.0, 0.0).into_inner();
    let tilted = Detector::new(planes, None);
    let r = fit_track(&tilted, &hits_of(&tilted, [0.4, -0.3, 0.03, -0.05]), 3.0, 1.0, &FitConfig::default(), &mut ws);
    assert_eq!(r.status, Status::Ok);
    assert!(!matches!(ws.sm.path(), TrackClass::Split(_)));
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
