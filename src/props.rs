//! Property tests of the core's entry points (those the bindings call): whatever
//! the numbers, finite or not, in the detector, the hits, the spec and the options,
//! every entry returns a result or an error, never a panic. `make test` runs the
//! default number of cases; `make fuzz` many more (PROPTEST_CASES).

use crate::alignment::{accumulate_many, AlignSpec, VertexOptions, NDOF};
use crate::batch;
use crate::fit::{FitConfig, Tracks};
use crate::geometry::{Bounds, Detector, MeasKind, Plane};
use crate::scatterers::Gradient;
use crate::vertex::{BeamSpot, MassHypothesis, VertexConfig};
use nalgebra::{Matrix3, Rotation3, Vector3};
use proptest::prelude::*;

/// Any f64 a hostile file could hold: ordinary values, zero, tiny and huge ones,
/// NaN and the infinities.
fn hostile() -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => -100.0..100.0f64,
        1 => Just(0.0),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(1e-300),
        1 => Just(-1e300),
        1 => any::<f64>(),
    ]
}

/// Mostly sensible values (so that fits get far enough to reach the later code),
/// sometimes hostile ones.
fn mostly(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
    prop_oneof![8 => lo..hi, 1 => hostile()]
}

fn plane() -> impl Strategy<Value = Plane> {
    (
        (mostly(-1.0, 1.0), mostly(-1.0, 1.0), mostly(-500.0, 500.0)),
        (prop_oneof![Just(0.0), mostly(-0.3, 0.3)], prop_oneof![Just(0.0), mostly(-0.3, 0.3)], mostly(-3.2, 3.2)),
        prop_oneof![3 => Just(0i32), 2 => -1i32..4],
        (mostly(1e-4, 0.1), mostly(1e-4, 0.1)),
        mostly(0.0, 0.05),
        (0u8..3, mostly(-50.0, 50.0), mostly(-50.0, 50.0)),
    )
        .prop_map(|((x, y, z), (a, b, c), kind, (s0, s1), x0, (bk, b0, b1))| {
            let rot: Matrix3<f64> = Rotation3::from_euler_angles(a, b, c).into_inner();
            let bounds = match bk {
                0 => Bounds::None,
                1 => Bounds::Box { u: [b0.min(b1), b0.max(b1)], v: [b0, b1] },
                _ => Bounds::Polar { r: [b0.abs().min(b1.abs()), b0.abs().max(b1.abs())], phi: [b0, b1] },
            };
            Plane { origin: Vector3::new(x, y, z), rot, kind: MeasKind::from_code(kind).flatten(), sigma: [s0, s1], x_over_x0: x0, bounds }
        })
}

fn detector() -> impl Strategy<Value = Detector> {
    (prop::collection::vec(plane(), 1..13), prop::option::of((mostly(-2.0, 2.0), mostly(-2.0, 2.0), mostly(-2.0, 2.0))))
        .prop_map(|(planes, field)| Detector::new(planes, field.map(|(a, b, c)| Vector3::new(a, b, c))))
}

/// The columns of a batch (plane, m, sigma, offsets, p, q), hits on measuring planes
/// (other plane indices are refused before any fit: `hits_off_the_measuring_planes_are_refused`).
type Columns = (Vec<i64>, Vec<f64>, Vec<f64>, Vec<i64>, Vec<f64>, Vec<f64>);

/// One track: a line (x, y, tx, ty at z = 0) measured on the planes it crosses, with
/// Gaussian-like noise, momentum and charge; then some values replaced by hostile ones
/// (`spoil`: which value of which hit). Mostly fittable, so the later code runs too.
type Line = ((f64, f64, f64, f64), f64, f64, Vec<(usize, usize, f64)>, Vec<f64>);

fn line() -> impl Strategy<Value = Line> {
    (
        (mostly(-5.0, 5.0), mostly(-5.0, 5.0), mostly(-0.2, 0.2), mostly(-0.2, 0.2)),
        mostly(0.5, 50.0),
        prop_oneof![Just(0.0), Just(1.0), Just(-1.0), hostile()],
        prop::collection::vec((0usize..12, 0usize..4, hostile()), 0..3),
        prop::collection::vec(-1.0..1.0f64, 24),
    )
}

fn columns_of(det: &Detector, lines: &[Line]) -> Columns {
    use crate::geometry::{cross, measure};
    let mut c: Columns = (Vec::new(), Vec::new(), Vec::new(), vec![0], Vec::new(), Vec::new());
    for ((x, y, tx, ty), p, q, spoil, noise) in lines {
        let first = c.0.len();
        for (i, pl) in det.planes.iter().enumerate() {
            let (Some(kind), Some(cr)) = (pl.kind, cross(pl, *x, *y, 0.0, *tx, *ty)) else { continue };
            let (mut h, mut dh) = ([0.0; 2], [[0.0; 4]; 2]);
            measure(kind, &cr, &mut h, &mut dh);
            let k = c.0.len() - first;
            c.0.push(i as i64);
            c.1.extend([h[0] + pl.sigma[0] * noise[(2 * k) % 24], h[1] + pl.sigma[1] * noise[(2 * k + 1) % 24]]);
            c.2.extend(pl.sigma);
        }
        let nh = c.0.len() - first;
        for &(hit, what, v) in spoil {
            if nh > 0 {
                let h = first + hit % nh;
                match what {
                    0 => c.1[2 * h] = v,
                    1 => c.1[2 * h + 1] = v,
                    2 => c.2[2 * h] = v,
                    _ => c.2[2 * h + 1] = v,
                }
            }
        }
        c.3.push(c.0.len() as i64);
        c.4.push(*p);
        c.5.push(*q);
    }
    c
}

/// An alignment spec for n planes: each plane in one of up to three alignables (or
/// none), frames and free dofs arbitrary.
fn spec(n_planes: usize) -> impl Strategy<Value = AlignSpec> {
    (
        prop::collection::vec(-1i32..3, n_planes),
        prop::collection::vec((mostly(-1.0, 1.0), mostly(-1.0, 1.0), mostly(-300.0, 300.0), mostly(-0.2, 0.2)), 3),
        prop::collection::vec(prop::bool::ANY, 3 * NDOF),
        0usize..3,
    )
        .prop_map(|(plane_alignable, frames, free, g)| {
            let mut par_index = vec![[-1i32; NDOF]; 3];
            let mut n_par = 0;
            for (a, pi) in par_index.iter_mut().enumerate() {
                for (k, p) in pi.iter_mut().enumerate() {
                    if free[a * NDOF + k] {
                        *p = n_par;
                        n_par += 1;
                    }
                }
            }
            AlignSpec {
                plane_alignable,
                frame_origin: frames.iter().map(|f| Vector3::new(f.0, f.1, f.2)).collect(),
                frame_axes: frames.iter().map(|f| Rotation3::from_euler_angles(f.3, 0.0, f.3).into_inner()).collect(),
                par_index,
                n_par: n_par as usize,
                gradient: [Gradient::Fixed, Gradient::Profile, Gradient::Marginal][g],
                tracks_from: Default::default(),
            }
        })
}

fn case() -> impl Strategy<Value = (Detector, Columns, AlignSpec, FitConfig, VertexOptions)> {
    let lines = prop::collection::vec(line(), 0..6);
    let cfg = (mostly(0.0, 1.0), mostly(0.5, 50.0), prop_oneof![4 => Just(10usize), 1 => 0usize..6], mostly(1e-6, 1.0), prop::bool::ANY);
    let vtx = (mostly(1.0, 100.0), prop::option::of((mostly(-1.0, 1.0), mostly(0.001, 0.1))), prop::option::of(mostly(0.1, 10.0)));
    (detector(), cfg, vtx, lines).prop_flat_map(|(det, (mass, p, iters, tol, material), (vcut, bs, mm), lines)| {
        let n = det.planes.len();
        let cfg = FitConfig { mass, default_p: p, max_iter: iters, tol_chi2: tol, material, ..FitConfig::default() };
        let vo = VertexOptions {
            fit: VertexConfig {
                beamspot: bs.map(|(xy, s)| BeamSpot { xy: [xy, -xy], sigma: [s, s] }),
                mass: mm.map(|m| MassHypothesis { mother: m, daughters: vec![0.106; 2] }),
                ..VertexConfig::default()
            },
            max_chi2_ndf: vcut,
        };
        let cols = columns_of(&det, &lines);
        (Just(det), Just(cols), spec(n), Just(cfg), Just(vo))
    })
}

/// Every entry on one case: results or errors, the test fails on a panic.
fn run_entries<const D: usize>(det: &Detector, tr: &Tracks, spec: &AlignSpec, cfg: &FitConfig, vo: &VertexOptions) {
    let _ = batch::fit_all::<D>(det, tr, cfg, true);
    let nt = tr.len();
    let singles: Vec<usize> = (0..=nt).collect();
    let pairs: Vec<usize> = if nt >= 2 { vec![0, 2, nt].into_iter().filter(|&g| g <= nt).collect::<std::collections::BTreeSet<_>>().into_iter().collect() } else { singles.clone() };
    for (groups, vtx) in [(&singles, None), (&pairs, Some(vo))] {
        for sparse in [false, true] {
            let _ = accumulate_many::<D>(det, tr, groups, cfg, spec, 25.0, false, vtx, sparse);
        }
    }
    for t in 0..nt {
        let _ = batch::track_model::<D>(det, tr, t, cfg, spec);
        let _ = batch::track_covariance::<D>(det, tr, t, cfg);
    }
    if nt >= 2 {
        let _ = batch::vertex_model::<D>(det, tr, 0, nt, cfg, vo, spec, 25.0);
        let bs = Some(([0.1, -0.2], [[20.0, 0.0], [1.0, 20.0]]));
        if let Ok(r) = batch::vertex_record::<D>(det, tr, 0, nt, cfg, vo, spec, 25.0, bs).record {
            let _ = r.rows.encoded(false, &r.label);
            let _ = r.local_correction();
        }
        let _ = batch::vertex_records::<D>(det, tr, &pairs, cfg, vo, spec, 25.0, bs, false, 1);
        let _ = batch::vertex_solution::<D>(det, tr, cfg, &vo.fit);
    }
}

proptest! {
    // 2000 cases in `make test` (a few seconds), PROPTEST_CASES in `make fuzz`
    #![proptest_config(ProptestConfig {
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(2000),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn no_entry_panics_on_hostile_numbers((det, c, spec, cfg, vo) in case()) {
        let tr = Tracks::new(&c.0, &c.1, &c.2, &c.3, &c.4, &c.5).expect("consistent columns");
        tr.check(&det, cfg.max_hits_per_track).expect("hits on measuring planes");
        if det.field.is_some() {
            run_entries::<5>(&det, &tr, &spec, &cfg, &vo);
        } else {
            run_entries::<4>(&det, &tr, &spec, &cfg, &vo);
        }
    }

    #[test]
    fn hits_off_the_measuring_planes_are_refused(det in detector(), pl in -3i64..12) {
        let tr = Tracks::new(&[pl], &[0.0, 0.0], &[0.01, 0.01], &[0, 1], &[1.0], &[0.0]);
        let measuring = pl >= 0 && (pl as usize) < det.planes.len() && det.planes[pl as usize].kind.is_some();
        match tr {
            Ok(tr) => prop_assert_eq!(tr.check(&det, 1000).is_ok(), measuring),
            Err(e) => prop_assert!(pl < 0 && e.contains("negative")),
        }
    }

    #[test]
    fn batches_reject_inconsistent_columns(n in 0usize..5, extra in 0usize..3, off_end in -2i64..3) {
        // offsets that do not end at the number of hits, p and q of the wrong length
        let plane = vec![0i64; n];
        let m = vec![0.0; 2 * n + extra];
        let r = Tracks::new(&plane, &m, &m, &[0, n as i64 + off_end], &[1.0], &[1.0]);
        prop_assert_eq!(r.is_ok(), extra == 0 && off_end == 0);
    }
}

#[test]
fn a_track_over_the_hit_limit_is_refused_before_the_fit() {
    let planes = (0..3).map(|i| Plane { origin: Vector3::new(0.0, 0.0, 10.0 * i as f64), rot: Matrix3::identity(), kind: Some(MeasKind::Pixel), sigma: [0.01; 2], x_over_x0: 0.0, bounds: Bounds::None }).collect();
    let det = Detector::new(planes, None);
    let n = 5000;
    let plane: Vec<i64> = (0..n).map(|i| (i % 3) as i64).collect();
    let tr = Tracks::new(&plane, &vec![0.0; 2 * n], &vec![0.01; 2 * n], &[0, n as i64], &[1.0], &[0.0]).unwrap();
    let err = tr.check(&det, 1000).unwrap_err();
    assert!(err.contains("track 0 has 5000 hits") && err.contains("max_hits_per_track = 1000"), "{err}");
    assert!(tr.check(&det, 5000).is_ok());
}
