//! Per-track time of the fit in Rust alone (no Python), on an N-plane pixel
//! telescope like `simulate.telescope`: for optimisation work with a profiler.
//! `cargo run --profile rtest --example fit_profile [N]`; NO_HCH=1 skips the
//! global-covariance pass, REPS=k sets the rounds (default 15, best of them). Also measures, taking turns with the fit, this core's
//! rate of independent double-precision multiplies and adds (SSE2, 2 lanes), and
//! prints the fit's rate from the hand count of its operations (benchmarks/README.md)
//! as a fraction of that limit.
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
    let mut peak: f64 = 0.0;
    let mut chi2 = 0.0;
    let reps: usize = std::env::var("REPS").ok().and_then(|s| s.parse().ok()).unwrap_or(15);
    for _ in 0..reps {
        peak = peak.max(peak_packed());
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
            for k in 0..ws.chain.rows.len() {
                chi2 += ws.residual(k, k / 2).1;
            }
            ws.compute_hch();
            chi2 += ws.hch[1];
        }
        best_g = best_g.min(t.elapsed().as_secs_f64());
    }
    let (tf, tg) = (best / nt as f64 * 1e6, best_g / nt as f64 * 1e6);
    let (ff, fg) = flops(n_planes);
    println!("{n_planes} planes: fit+residuals {tf:.3} us/track, + H C H^T {tg:.3} us/track  ({chi2:.3e})");
    // x86 executes a scalar multiply or add in the same port slot as a packed one
    let scalar = peak / 2.0;
    println!(
        "hand count {ff:.0} / {:.0} flops: {:.2} / {:.2} GFLOP/s; this core: {peak:.2} GFLOP/s 2-lane, {scalar:.2} scalar; \
         the fit takes {:.2}x / {:.2}x the scalar limit ({:.2}x / {:.2}x the 2-lane one)",
        ff + fg,
        ff / tf * 1e-3,
        (ff + fg) / tg * 1e-3,
        tf / (ff / scalar * 1e-3),
        tg / ((ff + fg) / scalar * 1e-3),
        tf / (ff / peak * 1e-3),
        tg / ((ff + fg) / peak * 1e-3),
    );
}

/// The hand count (benchmarks/README.md) of the split path for n pixel planes with
/// unit measurement rows and material on every plane: the fit with residuals and R_kk
/// of every row, and the H C H^T blocks of all row pairs on top.
fn flops(n: usize) -> (f64, f64) {
    let n = n as f64;
    let per_site = 27.0 + 6.0 + 10.0 + 12.0 + 52.0 + 36.0 + 96.0 + 42.0;
    let per_step = 22.0 + 24.0 + 88.0 + 16.0 + 30.0;
    let fit = per_site * n + per_step * (n - 1.0) + 140.0;
    let hch = 20.0 * n * (n - 1.0) + 39.0 * n;
    (fit, hch)
}

/// GFLOP/s of 12 independent chains a = a * m + c in SSE2's packed multiply and add
/// (no fused multiply-add, as in the fit's compiled code), best of 3.
fn peak_packed() -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        use std::hint::black_box;
        let n = black_box(4_000_000u64);
        let mut best: f64 = 0.0;
        for _ in 0..3 {
            let t = Instant::now();
            // SAFETY: SSE2 is part of the x86_64 baseline
            let s = unsafe {
                let m = _mm_set1_pd(black_box(0.9999999));
                let c = _mm_set1_pd(black_box(1e-7));
                let mut a = [_mm_setzero_pd(); 12];
                for (k, x) in a.iter_mut().enumerate() {
                    *x = _mm_set1_pd(1.0 + 0.1 * k as f64);
                }
                for _ in 0..n {
                    for x in a.iter_mut() {
                        *x = _mm_add_pd(_mm_mul_pd(*x, m), c);
                    }
                }
                let mut o = [0.0f64; 2];
                let mut s = 0.0;
                for x in a {
                    _mm_storeu_pd(o.as_mut_ptr(), x);
                    s += o[0] + o[1];
                }
                s
            };
            black_box(s);
            best = best.max(48.0 * n as f64 / t.elapsed().as_secs_f64() * 1e-9);
        }
        best
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        f64::NAN
    }
}
