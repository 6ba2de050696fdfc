//! The normal equations b, M summed over tracks: dense (row-major, upper triangle
//! while summing) or block-sparse (blocks per pair of alignables, summed in track
//! order whatever the threads), and the sparse M as CSR for the solvers.

use super::{AlignSpec, NDOF};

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

/// Off-diagonal entries of the sparse M below NOISE sqrt(M_ii M_jj) are dropped (`SparseM::to_csr`):
/// about 45 rounding errors of a unit-diagonal matrix, far above the 1e-18 that vanishing
/// couplings leave and far below any coupling that moves a result.
pub const NOISE: f64 = 1e-14;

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

/// Values per page of a partition's block arena: pages of fixed size, so that the arena
/// holds at most one partly filled page beyond its blocks (a growing Vec held up to twice
/// them: 256 MB for 152 MB of blocks on a 34k-parameter tracker).
const PAGE: usize = 1 << 13;

/// The summed blocks of one partition: key -> offset of the row-major block in the
/// paged arena (page offset / PAGE, at offset % PAGE in it; a block never spans pages).
#[derive(Clone, Debug, Default)]
pub struct BlockStore {
    map: std::collections::HashMap<u64, usize, FastHash>,
    pages: Vec<Vec<f64>>,
}

impl BlockStore {
    fn add_records(&mut self, r: &Records, layout: &BlockLayout) {
        let BlockStore { map, pages } = self;
        let mut o = 0;
        for &k in &r.keys {
            let sz = layout.dim((k >> 32) as u32) * layout.dim(k as u32);
            let off = *map.entry(k).or_insert_with(|| {
                if pages.last().is_none_or(|p| p.len() + sz > PAGE) {
                    pages.push(Vec::with_capacity(PAGE));
                }
                let last = pages.len() - 1;
                let page = &mut pages[last];
                let off = last * PAGE + page.len();
                page.resize(page.len() + sz, 0.0);
                off
            });
            for (x, v) in pages[off / PAGE][off % PAGE..][..sz].iter_mut().zip(&r.vals[o..o + sz]) {
                *x += v;
            }
            o += sz;
        }
    }

    /// The block of `sz` values at offset `off`.
    #[inline]
    fn block(&self, off: usize, sz: usize) -> &[f64] {
        &self.pages[off / PAGE][off % PAGE..][..sz]
    }

    /// The arena's extent in values (pages times PAGE).
    fn extent(&self) -> usize {
        self.pages.len() * PAGE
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
    pub(super) recs: Vec<Records>,
    store: Vec<BlockStore>,
}

impl SparseM {
    pub fn new(layout: std::sync::Arc<BlockLayout>) -> SparseM {
        let parts = layout.dofs.len().clamp(1, PARTS);
        SparseM { layout, recs: vec![Records::default(); parts], store: vec![BlockStore::default(); parts] }
    }

    /// A chunk partial that reuses emptied record buffers (no fresh pages per chunk).
    pub(super) fn with_records(layout: std::sync::Arc<BlockLayout>, recs: Vec<Records>) -> SparseM {
        SparseM { layout, recs, store: Vec::new() }
    }

    /// The record buffers, emptied, for `with_records`.
    pub(super) fn take_records(&mut self) -> Vec<Records> {
        let mut r = std::mem::take(&mut self.recs);
        for x in &mut r {
            x.keys.clear();
            x.vals.clear();
        }
        r
    }

    /// Emit the row-major block (a, b), a <= b.
    #[inline]
    pub(super) fn emit(recs: &mut [Records], a: u32, b: u32, vals: &[f64]) {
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
    /// columns increasing within a row; the entries of the blocks coupled by some track,
    /// except those below `NOISE` sqrt(M_ii M_jj) (off the diagonal): the rounding noise of
    /// couplings that vanish, e.g. Tx against Ty when x and y decouple, which a split-path
    /// fit's rotation into the kink axes leaves at 1e-18 of the diagonal. Without them a
    /// factorisation sees the decoupled systems apart (a quarter of the work).
    /// Consumes the store: its hash maps are freed once the block rows are listed, so that
    /// the peak is the arenas, the block list and the CSR arrays.
    pub fn to_csr(mut self) -> (Vec<i64>, Vec<i32>, Vec<f64>) {
        use rayon::prelude::*;
        self.recs = Vec::new();
        let first: Vec<u32> = self.layout.dofs.iter().map(|d| d.first().copied().unwrap_or(0)).collect();
        // the usual numbering: each alignable's parameters a contiguous range, in alignable
        // order. Then the upper triangle is the blocks (a, b >= a) as stored: it is built
        // first (half the entries beside the arenas), the arenas freed, and the full
        // matrix made from it (with the paged arenas: `kfalign align` on 34k parameters peaked at 0.96 GB, 1.22 before)
        let contiguous = self.layout.dofs.iter().all(|d| d.windows(2).all(|w| w[1] == w[0] + 1));
        let upper = contiguous && {
            let firsts: Vec<u32> = self.layout.dofs.iter().filter(|d| !d.is_empty()).map(|d| d[0]).collect();
            firsts.windows(2).all(|w| w[1] > w[0])
        };
        let (cnt, rows) = self.block_rows(&first, upper);
        for st in &mut self.store {
            st.map = Default::default();
        }
        let l = &*self.layout;
        let (nal, parts) = (l.dofs.len(), self.store.len());
        // the diagonal, from the diagonal blocks
        let mut diag = vec![0.0f64; l.n_par];
        for a in 0..nal {
            let na = l.dim(a as u32);
            for e in rows[cnt[a]..cnt[a + 1]].iter().filter(|e| e[0] as usize == a) {
                let blk = self.store[a % parts].block(e[1] as usize, na * na);
                for (i, &p) in l.dofs[a].iter().enumerate() {
                    diag[p as usize] = blk[i * na + i].abs().sqrt();
                }
            }
        }
        // each kept entry of block row a in order: put(row i of a, column, value)
        let walk = |a: usize, put: &mut dyn FnMut(usize, u32, f64)| {
            let na = l.dim(a as u32);
            for e in &rows[cnt[a]..cnt[a + 1]] {
                // block (a, b) is stored as (min, max) in the partition of the smaller
                let (b, off) = (e[0], e[1] as usize);
                let (part, tr) = ((b as usize).min(a) % parts, (b as usize) < a);
                let qs = &l.dofs[b as usize];
                let nb = qs.len();
                let blk = self.store[part].block(off, na * nb);
                for (i, &p) in l.dofs[a].iter().enumerate() {
                    let dp = diag[p as usize] * NOISE;
                    // the upper triangle only: a diagonal block from its diagonal on
                    let j0 = if upper && b as usize == a { i } else { 0 };
                    for (j, &q) in qs.iter().enumerate().skip(j0) {
                        // stored (a, b) is row-major na x nb; transposed: stored (b, a) is nb x na;
                        // a diagonal block by its upper triangle (as the dense M: exactly symmetric)
                        let v = if tr || (b as usize == a && j < i) { blk[j * na + i] } else { blk[i * nb + j] };
                        if p == q || v.abs() > dp * diag[q as usize] {
                            put(i, q, v);
                        }
                    }
                }
            }
        };
        // the rows' lengths, then the rows
        let lens: Vec<[u32; NDOF]> = (0..nal).into_par_iter().map(|a| {
            let mut c = [0u32; NDOF];
            walk(a, &mut |i, _, _| c[i] += 1);
            c
        }).collect();
        let mut indptr = vec![0i64; l.n_par + 1];
        for (dofs, len) in l.dofs.iter().zip(&lens) {
            for (&p, &c) in dofs.iter().zip(len) {
                indptr[p as usize + 1] = c as i64;
            }
        }
        for p in 0..l.n_par {
            indptr[p + 1] += indptr[p];
        }
        let nnz = indptr[l.n_par] as usize;
        let mut idx = vec![0i32; nnz];
        let mut val = vec![0.0f64; nnz];
        // the rows of alignable a into idx/val, row i starting at row_start(i)
        let fill = |a: usize, idx: &mut [i32], val: &mut [f64], row_start: &dyn Fn(usize) -> usize| {
            let mut o: [usize; NDOF] = std::array::from_fn(|i| if i < l.dim(a as u32) { row_start(i) } else { 0 });
            walk(a, &mut |i, q, v| {
                idx[o[i]] = q as i32;
                val[o[i]] = v;
                o[i] += 1;
            });
        };
        if contiguous {
            // each alignable's parameters are a contiguous range (the usual numbering): its rows
            // are one contiguous piece of the output, filled in parallel, columns increasing
            let mut order: Vec<usize> = (0..nal).filter(|&a| !l.dofs[a].is_empty()).collect();
            order.sort_unstable_by_key(|&a| first[a]);
            let base = |a: usize| indptr[first[a] as usize] as usize;
            let len = |a: usize| indptr[first[a] as usize + l.dofs[a].len()] as usize - base(a);
            let lens: Vec<usize> = order.iter().map(|&a| len(a)).collect();
            let ip = split_lengths(&mut idx, lens.iter().copied());
            let vp = split_lengths(&mut val, lens.iter().copied());
            order.into_par_iter().zip(ip).zip(vp).for_each(|((a, ix), vx)| {
                let (f, b0) = (first[a] as usize, base(a));
                fill(a, ix, vx, &|i| indptr[f + i] as usize - b0);
            });
            if upper {
                drop(rows);
                drop(std::mem::take(&mut self.store));
                return full_from_upper(&indptr, &idx, &val);
            }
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

    /// Per block row its blocks in the order of their columns' first parameters: (column
    /// alignable, offset in its partition), block row a being rows[cnt[a]..cnt[a + 1]]
    /// (the partition and whether the stored block is the transpose follow from a and b).
    /// `upper`: block row a only with its blocks (a, b >= a), as stored.
    fn block_rows(&self, first: &[u32], upper: bool) -> (Vec<usize>, Vec<[u32; 2]>) {
        use rayon::prelude::*;
        let nal = self.layout.dofs.len();
        let mut cnt = vec![0usize; nal + 1];
        for st in &self.store {
            assert!(st.extent() <= u32::MAX as usize, "sparse M: a partition of the block store exceeds 2^32 values");
            for &k in st.map.keys() {
                let (a, b) = ((k >> 32) as usize, (k as u32) as usize);
                cnt[a + 1] += 1;
                if a != b && !upper {
                    cnt[b + 1] += 1;
                }
            }
        }
        for a in 0..nal {
            cnt[a + 1] += cnt[a];
        }
        let mut pos = cnt.clone();
        let mut rows: Vec<[u32; 2]> = vec![[0; 2]; cnt[nal]];
        for st in &self.store {
            for (&k, &off) in &st.map {
                let (a, b) = ((k >> 32) as u32, k as u32);
                rows[pos[a as usize]] = [b, off as u32];
                pos[a as usize] += 1;
                if a != b && !upper {
                    rows[pos[b as usize]] = [a, off as u32];
                    pos[b as usize] += 1;
                }
            }
        }
        drop(pos);
        split_lengths(&mut rows, (0..nal).map(|a| cnt[a + 1] - cnt[a])).into_par_iter().for_each(|r| r.sort_unstable_by_key(|e| first[e[0] as usize]));
        (cnt, rows)
    }
}

/// The full symmetric CSR from its upper triangle (rows with their columns >= the row,
/// increasing): row p is the transposed entries of the rows above it, in row order, then
/// its own; one pass in row order, since a row's lower part is complete once the rows
/// above it are done.
fn full_from_upper(ipu: &[i64], idu: &[i32], vau: &[f64]) -> (Vec<i64>, Vec<i32>, Vec<f64>) {
    let n = ipu.len() - 1;
    let mut lower = vec![0i64; n];
    for p in 0..n {
        for &q in &idu[ipu[p] as usize..ipu[p + 1] as usize] {
            if q as usize > p {
                lower[q as usize] += 1;
            }
        }
    }
    let mut indptr = vec![0i64; n + 1];
    for p in 0..n {
        indptr[p + 1] = indptr[p] + lower[p] + ipu[p + 1] - ipu[p];
    }
    let nnz = indptr[n] as usize;
    let (mut idx, mut val) = (vec![0i32; nnz], vec![0.0f64; nnz]);
    // pos[p]: the next free place of row p's lower part
    let mut pos: Vec<usize> = indptr[..n].iter().map(|&x| x as usize).collect();
    for p in 0..n {
        let (s, e) = (ipu[p] as usize, ipu[p + 1] as usize);
        let o = pos[p];
        idx[o..o + e - s].copy_from_slice(&idu[s..e]);
        val[o..o + e - s].copy_from_slice(&vau[s..e]);
        for (&q, &v) in idu[s..e].iter().zip(&vau[s..e]) {
            let q = q as usize;
            if q > p {
                idx[pos[q]] = p as i32;
                val[pos[q]] = v;
                pos[q] += 1;
            }
        }
    }
    (indptr, idx, val)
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

/// m[r0 + i][c0 + j] += blk[i][j] for i < nrow, j < L (L <= NDOF).
#[inline(always)]
fn add_rect<const L: usize>(m: &mut [f64], n: usize, r0: usize, nrow: usize, c0: usize, blk: &[[f64; NDOF]; NDOF]) {
    for (i, bi) in blk.iter().enumerate().take(nrow) {
        let row: &mut [f64; L] = (&mut m[(r0 + i) * n + c0..][..L]).try_into().unwrap();
        for j in 0..L {
            row[j] += bi[j];
        }
    }
}

/// m[r0 + j][c0 + i] += blk[i][j] for j < nrow, i < L: the block of the lower triangle.
#[inline(always)]
fn add_rect_t<const L: usize>(m: &mut [f64], n: usize, r0: usize, nrow: usize, c0: usize, blk: &[[f64; NDOF]; NDOF]) {
    for j in 0..nrow {
        let row: &mut [f64; L] = (&mut m[(r0 + j) * n + c0..][..L]).try_into().unwrap();
        for i in 0..L {
            row[i] += blk[i][j];
        }
    }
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
    pub(super) fn add_block(&mut self, pa: &[u32], pb: &[u32], blk: &[[f64; NDOF]; NDOF], diag: bool) {
        let n = self.n;
        let Some(sp) = &mut self.sparse else {
            // upper triangle: (p, q) and (q, p) are one entry (twice on the diagonal)
            let m = &mut self.m[..];
            let (la, lb) = (pa.len(), pb.len());
            if la == 0 || lb == 0 {
                return;
            }
            // an alignable's free dofs have consecutive indices: then the block is a dense
            // rectangle of the triangle (two different alignables) or its own triangle
            let run = |v: &[u32]| v.windows(2).all(|w| w[1] == w[0] + 1);
            if run(pa) && run(pb) {
                let (a0, b0) = (pa[0] as usize, pb[0] as usize);
                if diag && a0 == b0 {
                    for (i, bi) in blk.iter().enumerate().take(la) {
                        let row = &mut m[(a0 + i) * n + a0 + i..][..la - i];
                        for (x, &v) in row.iter_mut().zip(&bi[i..la]) {
                            *x += v;
                        }
                    }
                    return;
                }
                // rows of a literal length (an alignable's free dofs), so the adds unroll
                macro_rules! rect {
                    ($f:ident, $r0:expr, $c0:expr, $nrow:expr, $ncol:expr) => {
                        match $ncol {
                            1 => $f::<1>(m, n, $r0, $nrow, $c0, blk),
                            2 => $f::<2>(m, n, $r0, $nrow, $c0, blk),
                            3 => $f::<3>(m, n, $r0, $nrow, $c0, blk),
                            4 => $f::<4>(m, n, $r0, $nrow, $c0, blk),
                            5 => $f::<5>(m, n, $r0, $nrow, $c0, blk),
                            _ => $f::<NDOF>(m, n, $r0, $nrow, $c0, blk),
                        }
                    };
                }
                if !diag && a0 + la <= b0 {
                    rect!(add_rect, a0, b0, la, lb);
                    return;
                }
                if !diag && b0 + lb <= a0 {
                    rect!(add_rect_t, b0, a0, lb, la);
                    return;
                }
            }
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
    pub(super) fn add_sym(&mut self, loc: &[usize], f: impl Fn(usize, usize) -> f64) {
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

