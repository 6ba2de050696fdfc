//! One fitted track into the normal equations: b += D^T V^-1 r (with the
//! moving-scatterer terms, section 8) and M += D^T V^-1 R V^-1 D, one block per
//! pair of sites.

use super::normal::Accum;
use super::{AlignSpec, NDOF};
use crate::fit::Workspace;
use crate::kalman::Vecd;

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
    /// in a vertex: the same derivatives at the vertex-updated states, for b (empty
    /// otherwise: b takes val). M keeps val, at the track's own states, where D and the
    /// track model H are linearised together: a rigid move of everything stays exactly
    /// in M's null space.
    pub val_b: Vec<f64>,
}

impl RowDerivs {
    /// The derivative k for b (see `val_b`).
    #[inline]
    pub fn for_b(&self, k: usize) -> f64 {
        if self.val_b.is_empty() {
            self.val[k]
        } else {
            self.val_b[k]
        }
    }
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
    vtx: Option<(&crate::vertex::TrackRef<D>, &Vecd<D>, &crate::kalman::Matd<D>)>,
) -> bool {
    // in a vertex, b takes the derivatives at the vertex-updated states: the gradient of
    // the vertex-constrained chi2 is taken at its minimum (the state-dependent ones, e.g.
    // a z move's, differ there by a few percent)
    let updated = match vtx {
        Some((r, dp, cp)) => match (crate::vertex::updated_states(ws, r, dp), crate::vertex::state_information(r, cp)) {
            (Some((xs, u)), Some(w)) => Some((r.site, xs, u, w)),
            _ => return false,
        },
        None => None,
    };
    let Some(any) = row_derivatives(det, spec, ws, updated.as_ref().map(|u| &u.1[..]), scratch, acc) else {
        return false;
    };
    let nr = ws.chain.rows.len();
    acc.chi2 += ws.sm.chi2;
    acc.ndf += nr as i64 - D as i64;
    acc.tracks += 1;
    if !any {
        return true;
    }
    let res: Vec<f64> = (0..nr).map(|a| ws.residual(a, scratch.site[a] as usize).0).collect();
    // the kinks that move with their sensors, and the marginal correction (section 8)
    let bacc = &mut acc.b;
    let shifted = updated.as_ref().map(|(r, xs, u, w)| (*r, &xs[..], u, w));
    if !crate::scatterers::gradient_terms(&det.planes, det.field.as_ref(), spec, ws, &res, spec.gradient, shifted, &mut |p, extra, expect| bacc[p] += extra - expect) {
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

    // E = V^-1 D (row a scaled by 1/v_a); b += E_a r_a, with the marginal gradient
    // b += E_a (r_a - E[r_a]), E[r_a] the residual's mean on a curved measurement ((C) of theory 8.2)
    scratch.eval.clear();
    let eres = &ws.ms.eres;
    for a in 0..nr {
        let (sa, la) = scratch.span[a];
        let inv_v = 1.0 / ws.chain.rows[a].v;
        let ra = if eres.is_empty() { res[a] } else { res[a] - eres[a] };
        for i in sa..sa + la {
            let e = scratch.val[i as usize] * inv_v;
            scratch.eval.push(e);
            acc.b[scratch.idx[i as usize] as usize] += scratch.for_b(i as usize) * inv_v * ra;
        }
    }
    // the kinks that move with their sensors in M too (profile and marginal), at the
    // track's own states (gradient_terms took the vertex-updated ones in a vertex)
    ws.ms.kh.moving.clear();
    if spec.gradient != crate::scatterers::Gradient::Fixed && !local {
        let (site, span, eval) = (&scratch.site[..], &scratch.span[..], &scratch.eval[..]);
        if !crate::scatterers::kink_hessian(&det.planes, det.field.as_ref(), spec, ws, updated.is_none(), site, span, eval) {
            return false;
        }
    }
    add_blocks(ws, scratch, local, acc);
    true
}

/// The alignment derivative of every row into `scratch` (per row the free parameters it
/// depends on and the values), hits counted per alignable. Some(any free parameter);
/// None if a derivative cannot be formed (the track parallel to a plane).
fn row_derivatives<const D: usize>(det: &crate::geometry::Detector, spec: &AlignSpec, ws: &Workspace<D>, updated: Option<&[Vecd<D>]>, scratch: &mut RowDerivs, acc: &mut Accum) -> Option<bool> {
    scratch.span.clear();
    scratch.idx.clear();
    scratch.val.clear();
    scratch.val_b.clear();
    scratch.site.clear();
    let mut any = false;
    for (s, site) in ws.sites.iter().enumerate() {
        let (ra, rb) = ws.chain.site_rows[s];
        if ra == rb {
            continue;
        }
        let al = spec.plane_alignable[site.plane];
        let mut dd = [[0.0; NDOF]; 2];
        let mut db = [[0.0; NDOF]; 2];
        let mut have = false;
        if let Some((a, d)) = spec.site_derivative(det, site.plane, site.z, &ws.sm.x[s])? {
            dd = d;
            if let Some(xs) = updated {
                db = spec.site_derivative(det, site.plane, site.z, &xs[s])??.1;
            }
            have = true;
            acc.hits[a] += 1;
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
                        if updated.is_some() {
                            scratch.val_b.push(db[c][k]);
                        }
                        any = true;
                    }
                }
            }
            scratch.span.push((start, scratch.idx.len() as u32 - start));
            scratch.site.push(s as u32);
        }
    }
    Some(any)
}

#[inline(always)]
fn separate_kinks() -> bool {
    crate::scatterers::reference_paths()
}

/// M += D^T V^-1 R V^-1 D = E^T R E from the rows' E (`scratch.eval`) and ws.hch,
/// with the moving kinks' part (`scatterers::kink_hessian`, in ws.ms.kh) in the same
/// site-pair blocks.
fn add_blocks<const D: usize>(ws: &Workspace<D>, scratch: &RowDerivs, local: bool, acc: &mut Accum) {
    let nr = ws.chain.rows.len();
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
    // the moving kinks (`scatterers::kink_hessian`): each goes into the blocks of the
    // group of its own site, its parameters at their places in that group's list
    let kh = &ws.ms.kh;
    let nm = kh.moving.len();
    let mut placed = vec![false; nm];
    let mut kink_of = if nm > 0 { vec![usize::MAX; groups.len()] } else { Vec::new() };
    // per placed kink, its dz/dalpha at its places in its group's list (zero elsewhere)
    let mut dvp = vec![[0.0f64; NDOF]; nm];
    for (m, &(s, pi, dv, l)) in kh.moving.iter().enumerate() {
        let Some(g) = groups.iter().position(|&(a0, _)| scratch.site[a0] as usize == s) else { continue };
        let (st, lg) = scratch.span[groups[g].0];
        let list = &scratch.idx[st as usize..(st + lg) as usize];
        let mut pos = [0usize; NDOF];
        if !separate_kinks() && pi[..l].iter().zip(pos.iter_mut()).all(|(p, o)| list.iter().position(|q| q == p).map(|k| *o = k).is_some()) {
            placed[m] = true;
            kink_of[g] = m;
            for j in 0..l {
                dvp[m][pos[j]] = dv[j];
            }
        }
    }
    for (g1, &(a0, a1)) in groups.iter().enumerate() {
        let (s1, l1) = scratch.span[a0];
        let (s1, l1) = (s1 as usize, l1 as usize);
        for (g2, &(b0, b1)) in groups.iter().enumerate().skip(g1) {
            if local && scratch.site[b0] != scratch.site[a0] {
                continue;
            }
            let (s2, l2) = scratch.span[b0];
            let (s2, l2) = (s2 as usize, l2 as usize);
            let mut blk = [[0.0f64; NDOF]; NDOF];
            let (r1, r2) = ((a0, a1), (b0, b1));
            // the common sizes as constants, so the loops unroll (an R sensor with Tx, Ty,
            // Rz has 2 non-zero derivatives, a phi sensor 3, a pixel plane with every dof NDOF)
            macro_rules! sizes {
                ($(($a:tt, $b:tt)),*) => {
                    match (l1, l2) {
                        $(($a, $b) => pair_block($a, $b, r1, r2, span, e, r, &mut blk),)*
                        _ => pair_block(l1, l2, r1, r2, span, e, r, &mut blk),
                    }
                };
            }
            sizes!((1, 1), (1, 2), (1, 3), (2, 1), (2, 2), (2, 3), (3, 1), (3, 2), (3, 3), (NDOF, NDOF));
            if nm > 0 {
                // E_1^T R V^-1 K_2 + (E_2^T R V^-1 K_1)^T + K_1^T V^-1 R V^-1 K_2 as two
                // rank-one updates over the padded lists (on one site the block is symmetric)
                let (k1, k2) = (kink_of[g1], kink_of[g2]);
                let (st1, st2) = (scratch.site[a0] as usize, scratch.site[b0] as usize);
                if k2 != usize::MAX {
                    let (x, d) = (kh.x_row(st1, k2), &dvp[k2]);
                    for (bi, &xi) in blk.iter_mut().zip(x) {
                        for (b, &dj) in bi.iter_mut().zip(d) {
                            *b += xi * dj;
                        }
                    }
                }
                if k1 != usize::MAX {
                    let mut y = *kh.x_row(st2, k1);
                    if k2 != usize::MAX {
                        let gk = kh.g[k1 * nm + k2];
                        for (yj, &dj) in y.iter_mut().zip(&dvp[k2]) {
                            *yj += gk * dj;
                        }
                    }
                    for (bi, &di) in blk.iter_mut().zip(&dvp[k1]) {
                        for (b, &yj) in bi.iter_mut().zip(&y) {
                            *b += di * yj;
                        }
                    }
                }
            }
            acc.add_block(&scratch.idx[s1..s1 + l1], &scratch.idx[s2..s2 + l2], &blk, a0 == b0);
        }
    }
    // a moving kink whose site has no parameter list, or not all of its parameters in
    // it: its blocks on their own
    for m in (0..nm).filter(|&m| !placed[m]) {
        let (_, pi, dv, l) = kh.moving[m];
        for &(a0, _) in &groups {
            let (st, lg) = (scratch.span[a0].0 as usize, scratch.span[a0].1 as usize);
            let sa = scratch.site[a0] as usize;
            let mut blk = [[0.0; NDOF]; NDOF];
            for (i, bi) in blk.iter_mut().enumerate().take(lg) {
                let x = kh.x(sa, i, m);
                for j in 0..l {
                    bi[j] = x * dv[j];
                }
            }
            acc.add_block(&scratch.idx[st..st + lg], &pi[..l], &blk, false);
        }
        for (m2, (&(_, p2, d2, l2), &placed2)) in kh.moving.iter().zip(&placed).enumerate() {
            // each pair once: with a kink at its place only from here, two apart from the lower
            if !placed2 && m2 < m {
                continue;
            }
            let gk = kh.g[m.min(m2) * nm + m.max(m2)];
            let mut blk = [[0.0; NDOF]; NDOF];
            for i in 0..l {
                for j in 0..l2 {
                    blk[i][j] = gk * dv[i] * d2[j];
                }
            }
            acc.add_block(&pi[..l], &p2[..l2], &blk, m == m2);
        }
    }
}
