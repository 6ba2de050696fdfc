//! Kalman filter, RTS smoother and the global covariance matrix of the
//! smoothed states (Hulsbergen, NIM A 600 (2009) 471, theory.md sections 2-3).
//!
//! The model (`model.rs`) is affine: x_{s+1} = F_s x_s + b_s + w_s,
//! cov(w_s) = Q_s (may be singular), and each site carries zero or more scalar
//! measurement rows m = h . x + e, var(e) = v (a correlated k-dim measurement is
//! whitened into rows by the caller). The prior x0, C0 acts on site 0.
//!
//! Call sequence, per track:
//! 1. the builder fills a `Chain` and says once which `TrackClass` it is;
//! 2. `smooth` runs the filter and smoother of the path for that class (the one
//!    place the choice is made);
//! 3. `Smoothed::remove_prior` takes the seed prior out (Woodbury);
//! 4. `Smoothed::row_hch`, `hch`, `state_covariance`, `cross_covariance` give the
//!    covariances without the prior, whatever path ran.
//!
//! The paths (theory.md section 9), each exact to rounding against the others:
//! - `general.rs`: any F, Q, rows;
//! - `straight.rs`: straight-line transports with kinks (sparse F, rank-2 gains);
//! - `split.rs`: straight chains that fall apart into two 2-state projections.

mod general;
mod linalg;
mod model;
mod split;
mod straight;

pub use general::General;
pub use linalg::{mat_mul, mat_vec, spd_solve};
pub use model::{Chain, Matd, Row, Vecd};
pub use split::{split_basis, Split};
pub use straight::{straight_q, Straight};

#[derive(Clone, Debug, PartialEq)]
pub enum KalmanError {
    /// a predicted or filtered covariance lost positive definiteness at this site
    NotPositiveDefinite(usize),
    /// the model has no sites
    Empty,
}

/// What a track's model allows, decided once per track by its builder.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum TrackClass {
    /// no promise: the chain's form decides (straight transports take the straight
    /// path, others the general one)
    #[default]
    General,
    /// every transport a straight line with the kink at its start
    Straight,
    /// straight, and falling apart into projections along e0 = (c, s), e1 = (-s, c)
    /// (`split_basis` says when)
    Split((f64, f64)),
}

/// The seed prior's removal (`Smoothed::remove_prior`): per row g_a = C_{0,s} h_a,
/// and K = (C0 - C_00^n)^-1.
#[derive(Clone, Debug)]
pub struct Prior<const D: usize> {
    pub removed: bool,
    pub g: Vec<Vecd<D>>,
    pub k: Matd<D>,
}

impl<const D: usize> Default for Prior<D> {
    fn default() -> Self {
        Prior { removed: false, g: Vec::new(), k: Matd::<D>::zeros() }
    }
}

/// Filter and smoother results; buffers are reused between tracks.
#[derive(Clone, Debug, Default)]
pub struct Smoothed<const D: usize> {
    // The filter's intermediate results (predicted and filtered) of the D-dimensional
    // paths; the split path keeps its own, per projection, in `lanes`.
    x_pred: Vec<Vecd<D>>,
    c_pred: Vec<Matd<D>>,
    x_filt: Vec<Vecd<D>>,
    c_filt: Vec<Matd<D>>,
    lanes: split::Lanes,
    /// the path that produced these results
    path: TrackClass,
    pub x: Vec<Vecd<D>>,
    pub c: Vec<Matd<D>>,
    /// smoother gains A_s = C_s F_s^T (C_{s+1}^s)^-1
    pub a: Vec<Matd<D>>,
    pub chi2: f64,
    pub n_rows: usize,
    pub prior: Prior<D>,
}

/// One way of smoothing a chain. The covariance methods have the D-dimensional
/// forms as defaults (`general.rs`); a path with its own representation overrides
/// them.
pub trait Smoother<const D: usize>: Sync {
    /// The filter and the RTS smoother; records the path taken in `out`.
    fn smooth(&self, ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError>;
    /// Remove the seed prior from states, chi2 and covariances; None if C0 - C_00 is
    /// not positive definite.
    fn remove_prior(&self, ch: &Chain<D>, sm: &mut Smoothed<D>) -> Option<()> {
        general::remove_prior(ch, sm)
    }
    /// h C_s h^T of chain row `row` at site `site` (the prior removed if it was).
    fn row_hch(&self, ch: &Chain<D>, sm: &Smoothed<D>, row: usize, site: usize) -> f64 {
        general::row_hch(ch, sm, row, site)
    }
    /// H C H^T over all rows (row-major), the prior removed if it was.
    fn hch(&self, ch: &Chain<D>, sm: &Smoothed<D>, out: &mut Vec<f64>, buf: &mut Vec<Vecd<D>>) {
        general::hch_with_prior(ch, sm, out, buf)
    }
    /// The covariance of the state at site s (the prior removed if it was).
    fn state_covariance(&self, sm: &Smoothed<D>, s: usize) -> Matd<D> {
        general::state_covariance(sm, s)
    }
}

/// Run the filter and the smoother of the chain's path: the one place the choice is
/// made. The class is the builder's promise; the chain's form is checked once (a chain
/// of straight transports takes at least the straight path, one with general
/// transports the general path whatever it was promised).
pub fn smooth<const D: usize>(ch: &Chain<D>, out: &mut Smoothed<D>) -> Result<(), KalmanError> {
    match (ch.class, ch.is_straight()) {
        (TrackClass::Split(axes), true) if D == 4 => split::run(ch, out, axes),
        (_, true) => straight::run(ch, out),
        _ => General.smooth(ch, out),
    }
}

impl<const D: usize> Smoothed<D> {
    /// Size the buffers for n sites and reset the sums (every path starts here).
    fn start(&mut self, n: usize, n_rows: usize) {
        let resize = |v: &mut Vec<Vecd<D>>| v.resize(n, Vecd::<D>::zeros());
        let resizem = |v: &mut Vec<Matd<D>>| v.resize(n, Matd::<D>::zeros());
        resize(&mut self.x_pred);
        resize(&mut self.x_filt);
        resize(&mut self.x);
        resizem(&mut self.c_pred);
        resizem(&mut self.c_filt);
        resizem(&mut self.c);
        self.a.resize(n.saturating_sub(1), Matd::<D>::zeros());
        self.chi2 = 0.0;
        self.n_rows = n_rows;
        self.path = TrackClass::General;
        self.prior.removed = false;
    }

    /// The path that produced these results.
    pub fn path(&self) -> TrackClass {
        self.path
    }

    /// The smoother that produced these results (no check of the chain: it had the form
    /// its path needs when it ran).
    fn smoother(&self, _ch: &Chain<D>) -> &'static dyn Smoother<D> {
        match self.path {
            TrackClass::Split(_) => &Split,
            TrackClass::Straight => &Straight,
            TrackClass::General => &General,
        }
    }

    /// The seed prior (x0, C0) at site 0 only starts the filter: its information is
    /// removed exactly (Woodbury, a rank-D downdate of the global information
    /// matrix): C'_ij = C_ij + C_i0 K C_0j and x'_i = x_i + C_i0 K (x_0 - x0),
    /// K = (C0 - C_00)^-1. So states, covariances, R and the alignment derivatives
    /// are those of the hits and kinks alone (the seed's parameters count out of
    /// the ndf, and global detector moves are exact zero modes).
    pub fn remove_prior(&mut self, ch: &Chain<D>) -> Option<()> {
        self.smoother(ch).remove_prior(ch, self)
    }

    /// h C_s h^T of one chain row (see `Smoother::row_hch`).
    pub fn row_hch(&self, ch: &Chain<D>, row: usize, site: usize) -> f64 {
        self.smoother(ch).row_hch(ch, self, row, site)
    }

    /// H C H^T over all rows (see `Smoother::hch`).
    pub fn hch(&self, ch: &Chain<D>, out: &mut Vec<f64>, buf: &mut Vec<Vecd<D>>) {
        self.smoother(ch).hch(ch, self, out, buf)
    }

    /// The covariance of the state at site s (see `Smoother::state_covariance`).
    pub fn state_covariance(&self, ch: &Chain<D>, s: usize) -> Matd<D> {
        self.smoother(ch).state_covariance(self, s)
    }

    /// cov(x_i, x_j) = A_i ... A_{j-1} C_j^n for i <= j (transpose for i > j), with
    /// the prior.
    pub fn cross_covariance(&self, i: usize, j: usize) -> Matd<D> {
        if i > j {
            return self.cross_covariance(j, i).transpose();
        }
        let mut m = self.c[j];
        for s in (i..j).rev() {
            m = self.a[s] * m;
        }
        m
    }
}

#[cfg(test)]
mod tests;
