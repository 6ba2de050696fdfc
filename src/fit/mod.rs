//! The track fit on a detector: seed, sites (hits and material), iterated
//! Kalman fit around a reference trajectory, residuals and their covariance.
//!
//! Sites are ordered along z. The state at a site is on the lower-z side of the
//! plane's material: the kink of plane s enters the transport s -> s+1, so
//! Q_s = F_s G Q_theta G^T F_s^T with G the slope columns. Each iteration
//! linearises transport and measurement around the previous smoothed states
//! (Gauss-Newton on the full chi2 of hits and kinks) and moves every site to
//! the z where the reference crosses its plane.

//!
//! Files: `seed.rs` (seed line and prior), `sites.rs` (sites, the track's shape,
//! the reference's move), `linearise.rs` (rows and transports of one pass),
//! `tracks.rs` (a checked batch of tracks).

mod linearise;
mod seed;
mod sites;
pub mod tracks;

pub(crate) use linearise::momentum_of;
pub use seed::seed_sigma;
pub use tracks::Tracks;

use crate::geometry::Detector;
use crate::kalman::{smooth, Chain, Matd, Smoothed, Vecd};
use crate::propagation::propagate_state;
use sites::Shape;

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
    /// the most hits a track may have: the fit's memory grows as the square of a
    /// track's measurements (`Tracks::check`)
    pub max_hits_per_track: usize,
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig { mass: 0.13957, default_p: 10.0, max_iter: 10, tol_chi2: 1e-3, seed_sigma: [f64::NAN; 3], material: true, max_hits_per_track: 1000 }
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
    /// per plane: the number of the last track that crossed it (`stamp`)
    plane_stamp: Vec<u32>,
    stamp: u32,
    /// buffers of the moving-scatterer gradient (`scatterers`)
    pub ms: crate::scatterers::Scratch<D>,
    /// per site but the last: the kink covariance Q_t of the pass (zero: no material)
    kink_q: Vec<[[f64; 2]; 2]>,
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
            plane_stamp: Vec::new(),
            stamp: 0,
            ms: Default::default(),
            kink_q: Vec::new(),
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
    let shape = Shape::of_hits::<D>(det, hits);
    let seed = if shape.iso { seed::seed_iso(det, hits, zref) } else { seed::seed_line(det, hits, zref, shape.linear_hits) };
    let Some(mut line) = seed else {
        return fail(Status::SeedFailed);
    };
    let qop0 = if D == 5 && q != 0.0 && p.is_finite() && p > 0.0 { q / p } else { 0.0 };
    // in a field with a known q/p: the reference follows the bending from the start
    let mut curved = D == 5 && qop0 != 0.0 && det.field.is_some();
    let mut seed_var = None;
    if curved {
        // where the curved seed cannot be had, the straight one starts the passes
        match seed::curved_line(det, hits, zref, qop0, line) {
            Some((l, v)) => (line, seed_var) = (l, v),
            None => curved = false,
        }
    }
    if let Err(status) = sites::build(det, hits, cfg.material, &line, zref, shape.iso, ws) {
        return fail(status);
    }
    let shape = shape.with_sites(det, &ws.sites, &line);
    ws.xref.clear();
    if curved {
        // the seed's trajectory through the field, site by site
        let (mut x, mut z) = (sites::seed_state::<D>(&line, zref, qop0, zref), zref);
        for s in &ws.sites {
            x = propagate_state(&x, z, s.z, det.field.as_ref());
            z = s.z;
            ws.xref.push(x);
        }
    } else {
        ws.xref.extend(ws.sites.iter().map(|s| sites::seed_state::<D>(&line, zref, qop0, s.z)));
    }
    let (converged, niter) = match iterate(det, hits, p, cfg, &shape, seed_var, ws) {
        Ok(it) => it,
        Err(status) => return fail(status),
    };
    if ws.sm.remove_prior(&ws.chain).is_none() {
        return fail(Status::Numerical);
    }
    let ndf = ws.chain.rows.len() as i32 - D as i32;
    TrackResult { status: if converged { Status::Ok } else { Status::NotConverged }, chi2: ws.sm.chi2, ndf, niter }
}

/// Gauss-Newton on the chi2 of hits and kinks: linearise around the reference,
/// smooth, move the reference, until one more pass could not move the chi2 by the
/// tolerance (`linearise::next_change`; one pass for a linear track). Returns
/// (converged, iterations).
fn iterate<const D: usize>(det: &Detector, hits: &[Hit], p: f64, cfg: &FitConfig, shape: &Shape, seed_var: Option<[f64; 5]>, ws: &mut Workspace<D>) -> Result<(bool, u32), Status> {
    let mut c0 = seed::prior_covariance::<D>(cfg, det.field.is_some());
    if let (Some(v), true) = (seed_var, D == 5) {
        // q/p's prior 100 of the curved seed's errors wide, as the later passes' (the
        // position and slope stay wide: a prior centred on the reference damps the step
        // from a seed still far from the hits)
        let mut c = c0;
        c[(4, 4)] = v[4];
        c0[(4, 4)] = seed::narrowed_prior(&c0, &c)[(4, 4)];
    }
    let max_iter = cfg.max_iter.max(1);
    let mut prev_chi2 = f64::INFINITY;
    for it in 0..max_iter {
        if it == 1 {
            c0 = seed::narrowed_prior(&c0, &ws.sm.c[0]);
        }
        linearise::build_chain(det, hits, p, cfg, shape, &c0, ws)?;
        smooth(&ws.chain, &mut ws.sm).map_err(|_| Status::Numerical)?;
        let chi2 = ws.sm.chi2;
        if !chi2.is_finite() {
            return Err(Status::Numerical);
        }
        // converged when the next pass could not move the chi2 by the tolerance: known
        // without making it from the exact model at this solution (`next_change`)
        if shape.linear || (it > 0 && (chi2 - prev_chi2).abs() < cfg.tol_chi2) || linearise::next_change(det, hits, p, cfg, ws) < cfg.tol_chi2 {
            return Ok((true, it as u32 + 1));
        }
        prev_chi2 = chi2;
        if it + 1 == max_iter {
            break;
        }
        sites::move_reference(det, ws)?;
    }
    Ok((false, max_iter as u32))
}

impl<const D: usize> Workspace<D> {
    /// Residual r = m - h(x^n) and R_kk = V - H C^n H^T of one chain row.
    pub fn residual(&self, row: usize, site: usize) -> (f64, f64) {
        let r = &self.chain.rows[row];
        let res = r.m - r.dot(&self.sm.x[site]);
        (res, r.v - self.sm.row_hch(&self.chain, row, site))
    }

    /// Covariance of the smoothed state at site s, the seed prior removed.
    pub fn state_covariance(&self, s: usize) -> Matd<D> {
        self.sm.state_covariance(&self.chain, s)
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

    /// H C H^T over all rows from the global covariance, the seed prior removed
    /// (into self.hch).
    pub fn compute_hch(&mut self) {
        self.sm.hch(&self.chain, &mut self.hch, &mut self.hch_buf);
    }
}

#[cfg(test)]
mod tests;
