//! Per-track time of the fit in Rust alone (no Python), on an N-plane pixel
//! telescope like `simulate.telescope`: for optimisation work with a profiler.
//! `cargo run --profile rtest --example fit_profile [N]`; NO_HCH=1 skips the
//! global-covariance pass.
use kfalign::fit::{fit_track, FitConfig, Hit, Workspace};
use kfalign::geometry::{Bounds, Detector, MeasKind, Plane};
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use std::time::Instant;

fn main() {
    let n_planes: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(12);
    let planes: Vec<Plane> = (0..n_planes)
        .map(|i| {
            Plane::new(
                Vector3::new(0.0, 0.0, 20.0 * i as f64),
                Matrix3::identity(),
                Some(MeasKind::Pixel),
                [0.004, 0.004],
                0.0032,
                Bounds::None,
            )
        })
        .collect();
    let det = Detector::new(planes, None);
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let nt = 20000;
    let mut tracks = Vec::new();
    for _ in 0..nt {
        let (mut x, mut y) = (rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0));
        let (mut tx, mut ty) = (rng.random_range(-0.01..0.01), rng.random_range(-0.01..0.01));
        let mut hits = Vec::new();
        for i in 0..n_planes {
            let g: f64 = rng.sample(StandardNormal);
            let g2: f64 = rng.sample(StandardNormal);
            hits.push(Hit {
                plane: i,
                m: [x + 0.004 * g, y + 0.004 * g2],
                sigma: [0.004, 0.004],
            });
            let k1: f64 = rng.sample(StandardNormal);
            let k2: f64 = rng.sample(StandardNormal);
            tx += 1e-4 * k1;
            ty += 1e-4 * k2;
            x += 20.0 * tx;
            y += 20.0 * ty;
        }
        tracks.push(hits);
    }
    let cfg = FitConfig::default();
    let mut ws = Workspace::<4>::default();
    let mut best = f64::INFINITY;
    let mut best_g = f64::INFINITY;
    let mut chi2 = 0.0;
    for _ in 0..7 {
        let t = Instant::now();
        for h in &tracks {
            let r = fit_track(&det, h, 5.0, 1.0, &cfg, &mut ws);
            chi2 += r.chi2;
            // residual and R_kk of every row, as the fit returns them (two rows per site here)
            for k in 0..ws.chain.rows.len() {
                chi2 += ws.residual(k, k / 2).1;
            }
        }
        best = best.min(t.elapsed().as_secs_f64());
        if std::env::var("NO_HCH").is_ok() {
            continue;
        }
        let t = Instant::now();
        for h in &tracks {
            let r = fit_track(&det, h, 5.0, 1.0, &cfg, &mut ws);
            chi2 += r.chi2;
            ws.compute_hch();
            chi2 += ws.hch[1];
        }
        best_g = best_g.min(t.elapsed().as_secs_f64());
    }
    println!(
        "{n_planes} planes: fit+residuals {:.3} us/track, fit+hch {:.3} us/track  ({chi2:.3e})",
        best / nt as f64 * 1e6,
        best_g / nt as f64 * 1e6
    );
}
