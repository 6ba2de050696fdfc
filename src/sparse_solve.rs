//! Sparse symmetric LDL^T of the bordered alignment system [[M + S, G^T], [G, 0]]
//! (ordered by faer's AMD or METIS's nested dissection, faer's supernodal symbolic
//! analysis, the numeric factorisation in src/sparse_factor.rs). The system is indefinite; pivots are
//! factorised without pivoting, with dynamic regularisation (a pivot of the wrong
//! sign or below `eps` in magnitude becomes +-`delta`, the sign given per row:
//! + for parameters, - for constraints). Iterative refinement against the
//! unregularised matrix then recovers the exact solution.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::supernodal::SupernodalLdltRef;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LdltRef, SymbolicCholesky, SymbolicCholeskyRaw,
    SymmetricOrdering,
};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::SymbolicSparseColMatRef;
use faer::{Conj, MatMut, Par, Side};
use rayon::prelude::*;

/// The factorisation together with the full matrix (for the refinement residuals).
pub struct SparseLdlt {
    pub(crate) n: usize,
    /// the lower triangle of the matrix in the factor's order (CSC: P K P^T, row k being
    /// the original row perm_fwd[k]), for the refinement residuals
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    vals: Vec<f64>,
    pub(crate) symbolic: SymbolicCholesky<usize>,
    /// L (D on its diagonal), or Z = K^-1 on L's pattern after `selected_inversion`
    pub(crate) l_values: Vec<f64>,
    /// D in the factor's (permuted) order
    pub(crate) pivots: Vec<f64>,
    n_regularized: usize,
    pub(crate) par: Par,
    /// the factor has been replaced by the selected inverse (src/selinv.rs)
    pub(crate) inverted: bool,
    /// seconds: ordering + symbolic analysis, numeric factorisation
    timings: (f64, f64),
}

fn check_csc(n: usize, col_ptr: &[usize], row_idx: &[usize], vals: &[f64]) -> Result<(), String> {
    if col_ptr.len() != n + 1 || col_ptr[0] != 0 {
        return Err(format!("indptr: length {} (expected {}) or first entry not 0", col_ptr.len(), n + 1));
    }
    if col_ptr.windows(2).any(|w| w[1] < w[0]) || col_ptr[n] != row_idx.len() || vals.len() != row_idx.len() {
        return Err("indptr must not decrease and end at the number of entries (= len(indices) = len(data))".into());
    }
    if let Some(&r) = row_idx.iter().find(|&&r| r >= n) {
        return Err(format!("row index {r} out of range (n = {n})"));
    }
    if !vals.iter().all(|v| v.is_finite()) {
        return Err("the matrix has non-finite entries".into());
    }
    Ok(())
}

/// The fill-reducing ordering of the factorisation.
#[derive(Clone, Debug)]
pub enum Ordering {
    /// faer's AMD on the whole matrix
    Amd,
    /// AMD on the leading n - k rows, the last k rows (the constraints) eliminated last, in
    /// their order: a null mode of M that a constraint removes then gives the last pivot of
    /// M's block, so that a regularised pivot is an exact rank-one change of the matrix
    AmdLast(usize),
    /// AmdLast with AMD's dense-row threshold (rows of degree above dense * sqrt(n) are
    /// ordered last; faer's default 10)
    AmdLastDense(usize, f64),
    /// a given permutation: perm[k] = the original index of the factor's row k
    Custom(Vec<usize>),
    /// nested dissection (METIS_NodeND) of the leading n - k rows' graph, the last k rows
    /// (the constraints) eliminated last, as in AmdLast
    NdLast(usize),
}

/// Held around each METIS call (see `nd_leading`).
static METIS_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Nested dissection (METIS, vendored by metis-sys) of the graph of the leading `m` rows of
/// the lower triangle (lcp, lri), the rest appended in order: (forward, inverse).
fn nd_leading(n: usize, m: usize, lcp: &[usize], lri: &[usize]) -> Result<(Vec<usize>, Vec<usize>), String> {
    use metis_sys as ms;
    if m > i32::MAX as usize {
        return Err(format!("nested dissection: {m} rows is more than METIS takes"));
    }
    // the symmetric adjacency without self loops, CSR with i32 indices (METIS's idx_t)
    let mut deg = vec![0usize; m + 1];
    for j in 0..m {
        for &r in &lri[lcp[j]..lcp[j + 1]] {
            if r < m && r != j {
                deg[j + 1] += 1;
                deg[r + 1] += 1;
            }
        }
    }
    for j in 0..m {
        deg[j + 1] += deg[j];
    }
    if deg[m] > i32::MAX as usize {
        return Err(format!("nested dissection: {} adjacencies is more than METIS takes", deg[m]));
    }
    let mut pos: Vec<usize> = deg[..m].to_vec();
    let mut adj = vec![0 as ms::idx_t; deg[m]];
    for j in 0..m {
        for &r in &lri[lcp[j]..lcp[j + 1]] {
            if r < m && r != j {
                adj[pos[j]] = r as ms::idx_t;
                pos[j] += 1;
                adj[pos[r]] = j as ms::idx_t;
                pos[r] += 1;
            }
        }
    }
    drop(pos);
    // the connected components (numbered by their first row); those that are the same graph
    // (each numbered in increasing row order, the adjacency sorted) share one ordering: a
    // tracker's x and y systems, which nothing couples, are usually two such copies, and
    // METIS's time is half of it
    let mut comp = vec![usize::MAX; m];
    let mut members: Vec<Vec<usize>> = Vec::new();
    let mut todo = Vec::new();
    for v0 in 0..m {
        if comp[v0] != usize::MAX {
            continue;
        }
        let c = members.len();
        comp[v0] = c;
        todo.push(v0);
        let mut mem = Vec::new();
        while let Some(v) = todo.pop() {
            mem.push(v);
            for &w in &adj[deg[v]..deg[v + 1]] {
                let w = w as usize;
                if comp[w] == usize::MAX {
                    comp[w] = c;
                    todo.push(w);
                }
            }
        }
        mem.sort_unstable();
        members.push(mem);
    }
    let order: Vec<usize> = if members.len() == 1 {
        let xadj: Vec<ms::idx_t> = deg.iter().map(|&d| d as ms::idx_t).collect();
        drop(deg);
        metis_node_nd(xadj, adj)?
    } else {
        let mut local = vec![0usize; m];
        for mem in &members {
            for (k, &v) in mem.iter().enumerate() {
                local[v] = k;
            }
        }
        // a component's graph in its own numbering: (xadj, adjncy)
        let graph = |mem: &[usize]| -> (Vec<ms::idx_t>, Vec<ms::idx_t>) {
            let mut x = Vec::with_capacity(mem.len() + 1);
            let mut a = Vec::new();
            x.push(0 as ms::idx_t);
            for &v in mem {
                let at = a.len();
                a.extend(adj[deg[v]..deg[v + 1]].iter().map(|&w| local[w as usize] as ms::idx_t));
                a[at..].sort_unstable();
                x.push(a.len() as ms::idx_t);
            }
            (x, a)
        };
        // the same graph, one ordering (keyed by the graph itself)
        let mut orders: Vec<std::rc::Rc<Vec<usize>>> = Vec::with_capacity(members.len());
        let mut seen: std::collections::HashMap<(Vec<ms::idx_t>, Vec<ms::idx_t>), usize> = Default::default();
        for mem in &members {
            let g = graph(mem);
            let o = match seen.get(&g) {
                Some(&c) => orders[c].clone(),
                None => {
                    let o = if mem.len() < 3 { (0..mem.len()).collect() } else { metis_node_nd(g.0.clone(), g.1.clone())? };
                    seen.insert(g, orders.len());
                    std::rc::Rc::new(o)
                }
            };
            orders.push(o);
        }
        drop(seen);
        members.iter().zip(&orders).flat_map(|(mem, o)| o.iter().map(move |&k| mem[k])).collect()
    };
    let mut f = order;
    let mut i = vec![0usize; n];
    for (k, &v) in f.iter().enumerate() {
        i[v] = k;
    }
    f.extend(m..n);
    for (k, x) in i.iter_mut().enumerate().skip(m) {
        *x = k;
    }
    Ok((f, i))
}

/// METIS_NodeND of a graph (CSR, no self loops, symmetric): the fill-reducing order,
/// order[k] = the vertex eliminated k-th.
fn metis_node_nd(mut xadj: Vec<metis_sys::idx_t>, mut adj: Vec<metis_sys::idx_t>) -> Result<Vec<usize>, String> {
    use metis_sys as ms;
    let m = xadj.len() - 1;
    let (mut fwd, mut inv) = (vec![0 as ms::idx_t; m], vec![0 as ms::idx_t; m]);
    if m > 0 {
        let mut opts = [0 as ms::idx_t; ms::METIS_NOPTIONS as usize];
        let mut nv = m as ms::idx_t;
        // one call at a time: GKlib's random numbers are one global state (random.c), so
        // that calls at once would race, and the order change from run to run
        let _one = METIS_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: the arrays have the lengths METIS_NodeND reads and writes (xadj m + 1,
        // adjncy xadj[m], perm and iperm m, options METIS_NOPTIONS); vwgt may be null.
        let rc = unsafe {
            ms::METIS_SetDefaultOptions(opts.as_mut_ptr());
            opts[ms::moptions_et_METIS_OPTION_NUMBERING as usize] = 0;
            ms::METIS_NodeND(&mut nv, xadj.as_mut_ptr(), adj.as_mut_ptr(), std::ptr::null_mut(), opts.as_mut_ptr(), fwd.as_mut_ptr(), inv.as_mut_ptr())
        };
        if rc != ms::rstatus_et_METIS_OK {
            return Err(format!("nested dissection: METIS_NodeND failed (status {rc})"));
        }
    }
    drop(inv);
    Ok(fwd.iter().map(|&x| x as usize).collect())
}

/// AMD of the leading `m` rows of the lower triangle (lcp, lri), the rest appended in order.
fn amd_leading(n: usize, m: usize, lcp: &[usize], lri: &[usize], dense: f64) -> Result<(Vec<usize>, Vec<usize>), String> {
    let mut cp = Vec::with_capacity(m + 1);
    let mut ri = Vec::new();
    cp.push(0usize);
    for j in 0..m {
        for &r in &lri[lcp[j]..lcp[j + 1]] {
            if r < m {
                ri.push(r);
            }
        }
        cp.push(ri.len());
    }
    let mut fwd = vec![0usize; m];
    let mut inv = vec![0usize; m];
    if m > 0 {
        let a = SymbolicSparseColMatRef::new_unsorted_checked(m, m, &cp, None, &ri);
        let req = faer::sparse::linalg::amd::order_maybe_unsorted_scratch::<usize>(m, ri.len());
        let mut mem = MemBuffer::try_new(req).map_err(|_| "out of memory for the ordering".to_string())?;
        let control = faer::sparse::linalg::amd::Control { dense, ..Default::default() };
        faer::sparse::linalg::amd::order_maybe_unsorted(&mut fwd, &mut inv, a, control, MemStack::new(&mut mem))
            .map_err(|e| format!("ordering: {e:?}"))?;
    }
    fwd.extend(m..n);
    inv.extend(m..n);
    Ok((fwd, inv))
}

/// The ordering and symbolic analysis of the lower triangle's pattern (lcp, lri).
fn symbolic_of(n: usize, lcp: &[usize], lri: &[usize], ordering: Ordering) -> Result<SymbolicCholesky<usize>, String> {
    let params = CholeskySymbolicParams {
        supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SUPERNODAL,
        ..Default::default()
    };
    let perms = match ordering {
        // faer's AMD, but as a given order: faer's own path takes AMD's flop count, which is
        // zero for a diagonal matrix, and then picks the simplicial factorisation
        Ordering::Amd => Some(amd_leading(n, n, lcp, lri, 10.0)?),
        Ordering::AmdLast(k) => {
            if k > n {
                return Err(format!("ordering: {k} last rows of {n}"));
            }
            Some(amd_leading(n, n - k, lcp, lri, 10.0)?)
        }
        Ordering::AmdLastDense(k, dense) => {
            if k > n {
                return Err(format!("ordering: {k} last rows of {n}"));
            }
            Some(amd_leading(n, n - k, lcp, lri, dense)?)
        }
        Ordering::NdLast(k) => {
            if k > n {
                return Err(format!("ordering: {k} last rows of {n}"));
            }
            Some(nd_leading(n, n - k, lcp, lri)?)
        }
        Ordering::Custom(fwd) => {
            let mut inv = vec![usize::MAX; n];
            if fwd.len() != n {
                return Err(format!("perm: {} entries, expected {n}", fwd.len()));
            }
            for (k, &i) in fwd.iter().enumerate() {
                if i >= n || inv[i] != usize::MAX {
                    return Err(format!("perm is not a permutation of 0..{n} (entry {k}: {i})"));
                }
                inv[i] = k;
            }
            Some((fwd, inv))
        }
    };
    let ord = match &perms {
        None => SymmetricOrdering::Amd,
        Some((f, i)) => SymmetricOrdering::Custom(faer::perm::PermRef::new_checked(f, i, n)),
    };
    let sym = SymbolicSparseColMatRef::new_unsorted_checked(n, n, lcp, None, lri);
    let symbolic = factorize_symbolic_cholesky(sym, Side::Lower, ord, params)
        .map_err(|e| format!("symbolic factorisation: {e:?}"))?;
    Ok(symbolic)
}

/// The number of values the factor of the lower triangle's pattern (lcp, lri) would hold
/// with this ordering (the ordering and the symbolic analysis alone: a memory estimate).
/// Also returns the flop count of the supernodal factorisation, sum over the supernodes
/// (p columns, r rows below) of p^2 r + p^3 / 3 + r^2 p.
pub fn factor_values(n: usize, lcp: &[usize], lri: &[usize], ordering: Ordering) -> Result<(usize, f64), String> {
    check_csc(n, lcp, lri, &vec![0.0; lri.len()])?;
    let sym = symbolic_of(n, lcp, lri, ordering)?;
    let mut flops = 0.0;
    if let SymbolicCholeskyRaw::Supernodal(s) = sym.raw() {
        for k in 0..s.n_supernodes() {
            let p = (s.supernode_end()[k] - s.supernode_begin()[k]) as f64;
            let r = s.supernode(k).pattern().len() as f64;
            flops += p * p * r + p * p * p / 3.0 + r * r * p;
        }
    }
    Ok((sym.len_val(), flops))
}

impl SparseLdlt {
    /// Factorise the symmetric matrix given in full (both triangles) as CSC, without
    /// duplicate entries. `signs[i]` (+1/-1) is the expected sign of pivot i.
    pub fn factorize(
        n: usize,
        col_ptr: Vec<usize>,
        row_idx: Vec<usize>,
        vals: Vec<f64>,
        signs: &[i8],
        eps: f64,
        delta: f64,
        threads: usize,
    ) -> Result<Self, String> {
        Self::factorize_ordered(n, col_ptr, row_idx, vals, signs, eps, delta, threads, Ordering::Amd)
    }

    /// `factorize` with a chosen fill-reducing ordering.
    #[allow(clippy::too_many_arguments)]
    pub fn factorize_ordered(
        n: usize,
        col_ptr: Vec<usize>,
        row_idx: Vec<usize>,
        vals: Vec<f64>,
        signs: &[i8],
        eps: f64,
        delta: f64,
        threads: usize,
        ordering: Ordering,
    ) -> Result<Self, String> {
        check_csc(n, &col_ptr, &row_idx, &vals)?;
        // the lower triangle, which is what faer reads
        let mut lcp = Vec::with_capacity(n + 1);
        let mut lri = Vec::new();
        let mut lv = Vec::new();
        lcp.push(0usize);
        for j in 0..n {
            for p in col_ptr[j]..col_ptr[j + 1] {
                if row_idx[p] >= j {
                    lri.push(row_idx[p]);
                    lv.push(vals[p]);
                }
            }
            lcp.push(lri.len());
        }
        drop((col_ptr, row_idx, vals));
        Self::factorize_lower(n, lcp, lri, lv, signs, eps, delta, threads, ordering)
    }

    /// The lower triangle (rows >= column) of a full symmetric CSC matrix given as the
    /// index arrays of numpy / scipy (int32 or int64), checked as `factorize` checks it,
    /// without a copy of the full matrix.
    pub fn lower_from_full<I: Copy + Into<i64>>(
        n: usize,
        indptr: &[i64],
        indices: &[I],
        data: &[f64],
    ) -> Result<(Vec<usize>, Vec<usize>, Vec<f64>), String> {
        if indptr.len() != n + 1 || indptr[0] != 0 {
            return Err(format!("indptr: length {} (expected {}) or first entry not 0", indptr.len(), n + 1));
        }
        if indptr.windows(2).any(|w| w[1] < w[0]) || indptr[n] as usize != indices.len() || data.len() != indices.len() {
            return Err("indptr must not decrease and end at the number of entries (= len(indices) = len(data))".into());
        }
        let mut lcp = Vec::with_capacity(n + 1);
        let mut lri = Vec::with_capacity(indices.len() / 2 + n);
        let mut lv = Vec::with_capacity(indices.len() / 2 + n);
        lcp.push(0usize);
        for j in 0..n {
            for p in indptr[j] as usize..indptr[j + 1] as usize {
                let r: i64 = indices[p].into();
                if r < 0 || r as usize >= n {
                    return Err(format!("row index {r} out of range (n = {n})"));
                }
                if !data[p].is_finite() {
                    return Err("the matrix has non-finite entries".into());
                }
                if r as usize >= j {
                    lri.push(r as usize);
                    lv.push(data[p]);
                }
            }
            lcp.push(lri.len());
        }
        Ok((lcp, lri, lv))
    }

    /// `factorize_ordered` of the matrix given by its lower triangle (CSC, rows >= column,
    /// no duplicates).
    #[allow(clippy::too_many_arguments)]
    pub fn factorize_lower(
        n: usize,
        lcp: Vec<usize>,
        lri: Vec<usize>,
        lv: Vec<f64>,
        signs: &[i8],
        eps: f64,
        delta: f64,
        threads: usize,
        ordering: Ordering,
    ) -> Result<Self, String> {
        check_csc(n, &lcp, &lri, &lv)?;
        if lcp.windows(2).enumerate().any(|(j, w)| lri[w[0]..w[1]].iter().any(|&r| r < j)) {
            return Err("factorize_lower: an entry above the diagonal".into());
        }
        let t0 = std::time::Instant::now();
        if signs.len() != n || signs.iter().any(|&s| s != 1 && s != -1) {
            return Err(format!("signs: {} entries of +1/-1 expected, got {}", n, signs.len()));
        }
        if !(eps >= 0.0 && delta > 0.0) {
            return Err(format!("regularisation: eps >= 0 and delta > 0 expected, got {eps}, {delta}"));
        }
        let symbolic = symbolic_of(n, &lcp, &lri, ordering)?;
        let t_order = t0.elapsed().as_secs_f64();
        let par = if threads > 1 { Par::rayon(threads) } else { Par::Seq };
        let sn = match symbolic.raw() {
            SymbolicCholeskyRaw::Supernodal(sn) => sn,
            SymbolicCholeskyRaw::Simplicial(_) => return Err("expected a supernodal factorisation".into()),
        };
        // the matrix and the signs in the factor's order, then the tree-parallel
        // factorisation (src/sparse_factor.rs)
        // (kept in that order for the residuals: one copy of the matrix beside the factor)
        let (lcp, lri, lv, psigns) = match symbolic.perm() {
            Some(perm) => {
                let (fwd, inv) = perm.arrays();
                let (acp, ari, av) = crate::sparse_factor::permute_lower(n, &lcp, &lri, &lv, inv);
                drop((lcp, lri, lv));
                (acp, ari, av, fwd.iter().map(|&i| signs[i]).collect::<Vec<i8>>())
            }
            None => (lcp, lri, lv, signs.to_vec()),
        };
        // (after the permuted copy replaced the matrix: the two copies and the factor are
        // not held at once)
        let mut l_values = Vec::new();
        l_values
            .try_reserve_exact(symbolic.len_val())
            .map_err(|_| format!("out of memory for the factor ({} values)", symbolic.len_val()))?;
        l_values.resize(symbolic.len_val(), 0.0);
        crate::sparse_factor::factorize(sn, &lcp, &lri, &lv, &mut l_values, &psigns, eps, delta, par)?;
        let t_factor = t0.elapsed().as_secs_f64() - t_order;
        let mut pivots = Vec::with_capacity(n);
        match symbolic.raw() {
            SymbolicCholeskyRaw::Supernodal(s) => {
                let f = SupernodalLdltRef::new(s, &l_values);
                for k in 0..s.n_supernodes() {
                    let m = f.supernode(k).val();
                    for i in 0..m.ncols() {
                        pivots.push(m[(i, i)]);
                    }
                }
            }
            SymbolicCholeskyRaw::Simplicial(_) => return Err("expected a supernodal factorisation".into()),
        }
        // a regularised pivot is exactly +-delta
        let n_regularized = pivots.iter().filter(|d| d.abs() == delta).count();
        Ok(Self { n, col_ptr: lcp, row_idx: lri, vals: lv, symbolic, l_values, pivots, n_regularized, par, inverted: false, timings: (t_order, t_factor) })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn n_regularized(&self) -> usize {
        self.n_regularized
    }

    pub fn factor_nnz(&self) -> usize {
        self.l_values.len()
    }

    /// The values the selected inversion holds beside the factor at its largest supernode
    /// (`selinv::supernode_workspace`: Z_RR and Y^T, then Y^T, L_JJ^-1 and a block of
    /// columns); the supernodes inverted at once (`threads` of them) hold less together.
    pub fn selinv_workspace(&self) -> usize {
        match self.symbolic.raw() {
            SymbolicCholeskyRaw::Supernodal(s) => (0..s.n_supernodes())
                .map(|k| crate::selinv::supernode_workspace(s.supernode_end()[k] - s.supernode_begin()[k], s.supernode(k).pattern().len()))
                .max()
                .unwrap_or(0),
            SymbolicCholeskyRaw::Simplicial(_) => 0,
        }
    }

    pub fn pivots(&self) -> &[f64] {
        &self.pivots
    }

    /// the fill-reducing permutation: perm[k] = the original index of the factor's row k
    pub fn perm_fwd(&self) -> Vec<usize> {
        match self.symbolic.perm() {
            Some(p) => p.arrays().0.to_vec(),
            None => (0..self.n).collect(),
        }
    }

    /// seconds spent on (ordering + symbolic analysis, numeric factorisation)
    pub fn timings(&self) -> (f64, f64) {
        self.timings
    }

    pub fn is_inverted(&self) -> bool {
        self.inverted
    }

    /// Let the matrix go (the selected inversion: no solve, hence no residual, after it).
    pub(crate) fn release_matrix(&mut self) {
        (self.col_ptr, self.row_idx, self.vals) = (Vec::new(), Vec::new(), Vec::new());
    }

    /// x <- F^-1 x for the n x k column-major block x (the regularised factor).
    fn apply_factor(&self, x: &mut [f64], k: usize) {
        let f = LdltRef::new(&self.symbolic, &self.l_values);
        let mut mem = MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(k, self.par));
        let x = MatMut::from_column_major_slice_mut(x, self.n, k);
        f.solve_in_place_with_conj(Conj::No, x, self.par, MemStack::new(&mut mem));
    }

    /// r <- b - K x, column by column (parallel over columns: no faer inside), from the
    /// lower triangle in the factor's order: each off-diagonal entry acts twice.
    fn residual(&self, b: &[f64], x: &[f64], r: &mut [f64]) {
        let n = self.n;
        let ident: Vec<usize>;
        let fwd = match self.symbolic.perm() {
            Some(p) => p.arrays().0,
            None => {
                ident = (0..n).collect();
                &ident
            }
        };
        r.par_chunks_mut(n).zip(b.par_chunks(n)).zip(x.par_chunks(n)).for_each(|((r, b), x)| {
            r.copy_from_slice(b);
            for (j, &oj) in fwd.iter().enumerate() {
                let xj = x[oj];
                let mut acc = 0.0;
                for p in self.col_ptr[j]..self.col_ptr[j + 1] {
                    let (i, v) = (self.row_idx[p], self.vals[p]);
                    let oi = fwd[i];
                    r[oi] -= v * xj;
                    if i != j {
                        acc += v * x[oi];
                    }
                }
                r[oj] -= acc;
            }
        });
    }

    /// Solve K X = B (n x k, column-major) with up to `max_refine` refinement steps
    /// against the unregularised K, stopping when the largest column residual
    /// ||b - K x|| / ||b|| is below `tol` or stops falling. Returns X and that residual.
    pub fn solve(&self, b: &[f64], k: usize, max_refine: usize, tol: f64) -> Result<(Vec<f64>, f64), String> {
        let n = self.n;
        if self.inverted {
            return Err("the factor was replaced by the selected inverse (inverse_entries): factorise again to solve".into());
        }
        if b.len() != n * k {
            return Err(format!("right-hand side: {} values, expected {} x {}", b.len(), n, k));
        }
        let mut x = b.to_vec();
        self.apply_factor(&mut x, k);
        if max_refine == 0 {
            return Ok((x, f64::NAN));
        }
        let bnorm: Vec<f64> = b.chunks(n.max(1)).map(|c| c.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-300)).collect();
        let mut r = vec![0.0; n * k];
        let rel = |r: &[f64]| -> f64 {
            r.chunks(n.max(1)).zip(&bnorm).map(|(c, bn)| c.iter().map(|v| v * v).sum::<f64>().sqrt() / bn).fold(0.0, f64::max)
        };
        self.residual(b, &x, &mut r);
        let mut res = rel(&r);
        for _ in 0..max_refine {
            if !(res > tol) {
                break;
            }
            self.apply_factor(&mut r, k);
            let mut xn = x.clone();
            xn.iter_mut().zip(&r).for_each(|(a, d)| *a += d);
            self.residual(b, &xn, &mut r);
            let rn = rel(&r);
            if !(rn < res) {
                break; // stagnation: keep the better iterate
            }
            x = xn;
            res = rn;
        }
        Ok((x, res))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A dense matrix's non-zeros as CSC (both triangles); also the selected inversion's tests.
    pub(crate) fn to_csc(a: &[Vec<f64>]) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let n = a.len();
        let (mut cp, mut ri, mut v) = (vec![0], vec![], vec![]);
        for j in 0..n {
            for i in 0..n {
                if a[i][j] != 0.0 {
                    ri.push(i);
                    v.push(a[i][j]);
                }
            }
            cp.push(ri.len());
        }
        (cp, ri, v)
    }

    #[test]
    fn diagonal_matrices_factorise() {
        // no off-diagonal entry (parameters that nothing couples): supernodal all the same,
        // with every ordering; the solve and the inverse exact
        for n in [1usize, 2, 5] {
            for ordering in [Ordering::Amd, Ordering::AmdLast(0), Ordering::NdLast(0)] {
                let d: Vec<f64> = (0..n).map(|i| 1.0 + i as f64).collect();
                let (cp, ri) = ((0..=n).collect::<Vec<_>>(), (0..n).collect::<Vec<_>>());
                for threads in [1, 2] {
                    let mut f = SparseLdlt::factorize_ordered(n, cp.clone(), ri.clone(), d.clone(), &vec![1i8; n], 1e-10, 1e-8, threads, ordering.clone()).unwrap();
                    let (x, _) = f.solve(&vec![1.0; n], 1, 2, 1e-14).unwrap();
                    assert!(x.iter().zip(&d).all(|(x, d)| (x * d - 1.0).abs() < 1e-15), "{ordering:?}: {x:?}");
                    f.selected_inversion().unwrap();
                    let z = f.inverse_entries(&ri, &ri).unwrap();
                    assert!(z.iter().zip(&d).all(|(z, d)| (z * d - 1.0).abs() < 1e-15), "{ordering:?}: {z:?}");
                }
            }
        }
    }

    #[test]
    fn nested_dissection_of_parts_and_a_constraint() {
        // three parts that nothing couples (two chains with cross links, the same graph, and an
        // isolated row), interleaved in the numbering, bordered by a constraint on the first part only:
        // METIS orders the leading rows (a permutation, each part contiguous), the constraint
        // last; the same order from threads at once; the solve is exact
        let n = 31;
        let part = |i: usize| if i == 30 { 2 } else { i % 2 };
        let mut a = vec![vec![0.0; n + 1]; n + 1];
        for i in 0..n {
            a[i][i] = 4.0;
            for j in i + 1..n {
                if part(i) == part(j) && part(i) < 2 && (j - i == 2 || j - i == 6) {
                    a[i][j] = -1.0;
                    a[j][i] = -1.0;
                }
            }
        }
        for i in (0..n).filter(|&i| part(i) == 0) {
            a[i][n] = 1.0;
            a[n][i] = 1.0;
        }
        let (cp, ri, v) = to_csc(&a);
        let (lcp, lri, _) = SparseLdlt::lower_from_full(n + 1, &cp.iter().map(|&x| x as i64).collect::<Vec<_>>(), &ri.iter().map(|&x| x as i64).collect::<Vec<_>>(), &v).unwrap();
        let (fwd, inv) = nd_leading(n + 1, n, &lcp, &lri).unwrap();
        assert_eq!(fwd[n], n, "the constraint last");
        for (k, &i) in fwd.iter().enumerate() {
            assert_eq!(inv[i], k);
        }
        let parts: Vec<usize> = fwd[..n].iter().map(|&i| part(i)).collect();
        assert_eq!(parts.windows(2).filter(|w| w[0] != w[1]).count(), 2, "each part contiguous: {parts:?}");
        // parts 0 and 1 are the same graph (rows 2k and 2k + 1): one ordering for both
        assert!(fwd[..15].iter().zip(&fwd[15..30]).all(|(a, b)| *b == a + 1), "part 1 not ordered as its copy, part 0: {fwd:?}");
        let again: Vec<Vec<usize>> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..4).map(|_| s.spawn(|| nd_leading(n + 1, n, &lcp, &lri).unwrap().0)).collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert!(again.iter().all(|f| *f == fwd), "the order depends on other calls at once");
        let mut signs = vec![1i8; n];
        signs.push(-1);
        let f = SparseLdlt::factorize_ordered(n + 1, cp, ri, v, &signs, 1e-10, 1e-8, 2, Ordering::NdLast(1)).unwrap();
        let b: Vec<f64> = (0..=n).map(|i| (i as f64 * 0.37).sin()).collect();
        let (x, res) = f.solve(&b, 1, 10, 1e-14).unwrap();
        assert!(res < 1e-13, "residual {res}");
        for i in 0..=n {
            let kx: f64 = (0..=n).map(|j| a[i][j] * x[j]).sum();
            assert!((kx - b[i]).abs() < 1e-12, "row {i}: {kx} vs {}", b[i]);
        }
    }

    #[test]
    fn bordered_singular_m_is_solved_exactly() {
        // M = Laplacian of a chain (null space: the constant vector), one constraint sum(x) = 1.
        let n = 6;
        let mut a = vec![vec![0.0; n + 1]; n + 1];
        for i in 0..n - 1 {
            a[i][i] += 1.0;
            a[i + 1][i + 1] += 1.0;
            a[i][i + 1] -= 1.0;
            a[i + 1][i] -= 1.0;
        }
        for i in 0..n {
            a[i][n] = 1.0;
            a[n][i] = 1.0;
        }
        let (cp, ri, v) = to_csc(&a);
        let mut signs = vec![1i8; n];
        signs.push(-1);
        let f = SparseLdlt::factorize(n + 1, cp, ri, v, &signs, 1e-10, 1e-8, 1).unwrap();
        let mut b: Vec<f64> = (0..n).map(|i| (i as f64) - 2.5).collect();
        b.push(1.0);
        let (x, res) = f.solve(&b, 1, 10, 1e-14).unwrap();
        assert!(res < 1e-13, "residual {res}");
        let s: f64 = x[..n].iter().sum();
        assert!((s - 1.0).abs() < 1e-12);
        for i in 0..=n {
            let kx: f64 = (0..=n).map(|j| a[i][j] * x[j]).sum();
            assert!((kx - b[i]).abs() < 1e-12, "row {i}: {kx} vs {}", b[i]);
        }
    }

    #[test]
    fn singular_system_does_not_refine() {
        // the same M without the constraint: singular; a rhs with a null-space component cannot be matched
        let n = 5;
        let mut a = vec![vec![0.0; n]; n];
        for i in 0..n - 1 {
            a[i][i] += 1.0;
            a[i + 1][i + 1] += 1.0;
            a[i][i + 1] -= 1.0;
            a[i + 1][i] -= 1.0;
        }
        let (cp, ri, v) = to_csc(&a);
        let f = SparseLdlt::factorize(n, cp, ri, v, &vec![1i8; n], 1e-10, 1e-8, 1).unwrap();
        assert!(f.n_regularized() >= 1);
        let b = vec![1.0, 0.0, 0.0, 0.0, 0.0];
        let (_, res) = f.solve(&b, 1, 10, 1e-14).unwrap();
        assert!(res > 1e-3, "residual {res}");
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(SparseLdlt::factorize(2, vec![0, 1], vec![0], vec![1.0], &[1, 1], 0.0, 1e-8, 1).is_err());
        assert!(SparseLdlt::factorize(1, vec![0, 1], vec![3], vec![1.0], &[1], 0.0, 1e-8, 1).is_err());
        assert!(SparseLdlt::factorize(1, vec![0, 1], vec![0], vec![f64::NAN], &[1], 0.0, 1e-8, 1).is_err());
    }
}
