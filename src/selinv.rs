//! Selected inversion of the sparse LDL^T factor (the Takahashi recursion over the
//! factor's supernodal structure): the entries of Z = K^-1 on the sparsity pattern of
//! L, which contains every entry of K, hence every per-alignable diagonal block of the
//! covariance, at the cost of one more pass of the factorisation's size (no solve
//! per column).
//!
//! With K = L D L^T and Z = L^-T D^-1 L^-1, Z L = L^-T D^-1 is upper triangular. For a
//! supernode with columns J and below-diagonal rows R (L_J = [L_JJ; L_RJ], L_JJ unit
//! lower) and Y = L_RJ L_JJ^-1:
//!     Z_RJ = -Z_RR Y,        Z_JJ = L_JJ^-T D_J^-1 L_JJ^-1 - Y^T Z_RJ.
//! Z_RR lies on the pattern of the ancestors (R is a clique of the filled graph), which
//! are done first: the supernodes with the largest dense blocks (and their ancestors)
//! one at a time from the last to the first, then the subtrees below them in parallel,
//! a supernode once its parent is done. Z overwrites L in place, so the memory is that
//! of the factor plus about one large supernode's dense blocks.

use crate::sparse_factor::{Blocks, Supernodes};
use crate::sparse_solve::SparseLdlt;
use faer::linalg::triangular_inverse::invert_unit_lower_triangular;
use faer::linalg::triangular_solve::solve_unit_upper_triangular_in_place;
use faer::sparse::linalg::cholesky::SymbolicCholeskyRaw;
use faer::linalg::matmul::triangular::{self as tri, BlockStructure as BS};
use faer::{Accum, Mat, MatMut, Par};

impl SparseLdlt {
    /// Replace the factor by Z = K_reg^-1 on its pattern (K_reg: the matrix as
    /// factorised, regularised pivots included). Afterwards `solve` refuses to run.
    pub fn selected_inversion(&mut self) -> Result<(), String> {
        if self.inverted {
            return Ok(());
        }
        if !matches!(self.symbolic.raw(), SymbolicCholeskyRaw::Supernodal(_)) {
            return Err("expected a supernodal factorisation".into());
        }
        // the matrix, kept for the refinement of solves, is not needed any more: the factor
        // is about to become the inverse
        self.release_matrix();
        let SymbolicCholeskyRaw::Supernodal(s) = self.symbolic.raw() else { unreachable!() };
        let tree = Supernodes::of(s);
        let ns = tree.len();
        let mut children: Vec<Vec<usize>> = vec![Vec::new(); ns];
        for (t, &q) in tree.parent.iter().enumerate() {
            if let Some(q) = q {
                children[q].push(t);
            }
        }
        let work: Vec<usize> = (0..ns).map(|t| supernode_workspace(tree.width(t), tree.patterns[t].len())).collect();
        let top = one_at_a_time(&work, &tree.parent, self.par.degree());
        let ctx = Inversion {
            blocks: Blocks::new(&mut self.l_values),
            tree: &tree,
            children: &children,
            pivots: &self.pivots,
            par: self.par,
            failed: std::sync::Mutex::new(None),
        };
        // from the last supernode to the first: every ancestor before its descendants
        let sequential = matches!(self.par, Par::Seq);
        for sn in (0..ns).rev().filter(|&t| sequential || top[t]) {
            ctx.invert(sn);
        }
        if !sequential {
            // the rest once its parent is done, the subtrees as tasks (most supernodes are
            // too small for parallel dense kernels: a third of the time on a 34k tracker)
            rayon::scope(|sc| {
                for t in (0..ns).filter(|&t| !top[t] && tree.parent[t].is_none_or(|q| top[q])) {
                    let ctx = &ctx;
                    sc.spawn(move |sc| ctx.run(sc, t));
                }
            });
        }
        let failed = ctx.failed.into_inner().unwrap_or_else(|e| e.into_inner());
        // either way the factor is gone (solves refuse); after a failure no entry is read as valid
        self.inverted = true;
        if let Some(e) = failed {
            self.l_values.fill(f64::NAN);
            return Err(e);
        }
        Ok(())
    }

    /// Entries (rows[k], cols[k]) of K^-1 (original order) after `selected_inversion`;
    /// NaN where the entry is not on the factor's pattern.
    pub fn inverse_entries(&self, rows: &[usize], cols: &[usize]) -> Result<Vec<f64>, String> {
        if !self.inverted {
            return Err("inverse_entries: run selected_inversion first".into());
        }
        if rows.len() != cols.len() {
            return Err("inverse_entries: rows and cols differ in length".into());
        }
        let s = match self.symbolic.raw() {
            SymbolicCholeskyRaw::Supernodal(s) => s,
            SymbolicCholeskyRaw::Simplicial(_) => return Err("expected a supernodal factorisation".into()),
        };
        let tree = Supernodes::of(s);
        let inv: Vec<usize> = match self.symbolic.perm() {
            Some(p) => p.arrays().1.to_vec(),
            None => (0..self.n).collect(),
        };
        let mut out = Vec::with_capacity(rows.len());
        for (&i, &j) in rows.iter().zip(cols) {
            if i >= self.n || j >= self.n {
                return Err(format!("inverse_entries: index ({i}, {j}) out of range (n = {})", self.n));
            }
            let (pi, pj) = (inv[i], inv[j]);
            let (r, c) = if pi >= pj { (pi, pj) } else { (pj, pi) };
            let t = tree.owner[c];
            let pt = tree.width(t);
            let pat = tree.patterns[t];
            let ld = pt + pat.len();
            let li = if r < tree.end[t] {
                Some(r - tree.begin[t])
            } else {
                pat.binary_search(&r).ok().map(|q| pt + q)
            };
            out.push(match li {
                Some(li) => self.l_values[tree.cpv[t] + (c - tree.begin[t]) * ld + li],
                None => f64::NAN,
            });
        }
        Ok(out)
    }
}

/// The lower triangle of Z_RR (R: the rows of a supernode's pattern) gathered from the
/// ancestors' columns, already inverted; the columns in parallel for a large R (a
/// memory-bound copy: a fifth of the selected inversion's time on a 34k tracker).
fn gather_zrr(vals: &Blocks, tree: &Supernodes, rows: &[usize], rel: &mut Vec<usize>) -> Result<Mat<f64>, String> {
    use rayon::prelude::*;
    let r = rows.len();
    let mut zrr = Mat::<f64>::zeros(r, r);
    // per run of rows that are columns of one ancestor t: (first row a, t's first column,
    // its leading dimension, its values' offset, where rel starts); rel[k] is the position
    // in t's rows of rows[a + k..] (its own columns, then its pattern, both sorted)
    let mut runs: Vec<(usize, usize, usize, usize, usize)> = Vec::new();
    rel.clear();
    let mut a = 0;
    while a < r {
        let t = tree.owner[rows[a]];
        let (t0, pt) = (tree.begin[t], tree.width(t));
        let pat_t = tree.patterns[t];
        let mut b = a;
        while b < r && rows[b] < tree.end[t] {
            b += 1;
        }
        runs.push((a, t0, pt + pat_t.len(), tree.cpv[t], rel.len()));
        rel.extend(rows[a..b].iter().map(|&gi| gi - t0));
        // rows[b..] in t's pattern, by one merge
        let mut q = 0usize;
        for &gi in &rows[b..] {
            while q < pat_t.len() && pat_t[q] < gi {
                q += 1;
            }
            if q == pat_t.len() || pat_t[q] != gi {
                return Err(format!("selected inversion: row {gi} missing from supernode {t}"));
            }
            rel.push(pt + q);
        }
        a = b;
    }
    let rel = &rel[..];
    // column ca of Z_RR, rows ca.. (its run k)
    let fill = |ca: usize, zc: &mut [f64], k: usize| {
        let (a, t0, ldt, base, r0) = runs[k];
        let lc = rows[ca] - t0;
        // SAFETY: t is an ancestor of the supernode being inverted, finished before it
        // started and not written since (`Inversion::run`)
        let col = unsafe { vals.get(base + lc * ldt, ldt) };
        for (z, &li) in zc[ca..].iter_mut().zip(&rel[r0 + ca - a..]) {
            *z = col[li];
        }
    };
    let run_of = |ca: usize| runs.partition_point(|x| x.0 <= ca) - 1;
    if r >= 4 * COLS {
        zrr.as_mut().par_col_chunks_mut(COLS).enumerate().for_each(|(c, mut chunk)| {
            for j in 0..chunk.ncols() {
                let ca = c * COLS + j;
                fill(ca, chunk.as_mut().col_mut(j).try_as_col_major_mut().expect("contiguous").as_slice_mut(), run_of(ca));
            }
        });
    } else {
        for ca in 0..r {
            fill(ca, zrr.col_mut(ca).try_as_col_major_mut().expect("contiguous").as_slice_mut(), run_of(ca));
        }
    }
    Ok(zrr)
}

/// The supernodes inverted one at a time (their dense kernels parallel): those with a
/// large dense workspace, and their ancestors. Below them the subtrees go at once, each of
/// their supernodes holding less than 1 / threads of the largest workspace, so that the
/// peak memory stays about that of the largest supernode's blocks beside the factor.
fn one_at_a_time(work: &[usize], parent: &[Option<usize>], threads: usize) -> Vec<bool> {
    let big = work.iter().max().copied().unwrap_or(0) / threads.max(1);
    let mut top = vec![false; work.len()];
    for (t, &w) in work.iter().enumerate() {
        let mut q = Some(t);
        if w >= big {
            while let Some(u) = q.filter(|&u| !top[u]) {
                top[u] = true;
                q = parent[u];
            }
        }
    }
    top
}

/// One selected inversion over the supernodal tree.
struct Inversion<'a> {
    blocks: Blocks<'a>,
    tree: &'a Supernodes<'a>,
    children: &'a [Vec<usize>],
    pivots: &'a [f64],
    par: Par,
    /// the first error met (a row missing from an ancestor's pattern: a corrupt structure)
    failed: std::sync::Mutex<Option<String>>,
}

impl Inversion<'_> {
    /// Supernode `sn` into Z, its ancestors being done.
    fn invert(&self, sn: usize) {
        let tr = self.tree;
        let (j0, p) = (tr.begin[sn], tr.width(sn));
        let rows = tr.patterns[sn];
        let r = rows.len();
        let ld = p + r;
        let mut rel = Vec::new();
        match gather_zrr(&self.blocks, tr, rows, &mut rel) {
            Ok(zrr) => {
                // SAFETY: only this task touches sn's block; its descendants, the only
                // readers, are spawned after it returns
                let blk = unsafe { self.blocks.get_mut(tr.cpv[sn], ld * p) };
                invert_supernode(blk, ld, p, r, zrr, &self.pivots[j0..j0 + p], self.par);
            }
            Err(e) => {
                self.failed.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert(e);
            }
        }
    }

    /// `sn`, then its children's subtrees as tasks of the scope.
    fn run<'s>(&'s self, sc: &rayon::Scope<'s>, sn: usize) {
        self.invert(sn);
        for &c in &self.children[sn] {
            sc.spawn(move |sc| self.run(sc, c));
        }
    }
}

/// Columns per parallel task of `gather_zrr` (which goes parallel from 4 COLS rows on);
/// small in the tests, so that they take that path.
#[cfg(not(test))]
const COLS: usize = 64;
#[cfg(test)]
const COLS: usize = 4;

/// Columns per block of Z_JJ's product (`invert_supernode`); small in the tests, so that
/// they take several blocks.
#[cfg(not(test))]
const B: usize = 256;
#[cfg(test)]
const B: usize = 8;

/// Overwrite one supernode's block of L (ld x p, columns J, pattern rows below) with
/// Z: Z_RJ = -Z_RR Y, Z_JJ = L_JJ^-T D_J^-1 L_JJ^-1 - Y^T Z_RJ.
fn invert_supernode(blk: &mut [f64], ld: usize, p: usize, r: usize, zrr: Mat<f64>, pivots: &[f64], par: Par) {
    let pp = if p * p * (r + p) > 1 << 18 { par } else { Par::Seq };
    let out = MatMut::from_column_major_slice_mut(blk, ld, p);
    let (mut ojj, mut orj) = out.split_at_row_mut(p);
    // Y^T = L_JJ^-T L_RJ^T  (p x r)
    let mut yt = orj.as_ref().transpose().to_owned();
    solve_unit_upper_triangular_in_place(ojj.as_ref().transpose(), yt.as_mut(), pp);
    // Z_RJ = -Z_RR Y (r x p) in place of L_RJ (no longer needed), Z_RR = its lower triangle
    // + the transpose of its strict lower one
    if r > 0 {
        let pr = if r * r * p > 1 << 18 { par } else { Par::Seq };
        tri::matmul(orj.as_mut(), BS::Rectangular, Accum::Replace, zrr.as_ref(), BS::TriangularLower,
                    yt.transpose(), BS::Rectangular, -1.0, pr);
        tri::matmul(orj.as_mut(), BS::Rectangular, Accum::Add, zrr.transpose(), BS::StrictTriangularUpper,
                    yt.transpose(), BS::Rectangular, -1.0, pr);
    }
    drop(zrr);
    // Z_JJ = X^T D^-1 X - Y^T Z_RJ with X = L_JJ^-1 (unit lower), its lower triangle only:
    // p^3 / 3 multiply-adds (the inverse and a triangle of X^T (D^-1 X)) instead of two
    // solves with full right-hand sides (p^3); the root supernode of a tracker has p ~ 5000
    let mut x = Mat::<f64>::zeros(p, p);
    invert_unit_lower_triangular(x.as_mut(), ojj.as_ref(), pp);
    for j in 0..p {
        x[(j, j)] = 1.0;
    }
    // into L_JJ's place (no longer needed): Z_JJ's lower triangle (the part that is read:
    // `gather_zrr`, `inverse_entries`). By blocks of columns J = j0..j0+b:
    // Z[j0.., J] = X[j0.., j0..]^T (D^-1 X[j0.., J]) (X is lower, so its rows above j0
    // vanish there), with one p x b buffer instead of D^-1 X whole
    let mut tb = Mat::<f64>::zeros(p, B.min(p));
    for j0 in (0..p).step_by(B) {
        let (b, m) = (B.min(p - j0), p - j0);
        for jj in 0..b {
            for i in 0..m {
                tb[(i, jj)] = if i >= jj { x[(j0 + i, j0 + jj)] / pivots[j0 + i] } else { 0.0 };
            }
        }
        tri::matmul(ojj.as_mut().submatrix_mut(j0, j0, m, b), BS::Rectangular, Accum::Replace,
                    x.as_ref().submatrix(j0, j0, m, m).transpose(), BS::TriangularUpper,
                    tb.as_ref().submatrix(0, 0, m, b), BS::Rectangular, 1.0, pp);
    }
    drop((x, tb));
    if r > 0 {
        tri::matmul(ojj.as_mut(), BS::TriangularLower, Accum::Add, yt.as_ref(), BS::Rectangular,
                    orj.as_ref(), BS::Rectangular, -1.0, pp);
    }
}

/// The dense values `invert_supernode` holds at most at once for a supernode of p
/// columns and r pattern rows: Z_RR and Y^T, then Y^T, L_JJ^-1 and a block of columns.
pub(crate) fn supernode_workspace(p: usize, r: usize) -> usize {
    (r * r + p * r).max(p * r + p * p + p * B.min(p))
}

#[cfg(test)]
pub(crate) mod tests {
    use crate::sparse_solve::tests::to_csc;
    use crate::sparse_solve::SparseLdlt;

    /// dense inverse by Gauss-Jordan with partial pivoting (the independent truth)
    fn dense_inverse(a: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let n = a.len();
        let mut m: Vec<Vec<f64>> = a.to_vec();
        let mut inv: Vec<Vec<f64>> = (0..n).map(|i| (0..n).map(|j| (i == j) as i32 as f64).collect()).collect();
        for k in 0..n {
            let p = (k..n).max_by(|&x, &y| m[x][k].abs().partial_cmp(&m[y][k].abs()).unwrap()).unwrap();
            m.swap(k, p);
            inv.swap(k, p);
            let d = m[k][k];
            for j in 0..n {
                m[k][j] /= d;
                inv[k][j] /= d;
            }
            for i in 0..n {
                if i != k {
                    let f = m[i][k];
                    if f != 0.0 {
                        for j in 0..n {
                            m[i][j] -= f * m[k][j];
                            inv[i][j] -= f * inv[k][j];
                        }
                    }
                }
            }
        }
        inv
    }

    /// a random sparse SPD matrix: a 2-d grid of blocks of `b` parameters coupled to neighbours
    pub(crate) fn grid_matrix(nx: usize, ny: usize, b: usize, seed: u64) -> Vec<Vec<f64>> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let n = nx * ny * b;
        let mut a = vec![vec![0.0; n]; n];
        let id = |x: usize, y: usize, k: usize| (x * ny + y) * b + k;
        for x in 0..nx {
            for y in 0..ny {
                for (dx, dy) in [(0usize, 0usize), (1, 0), (0, 1), (1, 1)] {
                    if x + dx >= nx || y + dy >= ny {
                        continue;
                    }
                    // a rank-b contribution coupling the two blocks (a 'track')
                    let v: Vec<f64> = (0..2 * b).map(|_| rng.random_range(-1.0..1.0)).collect();
                    let idx: Vec<usize> = (0..b).map(|k| id(x, y, k)).chain((0..b).map(|k| id(x + dx, y + dy, k))).collect();
                    for (p, &i) in idx.iter().enumerate() {
                        for (q, &j) in idx.iter().enumerate() {
                            a[i][j] += v[p] * v[q];
                        }
                    }
                }
            }
        }
        for i in 0..n {
            a[i][i] += 0.1;
        }
        a
    }

    /// The inverted factor's entries on K's pattern (its lower triangle only, or both)
    /// against the dense inverse, to 1e-11 of its largest entry.
    fn assert_pattern_entries_are_dense_inverse(f: &SparseLdlt, a: &[Vec<f64>], lower_only: bool) {
        let n = a.len();
        let z = dense_inverse(a);
        let scale = z.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
        let (rows, cols): (Vec<usize>, Vec<usize>) =
            (0..n).flat_map(|i| (0..if lower_only { i + 1 } else { n }).map(move |j| (i, j))).filter(|&(i, j)| a[i][j] != 0.0).unzip();
        let got = f.inverse_entries(&rows, &cols).unwrap();
        for ((&i, &j), g) in rows.iter().zip(&cols).zip(&got) {
            assert!((g - z[i][j]).abs() < 1e-11 * scale, "({i}, {j}): {g} vs {}", z[i][j]);
        }
    }

    #[test]
    fn selected_inverse_matches_dense_inverse() {
        let a = grid_matrix(6, 5, 2, 7);
        let n = a.len();
        let (cp, ri, v) = to_csc(&a);
        let mut f = SparseLdlt::factorize(n, cp, ri, v, &vec![1i8; n], 1e-12, 1e-8, 1).unwrap();
        assert_eq!(f.n_regularized(), 0);
        f.selected_inversion().unwrap();
        assert!(f.solve(&vec![1.0; n], 1, 0, 0.0).is_err(), "the factor is gone after the inversion");
        // every entry of K's pattern (and the diagonal) is on the factor's pattern
        assert_pattern_entries_are_dense_inverse(&f, &a, false);
    }

    #[test]
    fn selected_inverse_with_wide_supernodes_matches_dense_inverse() {
        // a larger grid: its separators are wide supernodes (Z_JJ by the triangular inverse
        // of L_JJ, with and without rows below)
        let a = grid_matrix(14, 12, 3, 11);
        let n = a.len();
        let (cp, ri, v) = to_csc(&a);
        let mut f = SparseLdlt::factorize(n, cp, ri, v, &vec![1i8; n], 1e-12, 1e-8, 2).unwrap();
        let wide = |below: bool| match f.symbolic.raw() {
            faer::sparse::linalg::cholesky::SymbolicCholeskyRaw::Supernodal(s) => (0..s.n_supernodes())
                .filter(|&t| s.supernode_end()[t] - s.supernode_begin()[t] >= 16 && s.supernode(t).pattern().is_empty() != below)
                .count(),
            _ => 0,
        };
        assert!(wide(true) > 0 && wide(false) > 0, "expected supernodes of 16 columns or more, with and without rows below");
        // both ways of the inversion are taken: supernodes one at a time, and subtrees at once
        let faer::sparse::linalg::cholesky::SymbolicCholeskyRaw::Supernodal(s) = f.symbolic.raw() else { unreachable!() };
        let tree = crate::sparse_factor::Supernodes::of(s);
        let work: Vec<usize> = (0..tree.len()).map(|t| super::supernode_workspace(tree.width(t), tree.patterns[t].len())).collect();
        let parent = tree.parent.clone();
        let top = super::one_at_a_time(&work, &parent, 2);
        let (n_top, n_tree) = (top.iter().filter(|&&t| t).count(), top.iter().filter(|&&t| !t).count());
        assert!(n_top >= 1 && n_tree > n_top, "one at a time {n_top}, in subtrees {n_tree}");
        // an ancestor of a supernode done one at a time is too
        assert!(parent.iter().enumerate().all(|(t, q)| !top[t] || q.is_none_or(|q| top[q])));
        f.selected_inversion().unwrap();
        assert_pattern_entries_are_dense_inverse(&f, &a, true);
    }

    #[test]
    fn selected_inverse_of_bordered_system() {
        // an SPD grid matrix bordered by two dense constraint rows: the indefinite case
        let m = grid_matrix(4, 4, 2, 3);
        let n = m.len();
        let k = 2;
        let mut a = vec![vec![0.0; n + k]; n + k];
        for i in 0..n {
            a[i][..n].copy_from_slice(&m[i]);
            a[i][n] = 1.0;
            a[n][i] = 1.0;
            let w = (i % 3) as f64 - 1.0;
            a[i][n + 1] = w;
            a[n + 1][i] = w;
        }
        let (cp, ri, v) = to_csc(&a);
        let mut signs = vec![1i8; n];
        signs.extend([-1, -1]);
        let mut f = SparseLdlt::factorize(n + k, cp, ri, v, &signs, 1e-12, 1e-8, 1).unwrap();
        f.selected_inversion().unwrap();
        let z = dense_inverse(&a);
        let (rows, cols): (Vec<usize>, Vec<usize>) = (0..n + k).flat_map(|i| [(i, i), (i, i ^ 1)]).filter(|&(_, j)| j < n + k).unzip();
        let got = f.inverse_entries(&rows, &cols).unwrap();
        for ((&i, &j), g) in rows.iter().zip(&cols).zip(&got) {
            assert!((g - z[i][j]).abs() < 1e-10 * (1.0 + z[i][j].abs()), "({i}, {j}): {g} vs {}", z[i][j]);
        }
    }

    #[test]
    fn entries_before_inversion_or_out_of_range_are_errors() {
        let a = grid_matrix(2, 2, 1, 1);
        let n = a.len();
        let (cp, ri, v) = to_csc(&a);
        let mut f = SparseLdlt::factorize(n, cp, ri, v, &vec![1i8; n], 1e-12, 1e-8, 1).unwrap();
        assert!(f.inverse_entries(&[0], &[0]).is_err());
        f.selected_inversion().unwrap();
        assert!(f.inverse_entries(&[n], &[0]).is_err());
        assert!(f.inverse_entries(&[0, 1], &[0]).is_err());
    }
}
