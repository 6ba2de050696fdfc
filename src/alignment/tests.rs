//! The block-sparse M against the dense sums.

use super::*;

/// A layout of `dims.len()` alignables, parameters numbered by alignable (`numbering` 0),
/// interleaved (1), or in contiguous ranges in the reverse order of the alignables (2).
fn layout(dims: &[usize], numbering: u8) -> BlockLayout {
    let n: usize = dims.iter().sum();
    let mut perm: Vec<i32> = (0..n as i32).collect();
    if numbering == 1 {
        perm.reverse();
        perm.rotate_left(n / 3);
    } else if numbering == 2 {
        let mut k = 0;
        for a in 0..dims.len() {
            let start: usize = dims[a + 1..].iter().sum();
            for j in 0..dims[a] {
                perm[k] = (start + j) as i32;
                k += 1;
            }
        }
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
    let spec = AlignSpec { plane_alignable: vec![], frame_origin: vec![Vector3::zeros(); nal], frame_axes: vec![Matrix3::identity(); nal], par_index, n_par: n, gradient: Default::default(), tracks_from: Default::default() };
    BlockLayout::new(&spec).unwrap()
}

#[test]
fn block_sparse_sums_every_entry_in_emission_order_whatever_the_chunks() {
    for numbering in [0, 1, 2] {
        let dims = [2, 3, 1, 6, 2, 4, 1];
        let l = std::sync::Arc::new(layout(&dims, numbering));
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
        // reference: the dense sums in emission order, both triangles; a diagonal block by
        // its upper triangle (i <= j), mirrored
        let mut dense = vec![0.0f64; n * n];
        for (a, b, v) in &blocks {
            let (pa, pb) = (&l.dofs[*a as usize], &l.dofs[*b as usize]);
            for (i, &p) in pa.iter().enumerate() {
                for (j, &q) in pb.iter().enumerate() {
                    if a == b && j < i {
                        continue;
                    }
                    dense[p as usize * n + q as usize] += v[i * pb.len() + j];
                    if a != b || i != j {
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
    let mut spec = AlignSpec { plane_alignable: vec![], frame_origin: vec![Vector3::zeros(); 2], frame_axes: vec![Matrix3::identity(); 2], par_index: vec![[0, 1, -1, -1, -1, -1], [2, 1, -1, -1, -1, -1]], n_par: 3, gradient: Default::default(), tracks_from: Default::default() };
    assert!(BlockLayout::new(&spec).unwrap_err().contains("parameter 1 belongs to two"));
    spec.par_index[1][1] = -1;
    assert!(BlockLayout::new(&spec).is_ok());
}

#[test]
fn sparse_m_drops_only_the_rounding_noise() {
    // two alignables of two dofs (diagonals 4, 9 and 4, 0): an entry below NOISE sqrt(M_ii M_jj)
    // off the diagonal is dropped, and an exact zero; a small real coupling (1e-12 of the
    // diagonal) and a zero diagonal entry are kept
    for numbering in [0, 1, 2] {
        let l = std::sync::Arc::new(layout(&[2, 2], numbering));
        let mut s = SparseM::new(l.clone());
        let (x, y) = (6.0 * super::normal::NOISE, 6.0e-12);
        SparseM::emit(&mut s.recs, 0, 0, &[4.0, 0.1 * x, 0.1 * x, 9.0]);
        SparseM::emit(&mut s.recs, 1, 1, &[4.0, 3.0, 3.0, 0.0]);
        SparseM::emit(&mut s.recs, 0, 1, &[y, 0.0, 0.5 * x, 2.0]);
        let mut total = SparseM::new(l.clone());
        total.merge(&[&s]);
        let (ip, ix, vx) = total.to_csr();
        let (p0, p1) = (&l.dofs[0], &l.dofs[1]);
        let mut want: Vec<(u32, u32, f64)> = vec![(p0[0], p0[0], 4.0), (p0[1], p0[1], 9.0), (p1[0], p1[0], 4.0), (p1[0], p1[1], 3.0), (p1[1], p1[0], 3.0), (p1[1], p1[1], 0.0), (p0[0], p1[0], y), (p1[0], p0[0], y), (p0[1], p1[1], 2.0), (p1[1], p0[1], 2.0)];
        want.sort_by_key(|e| (e.0, e.1));
        let mut got = Vec::new();
        for r in 0..4 {
            for k in ip[r] as usize..ip[r + 1] as usize {
                got.push((r as u32, ix[k] as u32, vx[k]));
            }
        }
        assert_eq!(got, want, "numbering {numbering}");
    }
}
