//! The parallel driver: fit and accumulate many tracks, grouped into vertices,
//! deterministically for any number of threads.

use super::group::{choose_vertex, fit_and_cut, vertex_position, TrackOutcome, VertexChoice, VertexOutcome};
use super::normal::{Accum, BlockLayout, Records, SparseM};
use super::track::{accumulate_track, RowDerivs};
use super::vertex::accumulate_vertex;
use super::{AccumOut, AlignSpec, VertexOptions};
use crate::fit::{FitConfig, Tracks, Workspace};
use crate::geometry::Detector;

/// Fit and accumulate many tracks, grouped: group g is tracks groups[g]..groups[g+1];
/// a group of one is a single track, a larger one a vertex (with `vtx`) whose tracks
/// are accumulated together with the vertex constraint; tracks of a rejected vertex
/// are accumulated alone (`group.rs` selects). Deterministic for any number of
/// threads: groups are summed in fixed chunks (in order) and the chunks are added in
/// order; with `sparse`, M is block-sparse (`SparseM`, each entry summed in track
/// order). Err: a spec the sparse M cannot take.
#[allow(clippy::too_many_arguments)]
pub fn accumulate_many<const D: usize>(det: &Detector, tracks: &Tracks, groups: &[usize], cfg: &FitConfig, spec: &AlignSpec, max_chi2_ndf: f64, local: bool, vtx: Option<&VertexOptions>, sparse: bool) -> Result<AccumOut, String> {
    use rayon::prelude::*;
    let (nt, ng) = (tracks.len(), groups.len().saturating_sub(1));
    let n = spec.n_par;
    let layout = if sparse { Some(std::sync::Arc::new(BlockLayout::new(spec)?)) } else { None };
    // emptied record buffers of merged chunks, for the next ones
    let pool: std::sync::Mutex<Vec<Vec<Records>>> = std::sync::Mutex::new(Vec::new());
    let new_acc = || match &layout {
        Some(l) => {
            let mut acc = Accum::new_sparse(l.clone());
            if let Some(r) = pool.lock().unwrap().pop() {
                acc.sparse = Some(SparseM::with_records(l.clone(), r));
            }
            acc
        }
        None => Accum::new(n, spec.frame_origin.len()),
    };
    // groups per chunk: about 1024 tracks' worth, more for large dense systems (zeroing M)
    let per = if sparse { 1024 } else { (n * n / 256).max(1024) };
    let chunk = (per * ng / nt.max(1)).max(1);
    let nchunks = ng.div_ceil(chunk);
    // partial sums alive at once: bounded memory (dense ~1 GB; sparse: the chunks' block
    // records, ~7 MB per 1024 tracks of 20 modules; two per thread). The sparse result does
    // not depend on it (see SparseM).
    let wave = if sparse { 2 * rayon::current_num_threads().max(1) } else { ((1usize << 30) / (8 * n * n).max(1)).clamp(1, 16) };
    let job = Job { det, tracks, groups, cfg, spec, max_chi2_ndf, local, vtx };
    let mut total = new_acc();
    let (mut info, mut vinfo) = (Vec::with_capacity(nt), Vec::new());
    for c0 in (0..nchunks).step_by(wave) {
        let parts: Vec<AccumOut> = (c0..(c0 + wave).min(nchunks))
            .into_par_iter()
            .map(|c| {
                let mut out = (new_acc(), Vec::new(), Vec::new());
                job.chunk::<D>(c * chunk..((c + 1) * chunk).min(ng), &mut out);
                out
            })
            .collect();
        total.add_all(&parts.iter().map(|p| &p.0).collect::<Vec<_>>());
        for (mut acc, inf, vin) in parts {
            if let Some(sp) = &mut acc.sparse {
                pool.lock().unwrap().push(sp.take_records());
            }
            info.extend(inf);
            vinfo.extend(vin);
        }
    }
    total.finish();
    Ok((total, info, vinfo))
}

/// The inputs of one accumulation, shared by its chunks.
struct Job<'a> {
    det: &'a Detector,
    tracks: &'a Tracks,
    groups: &'a [usize],
    cfg: &'a FitConfig,
    spec: &'a AlignSpec,
    max_chi2_ndf: f64,
    local: bool,
    vtx: Option<&'a VertexOptions>,
}

impl Job<'_> {
    /// The groups of one chunk into `out` (sums, per-track and per-vertex outcomes).
    fn chunk<const D: usize>(&self, gs: std::ops::Range<usize>, out: &mut AccumOut) {
        let (acc, inf, vin) = out;
        let mut wss: Vec<Workspace<D>> = vec![Workspace::<D>::default()];
        let mut scratch = RowDerivs::default();
        let mut slot = vec![-1i32; self.spec.n_par];
        for g in gs {
            let (t0, t1) = (self.groups[g], self.groups[g + 1]);
            let first = inf.len();
            let mut good = fit_and_cut(self.det, self.tracks, t0, t1, self.cfg, self.max_chi2_ndf, &mut wss, inf);
            // wss position -> track position within the group
            let mut pos_track: Vec<usize> = (0..t1 - t0).collect();
            if let (Some(vo), true) = (self.vtx, t1 - t0 >= 2) {
                let ngood = good.len();
                let choice = choose_vertex(self.det, &mut wss, &good, &self.tracks.p[t0..t1], self.cfg, vo);
                if ngood >= 2 {
                    // the good tracks now sit at the front of wss, in `good` order
                    pos_track = std::mem::replace(&mut good, (0..ngood).collect());
                }
                match choice {
                    VertexChoice::Accepted(vf, refs) => {
                        let ok = accumulate_vertex(self.det, self.spec, &mut wss[..ngood], &refs, &vf, self.local, &mut scratch, &mut slot, acc);
                        let outcome = if ok { VertexOutcome::Used } else { VertexOutcome::FitFailed };
                        vin.push((outcome, vf.chi2, vf.ndf, ngood as i32, vertex_position(&vf)));
                        if ok {
                            continue;
                        }
                    }
                    VertexChoice::Rejected(v) => vin.push(v),
                }
            }
            // single tracks (or the tracks of a rejected vertex)
            for &j in &good {
                if !accumulate_track(self.det, self.spec, &mut wss[j], self.local, &mut scratch, acc) {
                    inf[first + pos_track[j]].0 = TrackOutcome::NoDerivative;
                }
            }
        }
    }
}
