//! The numeric supernodal LDL^T factorisation, left-looking, over the supernodal
//! elimination tree in parallel: a supernode is assembled from the matrix, updated by
//! its descendants' columns (finished before it) and factorised; the subtrees of a
//! node go at once, each supernode as soon as its last child is done. faer's own
//! factorisation goes through the supernodes one after the other, with only the dense
//! kernels in parallel, which most supernodes are too small for (1.35x on two threads
//! for a 34k-parameter tracker).
//!
//! The layout of the values is faer's (`SymbolicSupernodalCholesky`: a supernode's
//! columns, column-major, its own rows then its pattern; D on the diagonal, the upper
//! triangle of the diagonal block zero), so that faer's solves and the selected
//! inversion (src/selinv.rs) read it as they read faer's; the dense block of each
//! supernode is factorised by faer's dense LDL^T with the same dynamic regularisation.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::ldlt::factor::{cholesky_in_place, cholesky_in_place_scratch, LdltRegularization};
use faer::linalg::matmul::triangular::{self as tri, BlockStructure as BS};
use faer::linalg::triangular_solve::solve_unit_lower_triangular_in_place;
use faer::sparse::linalg::cholesky::supernodal::SymbolicSupernodalCholesky;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use std::sync::atomic::{AtomicUsize, Ordering as AO};

/// Columns of a descendant's update formed at once (bounds its buffer at rows x UPD).
#[cfg(not(test))]
const UPD: usize = 256;
#[cfg(test)]
const UPD: usize = 3;

/// The factor's values, shared by the tasks of a tree-parallel pass (the factorisation
/// here, the selected inversion in src/selinv.rs): a task writes only its own
/// supernode's block, and reads only blocks that were finished before it started.
pub(crate) struct Blocks<'a> {
    ptr: *mut f64,
    len: usize,
    _vals: std::marker::PhantomData<&'a mut [f64]>,
}

// SAFETY: access is by disjoint blocks, ordered by the tree (see the users)
unsafe impl Sync for Blocks<'_> {}

impl<'a> Blocks<'a> {
    pub(crate) fn new(vals: &'a mut [f64]) -> Self {
        Blocks { ptr: vals.as_mut_ptr(), len: vals.len(), _vals: std::marker::PhantomData }
    }

    /// SAFETY: nobody writes values[off..off + len] while the slice lives
    pub(crate) unsafe fn get(&self, off: usize, len: usize) -> &[f64] {
        assert!(off + len <= self.len, "block out of the factor");
        std::slice::from_raw_parts(self.ptr.add(off), len)
    }

    /// SAFETY: nobody else reads or writes values[off..off + len] while the slice lives
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn get_mut(&self, off: usize, len: usize) -> &mut [f64] {
        assert!(off + len <= self.len, "block out of the factor");
        std::slice::from_raw_parts_mut(self.ptr.add(off), len)
    }
}

/// The supernodal structure as the tree passes read it: each supernode's columns
/// begin..end, its values' offset cpv, its pattern (rows below its columns, sorted),
/// the supernode owning each column, and its parent (the owner of its first pattern row,
/// numbered after it).
pub(crate) struct Supernodes<'a> {
    pub(crate) begin: &'a [usize],
    pub(crate) end: &'a [usize],
    pub(crate) cpv: &'a [usize],
    pub(crate) patterns: Vec<&'a [usize]>,
    pub(crate) owner: Vec<usize>,
    pub(crate) parent: Vec<Option<usize>>,
}

impl<'a> Supernodes<'a> {
    pub(crate) fn of(s: &'a SymbolicSupernodalCholesky<usize>) -> Self {
        let ns = s.n_supernodes();
        let (begin, end) = (s.supernode_begin(), s.supernode_end());
        let mut owner = vec![0usize; s.nrows()];
        for t in 0..ns {
            owner[begin[t]..end[t]].fill(t);
        }
        let patterns: Vec<&[usize]> = (0..ns).map(|t| s.supernode(t).pattern()).collect();
        let parent = patterns.iter().map(|pat| pat.first().map(|&r| owner[r])).collect();
        Supernodes { begin, end, cpv: s.col_ptr_for_val(), patterns, owner, parent }
    }

    pub(crate) fn len(&self) -> usize {
        self.patterns.len()
    }

    /// Columns of supernode t.
    pub(crate) fn width(&self, t: usize) -> usize {
        self.end[t] - self.begin[t]
    }
}

/// Factorise the permuted matrix, given by its lower triangle in the factor's order (CSC,
/// rows >= column, unsorted within a column), into `l_values` (zero on entry, faer's
/// layout). `signs`: the expected pivot signs in the factor's order. Returns the number
/// of regularised pivots.
#[allow(clippy::too_many_arguments)]
pub(crate) fn factorize(
    s: &SymbolicSupernodalCholesky<usize>,
    acp: &[usize],
    ari: &[usize],
    av: &[f64],
    l_values: &mut [f64],
    signs: &[i8],
    eps: f64,
    delta: f64,
    par: Par,
) -> Result<usize, String> {
    let tree = Supernodes::of(s);
    let ns = tree.len();
    // who updates whom: d updates every supernode that owns a row of d's pattern (in
    // increasing d, the order of faer's factorisation)
    let mut updaters: Vec<Vec<usize>> = vec![Vec::new(); ns];
    for (d, pat) in tree.patterns.iter().enumerate() {
        let mut last = usize::MAX;
        for &r in pat.iter() {
            if tree.owner[r] != last {
                last = tree.owner[r];
                updaters[last].push(d);
            }
        }
    }
    let ctx = Factor {
        blocks: Blocks::new(l_values),
        tree: &tree,
        updaters: &updaters,
        acp,
        ari,
        av,
        signs,
        eps,
        delta,
        par,
        regularized: AtomicUsize::new(0),
        failed: std::sync::Mutex::new(None),
    };
    if matches!(par, Par::Seq) || ns < 2 {
        for t in 0..ns {
            ctx.factor(t);
        }
    } else {
        // a supernode once its children are done: the last child to finish goes on with it
        let pending: Vec<AtomicUsize> = {
            let mut c = vec![0usize; ns];
            for q in tree.parent.iter().flatten() {
                c[*q] += 1;
            }
            c.into_iter().map(AtomicUsize::new).collect()
        };
        let (ctx, pending, parent) = (&ctx, &pending, &tree.parent);
        rayon::scope(|sc| {
            for leaf in (0..ns).filter(|&t| pending[t].load(AO::Relaxed) == 0) {
                sc.spawn(move |_| {
                    let mut t = leaf;
                    loop {
                        ctx.factor(t);
                        // AcqRel: the last child sees every other child's block
                        match parent[t] {
                            Some(q) if pending[q].fetch_sub(1, AO::AcqRel) == 1 => t = q,
                            _ => break,
                        }
                    }
                });
            }
        });
    }
    if let Some(e) = ctx.failed.into_inner().unwrap_or_else(|e| e.into_inner()) {
        return Err(e);
    }
    Ok(ctx.regularized.into_inner())
}

struct Factor<'a> {
    blocks: Blocks<'a>,
    tree: &'a Supernodes<'a>,
    updaters: &'a [Vec<usize>],
    acp: &'a [usize],
    ari: &'a [usize],
    av: &'a [f64],
    signs: &'a [i8],
    eps: f64,
    delta: f64,
    par: Par,
    regularized: AtomicUsize,
    failed: std::sync::Mutex<Option<String>>,
}

impl Factor<'_> {
    fn fail(&self, e: String) {
        self.failed.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert(e);
    }

    /// Supernode `t`, its descendants being done.
    fn factor(&self, t: usize) {
        let tr = self.tree;
        let (s0, s1) = (tr.begin[t], tr.end[t]);
        let p = s1 - s0;
        let pat = tr.patterns[t];
        let ld = p + pat.len();
        // the local row of a global row of this supernode
        let local = |r: usize| -> Option<usize> {
            if (s0..s1).contains(&r) {
                Some(r - s0)
            } else {
                pat.binary_search(&r).ok().map(|q| p + q)
            }
        };
        // SAFETY: only this task touches t's block; its ancestors, the only readers, start
        // after it is done (`factorize`), and it reads only its descendants' blocks
        let blk = unsafe { self.blocks.get_mut(tr.cpv[t], ld * p) };
        let mut ls = MatMut::from_column_major_slice_mut(blk, ld, p);
        for j in s0..s1 {
            for k in self.acp[j]..self.acp[j + 1] {
                match local(self.ari[k]) {
                    Some(i) => ls[(i, j - s0)] += self.av[k],
                    None => return self.fail(format!("factorisation: entry ({}, {j}) off the symbolic pattern", self.ari[k])),
                }
            }
        }
        let mut pos: Vec<usize> = Vec::new();
        for &d in &self.updaters[t] {
            let dp = tr.width(d);
            let dpat = tr.patterns[d];
            // SAFETY: d is a descendant of t, finished before t started
            let ldv = unsafe { self.blocks.get(tr.cpv[d], (dp + dpat.len()) * dp) };
            let lmat = MatRef::from_column_major_slice(ldv, dp + dpat.len(), dp);
            let a = dpat.partition_point(|&r| r < s0);
            let m = dpat[a..].partition_point(|&r| r < s1);
            // the rows of d's pattern from t's first column on, and where they go in t
            let rows = &dpat[a..];
            pos.clear();
            let mut q = 0usize;
            for &r in rows {
                if r < s1 {
                    pos.push(r - s0);
                } else {
                    while q < pat.len() && pat[q] < r {
                        q += 1;
                    }
                    if q == pat.len() || pat[q] != r {
                        return self.fail(format!("factorisation: row {r} of supernode {d} missing from supernode {t}"));
                    }
                    pos.push(p + q);
                }
            }
            let below = lmat.subrows(dp + a, rows.len());
            // L_d[rows] D_d L_d[mid]^T for the columns of t (mid), UPD columns at a time
            for c0 in (0..m).step_by(UPD) {
                let b = UPD.min(m - c0);
                let h = rows.len() - c0;
                let mut ldt = Mat::<f64>::zeros(dp, b);
                for jj in 0..b {
                    for k in 0..dp {
                        ldt[(k, jj)] = below[(c0 + jj, k)] * lmat[(k, k)];
                    }
                }
                let mut tmp = Mat::<f64>::zeros(h, b);
                let pr = if h * b * dp > 1 << 18 { self.par } else { Par::Seq };
                let (mut top, mut bot) = tmp.as_mut().split_at_row_mut(b);
                let (btop, bbot) = below.subrows(c0, h).split_at_row(b);
                tri::matmul(top.as_mut(), BS::TriangularLower, Accum::Replace, btop, BS::Rectangular, ldt.as_ref(), BS::Rectangular, 1.0, pr);
                faer::linalg::matmul::matmul(bot.as_mut(), Accum::Replace, bbot, ldt.as_ref(), 1.0, pr);
                for jj in 0..b {
                    let j = pos[c0 + jj];
                    let col = ls.as_mut().col_mut(j).try_as_col_major_mut().expect("contiguous").as_slice_mut();
                    for (ii, &i) in pos[c0 + jj..].iter().enumerate() {
                        col[i] -= tmp[(jj + ii, jj)];
                    }
                }
            }
        }
        let pp = if p * p * (p + pat.len()) > 1 << 18 { self.par } else { Par::Seq };
        let (mut top, mut bot) = ls.split_at_row_mut(p);
        let mut mem = match MemBuffer::try_new(cholesky_in_place_scratch::<f64>(p, pp, Default::default())) {
            Ok(m) => m,
            Err(_) => return self.fail("out of memory for the factorisation workspace".into()),
        };
        let reg = LdltRegularization {
            dynamic_regularization_signs: Some(&self.signs[s0..s1]),
            dynamic_regularization_delta: self.delta,
            dynamic_regularization_epsilon: self.eps,
        };
        match cholesky_in_place(top.as_mut(), reg, pp, MemStack::new(&mut mem), Default::default()) {
            Ok(info) => {
                self.regularized.fetch_add(info.dynamic_regularization_count, AO::Relaxed);
            }
            Err(e) => return self.fail(format!("numeric factorisation: {e:?} in columns {s0}..{s1}")),
        }
        for j in 1..p {
            for i in 0..j {
                top[(i, j)] = 0.0;
            }
        }
        // L_RJ = A_RJ L_JJ^-T D_J^-1
        solve_unit_lower_triangular_in_place(top.as_ref(), bot.as_mut().transpose_mut(), pp);
        for j in 0..p {
            let d = 1.0 / top[(j, j)];
            for i in 0..pat.len() {
                bot[(i, j)] *= d;
            }
        }
    }
}

/// The lower triangle of P A P^T (the factor's order: row k is the original fwd[k]) from
/// the lower triangle of A (CSC, rows >= column), `inv` the inverse permutation.
pub(crate) fn permute_lower(n: usize, lcp: &[usize], lri: &[usize], lv: &[f64], inv: &[usize]) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
    let mut cp = vec![0usize; n + 1];
    for j in 0..n {
        for &i in &lri[lcp[j]..lcp[j + 1]] {
            cp[inv[i].min(inv[j]) + 1] += 1;
        }
    }
    for j in 0..n {
        cp[j + 1] += cp[j];
    }
    let mut at = cp[..n].to_vec();
    let mut ri = vec![0usize; lri.len()];
    let mut v = vec![0.0; lri.len()];
    for j in 0..n {
        for k in lcp[j]..lcp[j + 1] {
            let (a, b) = (inv[lri[k]], inv[j]);
            let c = a.min(b);
            ri[at[c]] = a.max(b);
            v[at[c]] = lv[k];
            at[c] += 1;
        }
    }
    (cp, ri, v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::selinv::tests::grid_matrix;
    use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, CholeskySymbolicParams, SymbolicCholeskyRaw, SymmetricOrdering};
    use faer::sparse::linalg::SupernodalThreshold;
    use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
    use faer::Side;

    /// The lower triangle of a dense matrix as CSC, the diagonal always present.
    fn lower(a: &[Vec<f64>]) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
        let n = a.len();
        let (mut cp, mut ri, mut v) = (vec![0], vec![], vec![]);
        for j in 0..n {
            for (i, row) in a.iter().enumerate().skip(j) {
                if i == j || row[j] != 0.0 {
                    ri.push(i);
                    v.push(row[j]);
                }
            }
            cp.push(ri.len());
        }
        (cp, ri, v)
    }

    /// This factorisation against faer's on the same symbolic structure (AMD): every value
    /// of L and D to 1e-12 of the largest, the same regularised pivots, on one thread and
    /// on several.
    fn matches_faer(a: &[Vec<f64>], signs: &[i8], eps: f64, delta: f64) -> usize {
        let n = a.len();
        let (cp, ri, v) = lower(a);
        let sym = SymbolicSparseColMatRef::new_unsorted_checked(n, n, &cp, None, &ri);
        let params = CholeskySymbolicParams { supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SUPERNODAL, ..Default::default() };
        let symbolic = factorize_symbolic_cholesky(sym, Side::Lower, SymmetricOrdering::Amd, params).unwrap();
        let SymbolicCholeskyRaw::Supernodal(sn) = symbolic.raw() else { panic!("supernodal expected") };
        let reg = LdltRegularization { dynamic_regularization_signs: Some(signs), dynamic_regularization_delta: delta, dynamic_regularization_epsilon: eps };
        let mut want = vec![0.0; symbolic.len_val()];
        let mut mem = MemBuffer::new(symbolic.factorize_numeric_ldlt_scratch::<f64>(Par::Seq, Default::default()));
        symbolic
            .factorize_numeric_ldlt(&mut want, SparseColMatRef::new(sym, &v), Side::Lower, reg, Par::Seq, MemStack::new(&mut mem), Default::default())
            .unwrap();
        let n_reg_faer = want.iter().filter(|x| x.abs() == delta).count();
        let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let (fwd, inv) = symbolic.perm().unwrap().arrays();
        let (acp, ari, av) = permute_lower(n, &cp, &ri, &v, inv);
        let ps: Vec<i8> = fwd.iter().map(|&i| signs[i]).collect();
        let mut n_reg = 0;
        for par in [Par::Seq, Par::rayon(2), Par::rayon(3)] {
            let mut got = vec![0.0; symbolic.len_val()];
            n_reg = factorize(sn, &acp, &ari, &av, &mut got, &ps, eps, delta, par).unwrap();
            assert_eq!(n_reg, n_reg_faer, "regularised pivots ({par:?})");
            for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!((g - w).abs() <= 1e-12 * scale, "value {k}: {g} vs faer's {w} ({par:?})");
            }
        }
        n_reg
    }

    #[test]
    fn tree_parallel_factor_is_faers() {
        // a grid: a branched tree of supernodes, several of many columns and rows
        let a = grid_matrix(14, 12, 3, 5);
        assert_eq!(matches_faer(&a, &vec![1; a.len()], 1e-12, 1e-8), 0);
    }

    #[test]
    fn tree_parallel_factor_regularises_as_faer() {
        // bordered by a constraint row (a negative pivot), with a parameter of no
        // information (a zero pivot, regularised to +delta)
        let m = grid_matrix(6, 5, 2, 9);
        let n = m.len();
        let mut a = vec![vec![0.0; n + 2]; n + 2];
        for i in 0..n {
            a[i][..n].copy_from_slice(&m[i]);
            a[i][n + 1] = 1.0;
            a[n + 1][i] = 1.0;
        }
        let mut signs = vec![1i8; n + 2];
        signs[n + 1] = -1;
        assert_eq!(matches_faer(&a, &signs, 1e-10, 1e-6), 1);
    }

    #[test]
    fn permuted_lower_triangle() {
        // [[1, 2, 0], [2, 3, 4], [0, 4, 5]] reversed: rows and columns 2, 1, 0
        let (cp, ri, v) = (vec![0, 2, 4, 5], vec![0, 1, 1, 2, 2], vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        let (pc, pr, pv) = permute_lower(3, &cp, &ri, &v, &[2, 1, 0]);
        let mut dense = [[0.0; 3]; 3];
        for j in 0..3 {
            for k in pc[j]..pc[j + 1] {
                assert!(pr[k] >= j, "an entry above the diagonal");
                dense[pr[k]][j] = pv[k];
            }
        }
        assert_eq!(dense, [[5.0, 0.0, 0.0], [4.0, 3.0, 0.0], [0.0, 2.0, 1.0]]);
    }
}
