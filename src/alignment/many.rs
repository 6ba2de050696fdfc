//! The parallel driver: fit and accumulate many tracks, grouped into vertices,
//! deterministically for any number of threads.

use super::normal::{Accum, BlockLayout, Records, SparseM};
use super::track::{accumulate_track, RowDerivs};
use super::vertex::accumulate_vertex;
use super::{AccumOut, AlignSpec, VertexOptions};
use crate::fit::Workspace;

/// Fit and accumulate many tracks, grouped: group g is tracks groups[g]..groups[g+1];
/// a group of one is a single track, a larger one a vertex (with `vtx`) whose tracks
/// are accumulated together with the vertex constraint; tracks of a rejected vertex
/// are accumulated alone. Deterministic for any number of threads: groups are summed
/// in fixed chunks (in order) and the chunks are added in order; with `sparse`, M is
/// block-sparse (`SparseM`, each entry summed in track order). Err: a spec the sparse M
/// cannot take. Per track: (status, chi2, ndf): status = the fit status, or 6 = outlier
/// (chi2/ndf above the cut), 7 = no derivative (track parallel to a plane).
#[allow(clippy::too_many_arguments)]
pub fn accumulate_many<const D: usize>(
    det: &crate::geometry::Detector,
    hits: &[crate::fit::Hit],
    off: &[usize],
    p: &[f64],
    q: &[f64],
    groups: &[usize],
    cfg: &crate::fit::FitConfig,
    spec: &AlignSpec,
    max_chi2_ndf: f64,
    local: bool,
    vtx: Option<&VertexOptions>,
    sparse: bool,
) -> Result<AccumOut, String> {
    use crate::fit::{fit_track, Status};
    use rayon::prelude::*;
    let nt = off.len().saturating_sub(1);
    let ng = groups.len().saturating_sub(1);
    let n = spec.n_par;
    let nal = spec.frame_origin.len();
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
        None => Accum::new(n, nal),
    };
    // groups per chunk: about 1024 tracks' worth, more for large dense systems (zeroing M)
    let per = if sparse { 1024 } else { (n * n / 256).max(1024) };
    let chunk = (per * ng / nt.max(1)).max(1);
    let nchunks = ng.div_ceil(chunk);
    // partial sums alive at once: bounded memory (dense ~1 GB; sparse: the chunks' block
    // records, ~10-60 MB each). The sparse result does not depend on it (see SparseM).
    let wave = if sparse { 4 * rayon::current_num_threads().max(1) } else { ((1usize << 30) / (8 * n * n).max(1)).clamp(1, 16) };
    let mut total = new_acc();
    let mut info = Vec::with_capacity(nt);
    let mut vinfo = Vec::new();
    let mut c0 = 0;
    while c0 < nchunks {
        let c1 = (c0 + wave).min(nchunks);
        let parts: Vec<AccumOut> = (c0..c1)
            .into_par_iter()
            .map(|c| {
                let mut acc = new_acc();
                let mut wss: Vec<Workspace<D>> = vec![Workspace::<D>::default()];
                let mut scratch = RowDerivs::default();
                let mut slot = vec![-1i32; n];
                let (g0, g1) = (c * chunk, ((c + 1) * chunk).min(ng));
                let mut inf = Vec::with_capacity(groups[g1] - groups[g0]);
                let mut vin = Vec::new();
                for g in g0..g1 {
                    let (t0, t1) = (groups[g], groups[g + 1]);
                    let size = t1 - t0;
                    while wss.len() < size {
                        wss.push(Workspace::<D>::default());
                    }
                    // fit every track of the group; keep the good ones at the front
                    let mut good: Vec<usize> = Vec::with_capacity(size);
                    let first = inf.len();
                    for (j, t) in (t0..t1).enumerate() {
                        let r = fit_track::<D>(det, &hits[off[t]..off[t + 1]], p[t], q[t], cfg, &mut wss[j]);
                        let mut status = r.status as i32;
                        if r.status == Status::Ok {
                            if r.ndf > 0 && r.chi2 / r.ndf as f64 > max_chi2_ndf {
                                status = 6;
                            } else {
                                good.push(j);
                            }
                        }
                        inf.push((status, r.chi2, r.ndf));
                    }
                    let mut as_vertex = false;
                    // wss position -> track index within the group
                    let mut pos_track: Vec<usize> = (0..size).collect();
                    if let (Some(vo), true) = (vtx, size >= 2) {
                        if good.len() >= 2 {
                            for (k, &j) in good.iter().enumerate() {
                                wss.swap(k, j);
                            }
                            let ng_ = good.len();
                            let pg: Vec<f64> = good.iter().map(|&j| p[t0 + j]).collect();
                            match crate::vertex::fit_group(det, &wss[..ng_], &pg, cfg, &vo.fit) {
                                Some((vf, refs)) => {
                                    let v = [vf.theta[0], vf.theta[1], vf.theta[2]];
                                    if vf.ndf > 0 && vf.chi2 / vf.ndf as f64 > vo.max_chi2_ndf {
                                        vin.push((2, vf.chi2, vf.ndf, ng_ as i32, v));
                                    } else {
                                        let ok = accumulate_vertex(det, spec, &mut wss[..ng_], &refs, &vf, local, &mut scratch, &mut slot, &mut acc);
                                        if ok {
                                            vin.push((0, vf.chi2, vf.ndf, ng_ as i32, v));
                                            as_vertex = true;
                                        } else {
                                            vin.push((1, vf.chi2, vf.ndf, ng_ as i32, v));
                                        }
                                    }
                                }
                                None => vin.push((1, f64::NAN, 0, ng_ as i32, [f64::NAN; 3])),
                            }
                            // the good tracks now sit at the front of wss, in `good` order
                            pos_track = good.clone();
                            good = (0..ng_).collect();
                        } else {
                            vin.push((3, f64::NAN, 0, good.len() as i32, [f64::NAN; 3]));
                        }
                    }
                    if !as_vertex {
                        // single tracks (or the tracks of a rejected vertex)
                        for &j in &good {
                            if !accumulate_track(det, spec, &mut wss[j], local, &mut scratch, &mut acc) {
                                inf[first + pos_track[j]].0 = 7;
                            }
                        }
                    }
                }
                (acc, inf, vin)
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
        c0 = c1;
    }
    total.finish();
    Ok((total, info, vinfo))
}

