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

/// A hits table grouped by track: (order, starts, duplicate_first), the rows sorted by
/// (event, track) stably (the identity where the table is sorted already, as files
/// written track by track are: one linear pass), the first sorted row of each track, and
/// per row (in the table's order) the earliest row of its track with the same module,
/// -1 where none.
pub fn group_rows(ev: &[i64], tr: &[i64], module: &[i64]) -> (Vec<i64>, Vec<i64>, Vec<i64>) {
    let order = track_order(ev, tr);
    let mut starts = Vec::new();
    for (k, &r) in order.iter().enumerate() {
        let r = r as usize;
        if k == 0 || {
            let p = order[k - 1] as usize;
            (ev[p], tr[p]) != (ev[r], tr[r])
        } {
            starts.push(k as i64);
        }
    }
    let first = duplicate_first(&order, &starts, module);
    (order, starts, first)
}

/// The rows ordered by (event, track), stably (the identity where already so).
fn track_order(ev: &[i64], tr: &[i64]) -> Vec<i64> {
    let n = ev.len();
    let sorted = (1..n).all(|i| (ev[i - 1], tr[i - 1]) <= (ev[i], tr[i]));
    let mut order: Vec<i64> = (0..n as i64).collect();
    if !sorted {
        // the row number in the key keeps the sort stable
        order.sort_unstable_by_key(|&i| (ev[i as usize], tr[i as usize], i));
    }
    order
}

/// For each row, the earliest row of the same track with the same module (-1: none),
/// given the rows in track order: rows of a track are in increasing row order there.
fn duplicate_first(order: &[i64], starts: &[i64], module: &[i64]) -> Vec<i64> {
    let n = order.len();
    let mut first = vec![-1i64; n];
    let mut buf: Vec<(i64, i64)> = Vec::new();
    for (g, &a) in starts.iter().enumerate() {
        let a = a as usize;
        let b = starts.get(g + 1).map_or(n, |&s| s as usize);
        let rows = &order[a..b];
        if rows.len() <= 32 {
            for (k, &r) in rows.iter().enumerate() {
                let m = module[r as usize];
                if let Some(&e) = rows[..k].iter().find(|&&e| module[e as usize] == m) {
                    first[r as usize] = e;
                }
            }
        } else {
            buf.clear();
            buf.extend(rows.iter().map(|&r| (module[r as usize], r)));
            buf.sort_unstable();
            for w in 1..buf.len() {
                let (m, r) = buf[w];
                if buf[w - 1].0 == m {
                    let e = buf[w - 1].1;
                    first[r as usize] = if first[e as usize] >= 0 { first[e as usize] } else { e };
                }
            }
        }
    }
    first
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grouping_is_stable_and_finds_each_duplicates_first_row() {
        let ev = [1, 0, 1, 0, 1, 0];
        let tr = [2, 5, 2, 5, 2, 3];
        let md = [7, 4, 7, 4, 8, 4];
        let order = track_order(&ev, &tr);
        assert_eq!(order, vec![5, 1, 3, 0, 2, 4]);
        let starts = [0, 1, 3];
        let first = duplicate_first(&order, &starts, &md);
        assert_eq!(first, vec![-1, -1, 0, 1, -1, -1]);
        // a long track takes the sorting branch: every copy points at the first row
        let n = 100;
        let ev = vec![0i64; n];
        let tr = vec![0i64; n];
        let md: Vec<i64> = (0..n as i64).map(|i| i % 40).collect();
        let order = track_order(&ev, &tr);
        let first = duplicate_first(&order, &[0], &md);
        for i in 0..n {
            assert_eq!(first[i], if i < 40 { -1 } else { (i % 40) as i64 });
        }
    }
}
