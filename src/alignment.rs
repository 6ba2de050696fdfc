//! Closed-form alignment: derivatives of the residuals with respect to the
//! alignment parameters and their accumulation over tracks into the normal
//! equations (theory.md section 4):
//!
//!   b = sum D^T V^-1 r,   M = sum D^T V^-1 R V^-1 D,   R = V - H C H^T,
//!
//! where C is the global covariance of the track (so M contains the cross
//! terms between the planes of a track). The Newton step is M delta = -b.

use nalgebra::{Matrix3, Vector3};

use crate::fit::Workspace;
use crate::kalman::Vecd;


pub use crate::derivative::{derivative, NDOF};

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
}

/// Normal equations and bookkeeping summed over tracks.
#[derive(Clone, Debug)]
pub struct Accum {
    pub n: usize,
    pub b: Vec<f64>,
    /// n x n, row-major (empty when sparse): while accumulating only the upper
    /// triangle (p <= q) is summed, `finish` mirrors it (half the scattered writes,
    /// and an exactly symmetric M)
    pub m: Vec<f64>,
    /// block-sparse M for large systems (10^4-10^5 parameters)
    pub sparse: Option<SparseM>,
    pub chi2: f64,
    pub ndf: i64,
    pub tracks: u64,
    pub hits: Vec<u64>,
}

/// A multiplicative hasher for the sparse M's integer keys (the default SipHash is
/// several times slower here, and the keys are not adversarial).
#[derive(Clone, Copy, Default, Debug)]
pub struct FastHasher(u64);

impl std::hash::Hasher for FastHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(5) ^ b as u64).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
        }
    }
    fn write_u64(&mut self, k: u64) {
        self.0 = (k ^ (k >> 29)).wrapping_mul(0xbf58_476d_1ce4_e5b9) ^ (k >> 32);
    }
}

pub type FastHash = std::hash::BuildHasherDefault<FastHasher>;

/// Which alignable owns each free parameter: the blocks of the sparse M are the
/// (free dofs of alignable a) x (free dofs of alignable b).
#[derive(Clone, Debug)]
pub struct BlockLayout {
    pub n_par: usize,
    /// per alignable: its free parameters, increasing
    pub dofs: Vec<Vec<u32>>,
    /// per parameter: (alignable, position among its free parameters); u32::MAX: none
    pub owner: Vec<(u32, u32)>,
}

impl BlockLayout {
    /// Every free parameter must belong to exactly one alignable dof.
    pub fn new(spec: &AlignSpec) -> Result<BlockLayout, String> {
        let n = spec.n_par;
        if n >= i32::MAX as usize || spec.par_index.len() >= u32::MAX as usize {
            return Err(format!("sparse normal equations: {n} parameters, {} alignables: too many", spec.par_index.len()));
        }
        let mut owner = vec![(u32::MAX, u32::MAX); n];
        let mut dofs = Vec::with_capacity(spec.par_index.len());
        for (a, pi) in spec.par_index.iter().enumerate() {
            let mut d: Vec<u32> = pi.iter().filter(|&&p| p >= 0).map(|&p| p as u32).collect();
            d.sort_unstable();
            for (k, &p) in d.iter().enumerate() {
                if owner[p as usize].0 != u32::MAX {
                    return Err(format!("sparse normal equations: parameter {p} belongs to two alignable dofs (alignables {} and {a})", owner[p as usize].0));
                }
                owner[p as usize] = (a as u32, k as u32);
            }
            dofs.push(d);
        }
        Ok(BlockLayout { n_par: n, dofs, owner })
    }
    #[inline]
    fn dim(&self, a: u32) -> usize {
        self.dofs[a as usize].len()
    }
}

/// Partitions of the block store (block row a goes to a mod PARTS): each is merged by one
/// thread and is small enough to stay in cache. (The results do not depend on it: see `SparseM`.)
const PARTS: usize = 256;

#[inline]
fn block_key(a: u32, b: u32) -> u64 {
    ((a as u64) << 32) | b as u64
}

/// Blocks of one partition in the order they were emitted: key, then the values.
#[derive(Clone, Debug, Default)]
pub struct Records {
    keys: Vec<u64>,
    vals: Vec<f64>,
}

/// The summed blocks of one partition: key -> offset of the row-major block in `arena`.
#[derive(Clone, Debug, Default)]
pub struct BlockStore {
    map: std::collections::HashMap<u64, usize, FastHash>,
    arena: Vec<f64>,
}

impl BlockStore {
    fn add_records(&mut self, r: &Records, layout: &BlockLayout) {
        let BlockStore { map, arena } = self;
        let mut o = 0;
        for &k in &r.keys {
            let sz = layout.dim((k >> 32) as u32) * layout.dim(k as u32);
            let off = *map.entry(k).or_insert_with(|| {
                let off = arena.len();
                arena.resize(off + sz, 0.0);
                off
            });
            for (x, v) in arena[off..off + sz].iter_mut().zip(&r.vals[o..o + sz]) {
                *x += v;
            }
            o += sz;
        }
    }
}

/// Block-sparse symmetric M: blocks (a, b) with a <= b only (the lower triangle is their
/// transpose), a diagonal block in full. A chunk of tracks emits its blocks as records,
/// per partition, in track order; `merge` adds the chunks' records in chunk order. So
/// every block is the sum of its contributions in track order, whatever the chunks,
/// threads or partitions: the result is reproducible bit for bit.
#[derive(Clone, Debug)]
pub struct SparseM {
    pub layout: std::sync::Arc<BlockLayout>,
    recs: Vec<Records>,
    store: Vec<BlockStore>,
}

impl SparseM {
    pub fn new(layout: std::sync::Arc<BlockLayout>) -> SparseM {
        let parts = layout.dofs.len().clamp(1, PARTS);
        SparseM { layout, recs: vec![Records::default(); parts], store: vec![BlockStore::default(); parts] }
    }

    /// A chunk partial that reuses emptied record buffers (no fresh pages per chunk).
    fn with_records(layout: std::sync::Arc<BlockLayout>, recs: Vec<Records>) -> SparseM {
        SparseM { layout, recs, store: Vec::new() }
    }

    /// The record buffers, emptied, for `with_records`.
    fn take_records(&mut self) -> Vec<Records> {
        let mut r = std::mem::take(&mut self.recs);
        for x in &mut r {
            x.keys.clear();
            x.vals.clear();
        }
        r
    }

    /// Emit the row-major block (a, b), a <= b.
    #[inline]
    fn emit(recs: &mut [Records], a: u32, b: u32, vals: &[f64]) {
        let r = &mut recs[a as usize % recs.len()];
        r.keys.push(block_key(a, b));
        r.vals.extend_from_slice(vals);
    }

    /// Add the records of the chunk partials `parts`, in order, to this store (one thread
    /// per partition).
    pub fn merge(&mut self, parts: &[&SparseM]) {
        use rayon::prelude::*;
        let layout = &*self.layout;
        self.store.par_iter_mut().enumerate().for_each(|(p, st)| {
            for part in parts {
                st.add_records(&part.recs[p], layout);
            }
        });
    }

    /// The full symmetric M (both triangles) as CSR: (indptr, column indices, values),
    /// columns increasing within a row; the entries are those of the blocks coupled by
    /// some track (explicit zeros included).
    pub fn to_csr(&self) -> (Vec<i64>, Vec<i32>, Vec<f64>) {
        use rayon::prelude::*;
        let l = &*self.layout;
        let nal = l.dofs.len();
        let first: Vec<u32> = l.dofs.iter().map(|d| d.first().copied().unwrap_or(0)).collect();
        // per block row its blocks: (first parameter of the column alignable, column
        // alignable, partition << 1 | transposed, offset), sorted
        let mut cnt = vec![0usize; nal + 1];
        for st in &self.store {
            assert!(st.arena.len() <= u32::MAX as usize, "sparse M: a partition of the block store exceeds 2^32 values");
            for &k in st.map.keys() {
                let (a, b) = ((k >> 32) as usize, (k as u32) as usize);
                cnt[a + 1] += 1;
                if a != b {
                    cnt[b + 1] += 1;
                }
            }
        }
        for a in 0..nal {
            cnt[a + 1] += cnt[a];
        }
        let mut pos = cnt.clone();
        let mut rows: Vec<[u32; 4]> = vec![[0; 4]; cnt[nal]];
        for (p, st) in self.store.iter().enumerate() {
            for (&k, &off) in &st.map {
                let (a, b) = ((k >> 32) as u32, k as u32);
                rows[pos[a as usize]] = [first[b as usize], b, (p as u32) << 1, off as u32];
                pos[a as usize] += 1;
                if a != b {
                    rows[pos[b as usize]] = [first[a as usize], a, (p as u32) << 1 | 1, off as u32];
                    pos[b as usize] += 1;
                }
            }
        }
        drop(pos);
        split_lengths(&mut rows, (0..nal).map(|a| cnt[a + 1] - cnt[a])).into_par_iter().for_each(|r| r.sort_unstable());
        let mut indptr = vec![0i64; l.n_par + 1];
        for a in 0..nal {
            let w: usize = rows[cnt[a]..cnt[a + 1]].iter().map(|e| l.dim(e[1])).sum();
            for &p in &l.dofs[a] {
                indptr[p as usize + 1] = w as i64;
            }
        }
        for p in 0..l.n_par {
            indptr[p + 1] += indptr[p];
        }
        let nnz = indptr[l.n_par] as usize;
        let mut idx = vec![0i32; nnz];
        let mut val = vec![0.0f64; nnz];
        // the rows of alignable a, each its block row's columns in order
        let fill = |a: usize, idx: &mut [i32], val: &mut [f64], row_start: &dyn Fn(usize) -> usize| {
            let na = l.dim(a as u32);
            let mut o: [usize; NDOF] = std::array::from_fn(|i| if i < na { row_start(i) } else { 0 });
            for e in &rows[cnt[a]..cnt[a + 1]] {
                let (b, part, tr, off) = (e[1], (e[2] >> 1) as usize, e[2] & 1 == 1, e[3] as usize);
                let qs = &l.dofs[b as usize];
                let nb = qs.len();
                let blk = &self.store[part].arena[off..off + na * nb];
                for (i, oi) in o.iter_mut().enumerate().take(na) {
                    for (j, &q) in qs.iter().enumerate() {
                        idx[*oi + j] = q as i32;
                        // stored (a, b) is row-major na x nb; transposed: stored (b, a) is nb x na
                        val[*oi + j] = if tr { blk[j * na + i] } else { blk[i * nb + j] };
                    }
                    *oi += nb;
                }
            }
        };
        if l.dofs.iter().all(|d| d.windows(2).all(|w| w[1] == w[0] + 1)) {
            // each alignable's parameters are a contiguous range (the usual numbering): its rows
            // are one contiguous piece of the output, filled in parallel, columns increasing
            let mut order: Vec<usize> = (0..nal).filter(|&a| !l.dofs[a].is_empty()).collect();
            order.sort_unstable_by_key(|&a| first[a]);
            let len = |a: usize| (indptr[first[a] as usize + l.dofs[a].len()] - indptr[first[a] as usize]) as usize;
            let lens: Vec<usize> = order.iter().map(|&a| len(a)).collect();
            let ip = split_lengths(&mut idx, lens.iter().copied());
            let vp = split_lengths(&mut val, lens.iter().copied());
            order.into_par_iter().zip(ip).zip(vp).for_each(|((a, ix), vx)| {
                let w = if l.dofs[a].is_empty() { 0 } else { ix.len() / l.dofs[a].len() };
                fill(a, ix, vx, &|i| i * w);
            });
        } else {
            // otherwise fill row by row and sort each row by column
            let (idx_all, val_all) = (&mut idx, &mut val);
            for a in 0..nal {
                let dofs = &l.dofs[a];
                fill(a, idx_all, val_all, &|i| indptr[dofs[i] as usize] as usize);
                for &p in dofs {
                    let (s, e) = (indptr[p as usize] as usize, indptr[p as usize + 1] as usize);
                    let mut row: Vec<(i32, f64)> = idx_all[s..e].iter().copied().zip(val_all[s..e].iter().copied()).collect();
                    row.sort_unstable_by_key(|x| x.0);
                    for (k, (c, v)) in row.into_iter().enumerate() {
                        idx_all[s + k] = c;
                        val_all[s + k] = v;
                    }
                }
            }
        }
        (indptr, idx, val)
    }
}

/// `s` cut into consecutive pieces of the given lengths (summing to at most its length).
fn split_lengths<T>(mut s: &mut [T], lens: impl Iterator<Item = usize>) -> Vec<&mut [T]> {
    let mut out = Vec::new();
    for n in lens {
        let (h, t) = std::mem::take(&mut s).split_at_mut(n);
        out.push(h);
        s = t;
    }
    out
}

impl Accum {
    pub fn new(n: usize, n_alignables: usize) -> Accum {
        Accum { n, b: vec![0.0; n], m: vec![0.0; n * n], sparse: None, chi2: 0.0, ndf: 0, tracks: 0, hits: vec![0; n_alignables] }
    }
    /// A sparse accumulator: M in blocks per pair of alignables (memory ~ non-zeros).
    pub fn new_sparse(layout: std::sync::Arc<BlockLayout>) -> Accum {
        let (n, nal) = (layout.n_par, layout.dofs.len());
        Accum { n, b: vec![0.0; n], m: Vec::new(), sparse: Some(SparseM::new(layout)), chi2: 0.0, ndf: 0, tracks: 0, hits: vec![0; nal] }
    }

    /// M += the block between the parameters `pa` (one alignable's) and `pb` (one
    /// alignable's): blk[i][j] at (pa[i], pb[j]) and, unless `diag`, also at (pb[j], pa[i]).
    /// `diag`: pa and pb are the same list and blk is the whole symmetric contribution.
    #[inline]
    fn add_block(&mut self, pa: &[u32], pb: &[u32], blk: &[[f64; NDOF]; NDOF], diag: bool) {
        let n = self.n;
        let Some(sp) = &mut self.sparse else {
            // upper triangle: (p, q) and (q, p) are one entry (twice on the diagonal)
            let m = &mut self.m[..];
            for (i, &p) in pa.iter().enumerate() {
                let p = p as usize;
                for (j, &q) in pb.iter().enumerate() {
                    let q = q as usize;
                    if diag {
                        if j >= i {
                            m[p.min(q) * n + p.max(q)] += blk[i][j];
                        }
                    } else if p == q {
                        m[p * n + p] += 2.0 * blk[i][j];
                    } else {
                        m[p.min(q) * n + p.max(q)] += blk[i][j];
                    }
                }
            }
            return;
        };
        let SparseM { layout, recs, .. } = sp;
        let l = &**layout;
        let (a, b) = (l.owner[pa[0] as usize].0, l.owner[pb[0] as usize].0);
        let (lo, hi) = (a.min(b), a.max(b));
        let nh = l.dim(hi);
        let mut buf = [0.0f64; NDOF * NDOF];
        let buf = &mut buf[..l.dim(lo) * nh];
        for (i, &p) in pa.iter().enumerate() {
            let ip = l.owner[p as usize].1 as usize;
            for (j, &q) in pb.iter().enumerate() {
                let jq = l.owner[q as usize].1 as usize;
                let v = blk[i][j];
                if a < b {
                    buf[ip * nh + jq] += v;
                } else if a > b {
                    buf[jq * nh + ip] += v;
                } else {
                    buf[ip * nh + jq] += v;
                    if !diag {
                        buf[jq * nh + ip] += v;
                    }
                }
            }
        }
        SparseM::emit(recs, lo, hi, buf);
    }

    /// M[loc[i], loc[j]] += f(i, j) for all i, j: a symmetric contribution over `loc`
    /// (f(i, j) = f(j, i) up to rounding; the sparse M takes the upper triangle's).
    fn add_sym(&mut self, loc: &[usize], f: impl Fn(usize, usize) -> f64) {
        let n = self.n;
        let Some(sp) = &mut self.sparse else {
            // upper triangle (see `m`): the (l1, l2), l1 <= l2 half of the symmetric f
            for (l1, &p1) in loc.iter().enumerate() {
                for (l2, &p2) in loc.iter().enumerate().skip(l1) {
                    let v = f(l1, l2);
                    if l1 == l2 {
                        self.m[p1 * n + p1] += v;
                    } else if p1 == p2 {
                        self.m[p1 * n + p1] += 2.0 * v;
                    } else {
                        self.m[p1.min(p2) * n + p1.max(p2)] += v;
                    }
                }
            }
            return;
        };
        let SparseM { layout, recs, .. } = sp;
        let l = &**layout;
        let mut buf = [0.0f64; NDOF * NDOF];
        // loc positions grouped by alignable, in alignable order
        let mut ord: Vec<(u32, u32, usize)> = loc.iter().enumerate().map(|(k, &p)| (l.owner[p].0, l.owner[p].1, k)).collect();
        ord.sort_unstable();
        let mut groups: Vec<(usize, usize)> = Vec::new();
        let mut s = 0;
        while s < ord.len() {
            let mut e = s + 1;
            while e < ord.len() && ord[e].0 == ord[s].0 {
                e += 1;
            }
            groups.push((s, e));
            s = e;
        }
        for (g, &(s1, e1)) in groups.iter().enumerate() {
            for &(s2, e2) in &groups[g..] {
                let (a, b) = (ord[s1].0, ord[s2].0);
                let nb = l.dim(b);
                let buf = &mut buf[..l.dim(a) * nb];
                buf.fill(0.0);
                for x in &ord[s1..e1] {
                    for y in &ord[s2..e2] {
                        buf[x.1 as usize * nb + y.1 as usize] = f(x.2, y.2);
                    }
                }
                SparseM::emit(recs, a, b, buf);
            }
        }
    }

    pub fn add(&mut self, o: &Accum) {
        for (a, b) in self.b.iter_mut().zip(&o.b) {
            *a += b;
        }
        for (a, b) in self.m.iter_mut().zip(&o.m) {
            *a += b;
        }
        if let (Some(sp), Some(osp)) = (&mut self.sparse, &o.sparse) {
            sp.merge(&[osp]);
        }
        self.chi2 += o.chi2;
        self.ndf += o.ndf;
        self.tracks += o.tracks;
        for (a, b) in self.hits.iter_mut().zip(&o.hits) {
            *a += b;
        }
    }

    /// The dense M in full: its upper triangle mirrored into the lower (call once,
    /// after the last `add`).
    pub fn finish(&mut self) {
        let n = self.n;
        if self.sparse.is_none() && self.m.len() == n * n {
            for p in 0..n {
                for q in 0..p {
                    self.m[p * n + q] = self.m[q * n + p];
                }
            }
        }
    }

    /// `add` for many parts in order, the sparse M's records merged in one parallel pass.
    pub fn add_all(&mut self, parts: &[&Accum]) {
        if let Some(sp) = &mut self.sparse {
            let sps: Vec<&SparseM> = parts.iter().filter_map(|p| p.sparse.as_ref()).collect();
            sp.merge(&sps);
        }
        let sp = self.sparse.take();
        for p in parts {
            self.add(p);
        }
        self.sparse = sp;
    }
}

/// Per-vertex outcome: status (0 used, 1 vertex fit failed, 2 above the vertex chi2/ndf
/// cut, 3 fewer than two good tracks), chi2, ndf, tracks in the fit, position.
pub type VertexInfo = (i32, f64, i32, i32, [f64; 3]);

/// The accumulation's sums, per-track (status, chi2, ndf) and per-vertex outcomes.
pub type AccumOut = (Accum, Vec<(i32, f64, i32)>, Vec<VertexInfo>);

/// Vertex options of the accumulation.
#[derive(Clone, Debug)]
pub struct VertexOptions {
    pub fit: crate::vertex::VertexConfig,
    pub max_chi2_ndf: f64,
}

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

/// The moving-scatterer term of the material between a track and its vertex into b.
fn vertex_kinks<const D: usize>(det: &crate::geometry::Detector, spec: &AlignSpec, r: &crate::vertex::TrackRef<D>, dp: &Vecd<D>, acc: &mut Accum) {
    let b = &mut acc.b;
    // a failure (a kink plane parallel to the track) leaves the term out, as for a track
    let _ = crate::scatterers::vertex_kink_terms(&det.planes, det.field.as_ref(), spec, r, dp, spec.gradient, &mut |p, extra, expect| b[p] += extra - expect);
}

/// Accumulate the tracks of an accepted vertex as one object: per track its own
/// contribution, plus the vertex's (theory section 6): with E = D_alpha^T V^-1 D_p
/// (alignment parameters x the tracks' reference states),
///   b += E (p' - p),   M -= E (C' - blockdiag C_in) E^T,   chi2 += chi2_vtx.
/// C' = J C_theta J^T is never formed: E C' E^T = (E J) C_theta (E J)^T.
#[allow(clippy::too_many_arguments)]
fn accumulate_vertex<const D: usize>(
    det: &crate::geometry::Detector,
    spec: &AlignSpec,
    wss: &mut [Workspace<D>],
    refs: &[crate::vertex::TrackRef<D>],
    vf: &crate::vertex::VertexFit<D>,
    local: bool,
    scratch: &mut RowDerivs,
    slot: &mut [i32],
    acc: &mut Accum,
) -> bool {
    let nt = wss.len();
    let m = vf.theta.len();
    // dr/dp of every row, before anything is added (a failure leaves acc untouched)
    let Some(all_ds) = refs.iter().map(crate::vertex::residual_derivs).collect::<Option<Vec<_>>>() else {
        return false;
    };
    if let (false, Some((cv, ub))) = (local, &vf.blocks) {
        // Billoir structure, C'_ij = U_i C_v U_j^T + delta_ij P_i:
        //   M = sum_i [track i with H C H^T + D_p (P_i - C_in,i) D_p^T] - Y C_v Y^T,
        //   b += E (p' - p),  with E = D_alpha^T V^-1 D_p and Y = sum_i E_i U_i (params x 3).
        let mut loc: Vec<usize> = Vec::new();
        let mut y: Vec<[f64; 3]> = Vec::new();
        for i in 0..nt {
            let ds = &all_ds[i];
            let (u, p) = &ub[i];
            let delta = p - refs[i].cin;
            let dp = vf.p_new[i] - refs[i].p;
            accumulate_track_with(det, spec, &mut wss[i], local, scratch, acc, Some((ds, &delta)), Some((&refs[i], &dp)));
            vertex_kinks(det, spec, &refs[i], &dp, acc);
            for (a, &(sa, la)) in scratch.span.iter().enumerate() {
                if la == 0 {
                    continue;
                }
                let va = wss[i].chain.rows[a].v;
                let sb = ds[a].dot(&dp) / va;
                let du = u.transpose() * ds[a] / va; // (D_a U_i)^T / v_a
                for k in sa..sa + la {
                    let pidx = scratch.idx[k as usize] as usize;
                    let val = scratch.val[k as usize];
                    acc.b[pidx] += val * sb;
                    if slot[pidx] < 0 {
                        slot[pidx] = loc.len() as i32;
                        loc.push(pidx);
                        y.push([0.0; 3]);
                    }
                    let l = slot[pidx] as usize;
                    for c in 0..3 {
                        y[l][c] += val * du[c];
                    }
                }
            }
        }
        let ycv: Vec<[f64; 3]> = y.iter().map(|r| std::array::from_fn(|c| (0..3).map(|a| r[a] * cv[(a, c)]).sum())).collect();
        acc.add_sym(&loc, |l1, l2| -(ycv[l1][0] * y[l2][0] + ycv[l1][1] * y[l2][1] + ycv[l1][2] * y[l2][2]));
        for &pidx in &loc {
            slot[pidx] = -1;
        }
        acc.chi2 += vf.chi2;
        acc.ndf += vf.ndf as i64;
        return true;
    }
    let mut loc: Vec<usize> = Vec::new();
    // E rows per local parameter: D * nt columns
    let mut e: Vec<Vec<f64>> = Vec::new();
    let ok = true;
    for i in 0..nt {
        let ds = &all_ds[i];
        // (a track without derivatives adds its chi2 only; its hits still enter r')
        let dp = vf.p_new[i] - refs[i].p;
        accumulate_track_with(det, spec, &mut wss[i], local, scratch, acc, None, Some((&refs[i], &dp)));
        vertex_kinks(det, spec, &refs[i], &dp, acc);
        for (a, &(sa, la)) in scratch.span.iter().enumerate() {
            if la == 0 {
                continue;
            }
            let va = wss[i].chain.rows[a].v;
            for k in sa..sa + la {
                let pidx = scratch.idx[k as usize] as usize;
                if slot[pidx] < 0 {
                    slot[pidx] = loc.len() as i32;
                    loc.push(pidx);
                    e.push(vec![0.0; D * nt]);
                }
                let row = &mut e[slot[pidx] as usize];
                let w = scratch.val[k as usize] / va;
                for c in 0..D {
                    row[D * i + c] += w * ds[a][c];
                }
            }
        }
    }
    if ok {
        let nl = loc.len();
        let dp: Vec<Vecd<D>> = (0..nt).map(|i| vf.p_new[i] - refs[i].p).collect();
        for (l, &pidx) in loc.iter().enumerate() {
            let mut s = 0.0;
            for i in 0..nt {
                for c in 0..D {
                    s += e[l][D * i + c] * dp[i][c];
                }
            }
            acc.b[pidx] += s;
        }
        if !local && nl > 0 {
            // dense C' (mass constraint couples the tracks' momenta): EJ = sum_i E_i J_i (nl x m)
            let mut ej = nalgebra::DMatrix::<f64>::zeros(nl, m);
            let mut ecin = nalgebra::DMatrix::<f64>::zeros(nl, nl);
            for i in 0..nt {
                let ji = crate::vertex::jacobian::<D>(&vf.theta, i, vf.z0);
                let ei = nalgebra::DMatrix::<f64>::from_fn(nl, D, |l, c| e[l][D * i + c]);
                ej += &ei * &ji;
                let cin = nalgebra::DMatrix::<f64>::from_fn(D, D, |a, b| refs[i].cin[(a, b)]);
                ecin += &ei * cin * ei.transpose();
            }
            let corr = &ej * &vf.cov * ej.transpose();

            acc.add_sym(&loc, |l1, l2| ecin[(l1, l2)] - corr[(l1, l2)]);
        }
        acc.chi2 += vf.chi2;
        acc.ndf += vf.ndf as i64;
    }
    for &pidx in &loc {
        slot[pidx] = -1;
    }
    ok
}

/// Per-row scratch for one track: the free parameters a row depends on.
#[derive(Clone, Debug, Default)]
pub struct RowDerivs {
    /// (start, len) into idx/val per chain row
    pub span: Vec<(u32, u32)>,
    pub idx: Vec<u32>,
    pub val: Vec<f64>,
    pub site: Vec<u32>,
    /// val / v of its row (the rows of E = V^-1 D)
    pub eval: Vec<f64>,
}

/// The block sum_{a in rows1, b in rows2} R_ab e_a e_b^T (l1 x l2 of the two sites'
/// parameters) into blk, R_ab = v_a delta_ab - (H C H^T)_ab. Always inlined: called
/// with literal sizes, its loops unroll.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn pair_block(l1: usize, l2: usize, rows1: (usize, usize), rows2: (usize, usize), span: &[(u32, u32)], e: &[f64], r: impl Fn(usize, usize) -> f64, blk: &mut [[f64; NDOF]; NDOF]) {
    for ra in rows1.0..rows1.1 {
        let ea = &e[span[ra].0 as usize..][..l1];
        let mut t = [0.0f64; NDOF];
        for rb in rows2.0..rows2.1 {
            let w = r(ra, rb);
            let eb = &e[span[rb].0 as usize..][..l2];
            for j in 0..l2 {
                t[j] += w * eb[j];
            }
        }
        for i in 0..l1 {
            for j in 0..l2 {
                blk[i][j] += ea[i] * t[j];
            }
        }
    }
}

/// Add one fitted track (in `ws`) to `acc`. `local`: drop the cross terms
/// between different sites (the 'local' method, for comparison).
/// Returns false if a derivative could not be formed (track parallel to a plane).
pub fn accumulate_track<const D: usize>(det: &crate::geometry::Detector, spec: &AlignSpec, ws: &mut Workspace<D>, local: bool, scratch: &mut RowDerivs, acc: &mut Accum) -> bool {
    accumulate_track_with(det, spec, ws, local, scratch, acc, None, None)
}

/// `accumulate_track`, with `extra` = (D_p rows, Delta): H C H^T_ab += D_a Delta D_b^T
/// for the rows of this track before M is formed (a vertex's same-track part); `vtx` =
/// (reference, dp): the track's reference state moved by dp in its vertex, for the
/// moving-scatterer term (`scatterers::gradient_terms`).
#[allow(clippy::too_many_arguments)]
pub fn accumulate_track_with<const D: usize>(
    det: &crate::geometry::Detector,
    spec: &AlignSpec,
    ws: &mut Workspace<D>,
    local: bool,
    scratch: &mut RowDerivs,
    acc: &mut Accum,
    extra: Option<(&[Vecd<D>], &crate::kalman::Matd<D>)>,
    vtx: Option<(&crate::vertex::TrackRef<D>, &Vecd<D>)>,
) -> bool {
    scratch.span.clear();
    scratch.idx.clear();
    scratch.val.clear();
    scratch.site.clear();
    let nr = ws.chain.rows.len();
    let mut any = false;
    for (s, site) in ws.sites.iter().enumerate() {
        let (ra, rb) = ws.chain.site_rows[s];
        if ra == rb {
            continue;
        }
        let al = spec.plane_alignable[site.plane];
        let mut dd = [[0.0; NDOF]; 2];
        let mut have = false;
        if al >= 0 {
            let pl = &det.planes[site.plane];
            let x = ws.sm.x[s];
            match derivative(pl, pl.kind.unwrap(), [x[0], x[1], x[2], x[3]], site.z, &spec.frame_origin[al as usize], &spec.frame_axes[al as usize], &mut dd) {
                Some(_) => have = true,
                None => return false,
            }
            acc.hits[al as usize] += 1;
        }
        for c in 0..(rb - ra) as usize {
            let start = scratch.idx.len() as u32;
            if have {
                // the rows of a site share one parameter list (the M blocks below are per
                // site pair): with several rows keep zeros too; a single row drops them
                let single = rb - ra == 1;
                for k in 0..NDOF {
                    let p = spec.par_index[al as usize][k];
                    if p >= 0 && !(single && dd[c][k] == 0.0) {
                        scratch.idx.push(p as u32);
                        scratch.val.push(dd[c][k]);
                        any = true;
                    }
                }
            }
            scratch.span.push((start, scratch.idx.len() as u32 - start));
            scratch.site.push(s as u32);
        }
    }
    acc.chi2 += ws.sm.chi2;
    acc.ndf += nr as i64 - D as i64;
    acc.tracks += 1;
    if !any {
        return true;
    }
    let res: Vec<f64> = (0..nr).map(|a| ws.residual(a, scratch.site[a] as usize).0).collect();
    // the kinks that move with their sensors, and the marginal correction (section 8)
    let bacc = &mut acc.b;
    if !crate::scatterers::gradient_terms(&det.planes, det.field.as_ref(), spec, ws, &res, spec.gradient, vtx, &mut |p, extra, expect| bacc[p] += extra - expect) {
        return false;
    }
    ws.compute_hch();
    if let Some((dp, delta)) = extra {
        let t: Vec<Vecd<D>> = dp.iter().map(|d| delta * d).collect();
        for a in 0..nr {
            for b in 0..nr {
                ws.hch[a * nr + b] += dp[a].dot(&t[b]);
            }
        }
    }

    // E = V^-1 D (row a scaled by 1/v_a); b += E_a r_a
    scratch.eval.clear();
    for a in 0..nr {
        let (sa, la) = scratch.span[a];
        let inv_v = 1.0 / ws.chain.rows[a].v;
        for i in sa..sa + la {
            let e = scratch.val[i as usize] * inv_v;
            scratch.eval.push(e);
            acc.b[scratch.idx[i as usize] as usize] += e * res[a];
        }
    }
    // M += D^T V^-1 R V^-1 D = E^T R E, R = V - H C H^T, one 6x6 (at most) block per
    // pair of sites: B_12 = sum_{a in site 1, b in site 2} R_ab e_a e_b^T, scattered once.
    let mut groups: Vec<(usize, usize)> = Vec::new();
    let mut a = 0;
    while a < nr {
        let mut b = a + 1;
        while b < nr && scratch.site[b] == scratch.site[a] {
            b += 1;
        }
        if scratch.span[a].1 > 0 {
            groups.push((a, b));
        }
        a = b;
    }
    let (hch, rows) = (&ws.hch, &ws.chain.rows);
    let r = |ra: usize, rb: usize| if ra == rb { rows[ra].v } else { 0.0 } - hch[ra * nr + rb];
    let (span, e) = (&scratch.span[..], &scratch.eval[..]);
    for (g1, &(a0, a1)) in groups.iter().enumerate() {
        let (s1, l1) = scratch.span[a0];
        let (s1, l1) = (s1 as usize, l1 as usize);
        for &(b0, b1) in &groups[g1..] {
            if local && scratch.site[b0] != scratch.site[a0] {
                continue;
            }
            let (s2, l2) = scratch.span[b0];
            let (s2, l2) = (s2 as usize, l2 as usize);
            let mut blk = [[0.0f64; NDOF]; NDOF];
            let (r1, r2) = ((a0, a1), (b0, b1));
            // the common sizes with literal arguments, so the loops unroll (an R sensor
            // with Tx, Ty, Rz has 2 non-zero derivatives, a phi sensor 3, a pixel plane
            // with six dofs 6)
            macro_rules! sizes {
                ($(($a:literal, $b:literal)),*) => {
                    match (l1, l2) {
                        $(($a, $b) => pair_block($a, $b, r1, r2, span, e, r, &mut blk),)*
                        _ => pair_block(l1, l2, r1, r2, span, e, r, &mut blk),
                    }
                };
            }
            sizes!((1, 1), (1, 2), (1, 3), (2, 1), (2, 2), (2, 3), (3, 1), (3, 2), (3, 3), (6, 6));
            acc.add_block(&scratch.idx[s1..s1 + l1], &scratch.idx[s2..s2 + l2], &blk, a0 == b0);
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A layout of `dims.len()` alignables, parameters numbered by alignable (or interleaved).
    fn layout(dims: &[usize], interleaved: bool) -> BlockLayout {
        let n: usize = dims.iter().sum();
        let mut perm: Vec<i32> = (0..n as i32).collect();
        if interleaved {
            perm.reverse();
            perm.rotate_left(n / 3);
        }
        let mut k = 0;
        let par_index = dims
            .iter()
            .map(|&d| {
                std::array::from_fn(|j| {
                    if j < d {
                        k += 1;
                        perm[k - 1]
                    } else {
                        -1
                    }
                })
            })
            .collect();
        let nal = dims.len();
        let spec = AlignSpec { plane_alignable: vec![], frame_origin: vec![Vector3::zeros(); nal], frame_axes: vec![Matrix3::identity(); nal], par_index, n_par: n, gradient: Default::default() };
        BlockLayout::new(&spec).unwrap()
    }

    #[test]
    fn block_sparse_sums_every_entry_in_emission_order_whatever_the_chunks() {
        for interleaved in [false, true] {
            let dims = [2, 3, 1, 6, 2, 4, 1];
            let l = std::sync::Arc::new(layout(&dims, interleaved));
            let n = l.n_par;
            // random blocks (a <= b), some repeated
            let mut seed = 12345u64;
            let mut rnd = || {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (seed >> 11) as f64 / (1u64 << 53) as f64
            };
            let mut blocks: Vec<(u32, u32, Vec<f64>)> = Vec::new();
            for _ in 0..400 {
                let (x, y) = ((rnd() * 7.0) as u32, (rnd() * 7.0) as u32);
                let (a, b) = (x.min(y), x.max(y));
                let vals = (0..dims[a as usize] * dims[b as usize]).map(|_| rnd() - 0.5).collect();
                blocks.push((a, b, vals));
            }
            // reference: the dense sums in emission order, both triangles
            let mut dense = vec![0.0f64; n * n];
            for (a, b, v) in &blocks {
                let (pa, pb) = (&l.dofs[*a as usize], &l.dofs[*b as usize]);
                for (i, &p) in pa.iter().enumerate() {
                    for (j, &q) in pb.iter().enumerate() {
                        dense[p as usize * n + q as usize] += v[i * pb.len() + j];
                        if a != b {
                            dense[q as usize * n + p as usize] += v[i * pb.len() + j];
                        }
                    }
                }
            }
            let mut results = Vec::new();
            for (chunk, wave) in [(400, 1), (1, 1), (7, 3), (64, 2)] {
                let mut total = SparseM::new(l.clone());
                for w in blocks.chunks(chunk * wave) {
                    let parts: Vec<SparseM> = w
                        .chunks(chunk)
                        .map(|c| {
                            let mut s = SparseM::new(l.clone());
                            for (a, b, v) in c {
                                SparseM::emit(&mut s.recs, *a, *b, v);
                            }
                            s
                        })
                        .collect();
                    total.merge(&parts.iter().collect::<Vec<_>>());
                }
                results.push(total.to_csr());
            }
            let (ip, ix, vx) = &results[0];
            for r in &results[1..] {
                assert_eq!(&results[0], r);
            }
            for p in 0..n {
                let row = &ix[ip[p] as usize..ip[p + 1] as usize];
                assert!(row.windows(2).all(|w| w[0] < w[1]), "row {p} not sorted");
                for k in ip[p] as usize..ip[p + 1] as usize {
                    assert_eq!(vx[k], dense[p * n + ix[k] as usize], "({p}, {})", ix[k]);
                }
            }
            // every dense entry is stored
            let nnz_dense = dense.iter().filter(|&&x| x != 0.0).count();
            assert_eq!(vx.iter().filter(|&&x| x != 0.0).count(), nnz_dense);
        }
    }

    #[test]
    fn block_layout_rejects_shared_parameters() {
        let mut spec = AlignSpec { plane_alignable: vec![], frame_origin: vec![Vector3::zeros(); 2], frame_axes: vec![Matrix3::identity(); 2], par_index: vec![[0, 1, -1, -1, -1, -1], [2, 1, -1, -1, -1, -1]], n_par: 3, gradient: Default::default() };
        assert!(BlockLayout::new(&spec).unwrap_err().contains("parameter 1 belongs to two"));
        spec.par_index[1][1] = -1;
        assert!(BlockLayout::new(&spec).is_ok());
    }
}
