//! A batch of tracks: the hits of all tracks in one array, track t being hits
//! off[t]..off[t+1], with each track's momentum and charge. Checked once, when it
//! is built and against the detector it is fitted on.

use super::Hit;
use crate::geometry::Detector;

#[derive(Clone, Debug, Default)]
pub struct Tracks {
    pub hits: Vec<Hit>,
    pub off: Vec<usize>,
    /// per track: momentum [GeV] (NaN: unknown) and charge (0: unknown)
    pub p: Vec<f64>,
    pub q: Vec<f64>,
}

impl Tracks {
    /// From the columns: plane index, measurement (u, v) and its errors per hit (m and
    /// sigma row-major, two per hit), offsets rising from 0 to the number of hits, and p,
    /// q per track.
    pub fn new(plane: &[i64], m: &[f64], sigma: &[f64], offsets: &[i64], p: &[f64], q: &[f64]) -> Result<Tracks, String> {
        let n = plane.len();
        if m.len() != 2 * n || sigma.len() != 2 * n {
            return Err(format!("m and sigma must have shape (N, 2) with N = {n} hits"));
        }
        if offsets.first() != Some(&0) || offsets.last().copied() != Some(n as i64) || offsets.windows(2).any(|w| w[0] > w[1]) {
            return Err("offsets must rise from 0 to the number of hits".into());
        }
        let nt = offsets.len() - 1;
        if p.len() != nt || q.len() != nt {
            return Err(format!("p and q need one entry per track ({nt})"));
        }
        let mut hits = Vec::with_capacity(n);
        for i in 0..n {
            let pl = usize::try_from(plane[i]).map_err(|_| format!("hit {i}: plane index {} is negative", plane[i]))?;
            hits.push(Hit { plane: pl, m: [m[2 * i], m[2 * i + 1]], sigma: [sigma[2 * i], sigma[2 * i + 1]] });
        }
        Ok(Tracks { hits, off: offsets.iter().map(|&o| o as usize).collect(), p: p.to_vec(), q: q.to_vec() })
    }

    pub fn len(&self) -> usize {
        self.off.len().saturating_sub(1)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The hits of track t.
    pub fn hits_of(&self, t: usize) -> &[Hit] {
        &self.hits[self.off[t]..self.off[t + 1]]
    }

    /// Every hit on a measuring plane of `det`, every track within `max_hits` hits (the
    /// fit's memory grows as the square of a track's measurements).
    pub fn check(&self, det: &Detector, max_hits: usize) -> Result<(), String> {
        (0..self.len()).try_for_each(|t| self.check_track(det, t, max_hits))
    }

    /// `check` for track t alone.
    pub fn check_track(&self, det: &Detector, t: usize, max_hits: usize) -> Result<(), String> {
        let (a, b) = (self.off[t], self.off[t + 1]);
        if b - a > max_hits {
            return Err(format!("track {t} has {} hits, more than max_hits_per_track = {max_hits}", b - a));
        }
        for (i, h) in self.hits[a..b].iter().enumerate() {
            if h.plane >= det.planes.len() || det.planes[h.plane].kind.is_none() {
                return Err(format!("hit {}: plane index {} is not a measuring plane", a + i, h.plane));
            }
        }
        Ok(())
    }
}
