//! Closed-form alignment: derivatives of the residuals with respect to the
//! alignment parameters and their accumulation over tracks into the normal
//! equations (theory.md section 4):
//!
//!   b = sum D^T V^-1 r,   M = sum D^T V^-1 R V^-1 D,   R = V - H C H^T,
//!
//! where C is the global covariance of the track (so M contains the cross
//! terms between the planes of a track). The Newton step is M delta = -b.

//!
//! Files: `derivative.rs` (the rigid-body derivative of a measurement and of its
//! crossing), `normal.rs` (dense and block-sparse b, M), `track.rs` (one track),
//! `vertex.rs` (the tracks of a vertex), `group.rs` (which tracks enter, and as a
//! vertex or alone), `many.rs` (the parallel driver).

pub mod derivative;
pub mod group;
mod many;
mod normal;
mod track;
pub(crate) mod vertex;

pub use derivative::{derivative, NDOF};
pub use group::{TrackInfo, TrackOutcome, VertexInfo, VertexOutcome};
pub use many::accumulate_many;
pub use normal::{Accum, BlockLayout, FastHash, FastHasher, SparseM};
pub use track::{accumulate_track, accumulate_track_with, RowDerivs};
#[cfg(test)]
pub(crate) use vertex::accumulate_vertex;

use nalgebra::{Matrix3, Vector3};

/// What may move: per plane its alignable, per alignable its frame and the
/// index of each of its six dofs among the free parameters (-1: not free).
#[derive(Clone, Debug)]
pub struct AlignSpec {
    pub plane_alignable: Vec<i32>,
    pub frame_origin: Vec<Vector3<f64>>,
    pub frame_axes: Vec<Matrix3<f64>>,
    pub par_index: Vec<[i32; NDOF]>,
    pub n_par: usize,
    /// the gradient's treatment of the scattering (theory section 8)
    pub gradient: crate::scatterers::Gradient,
    /// where the tracks without a vertex begin (the marginal correction's reference end)
    pub tracks_from: crate::scatterers::TracksFrom,
}

impl AlignSpec {
    /// The alignment derivative of the coordinates measured at a site of plane `plane`
    /// (at z) for the track state x: Some(None) where the plane belongs to no alignable,
    /// Some(Some((alignable, d coordinate / d dof))), None where it cannot be formed (the
    /// track parallel to the plane, or a plane that measures nothing).
    #[inline]
    pub fn site_derivative<const D: usize>(&self, det: &crate::geometry::Detector, plane: usize, z: f64, x: &crate::kalman::Vecd<D>) -> Option<Option<(usize, [[f64; NDOF]; 2])>> {
        let al = self.plane_alignable[plane];
        if al < 0 {
            return Some(None);
        }
        let (al, pl) = (al as usize, &det.planes[plane]);
        let mut dd = [[0.0; NDOF]; 2];
        derivative(pl, pl.kind?, [x[0], x[1], x[2], x[3]], z, &self.frame_origin[al], &self.frame_axes[al], &mut dd)?;
        Some(Some((al, dd)))
    }
}

/// The accumulation's sums, per-track and per-vertex outcomes.
pub type AccumOut = (Accum, Vec<TrackInfo>, Vec<VertexInfo>);

/// Vertex options of the accumulation.
#[derive(Clone, Debug)]
pub struct VertexOptions {
    pub fit: crate::vertex::VertexConfig,
    pub max_chi2_ndf: f64,
}

#[cfg(test)]
mod tests;
