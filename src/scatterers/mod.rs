//! Scatterers that move with their sensors, and the marginal gradient (theory
//! section 8).
//!
//! A sensor is its own scatterer: when alignment moves it, the crossing point, and
//! with it the kink of the plane, moves along the track by dz = n.Delta / n.d
//! (`derivative_g`). By the envelope theorem the gradient of the refitted chi2 is the
//! partial derivative of the full chi2 at the fitted track (states and kinks held):
//! moving kink s by dz shifts every later state by F (g(x_s) - g(x_s + G theta_s)) dz
//! (g = dx/dz, the equations of motion; for a straight line (-theta, 0) dz), so
//!
//!   b_alpha += -dz_s/dalpha (Delta_{s+1} . lambda_{s+1}),
//!   lambda_s = sum_{rows a at s} h_a r_a / v_a + F_s^T lambda_{s+1}.
//!
//! The marginal correction subtracts the expectation of the whole gradient at the
//! truth, E[b] = -sum over kink columns c of [(dH/dalpha)^T V^-1 H C]_cc (H: all
//! measured rows against the track's parameters x_0 and kinks, C their covariance).
//! It has two parts: the moving kinks (A) and the state dependence of each
//! measurement's own derivative D_a(x) (B), with T_a = cov(x_a - F_{a<-0} x_0, h_a):
//!
//!   E_A = dz_s/dalpha tr(N_s^T F_s^T cov(lambda_{s+1}, theta_s)),  N_s = dg/dx G,
//!   E_B = sum_a (dD_a/dx . T_a) / v_a,
//!
//! and (C) the residuals' own mean on curved measurements (R, phi), which the
//! measurement term takes as r - E[r] (`curvature_expectation`). The kinks' part of a
//! state is relative to where the track begins (`TracksFrom`; in a vertex, its site),
//! and in a vertex the covariances are those after the vertex.
//!
//! Every covariance is the global one of the hits and kinks alone (the seed prior
//! removed): C'_ij = C_ij + C_i0 K C_0j.

use nalgebra::Vector3;

use crate::alignment::AlignSpec;
use crate::alignment::derivative::{derivative_g, Dual, NDOF};
use crate::fit::Workspace;
use crate::geometry::Plane;
use crate::kalman::{mat_mul, Matd, Vecd};
use crate::propagation::motion;
use crate::vertex::TrackRef;

/// What the alignment gradient holds: `Fixed`, the scattering held where the fit
/// put it (the gradient of earlier versions); `Profile`, the exact gradient of the
/// refitted chi2 with the kinks moving with their sensors; `Marginal`, the profile
/// gradient less its expectation (unbiased; the default).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Gradient {
    Fixed,
    Profile,
    #[default]
    Marginal,
}

impl Gradient {
    pub const NAMES: [&'static str; 3] = ["fixed", "profile", "marginal"];
    pub fn from_name(s: &str) -> Option<Gradient> {
        match s {
            "fixed" => Some(Gradient::Fixed),
            "profile" => Some(Gradient::Profile),
            "marginal" => Some(Gradient::Marginal),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Gradient::Fixed => "fixed",
            Gradient::Profile => "profile",
            Gradient::Marginal => "marginal",
        }
    }
}

/// Where a track without a vertex begins, the end whose state is independent of the
/// track's scattering: the marginal correction's (B) and (C) take the kinks' part of
/// each state relative to it (8.2). `Upstream`: every track at its lowest z.
/// `BeamLine`: at the end nearer to where the fitted line passes closest to the z axis
/// (a vertex detector around the interaction region, backward tracks flying to lower
/// z). A track in a vertex begins at the site nearest its vertex, whatever this says.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum TracksFrom {
    #[default]
    Upstream,
    BeamLine,
}

impl TracksFrom {
    pub const NAMES: [&'static str; 2] = ["upstream", "beam_line"];
    pub fn from_name(s: &str) -> Option<TracksFrom> {
        match s {
            "upstream" => Some(TracksFrom::Upstream),
            "beam_line" => Some(TracksFrom::BeamLine),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            TracksFrom::Upstream => "upstream",
            TracksFrom::BeamLine => "beam_line",
        }
    }
}

/// Per-track buffers, kept in the workspace.
#[derive(Clone, Debug, Default)]
pub struct Scratch<const D: usize> {
    /// per site: dz_cross/dalpha of the free dofs (zero elsewhere) if its kink moves
    dz: Vec<Option<[f64; NDOF]>>,
    /// per moving site s: the state shift at s+1 per unit dz of its kink
    shift: Vec<Vecd<D>>,
    /// per site: Pi_s = A_0 ... A_{s-1}, and F_{s<-0} (general transports only)
    pi: Vec<Matd<D>>,
    f0: Vec<Matd<D>>,
    /// the track begins at its last site (`TracksFrom`); then per site A_s ... A_{n-2}
    /// and F_{s<-n-1} (general transports only)
    top: bool,
    pin: Vec<Matd<D>>,
    fn_: Vec<Matd<D>>,
    /// per chain row: T_a of (B), NaN where (B) did not form it
    t_row: Vec<Vecd<D>>,
    /// a track in a vertex: the columns L_s = C'_{s,r} of its reference site r and the
    /// vertex's information W on x_r (the covariances after the vertex are C' - L W L^T);
    /// empty otherwise
    lv: Vec<Matd<D>>,
    wv: Option<Matd<D>>,
    /// per site: u_s and dx_s of (C) (`curvature_terms`)
    us: Vec<Vecd<D>>,
    dx: Vec<Vecd<D>>,
    /// per chain row: the expectation of its residual at the truth from the curvature
    /// of the measurement ((C) of theory 8.2), empty when it vanishes (`Gradient::Marginal` only)
    pub eres: Vec<f64>,
    /// per chain row: y_a = tr(h_a'' (X_a - C'_aa / 2)) of (C)
    curv: Vec<f64>,
    /// the moving kinks' part of M (`kink_hessian`)
    pub kh: KinkHessian,
    /// a track in a vertex: xi = sum_b L_b^T u_b of (C), what carries its curvature
    /// terms to the other tracks of the vertex (None where it has none)
    pub xi: Option<Vecd<D>>,
}

impl<const D: usize> Scratch<D> {
    /// A track in a vertex, after `gradient_terms` with the marginal gradient: L_s (the
    /// columns of its reference site, `vertex_columns`) and xi of (C); None otherwise.
    pub fn vertex_curvature(&self) -> Option<(&[Matd<D>], Option<&Vecd<D>>)> {
        (!self.lv.is_empty() && self.wv.is_some()).then(|| (&self.lv[..], self.xi.as_ref()))
    }

    /// Forget the vertex columns and xi of an earlier track.
    pub fn clear_vertex(&mut self) {
        self.lv.clear();
        self.wv = None;
        self.xi = None;
    }
}

/// The transport s -> s+1 as (F, F^-1), None if F is singular.
fn transport_pair<const D: usize>(ws: &Workspace<D>, s: usize) -> Option<(Matd<D>, Matd<D>)> {
    let (f, _) = ws.chain.transport(s);
    let finv = f.try_inverse()?;
    Some((f, finv))
}

/// Whether transport s carries a kink (its process noise is not zero).
fn has_kink<const D: usize>(ws: &Workspace<D>, s: usize) -> bool {
    let ch = &ws.chain;
    if s < ch.qt.len() && ch.straight_dz.get(s).is_some_and(|d| d.is_finite()) {
        return ch.qt[s].iter().any(|&v| v != 0.0);
    }
    s < ch.q.len() && ch.q[s].iter().any(|&v| v != 0.0)
}

/// The moving-scatterer gradient and (with `Gradient::Marginal`) its expectation for
/// the fitted track in `ws`, per free parameter: `sink(p, extra, expectation)`, to be
/// added to b as extra - expectation. `res`: the residual of every chain row at the
/// fitted states. Returns false if a crossing cannot be formed (track parallel to a
/// plane). `vtx`, for a track in a vertex: its reference site r, its states after the
/// vertex update x_s' and the vertex's pull on x_r, u (`vertex::updated_states`): the
/// kinks and residuals of the profile term are then those after the update (the kinks
/// of the x_s', r'_a = r_a - h_a . (x_s' - x_s)), and lambda gets u at r; the marginal
/// correction stays the track's own.
#[allow(clippy::too_many_arguments)]
pub fn gradient_terms<const D: usize>(planes: &[Plane], field: Option<&Vector3<f64>>, spec: &AlignSpec, ws: &mut Workspace<D>, res: &[f64], mode: Gradient, vtx: Option<(usize, &[Vecd<D>], &Vecd<D>, &Matd<D>)>, sink: &mut impl FnMut(usize, f64, f64)) -> bool {
    ws.ms.eres.clear();
    if mode == Gradient::Fixed || ws.sites.is_empty() {
        return true;
    }
    let mut sc = std::mem::take(&mut ws.ms);
    let ok = match vtx {
        None => terms(planes, field, spec, ws, &ws.sm.x, res, None, None, mode, &mut sc, sink),
        Some((r, xs, u, w)) => {
            let mut rs = res.to_vec();
            for (s, &(a0, a1)) in ws.chain.site_rows.iter().enumerate() {
                let d = xs[s] - ws.sm.x[s];
                let (a0, a1) = (a0 as usize, a1 as usize);
                for (r, row) in rs[a0..a1].iter_mut().zip(&ws.chain.rows[a0..a1]) {
                    *r -= row.dot(&d);
                }
            }
            terms(planes, field, spec, ws, xs, &rs, Some((r, *u)), Some(w), mode, &mut sc, sink)
        }
    };
    ws.ms = sc;
    ok
}

#[cfg(test)]
thread_local! {
    /// Tests: `kink_hessian` and its blocks by their reference paths (the general
    /// products of a track in a field, each kink's blocks on their own as for a site whose
    /// list lacks a kink's parameter), to compare with the fast ones.
    pub(crate) static REFERENCE_PATHS: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

#[cfg(test)]
thread_local! {
    /// Tests: which expectations the marginal gradient subtracts (bit 0: (A), 1: (B), 2: (C)),
    /// to compare each with the bias it removes.
    pub(crate) static TERMS: std::cell::Cell<u8> = const { std::cell::Cell::new(7) };
}

#[inline(always)]
fn term_on(bit: u8) -> bool {
    #[cfg(test)]
    return TERMS.with(|c| c.get()) & (1 << bit) != 0;
    #[cfg(not(test))]
    {
        let _ = bit;
        true
    }
}

#[inline(always)]
pub(crate) fn reference_paths() -> bool {
    #[cfg(test)]
    return REFERENCE_PATHS.with(|c| c.get());
    #[cfg(not(test))]
    false
}

/// The moving kinks' part of the Gauss-Newton M for one track (`kink_hessian`), which
/// `alignment::track` adds into the site-pair blocks of M. `nm` moving kinks.
#[derive(Clone, Debug, Default)]
pub struct KinkHessian {
    /// per moving kink: its site, its free parameters and their dz/dalpha (the first l)
    pub moving: Vec<(usize, [u32; NDOF], [f64; NDOF], usize)>,
    /// per site s and moving kink m, at s nm + m: E_s^T R V^-1 kappa_m over the site's
    /// parameter list (zero for a site without one)
    x: Vec<[f64; NDOF]>,
    /// per pair of moving kinks, at m1 * nm + m2: kappa_m1^T V^-1 R V^-1 kappa_m2
    pub g: Vec<f64>,
    /// per row a and moving kink m, at a * nm + m: V^-1 kappa_m and R V^-1 kappa_m
    wk: Vec<f64>,
    rwk: Vec<f64>,
    /// straight tracks: per row -h_pos / v
    c: Vec<[f64; 2]>,
    /// per moving kink the first row after its site
    start: Vec<usize>,
}

impl KinkHessian {
    /// E_s^T R V^-1 kappa_m, entry i of site s's parameter list.
    #[inline(always)]
    pub fn x(&self, s: usize, i: usize, m: usize) -> f64 {
        self.x[s * self.moving.len() + m][i]
    }

    /// (V^-1 kappa_m) at row a.
    #[inline(always)]
    pub fn wk(&self, a: usize, m: usize) -> f64 {
        self.wk[a * self.moving.len() + m]
    }

    /// E_s^T R V^-1 kappa_m over site s's list, zero-padded to NDOF.
    #[inline(always)]
    pub fn x_row(&self, s: usize, m: usize) -> &[f64; NDOF] {
        &self.x[s * self.moving.len() + m]
    }
}

/// The moving kinks' part of the Gauss-Newton M (theory 8.1): the refitted residuals
/// respond to a kink moved by dz with K_{a,s} dz, K_{a,s} = -h_a . F_{j<-s+1} shift_s for
/// the rows a at the sites j after s (shift_s as in `moving_kinks`), so the profile
/// gradient is (D + K)^T V^-1 r and its M is (D + K)^T V^-1 R V^-1 (D + K). Forms, into
/// `ws.ms.kh`, what E^T R V^-1 K + its transpose + K^T V^-1 R V^-1 K adds to the M of
/// `add_blocks` (E = V^-1 D, R = V - H C H^T from `ws.hch`). Taken at the track's own
/// fitted states and kinks (`own`: whether `gradient_terms` took them there; in a vertex
/// it took the updated ones): a rigid move of the whole detector along z then stays
/// exactly in M's null space (D + K of a common Tz is the track's first slope at every
/// row). `site`, `span`, `eval`: per row its site, parameters and E, rows of one site
/// sharing one list. False if a crossing cannot be formed.
#[allow(clippy::too_many_arguments)]
pub fn kink_hessian<const D: usize>(planes: &[Plane], field: Option<&Vector3<f64>>, spec: &AlignSpec, ws: &mut Workspace<D>, own: bool, site: &[u32], span: &[(u32, u32)], eval: &[f64]) -> bool {
    let mut sc = std::mem::take(&mut ws.ms);
    let ok = kink_hessian_with(planes, field, spec, ws, own, site, span, eval, &mut sc);
    ws.ms = sc;
    ok
}

#[allow(clippy::too_many_arguments)]
fn kink_hessian_with<const D: usize>(planes: &[Plane], field: Option<&Vector3<f64>>, spec: &AlignSpec, ws: &Workspace<D>, own: bool, site: &[u32], span: &[(u32, u32)], eval: &[f64], sc: &mut Scratch<D>) -> bool {
    let (n, ch) = (ws.sites.len(), &ws.chain);
    let nr = ch.rows.len();
    sc.kh.moving.clear();
    if n < 2 || nr == 0 {
        return true;
    }
    let straight = ch.is_straight();
    if !own || sc.dz.len() != n {
        match moving_kinks(planes, field, spec, ws, &ws.sm.x, straight, sc) {
            None => return false,
            Some(false) => return true,
            Some(true) => {}
        }
    }
    let kh = &mut sc.kh;
    moving_list(spec, ws, &sc.dz, &mut kh.moving);
    let nm = kh.moving.len();
    if nm == 0 {
        return true;
    }
    // V^-1 kappa_m
    kh.wk.clear();
    kh.wk.resize(nr * nm, 0.0);
    for (m, &(s, ..)) in kh.moving.iter().enumerate() {
        kappa(ws, s, &sc.shift[s], |a, k| kh.wk[a * nm + m] = k / ch.rows[a].v);
    }
    // R V^-1 kappa = kappa - H C H^T V^-1 kappa, all kinks at once (the rows before a
    // kink's next site, from `start`, carry no V^-1 kappa)
    kh.start.clear();
    kh.start.extend(kh.moving.iter().map(|&(s, ..)| ch.site_rows[s + 1].0 as usize));
    let first = kh.start[0];
    kh.rwk.clear();
    kh.rwk.resize(nr * nm, 0.0);
    if straight && !reference_paths() {
        rwk_straight(ws, sc, nm);
        return kink_products(site, span, eval, n, nr, nm, first, &mut sc.kh);
    }
    for a in 0..nr {
        let (hrow, out) = (&ws.hch[a * nr..(a + 1) * nr], &mut kh.rwk[a * nm..(a + 1) * nm]);
        let va = ch.rows[a].v;
        for (o, &w) in out.iter_mut().zip(&kh.wk[a * nm..(a + 1) * nm]) {
            *o = va * w;
        }
        for (b, &h) in hrow.iter().enumerate().skip(first) {
            for (o, &w) in out.iter_mut().zip(&kh.wk[b * nm..(b + 1) * nm]) {
                *o -= h * w;
            }
        }
    }
    kink_products(site, span, eval, n, nr, nm, first, kh)
}

/// The moving kinks with a free parameter that moves them, in site order: per kink its
/// site, those parameters and their dz/dalpha (the first l), from `moving_kinks`' dz.
fn moving_list<const D: usize>(spec: &AlignSpec, ws: &Workspace<D>, dz: &[Option<[f64; NDOF]>], out: &mut Vec<(usize, [u32; NDOF], [f64; NDOF], usize)>) {
    out.clear();
    for (s, dz) in dz.iter().enumerate() {
        let Some(dz) = dz else { continue };
        let al = spec.plane_alignable[ws.sites[s].plane] as usize;
        let (mut pi, mut dv, mut l) = ([0u32; NDOF], [0.0; NDOF], 0);
        for (&p, &d) in spec.par_index[al].iter().zip(dz) {
            if p >= 0 && d != 0.0 {
                (pi[l], dv[l]) = (p as u32, d);
                l += 1;
            }
        }
        if l > 0 {
            out.push((s, pi, dv, l));
        }
    }
}

/// kappa of the kink at site s, the refitted residuals' response per unit dz of it:
/// zero on the rows up to its site, then -h_a . (its state shift carried on by the
/// transports); `put(a, kappa_a)` for each row after the site.
fn kappa<const D: usize>(ws: &Workspace<D>, s: usize, shift: &Vecd<D>, mut put: impl FnMut(usize, f64)) {
    let (n, ch) = (ws.sites.len(), &ws.chain);
    let mut v = *shift;
    for j in s + 1..n {
        let (a0, a1) = ch.site_rows[j];
        for a in a0 as usize..a1 as usize {
            put(a, -ch.rows[a].dot(&v));
        }
        if j + 1 < n {
            v = transport_times(ws, j, &v);
        }
    }
}

/// One moving kink's columns of a track's rows (`moving_kink_rows`).
#[derive(Clone, Debug)]
pub struct KinkRows {
    pub site: usize,
    /// the free parameters that move it and their dz/dalpha (the first `l`)
    pub par: [u32; NDOF],
    pub dz: [f64; NDOF],
    pub l: usize,
    /// per chain row, the refitted residual's response per unit dz (K_{a,s} of 8.1)
    pub kappa: Vec<f64>,
}

/// The moving kinks of the fitted track in `ws` at its fitted states and kinks, for a
/// Millepede-II record whose rows carry D + K (theory 8.1): row a's derivative along
/// parameter `par[i]` gains kappa_a dz[i]. None if a crossing cannot be formed.
pub fn moving_kink_rows<const D: usize>(planes: &[Plane], field: Option<&Vector3<f64>>, spec: &AlignSpec, ws: &Workspace<D>) -> Option<Vec<KinkRows>> {
    let (n, nr) = (ws.sites.len(), ws.chain.rows.len());
    if n < 2 || nr == 0 {
        return Some(Vec::new());
    }
    let mut sc = Scratch::<D>::default();
    if !moving_kinks(planes, field, spec, ws, &ws.sm.x, ws.chain.is_straight(), &mut sc)? {
        return Some(Vec::new());
    }
    let mut list = Vec::new();
    moving_list(spec, ws, &sc.dz, &mut list);
    Some(list.into_iter().map(|(site, par, dz, l)| {
        let mut k = vec![0.0; nr];
        kappa(ws, site, &sc.shift[site], |a, v| k[a] = v);
        KinkRows { site, par, dz, l, kappa: k }
    }).collect())
}

/// `kink_hessian` on a straight track: kappa_m is -h_a,pos . shift_m,pos on every row
/// after its site (the shift is in the positions, which the transports keep), so H C H^T
/// V^-1 kappa_m at row a is shift_m . sum_{b >= f_m} (H C H^T)_ab c_b, c_b = -h_b,pos /
/// v_b: one suffix sum per row for all kinks instead of a product per kink.
fn rwk_straight<const D: usize>(ws: &Workspace<D>, sc: &mut Scratch<D>, nm: usize) {
    let (ch, nr) = (&ws.chain, ws.chain.rows.len());
    let kh = &mut sc.kh;
    kh.c.clear();
    kh.c.extend(ch.rows.iter().map(|r| [-r.h[0] / r.v, -r.h[1] / r.v]));
    let (c, start) = (&kh.c[..], &kh.start[..]);
    for a in 0..nr {
        let hrow = &ws.hch[a * nr..(a + 1) * nr];
        let va = ch.rows[a].v;
        let (wk, rwk) = (&kh.wk[a * nm..(a + 1) * nm], &mut kh.rwk[a * nm..(a + 1) * nm]);
        // the suffix sum from the last row down, read off at each kink's first row (the
        // kinks in site order; one whose site is the last has no rows after it: sum 0)
        let (mut s0, mut s1, mut b) = (0.0f64, 0.0f64, nr);
        for m in (0..nm).rev() {
            let st = start[m];
            if st < b {
                for (&h, cb) in hrow[st..b].iter().zip(&c[st..b]) {
                    s0 += h * cb[0];
                    s1 += h * cb[1];
                }
                b = st;
            }
            let sh = &sc.shift[kh.moving[m].0];
            rwk[m] = va * wk[m] - (sh[0] * s0 + sh[1] * s1);
        }
    }
}

/// The rest of `kink_hessian` from V^-1 kappa and R V^-1 kappa.
#[allow(clippy::too_many_arguments)]
fn kink_products(site: &[u32], span: &[(u32, u32)], eval: &[f64], n: usize, nr: usize, nm: usize, first: usize, kh: &mut KinkHessian) -> bool {
    // E_s^T R V^-1 kappa_m per site with a parameter list
    kh.x.clear();
    kh.x.resize(n * nm, [0.0; NDOF]);
    for a in 0..nr {
        let (sr, lr) = (span[a].0 as usize, span[a].1 as usize);
        let s = site[a] as usize;
        // E padded to NDOF: fixed-size inner loops
        let mut e = [0.0; NDOF];
        e[..lr].copy_from_slice(&eval[sr..sr + lr]);
        let (xs, rs) = (&mut kh.x[s * nm..(s + 1) * nm], &kh.rwk[a * nm..(a + 1) * nm]);
        for m in 0..nm.min(xs.len()).min(rs.len()) {
            let (x, r) = (&mut xs[m], rs[m]);
            for i in 0..NDOF {
                x[i] += e[i] * r;
            }
        }
    }
    // kappa^T V^-1 R V^-1 kappa: V^-1 kappa_m1 is zero above its first row, so row a
    // takes the kinks that begin at or before it
    kh.g.clear();
    kh.g.resize(nm * nm, 0.0);
    let mut cnt = 0;
    for a in first..nr {
        while cnt < nm && kh.start[cnt] <= a {
            cnt += 1;
        }
        let (w, r) = (&kh.wk[a * nm..(a + 1) * nm], &kh.rwk[a * nm..(a + 1) * nm]);
        for (m1, &wm) in w.iter().enumerate().take(cnt) {
            for (gm, &rm) in kh.g[m1 * nm + m1..(m1 + 1) * nm].iter_mut().zip(&r[m1..]) {
                *gm += wm * rm;
            }
        }
    }
    true
}

/// The moving-scatterer term of the material between a track's reference site and its
/// vertex (`TrackRef::ext`, e.g. a backward track's last plane): moving kink m by dz
/// moves the track's state at the vertex by G_m (g(x_m) - g(x_m + w_m)) dz, with the
/// kink's estimate after the vertex fit w_m = Q_m G_m^T C_in^-1 dp; the vertex term of
/// the chi2, (p - p')^T C_in^-1 (p - p'), then changes at the rate
/// -2 (C_in^-1 dp) . G_m (g(x_m) - g(x_m + w_m)) per unit dz.
#[allow(clippy::too_many_arguments)]
pub fn vertex_kink_terms<const D: usize>(planes: &[Plane], field: Option<&Vector3<f64>>, spec: &AlignSpec, r: &TrackRef<D>, dp: &Vecd<D>, mode: Gradient, sink: &mut impl FnMut(usize, f64, f64)) -> bool {
    if mode == Gradient::Fixed || r.ext.is_empty() {
        return true;
    }
    let Some(wdp) = crate::kalman::spd_solve(&r.cin, dp) else {
        return false;
    };
    for k in &r.ext {
        let al = spec.plane_alignable[k.plane];
        if al < 0 || !moves_crossing(&planes[k.plane], &spec.frame_axes[al as usize], &spec.par_index[al as usize]) {
            continue;
        }
        let al = al as usize;
        let mut dz = [0.0; NDOF];
        let mut dummy = [[0.0; NDOF]; 2];
        if derivative_g(&planes[k.plane], None, [k.x[0], k.x[1], k.x[2], k.x[3]], k.z, &spec.frame_origin[al], &spec.frame_axes[al], &mut dummy, Some(&mut dz)).is_none() {
            return false;
        }
        let w = k.q * (k.g.tr_mul(&wdp));
        let shift = k.g * (motion(&k.x, field).0 - motion(&(k.x + w), field).0);
        let term = -wdp.dot(&shift);
        for (j, &dzj) in dz.iter().enumerate() {
            let p = spec.par_index[al][j];
            if p >= 0 && dzj != 0.0 {
                sink(p as usize, dzj * term, 0.0);
            }
        }
    }
    true
}

/// The gradient's scattering terms of one track (see `gradient_terms`), evaluated at
/// the states `xs` with residuals `res`: the moving kinks' profile term (8.1) and, for
/// `Gradient::Marginal`, the expectation to subtract (8.2: (B) each measurement's own
/// derivative, (A) the moving kinks).
#[allow(clippy::too_many_arguments)]
fn terms<const D: usize>(planes: &[Plane], field: Option<&Vector3<f64>>, spec: &AlignSpec, ws: &Workspace<D>, xs: &[Vecd<D>], res: &[f64], pull: Option<(usize, Vecd<D>)>, vertex_w: Option<&Matd<D>>, mode: Gradient, sc: &mut Scratch<D>, sink: &mut impl FnMut(usize, f64, f64)) -> bool {
    let straight = ws.chain.is_straight();
    let Some(any) = moving_kinks(planes, field, spec, ws, xs, straight, sc) else {
        return false;
    };
    if any {
        profile_term(spec, ws, res, pull, sc, sink);
    }
    if mode != Gradient::Marginal {
        return true;
    }
    sc.top = begins_at_last_site(spec, ws, pull.as_ref().map(|p| p.0));
    if !forward_products(ws, straight, sc) {
        return false;
    }
    vertex_columns(ws, pull.as_ref().map(|p| p.0), vertex_w, sc);
    // (B) also forms T_a for (C); a test that leaves (B) out discards its terms
    let ok_b = if term_on(1) { own_derivative_terms(planes, spec, ws, straight, sc, sink) } else { own_derivative_terms(planes, spec, ws, straight, sc, &mut |_, _, _| {}) };
    if !ok_b || (term_on(2) && !curvature_expectation(planes, ws, straight, true, sc)) {
        return false;
    }
    !any || !term_on(0) || moving_kink_expectation(field, spec, ws, straight, sc, sink)
}

/// (extra, expect) times dz/dalpha into the sink, for the free dofs of site s's alignable.
fn emit<const D: usize>(spec: &AlignSpec, ws: &Workspace<D>, sink: &mut impl FnMut(usize, f64, f64), s: usize, extra: f64, expect: f64, dz: &[f64; NDOF]) {
    let al = spec.plane_alignable[ws.sites[s].plane] as usize;
    for k in 0..NDOF {
        let p = spec.par_index[al][k];
        if p >= 0 && dz[k] != 0.0 {
            sink(p as usize, dz[k] * extra, dz[k] * expect);
        }
    }
}

/// The kinks that move (8.1): per site dz/dalpha of its crossing (`sc.dz`, None where
/// no free dof moves it) and the state shift at s+1 per unit dz (`sc.shift`). Some(any
/// moves); None if a crossing cannot be formed.
fn moving_kinks<const D: usize>(planes: &[Plane], field: Option<&Vector3<f64>>, spec: &AlignSpec, ws: &Workspace<D>, xs: &[Vecd<D>], straight: bool, sc: &mut Scratch<D>) -> Option<bool> {
    let n = ws.sites.len();
    let ch = &ws.chain;
    let state4 = |x: &Vecd<D>| [x[0], x[1], x[2], x[3]];
    // 1. the kinks that move: dz/dalpha of the crossing, the kink and the state shift
    sc.dz.clear();
    sc.shift.clear();
    let mut any = false;
    for s in 0..n {
        sc.shift.push(Vecd::<D>::zeros());
        let site = &ws.sites[s];
        let al = spec.plane_alignable[site.plane];
        if s + 1 == n || al < 0 || !has_kink(ws, s) {
            sc.dz.push(None);
            continue;
        }
        let al = al as usize;
        if !moves_crossing(&planes[site.plane], &spec.frame_axes[al], &spec.par_index[al]) {
            sc.dz.push(None);
            continue;
        }
        let mut dz = [0.0; NDOF];
        let mut dummy = [[0.0; NDOF]; 2];
        if derivative_g(&planes[site.plane], None, state4(&xs[s]), site.z, &spec.frame_origin[al], &spec.frame_axes[al], &mut dummy, Some(&mut dz)).is_none() {
            return None;
        }
        for k in 0..NDOF {
            if spec.par_index[al][k] < 0 {
                dz[k] = 0.0;
            }
        }
        if dz.iter().all(|&d| d == 0.0) {
            sc.dz.push(None);
            continue;
        }
        any = true;
        let (x0, x1) = (&xs[s], &xs[s + 1]);
        if straight {
            let th = [x1[2] - x0[2], x1[3] - x0[3]];
            sc.shift[s][0] = -th[0];
            sc.shift[s][1] = -th[1];
        } else {
            // theta = G^T F^-1 (x_{s+1} - F x_s - b_s); shift = F (g(x_s) - g(x_s + G theta))
            let Some((f, finv)) = transport_pair(ws, s) else {
                return None;
            };
            let w = x1 - f * x0 - ch.b[s];
            let y = finv * w;
            let th = [y[2], y[3]];
            let mut xp = *x0;
            xp[2] += th[0];
            xp[3] += th[1];
            sc.shift[s] = f * (motion(x0, field).0 - motion(&xp, field).0);
        }
        sc.dz.push(Some(dz));
    }
    Some(any)
}

/// The profile term (8.1): -dz/dalpha (shift . lambda_{s+1}), lambda carried backwards.
fn profile_term<const D: usize>(spec: &AlignSpec, ws: &Workspace<D>, res: &[f64], pull: Option<(usize, Vecd<D>)>, sc: &Scratch<D>, sink: &mut impl FnMut(usize, f64, f64)) {
    let (n, ch) = (ws.sites.len(), &ws.chain);
    // 2. the profile term, lambda carried backwards. A vertex ties the track at its
    // reference site r: holding the track's x_0 and kinks, a kink before r moves x_r,
    // and the vertex term of the chi2 changes with it at the rate of its pull on x_r,
    // -(1/2) d chi2_vertex / dx_r = +(1/2) d chi2_track / dx_r = F^T C_in^-1 dp (the two
    // balance at the joint minimum): one more source of lambda at r (none for r = 0).
    {
        let mut lam = Vecd::<D>::zeros();
        for s in (0..n).rev() {
            if s + 1 < n {
                if let Some(dz) = &sc.dz[s] {
                    emit(spec, ws, sink, s, -sc.shift[s].dot(&lam), 0.0, dz);
                }
                lam = transpose_times(ws, s, &lam);
            }
            let (ra, rb) = ch.site_rows[s];
            for a in ra as usize..rb as usize {
                let row = &ch.rows[a];
                lam += row.h * (res[a] / row.v);
            }
            if let Some((r, u)) = &pull {
                if *r == s {
                    lam += u;
                }
            }
        }
    }
}

/// Whether the track begins at its last site: at the vertex's site r for a track in a
/// vertex; with `TracksFrom::BeamLine` where the line's closest approach to the z axis
/// is beyond the middle of its sites.
fn begins_at_last_site<const D: usize>(spec: &AlignSpec, ws: &Workspace<D>, vertex_site: Option<usize>) -> bool {
    let n = ws.sites.len();
    if n < 2 {
        return false;
    }
    if let Some(r) = vertex_site {
        return r + 1 == n;
    }
    if spec.tracks_from != TracksFrom::BeamLine {
        return false;
    }
    let x = &ws.sm.x[0];
    let t2 = x[2] * x[2] + x[3] * x[3];
    if t2.is_nan() || t2 <= 1e-12 {
        return false;
    }
    let z_poca = ws.sites[0].z - (x[0] * x[2] + x[1] * x[3]) / t2;
    z_poca > 0.5 * (ws.sites[0].z + ws.sites[n - 1].z)
}

/// Products for the marginal correction: Pi_s = A_0 ... A_{s-1} and F_{s<-0}; for a
/// track that begins at its last site N also A_s ... A_{N-1} and F_{s<-N}. False if a
/// transport cannot be inverted.
fn forward_products<const D: usize>(ws: &Workspace<D>, straight: bool, sc: &mut Scratch<D>) -> bool {
    let (n, ch, sm) = (ws.sites.len(), &ws.chain, &ws.sm);
    sc.pi.clear();
    sc.f0.clear();
    let mut pi = Matd::<D>::identity();
    let mut f0 = Matd::<D>::identity();
    for s in 0..n {
        if s > 0 {
            pi = mat_mul(&pi, &sm.a[s - 1]);
            if !straight {
                f0 = ch.transport(s - 1).0 * f0;
            }
        }
        sc.pi.push(pi);
        sc.f0.push(f0);
    }
    sc.pin.clear();
    sc.fn_.clear();
    if sc.top {
        sc.pin.resize(n, Matd::<D>::identity());
        sc.fn_.resize(n, Matd::<D>::identity());
        for s in (0..n - 1).rev() {
            sc.pin[s] = mat_mul(&sm.a[s], &sc.pin[s + 1]);
            if !straight {
                let Some((_, finv)) = transport_pair(ws, s) else {
                    return false;
                };
                sc.fn_[s] = finv * sc.fn_[s + 1];
            }
        }
    }
    true
}

/// For a track in a vertex (reference site r, the vertex's information W on x_r):
/// L_s = C'_{s,r} for every site, by the smoother gains (C_{s,r} = A_s .. A_{r-1} C_rr
/// below r, C_ss A_{s-1}^T .. A_r^T above), the seed prior removed (C'_{s,r} = C_{s,r} +
/// C_s0 K C_0r). Clears them otherwise.
fn vertex_columns<const D: usize>(ws: &Workspace<D>, r: Option<usize>, w: Option<&Matd<D>>, sc: &mut Scratch<D>) {
    sc.lv.clear();
    sc.wv = None;
    let (Some(r), Some(w)) = (r, w) else { return };
    let (sm, n) = (&ws.sm, ws.sites.len());
    sc.lv.resize(n, Matd::<D>::zeros());
    sc.lv[r] = sm.c[r];
    for s in (0..r).rev() {
        sc.lv[s] = sm.a[s] * sc.lv[s + 1];
    }
    let mut mu = Matd::<D>::identity();
    for s in r + 1..n {
        mu = sm.a[s - 1].transpose() * mu;
        sc.lv[s] = sm.c[s] * mu;
    }
    if sm.prior.removed {
        // C_s0 K C_0r = C_ss Pi_s^T K C_0r, C_0r = Pi_r C_rr
        let kc0r = sm.prior.k * (sc.pi[r] * sm.c[r]);
        for s in 0..n {
            sc.lv[s] += sm.c[s] * sc.pi[s].transpose() * kc0r;
        }
    }
    sc.wv = Some(*w);
}

/// F_{s<-ref} m: columns of states at the site where the track begins (0, or the last
/// site with `sc.top`) transported to site s (straight: the positions move by dz times
/// the slopes).
fn from_ref<const D: usize, const C: usize>(ws: &Workspace<D>, sc: &Scratch<D>, s: usize, straight: bool, m: &nalgebra::SMatrix<f64, D, C>) -> nalgebra::SMatrix<f64, D, C> {
    let n = ws.sites.len();
    if straight {
        let zref = if sc.top { ws.sites[n - 1].z } else { ws.sites[0].z };
        let dz = ws.sites[s].z - zref;
        let mut o = *m;
        for j in 0..C {
            o[(0, j)] += dz * m[(2, j)];
            o[(1, j)] += dz * m[(3, j)];
        }
        o
    } else if sc.top {
        sc.fn_[s] * m
    } else {
        sc.f0[s] * m
    }
}

/// The reference site's L (`vertex_columns`) transported to site s: F_{s<-ref} L_ref.
fn vertex_ref_at<const D: usize>(ws: &Workspace<D>, sc: &Scratch<D>, s: usize, straight: bool) -> Matd<D> {
    let lref = if sc.top { &sc.lv[ws.sites.len() - 1] } else { &sc.lv[0] };
    from_ref(ws, sc, s, straight, lref)
}

/// At site s: C'_ss and F_{s<-ref} C'_{ref,s}, the reference the site where the track
/// begins (0, or the last site N with `sc.top`); their difference X_s is the covariance
/// of the kinks' part of the state, x_s - F_{s<-ref} x_ref, with the state (the prior
/// removed: C'_ij = C_ij + C_i0 K C_0j).
fn kink_part_cov<const D: usize>(ws: &Workspace<D>, sc: &Scratch<D>, s: usize, straight: bool, c00k: &Matd<D>) -> (Matd<D>, Matd<D>) {
    kink_part_cov_in(ws, sc, s, straight, c00k, true)
}

/// `kink_part_cov`, with `vertex_c` false the first (C'_ss) the track's own also in a
/// vertex (what (C) takes, `curvature_terms`).
fn kink_part_cov_in<const D: usize>(ws: &Workspace<D>, sc: &Scratch<D>, s: usize, straight: bool, c00k: &Matd<D>, vertex_c: bool) -> (Matd<D>, Matd<D>) {
    let (sm, k) = (&ws.sm, &ws.sm.prior.k);
    let n = ws.sites.len();
    let c = &sm.c[s];
    let pc = sc.pi[s] * c; // C_0s
    let cp = c + pc.transpose() * k * pc;
    let cref = if sc.top {
        // C'_Ns = C_NN (A_s..A_{N-1})^T + C_N0 K C_0s, C_N0 = (Pi_N C_NN)^T
        let cnn = &sm.c[n - 1];
        let cn0 = (sc.pi[n - 1] * cnn).transpose();
        cnn * sc.pin[s].transpose() + cn0 * k * pc
    } else {
        pc + c00k * pc
    };
    let fc = from_ref(ws, sc, s, straight, &cref);
    let Some(w) = sc.wv else {
        return (cp, fc);
    };
    // after the vertex: C' - L W L^T in both
    let wl = w * sc.lv[s].transpose();
    let fc = fc - vertex_ref_at(ws, sc, s, straight) * wl;
    if vertex_c { (cp - sc.lv[s] * wl, fc) } else { (cp, fc) }
}

/// (B) of 8.2: each measurement's own derivative along T_a, for the sites whose
/// derivative depends on the state. False if a derivative cannot be formed.
fn own_derivative_terms<const D: usize>(planes: &[Plane], spec: &AlignSpec, ws: &Workspace<D>, straight: bool, sc: &mut Scratch<D>, sink: &mut impl FnMut(usize, f64, f64)) -> bool {
    let (ch, sm) = (&ws.chain, &ws.sm);
    let c00k = sm.c[0] * sm.prior.k;
    // T_a kept per row for (C) (NaN: not formed here)
    sc.t_row.clear();
    sc.t_row.resize(ch.rows.len(), Vecd::<D>::from_element(f64::NAN));
    // (B) each measurement's own derivative along T_a = (C'_aa - F_{a<-0} C'_{0a}) h_a
    for (s, site) in ws.sites.iter().enumerate() {
        let (ra, rb) = ch.site_rows[s];
        let al = spec.plane_alignable[site.plane];
        if ra == rb || al < 0 {
            continue;
        }
        let al = al as usize;
        let pl = &planes[site.plane];
        if !state_dependent(pl, &spec.frame_axes[al], &spec.par_index[al]) {
            continue;
        }
        // T_a of each row (at most two: a pixel's u and v), then dD/dx along each in one
        // dual-number pass with one direction per row
        let mut tt = [Vecd::<D>::zeros(); 2];
        let nr = ((rb - ra) as usize).min(2);
        for (ri, a) in (ra as usize..rb as usize).enumerate().take(2) {
            tt[ri] = own_direction(ws, sc, s, a, straight, &c00k);
            sc.t_row[a] = tt[ri];
        }
        let ok = if nr == 1 {
            own_terms::<D, 1>(ws, spec, pl, site, s, al, &tt, sink)
        } else {
            own_terms::<D, 2>(ws, spec, pl, site, s, al, &tt, sink)
        };
        if !ok {
            return false;
        }
    }
    true
}

/// (C) of theory 8.2: the residuals of a curved measurement (an R or phi sensor's r = |(u, v)|
/// or atan2, a tilted plane whose crossing depends on position times slope) have a
/// non-zero mean at the truth, to second order in the track's errors
///
///   E[r] = y - H C' (H^T V^-1 y + w),   y_a = tr(h_a'' (X_a - C'_aa / 2)),
///   w = sum_a G_a^T h_a'' T_a / v_a,
///
/// (h_a'' = d2h_a/dx2 at site s, X_a = C'_ss - F_{s<-ref} C'_{ref,s} the covariance of
/// the kinks' part of the state with the state, `kink_part_cov`, T_a = X_a h_a as in
/// (B), G_a = dx_s/dp).
/// y is the measurement's own curvature along the fit's errors, w the fit's normal
/// equations taken with the Jacobian at the fitted state, which the true kinks move
/// (on R and phi sensors w dominates: a phi sensor's d2phi/dr dt feeds the kinks'
/// covariance with the tangential position into the radial fit). `sc.eres` gets E[r]
/// per row (left empty when nothing is curved); the caller takes the gradient's
/// measurement term with r - E[r]. C' (H^T V^-1 y + w) at every site is one backward and
/// one forward pass over the smoother gains. The curvature of the transport in a field
/// is left out. False if a measurement cannot be formed.
fn curvature_expectation<const D: usize>(planes: &[Plane], ws: &Workspace<D>, straight: bool, near_normal: bool, sc: &mut Scratch<D>) -> bool {
    // the per-site buffers stay in the scratch across tracks
    let (mut us, mut dx) = (std::mem::take(&mut sc.us), std::mem::take(&mut sc.dx));
    let ok = curvature_terms(planes, ws, straight, near_normal, sc, &mut us, &mut dx);
    (sc.us, sc.dx) = (us, dx);
    ok
}

/// `curvature_expectation` with its buffers: u_s (sum over the site's rows of
/// (h_a y_a + h_a'' T_a) / v_a) and dx_s = sum_b C'_sb u_b.
fn curvature_terms<const D: usize>(planes: &[Plane], ws: &Workspace<D>, straight: bool, near_normal: bool, sc: &mut Scratch<D>, us: &mut Vec<Vecd<D>>, dx: &mut Vec<Vecd<D>>) -> bool {
    let (n, ch, sm) = (ws.sites.len(), &ws.chain, &ws.sm);
    let k = &sm.prior.k;
    let nr = ch.rows.len();
    sc.curv.clear();
    sc.curv.resize(nr, 0.0);
    sc.xi = None;
    us.clear();
    us.resize(n, Vecd::<D>::zeros());
    let mut any = false;
    let c00k = sm.c[0] * *k;
    for (s, site) in ws.sites.iter().enumerate() {
        let (ra, rb) = ch.site_rows[s];
        let pl = &planes[site.plane];
        let Some(kind) = pl.kind else { continue };
        if ra == rb || !curved(pl, kind) || (rb - ra) as usize != kind.dim() {
            continue;
        }
        if near_normal {
            if let Some(done) = curvature_near_normal(pl, kind, ws, sc, s, straight, &c00k, &mut us[s]) {
                any |= done;
                continue;
            }
        }
        let (cp, fc) = kink_part_cov_in(ws, sc, s, straight, &c00k, false);
        let x_k = cp - fc;
        let z = x_k - cp * 0.5;
        // one dual pass of dh/dx: directions 0..4 along the columns of Z = X - C'/2 (the
        // trace), 4 + row along T_row = X h_row (h'' T for w)
        let x = &sm.x[s];
        let tt: [Vecd<D>; 2] = std::array::from_fn(|ri| if ri < (rb - ra) as usize { x_k * ch.rows[ra as usize + ri].h } else { Vecd::<D>::zeros() });
        let sd: [Dual<6>; 4] = std::array::from_fn(|i| Dual { v: x[i], d: std::array::from_fn(|j| if j < 4 { z[(i, j)] } else { tt[j - 4][i] }) });
        let Some((rows, g)) = crate::geometry::measure_gradient(pl, kind, sd, site.z) else {
            return false;
        };
        for (ri, gr) in g.iter().enumerate().take(rows) {
            let a = ra as usize + ri;
            let row = &ch.rows[a];
            let y: f64 = (0..4).map(|j| gr[j].d[j]).sum();
            sc.curv[a] = y;
            let mut q = Vecd::<D>::zeros();
            for i in 0..4 {
                q[i] = gr[i].d[4 + ri];
            }
            us[s] += (row.h * y + q) / row.v;
            any |= y != 0.0 || q.iter().any(|&v| v != 0.0);
        }
    }
    if !any {
        return true;
    }
    // dx_s = sum_b C_sb u_b, C_sb = A_s..A_{b-1} C_bb (b > s), C_ss A_{s-1}^T..A_b^T
    // (b < s): backward w_s = A_s (C_{s+1} u_{s+1} + w_{s+1}), forward
    // y_s = A_{s-1}^T (u_{s-1} + y_{s-1}), dx_s = C_ss (u_s + y_s) + w_s
    dx.clear();
    dx.resize(n, Vecd::<D>::zeros());
    let mut w = Vecd::<D>::zeros();
    for s in (0..n).rev() {
        dx[s] = w;
        if s > 0 {
            w = sm.a[s - 1] * (sm.c[s] * us[s] + w);
        }
    }
    let mut y = Vecd::<D>::zeros();
    for s in 0..n {
        if s > 0 {
            y = sm.a[s - 1].tr_mul(&(us[s - 1] + y));
        }
        dx[s] += sm.c[s] * (us[s] + y);
    }
    // the prior removed: C'_sb = C_sb + C_s0 K C_0b, so dx'_s = dx_s + C_ss Pi_s^T K dx_0
    let kd0 = k * dx[0];
    // after the vertex: less L_s W sum_b L_b^T u_b
    if sc.wv.is_some() {
        sc.xi = Some((0..n).fold(Vecd::<D>::zeros(), |acc, b| acc + sc.lv[b].tr_mul(&us[b])));
    }
    let wlu = sc.wv.map(|w| w * sc.xi.unwrap_or_else(Vecd::<D>::zeros));
    sc.eres.clear();
    sc.eres.resize(nr, 0.0);
    for s in 0..n {
        let mut dxp = dx[s] + sm.c[s] * sc.pi[s].tr_mul(&kd0);
        if let Some(wlu) = &wlu {
            dxp -= sc.lv[s] * wlu;
        }
        let (ra, rb) = ch.site_rows[s];
        for a in ra as usize..rb as usize {
            sc.eres[a] = sc.curv[a] - ch.rows[a].dot(&dxp);
        }
    }
    true
}

/// (C) at an R or phi sensor within 1 mrad of normal to z (most of them), by products
/// with two directions instead of the 4 x 4 covariances and a dual-number pass: with the
/// crossing's first derivatives J = d(u, v)/dx and the measurement's 2 x 2 curvature
/// H_uv in (u, v) (R: t t^T / r, t the tangential unit; phi: [[2uv, v^2 - u^2],
/// [v^2 - u^2, -2uv]] / r^4), h'' = J^T H_uv J; the crossing's own second derivatives,
/// of the order of the tilt, are left out (below 1e-3 of the term at 1 mrad). Writes
/// `sc.curv` (y) and adds h_a y / v_a + h'' T_a / v_a to `u`. None where the plane is
/// not such a sensor (the general path then runs); Some(whether a term is not zero).
#[allow(clippy::too_many_arguments)]
fn curvature_near_normal<const D: usize>(pl: &Plane, kind: crate::geometry::MeasKind, ws: &Workspace<D>, sc: &mut Scratch<D>, s: usize, straight: bool, c00k: &Matd<D>, u: &mut Vecd<D>) -> Option<bool> {
    use crate::geometry::MeasKind;
    if !matches!(kind, MeasKind::Radial | MeasKind::Azimuthal) {
        return None;
    }
    let nrm = pl.normal();
    if nrm.x * nrm.x + nrm.y * nrm.y > 1e-6 {
        return None;
    }
    let (ch, sm) = (&ws.chain, &ws.sm);
    let (ra, rb) = ch.site_rows[s];
    if rb != ra + 1 {
        return None;
    }
    let x = &sm.x[s];
    let c = crate::geometry::cross(pl, x[0], x[1], ws.sites[s].z, x[2], x[3])?;
    let (uu, vv) = (c.uv[0], c.uv[1]);
    let r2 = uu * uu + vv * vv;
    if r2 < 1e-12 {
        return None;
    }
    // H_uv as the 2 x 2 [[a, b], [b, d]]
    let (a, b, d) = if kind == MeasKind::Radial {
        let r = r2.sqrt();
        (vv * vv / (r2 * r), -uu * vv / (r2 * r), uu * uu / (r2 * r))
    } else {
        let r4 = r2 * r2;
        (2.0 * uu * vv / r4, (vv * vv - uu * uu) / r4, -2.0 * uu * vv / r4)
    };
    // the rows of J as state vectors, and Z J^T = (X - C'/2) J^T column by column
    let j: [Vecd<D>; 2] = std::array::from_fn(|k| Vecd::<D>::from_fn(|i, _| if i < 4 { c.duv[k][i] } else { 0.0 }));
    let zj: [Vecd<D>; 2] = std::array::from_fn(|k| kink_part_times(ws, sc, s, straight, c00k, &j[k]));
    // y = tr(h'' Z) = tr(H_uv J Z J^T); J Z J^T symmetric in the trace
    let m00 = j[0].dot(&zj[0]);
    let m11 = j[1].dot(&zj[1]);
    let m01 = 0.5 * (j[0].dot(&zj[1]) + j[1].dot(&zj[0]));
    let y = a * m00 + 2.0 * b * m01 + d * m11;
    // h'' T_a = J^T H_uv (J T_a)
    let row = &ch.rows[ra as usize];
    let mut t = match sc.t_row.get(ra as usize) {
        Some(t) if t[0].is_finite() => *t,
        _ => own_direction(ws, sc, s, ra as usize, straight, c00k),
    };
    if let Some(w) = &sc.wv {
        t += sc.lv[s] * (w * sc.lv[s].tr_mul(&row.h));
    }
    let (jt0, jt1) = (j[0].dot(&t), j[1].dot(&t));
    let q = j[0] * (a * jt0 + b * jt1) + j[1] * (b * jt0 + d * jt1);
    sc.curv[ra as usize] = y;
    *u += (row.h * y + q) / row.v;
    Some(y != 0.0 || q.iter().any(|&v| v != 0.0))
}

/// (X_s - C'_ss / 2) v for a state vector v, X_s the covariance of the kinks' part of the
/// state with the state (`kink_part_cov`), by matrix-vector products.
fn kink_part_times<const D: usize>(ws: &Workspace<D>, sc: &Scratch<D>, s: usize, straight: bool, c00k: &Matd<D>, v: &Vecd<D>) -> Vecd<D> {
    let (sm, k) = (&ws.sm, &ws.sm.prior.k);
    let n = ws.sites.len();
    let c = &sm.c[s];
    let cv = c * v;
    let pcv = sc.pi[s] * cv; // C_0s v
    let cpv = cv + c * sc.pi[s].tr_mul(&(k * pcv)); // C'_ss v
    let crefv = if sc.top {
        let cnn = &sm.c[n - 1];
        // C'_Ns v = C_NN (A_s..A_{N-1})^T v + C_N0 K C_0s v, C_N0 = C_NN Pi_N^T
        cnn * sc.pin[s].tr_mul(v) + cnn * sc.pi[n - 1].tr_mul(&(k * pcv))
    } else {
        pcv + c00k * pcv
    };
    let fcv = from_ref(ws, sc, s, straight, &crefv);
    let Some(w) = sc.wv else {
        return cpv * 0.5 - fcv;
    };
    let wlv = w * sc.lv[s].tr_mul(v);
    cpv * 0.5 - (fcv - vertex_ref_at(ws, sc, s, straight) * wlv)
}

/// Whether a plane's measurement is curved in the track state: an R or phi sensor, or
/// a pixel or strip plane tilted by more than 1 mrad (the crossing then depends on the
/// product of position and slope; below, its bias is under 1e-6 of the hit error for
/// any realistic track errors).
#[inline]
fn curved(plane: &Plane, kind: crate::geometry::MeasKind) -> bool {
    use crate::geometry::MeasKind;
    if matches!(kind, MeasKind::Radial | MeasKind::Azimuthal) {
        return true;
    }
    let nrm = plane.normal();
    nrm.x * nrm.x + nrm.y * nrm.y > 1e-6
}

/// (A) of 8.2: the expectation of the moving kinks' term. False if a transport cannot
/// be inverted.
fn moving_kink_expectation<const D: usize>(field: Option<&Vector3<f64>>, spec: &AlignSpec, ws: &Workspace<D>, straight: bool, sc: &Scratch<D>, sink: &mut impl FnMut(usize, f64, f64)) -> bool {
    let (n, ch, sm) = (ws.sites.len(), &ws.chain, &ws.sm);
    let k = &sm.prior.k;
    // (A) the moving kinks: backward sums Y_s = sum_{a >= s} F_{a<-s}^T h_a W_a h_a^T C_{a,s}
    // (prior kept) and y_s = sum_{a >= s} F_{a<-s}^T h_a W_a g_a^T (the prior's part):
    // cov(lambda_{s+1}, theta_s) = [Y_{s+1} F_s^-T - Y_{s+1} A_s^T] G + y_{s+1} K [C_{0,s+1} F_s^-T - C_{0,s}] G
    let first = sc.dz.iter().position(|d| d.is_some()).unwrap_or(n);
    let mut yy = Matd::<D>::zeros();
    let mut yp = Matd::<D>::zeros();
    // in a vertex: Z_s = sum_{a >= s} F_{a<-s}^T h_a h_a^T L_a / v_a, and cov(lambda_{s+1},
    // theta_s) less Z_{s+1} W [L_{s+1}^T F_s^-T - L_s^T] G
    let vtx = sc.wv;
    let mut zz = Matd::<D>::zeros();
    // kink_columns(Pi_s, C_s) of the site after, when it was formed there (going down in s,
    // it is the next site's C_{0,s+1} columns of a straight track)
    let mut next_c0: Option<Matd<D>> = None;
    for s in (first..n).rev() {
        let mut this_c0 = None;
        if s + 1 < n {
            let ya = yy * sm.a[s].transpose();
            if let Some(dz) = &sc.dz[s] {
                // columns 2, 3 (the kink) of the cross covariance, D x 2
                let (yf, c1f) = if straight {
                    (yy, next_c0.unwrap_or_else(|| kink_columns(&sc.pi[s + 1], &sm.c[s + 1])))
                } else {
                    let Some((_, finv)) = transport_pair(ws, s) else {
                        return false;
                    };
                    (yy * finv.transpose(), sc.pi[s + 1] * sm.c[s + 1] * finv.transpose())
                };
                let c0s = kink_columns(&sc.pi[s], &sm.c[s]);
                this_c0 = Some(c0s);
                // yp K (C1F - C0S) on the two kink columns: K times the D x 2 difference first
                let mut kd = [[0.0; 2]; D];
                for (l, kl) in kd.iter_mut().enumerate() {
                    for (j, kj) in kl.iter_mut().enumerate() {
                        *kj = (0..D).map(|m| k[(l, m)] * (c1f[(m, 2 + j)] - c0s[(m, 2 + j)])).sum();
                    }
                }
                let mut cov = [[0.0; 2]; D];
                for (i, ci) in cov.iter_mut().enumerate() {
                    for j in 0..2 {
                        let mut v = yf[(i, 2 + j)] - ya[(i, 2 + j)];
                        for (l, kl) in kd.iter().enumerate() {
                            v += yp[(i, l)] * kl[j];
                        }
                        ci[j] = v;
                    }
                }
                if let Some(w) = vtx {
                    let l1 = if straight {
                        sc.lv[s + 1]
                    } else {
                        let Some((_, finv)) = transport_pair(ws, s) else {
                            return false;
                        };
                        finv * sc.lv[s + 1]
                    };
                    let dv = zz * w * (l1 - sc.lv[s]).transpose();
                    for (i, ci) in cov.iter_mut().enumerate() {
                        for (j, cij) in ci.iter_mut().enumerate() {
                            *cij -= dv[(i, 2 + j)];
                        }
                    }
                }
                // tr(N^T F_s^T cov) = sum_ij (F_s N)_ij cov_ij; straight: F N = [I; 0]
                let e = if straight {
                    cov[0][0] + cov[1][1]
                } else {
                    let (f, _) = ch.transport(s);
                    let nn = motion(&sm.x[s], field).1;
                    let fnm = f * nn;
                    (0..D).map(|i| fnm[(i, 2)] * cov[i][0] + fnm[(i, 3)] * cov[i][1]).sum()
                };
                emit(spec, ws, sink, s, 0.0, e, dz);
            }
            yy = transpose_times_mat(ws, s, &ya);
            yp = transpose_times_mat(ws, s, &yp);
            if vtx.is_some() {
                zz = transpose_times_mat(ws, s, &zz);
            }
        }
        next_c0 = this_c0;
        let (ra, rb) = ch.site_rows[s];
        for a in ra as usize..rb as usize {
            let row = &ch.rows[a];
            let wh = row.h / row.v;
            yy += wh * row.c_h(&sm.c[s]).transpose();
            yp += wh * ws.sm.prior.g[a].transpose();
            if vtx.is_some() {
                zz += wh * sc.lv[s].tr_mul(&row.h).transpose();
            }
        }
    }
    true
}

/// Whether a free dof of the alignable (frame axes Q) can move the crossing point along
/// the track: a translation with a component along the plane's normal n, or a rotation
/// about an axis other than n (dz = n.Q (t + w x l) / n.d, zero for every l only if
/// Q^T n is along w). Saves the crossing derivative where it vanishes (e.g. Tx, Ty, Rz of
/// planes normal to z in an unrotated frame).
#[inline]
fn moves_crossing(plane: &Plane, q: &nalgebra::Matrix3<f64>, par: &[i32; NDOF]) -> bool {
    let n = plane.normal();
    let m = q.tr_mul(&n); // the normal in the frame's axes
    let tol = 1e-15;
    (0..3).any(|k| par[k] >= 0 && m[k].abs() > tol) || (0..3).any(|k| par[3 + k] >= 0 && (0..3).any(|j| j != k && m[j].abs() > tol))
}

/// T_a = (C'_aa - F_{a<-0} C'_{0a}) h_a of chain row a at site s: the covariance of the
/// kinks' part of the state with the measurement (the prior removed); for a track that
/// begins at its last site N, (C'_aa - F_{a<-N} C'_{Na}) h_a.
#[inline]
fn own_direction<const D: usize>(ws: &Workspace<D>, sc: &Scratch<D>, s: usize, a: usize, straight: bool, c00k: &Matd<D>) -> Vecd<D> {
    if sc.top || sc.wv.is_some() {
        let (cp, fc) = kink_part_cov(ws, sc, s, straight, c00k);
        return (cp - fc) * ws.chain.rows[a].h;
    }
    let (sm, row, g) = (&ws.sm, &ws.chain.rows[a], &ws.sm.prior.g[a]);
    let c = &sm.c[s];
    let kg = ws.sm.prior.k * g;
    let mut t = row.c_h(c) + c * (sc.pi[s].tr_mul(&kg));
    let c0a = g + c00k * g;
    if straight {
        let dz = ws.sites[s].z - ws.sites[0].z;
        t[0] -= c0a[0] + dz * c0a[2];
        t[1] -= c0a[1] + dz * c0a[3];
        for i in 2..D {
            t[i] -= c0a[i];
        }
    } else {
        t -= sc.f0[s] * c0a;
    }
    t
}

/// (B) of the marginal correction at one measuring site: dD/dx . T per row, in one pass
/// of the derivative on dual numbers with N directions (the site's rows).
#[allow(clippy::too_many_arguments)]
#[inline]
fn own_terms<const D: usize, const N: usize>(ws: &Workspace<D>, spec: &AlignSpec, pl: &Plane, site: &crate::fit::Site, s: usize, al: usize, tt: &[Vecd<D>; 2], sink: &mut impl FnMut(usize, f64, f64)) -> bool {
    let x = &ws.sm.x[s];
    let sd: [Dual<N>; 4] = std::array::from_fn(|i| Dual { v: x[i], d: std::array::from_fn(|r| tt[r][i]) });
    let mut out = [[Dual::<N>::default(); NDOF]; 2];
    if derivative_g(pl, pl.kind, sd, site.z, &spec.frame_origin[al], &spec.frame_axes[al], &mut out, None).is_none() {
        return false;
    }
    let (ra, _) = ws.chain.site_rows[s];
    for ri in 0..N {
        let v = ws.chain.rows[ra as usize + ri].v;
        for kk in 0..NDOF {
            let p = spec.par_index[al][kk];
            if p >= 0 {
                sink(p as usize, 0.0, out[ri][kk].d[ri] / v);
            }
        }
    }
    true
}

/// Whether the measurement derivative of a free dof depends on the track state: not for
/// a pixel or strip plane whose free dofs are translations within the plane (D is then
/// the constant projection of the translation), so (B) of the marginal term vanishes.
#[inline]
fn state_dependent(plane: &Plane, q: &nalgebra::Matrix3<f64>, par: &[i32; NDOF]) -> bool {
    use crate::geometry::MeasKind;
    if !matches!(plane.kind, Some(MeasKind::Pixel) | Some(MeasKind::Strip)) || (3..NDOF).any(|k| par[k] >= 0) {
        return true;
    }
    let m = q.tr_mul(&plane.normal());
    (0..3).any(|k| par[k] >= 0 && m[k].abs() > 1e-15)
}

/// Columns 2, 3 (the slopes) of P C, the others zero.
#[inline]
fn kink_columns<const D: usize>(p: &Matd<D>, c: &Matd<D>) -> Matd<D> {
    let mut o = Matd::<D>::zeros();
    for j in 2..4 {
        for i in 0..D {
            let mut acc = 0.0;
            for l in 0..D {
                acc += p[(i, l)] * c[(l, j)];
            }
            o[(i, j)] = acc;
        }
    }
    o
}

/// F_s^T v.
#[inline]
fn transpose_times<const D: usize>(ws: &Workspace<D>, s: usize, v: &Vecd<D>) -> Vecd<D> {
    let dz = ws.chain.straight_dz.get(s).copied().unwrap_or(f64::NAN);
    if dz.is_finite() {
        let mut o = *v;
        o[2] += dz * v[0];
        o[3] += dz * v[1];
        return o;
    }
    ws.chain.transport(s).0.tr_mul(v)
}

/// F_s v.
#[inline]
fn transport_times<const D: usize>(ws: &Workspace<D>, s: usize, v: &Vecd<D>) -> Vecd<D> {
    let dz = ws.chain.straight_dz.get(s).copied().unwrap_or(f64::NAN);
    if dz.is_finite() {
        let mut o = *v;
        o[0] += dz * v[2];
        o[1] += dz * v[3];
        return o;
    }
    ws.chain.transport(s).0 * v
}

/// F_s^T M.
#[inline]
fn transpose_times_mat<const D: usize>(ws: &Workspace<D>, s: usize, m: &Matd<D>) -> Matd<D> {
    let dz = ws.chain.straight_dz.get(s).copied().unwrap_or(f64::NAN);
    if dz.is_finite() {
        let mut o = *m;
        for c in 0..D {
            o[(2, c)] += dz * m[(0, c)];
            o[(3, c)] += dz * m[(1, c)];
        }
        return o;
    }
    ws.chain.transport(s).0.transpose() * m
}

#[cfg(test)]
mod tests;
