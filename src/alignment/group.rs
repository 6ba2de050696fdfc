//! Which tracks of a group enter the alignment, and whether as a vertex: the one
//! selection that the accumulation and the Millepede-II export share.

use super::VertexOptions;
use crate::fit::{fit_track, FitConfig, Status, Tracks, Workspace};
use crate::geometry::Detector;
use crate::vertex::{fit_group, TrackRef, VertexFit};

/// What became of a track in the accumulation: the fit's status, or one of the
/// alignment's own outcomes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(i32)]
pub enum TrackOutcome {
    Ok = 0,
    TooFewMeasurements = 1,
    NotConverged = 2,
    Numerical = 3,
    SeedFailed = 4,
    ParallelPlane = 5,
    /// chi2/ndf above the cut
    Outlier = 6,
    /// no alignment derivative (the track parallel to a plane)
    NoDerivative = 7,
}

impl TrackOutcome {
    /// The names, by code (exported to Python as `_core.TRACK_OUTCOMES`).
    pub const NAMES: [&'static str; 8] = ["ok", "too few measurements", "not converged", "numerical failure", "seed failed", "track parallel to a plane", "outlier", "no derivative"];

    pub fn of_fit(s: Status) -> TrackOutcome {
        match s {
            Status::Ok => TrackOutcome::Ok,
            Status::TooFewMeasurements => TrackOutcome::TooFewMeasurements,
            Status::NotConverged => TrackOutcome::NotConverged,
            Status::Numerical => TrackOutcome::Numerical,
            Status::SeedFailed => TrackOutcome::SeedFailed,
            Status::ParallelPlane => TrackOutcome::ParallelPlane,
        }
    }
}

/// What became of a vertex candidate (a group of two or more tracks).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(i32)]
pub enum VertexOutcome {
    #[default]
    Used = 0,
    FitFailed = 1,
    AboveCut = 2,
    TooFewTracks = 3,
}

impl VertexOutcome {
    /// The names, by code (exported to Python as `_core.VERTEX_OUTCOMES`).
    pub const NAMES: [&'static str; 4] = ["used", "vertex fit failed", "vertex chi2/ndf above the cut", "fewer than two good tracks"];
}

/// Per-track outcome: (outcome, chi2, ndf).
pub type TrackInfo = (TrackOutcome, f64, i32);

/// Per-vertex outcome: outcome, chi2, ndf, tracks in the fit, position.
pub type VertexInfo = (VertexOutcome, f64, i32, i32, [f64; 3]);

/// Fit tracks t0..t1 of `tracks` into `wss[0..t1 - t0]` and cut them: per track its
/// outcome into `info` (outliers: chi2/ndf above `max_chi2_ndf`). Returns the
/// positions (within the group) of the tracks that pass.
#[allow(clippy::too_many_arguments)]
pub fn fit_and_cut<const D: usize>(det: &Detector, tracks: &Tracks, t0: usize, t1: usize, cfg: &FitConfig, max_chi2_ndf: f64, wss: &mut Vec<Workspace<D>>, info: &mut Vec<TrackInfo>) -> Vec<usize> {
    while wss.len() < t1 - t0 {
        wss.push(Workspace::<D>::default());
    }
    let mut good = Vec::with_capacity(t1 - t0);
    for (j, t) in (t0..t1).enumerate() {
        let r = fit_track::<D>(det, tracks.hits_of(t), tracks.p[t], tracks.q[t], cfg, &mut wss[j]);
        let mut outcome = TrackOutcome::of_fit(r.status);
        if r.status == Status::Ok {
            if r.ndf > 0 && r.chi2 / r.ndf as f64 > max_chi2_ndf {
                outcome = TrackOutcome::Outlier;
            } else {
                good.push(j);
            }
        }
        info.push((outcome, r.chi2, r.ndf));
    }
    good
}

/// The vertex of a group's good tracks (`fit_and_cut`).
pub enum VertexChoice<const D: usize> {
    /// fitted and within the cut: the good tracks now sit at the front of `wss`, in
    /// `good` order
    Accepted(VertexFit<D>, Vec<TrackRef<D>>),
    /// not a vertex: its tracks go alone (`wss` unchanged unless the fit ran)
    Rejected(VertexInfo),
}

/// Fit the common vertex of the good tracks `good` (positions in `wss`; `p_group`:
/// the group's momenta) and apply the vertex cut.
pub fn choose_vertex<const D: usize>(det: &Detector, wss: &mut [Workspace<D>], good: &[usize], p_group: &[f64], cfg: &FitConfig, vo: &VertexOptions) -> VertexChoice<D> {
    let n = good.len();
    if n < 2 {
        return VertexChoice::Rejected((VertexOutcome::TooFewTracks, f64::NAN, 0, n as i32, [f64::NAN; 3]));
    }
    for (k, &j) in good.iter().enumerate() {
        wss.swap(k, j);
    }
    let pg: Vec<f64> = good.iter().map(|&j| p_group[j]).collect();
    let Some((vf, refs)) = fit_group(det, &wss[..n], &pg, cfg, &vo.fit) else {
        return VertexChoice::Rejected((VertexOutcome::FitFailed, f64::NAN, 0, n as i32, [f64::NAN; 3]));
    };
    if vf.ndf > 0 && vf.chi2 / vf.ndf as f64 > vo.max_chi2_ndf {
        return VertexChoice::Rejected((VertexOutcome::AboveCut, vf.chi2, vf.ndf, n as i32, vertex_position(&vf)));
    }
    VertexChoice::Accepted(vf, refs)
}

pub fn vertex_position<const D: usize>(vf: &VertexFit<D>) -> [f64; 3] {
    [vf.theta[0], vf.theta[1], vf.theta[2]]
}
