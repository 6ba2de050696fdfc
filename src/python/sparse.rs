//! `SparseLdlt`: the sparse LDL^T of `sparse_solve`, held for many solves, and its
//! selected inverse (`selinv`).

use numpy::ndarray::{Array1, Array2, ShapeBuilder};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::{run, shape_err};
use crate::sparse_solve::SparseLdlt;

/// Sparse LDL^T of a symmetric (indefinite) matrix, held for many solves (see sparse_solve.rs).
#[pyclass(name = "SparseLdlt", module = "kfalign._core")]
pub(crate) struct PySparseLdlt {
    inner: SparseLdlt,
    /// the factorisation's threads, for its later parallel steps (each runs in a pool of
    /// its own through `run`: never in whatever pool the calling thread is in)
    threads: usize,
}

/// A numpy index array of int32 (scipy's default) or int64: taken without a copy.
#[derive(FromPyObject)]
pub(crate) enum Indices<'py> {
    I32(PyReadonlyArray1<'py, i32>),
    I64(PyReadonlyArray1<'py, i64>),
}

impl Indices<'_> {
    /// The entries widened to i64 (for the short indptr).
    fn to_i64(&self) -> PyResult<Vec<i64>> {
        Ok(match self {
            Indices::I32(a) => a.as_slice()?.iter().map(|&v| v as i64).collect(),
            Indices::I64(a) => a.as_slice()?.to_vec(),
        })
    }

    fn len(&self) -> PyResult<usize> {
        Ok(match self {
            Indices::I32(a) => a.len()?,
            Indices::I64(a) => a.len()?,
        })
    }

    /// The lower triangle of the full symmetric CSC (this: its row indices).
    fn lower(&self, n: usize, indptr: &Indices, data: &[f64]) -> PyResult<(Vec<usize>, Vec<usize>, Vec<f64>)> {
        let ip = indptr.to_i64()?;
        match self {
            Indices::I32(a) => SparseLdlt::lower_from_full(n, &ip, a.as_slice()?, data),
            Indices::I64(a) => SparseLdlt::lower_from_full(n, &ip, a.as_slice()?, data),
        }
        .map_err(PyValueError::new_err)
    }
}

fn usize_vec(a: &[i64], what: &str) -> PyResult<Vec<usize>> {
    a.iter()
        .map(|&v| usize::try_from(v).map_err(|_| PyValueError::new_err(format!("{what}: negative entry {v}"))))
        .collect()
}

/// The lower triangle of a symmetric matrix (CSC), copied from numpy arrays into the
/// core and held there until `SparseLdlt.from_lower` factorises it.
#[pyclass(name = "LowerCsc", module = "kfalign._core")]
pub(crate) struct PyLowerCsc {
    n: usize,
    inner: Option<(Vec<usize>, Vec<usize>, Vec<f64>)>,
}

#[pymethods]
impl PyLowerCsc {
    /// The lower triangle (rows >= column) of the n x n CSC matrix (indptr, indices, data),
    /// given in full or as its lower triangle alone; int32 or int64 indices.
    #[new]
    fn new(n: usize, indptr: Indices<'_>, indices: Indices<'_>, data: PyReadonlyArray1<f64>) -> PyResult<Self> {
        Ok(Self { n, inner: Some(indices.lower(n, &indptr, data.as_slice()?)?) })
    }

    /// The stored entries (0 once factorised).
    #[getter]
    fn nnz(&self) -> usize {
        self.inner.as_ref().map_or(0, |m| m.1.len())
    }
}

impl PySparseLdlt {
    #[allow(clippy::too_many_arguments)]
    fn factorised(py: Python<'_>, n: usize, lower: (Vec<usize>, Vec<usize>, Vec<f64>), signs: PyReadonlyArray1<i8>, eps: f64, delta: f64, threads: usize, n_last: usize, perm: Option<PyReadonlyArray1<i64>>, amd_dense: Option<f64>, nd: bool) -> PyResult<Self> {
        let (cp, ri, v) = lower;
        let sg = signs.as_slice()?.to_vec();
        let ord = ordering_arg(perm, n_last, amd_dense, nd)?;
        let pool = threads.max(1);
        let inner = run(py, pool, move || SparseLdlt::factorize_lower(n, cp, ri, v, &sg, eps, delta, threads, ord))?.map_err(PyValueError::new_err)?;
        Ok(Self { inner, threads: pool })
    }
}

#[pymethods]
impl PySparseLdlt {
    /// Factorise the n x n symmetric matrix given in full as CSC (indptr, indices, data;
    /// no duplicates). signs: expected pivot sign per row (+1/-1); a pivot of the wrong sign
    /// or below eps in magnitude is replaced by +-delta. threads <= 1: sequential.
    /// Ordering: AMD (faer) by default; n_last > 0: AMD on the leading n - n_last rows and
    /// the last n_last (the constraints) eliminated last; perm: a given permutation
    /// (perm[k] = the original index of the factor's row k); nd: nested dissection (METIS)
    /// instead of AMD, the last n_last rows last.
    #[new]
    #[pyo3(signature = (n, indptr, indices, data, signs, eps, delta, threads = 1, n_last = 0, perm = None, amd_dense = None, nd = false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        n: usize,
        indptr: Indices<'_>,
        indices: Indices<'_>,
        data: PyReadonlyArray1<f64>,
        signs: PyReadonlyArray1<i8>,
        eps: f64,
        delta: f64,
        threads: usize,
        n_last: usize,
        perm: Option<PyReadonlyArray1<i64>>,
        amd_dense: Option<f64>,
        nd: bool,
    ) -> PyResult<Self> {
        // the lower triangle straight from the arrays: no copy of the full matrix
        let lower = indices.lower(n, &indptr, data.as_slice()?)?;
        Self::factorised(py, n, lower, signs, eps, delta, threads, n_last, perm, amd_dense, nd)
    }

    /// `SparseLdlt(...)` of the matrix held by a `LowerCsc`, which is emptied: the caller
    /// can let its own arrays go before the factorisation (one copy of the matrix fewer
    /// beside the factor).
    #[staticmethod]
    #[pyo3(signature = (lower, signs, eps, delta, threads = 1, n_last = 0, perm = None, amd_dense = None, nd = false))]
    #[allow(clippy::too_many_arguments)]
    fn from_lower(
        py: Python<'_>,
        mut lower: PyRefMut<'_, PyLowerCsc>,
        signs: PyReadonlyArray1<i8>,
        eps: f64,
        delta: f64,
        threads: usize,
        n_last: usize,
        perm: Option<PyReadonlyArray1<i64>>,
        amd_dense: Option<f64>,
        nd: bool,
    ) -> PyResult<Self> {
        let n = lower.n;
        let m = lower.inner.take().ok_or_else(|| PyValueError::new_err("from_lower: this LowerCsc was already factorised"))?;
        Self::factorised(py, n, m, signs, eps, delta, threads, n_last, perm, amd_dense, nd)
    }

    /// Solve K X = B for B of shape (n,) or (n, k); up to `refine` refinement steps on the
    /// unregularised K until the relative residual is below tol. Returns (X, residual);
    /// residual is NaN with refine = 0.
    #[pyo3(signature = (b, refine = 10, tol = 1e-14))]
    fn solve<'py>(&self, py: Python<'py>, b: &Bound<'py, PyAny>, refine: usize, tol: f64) -> PyResult<(Bound<'py, PyAny>, f64)> {
        let n = self.inner.n();
        let (data, k, one_d) = if let Ok(a) = b.extract::<PyReadonlyArray1<f64>>() {
            (a.as_array().to_vec(), 1, true)
        } else {
            let a: PyReadonlyArray2<f64> = b.extract()?;
            let a = a.as_array();
            if a.nrows() != n {
                return Err(shape_err("b", a.shape(), &format!("({n}, k)")));
            }
            (a.t().iter().copied().collect::<Vec<f64>>(), a.ncols(), false)
        };
        let inner = &self.inner;
        let (x, res) = run(py, self.threads, || inner.solve(&data, k, refine, tol))?.map_err(PyValueError::new_err)?;
        let out = if one_d {
            Array1::from_vec(x).into_pyarray(py).into_any()
        } else {
            Array2::from_shape_vec((n, k).f(), x).expect("shape").into_pyarray(py).into_any()
        };
        Ok((out, res))
    }

    #[getter]
    fn n(&self) -> usize {
        self.inner.n()
    }

    /// pivots replaced by +-delta
    #[getter]
    fn n_regularized(&self) -> usize {
        self.inner.n_regularized()
    }

    /// stored values of the factor L (a memory measure)
    #[getter]
    fn factor_nnz(&self) -> usize {
        self.inner.factor_nnz()
    }

    /// values the selected inversion holds beside the factor (its largest supernode's dense
    /// blocks): what `errors: all` costs in memory on top of the factorisation
    #[getter]
    fn selinv_workspace(&self) -> usize {
        self.inner.selinv_workspace()
    }

    /// D, in the factor's (permuted) order
    #[getter]
    fn pivots<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray1<f64>> {
        Array1::from_vec(self.inner.pivots().to_vec()).into_pyarray(py)
    }

    /// Entries (rows[k], cols[k]) of K^-1 (of the matrix as factorised: regularised pivots
    /// included) by selected inversion of the factor (src/selinv.rs), NaN where an entry is
    /// off the factor's pattern (every entry of K's pattern is on it). The first call
    /// replaces the factor by the inverse in place: `solve` is refused afterwards.
    fn inverse_entries<'py>(
        &mut self,
        py: Python<'py>,
        rows: PyReadonlyArray1<i64>,
        cols: PyReadonlyArray1<i64>,
    ) -> PyResult<Bound<'py, numpy::PyArray1<f64>>> {
        let r = usize_vec(rows.as_slice()?, "rows")?;
        let c = usize_vec(cols.as_slice()?, "cols")?;
        let (inner, threads) = (&mut self.inner, self.threads);
        let v = run(py, threads, move || {
            inner.selected_inversion()?;
            inner.inverse_entries(&r, &c)
        })?
        .map_err(PyValueError::new_err)?;
        Ok(Array1::from_vec(v).into_pyarray(py))
    }

    /// the fill-reducing permutation: perm[k] is the original index of the factor's row k
    #[getter]
    fn perm<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray1<i64>> {
        Array1::from_vec(self.inner.perm_fwd().into_iter().map(|v| v as i64).collect()).into_pyarray(py)
    }

    /// seconds spent on (ordering + symbolic analysis, numeric factorisation)
    #[getter]
    fn timings(&self) -> (f64, f64) {
        self.inner.timings()
    }

    /// whether the factor has been replaced by the selected inverse
    #[getter]
    fn inverted(&self) -> bool {
        self.inner.is_inverted()
    }
}

/// The ordering of SparseLdlt: perm given, or AMD (amd_dense: its dense-row threshold, rows
/// of degree above amd_dense * sqrt(n) ordered last; faer's default 10) with the last n_last
/// rows after the others.
fn ordering_arg(perm: Option<PyReadonlyArray1<i64>>, n_last: usize, amd_dense: Option<f64>, nd: bool) -> PyResult<crate::sparse_solve::Ordering> {
    use crate::sparse_solve::Ordering;
    if nd {
        if perm.is_some() || amd_dense.is_some() {
            return Err(PyValueError::new_err("nested dissection takes neither perm nor amd_dense"));
        }
        return Ok(Ordering::NdLast(n_last));
    }
    Ok(match (perm, n_last, amd_dense) {
        (Some(_), _, Some(_)) => return Err(PyValueError::new_err("give perm or amd_dense, not both")),
        (Some(p), 0, None) => Ordering::Custom(usize_vec(p.as_slice()?, "perm")?),
        (Some(_), _, None) => return Err(PyValueError::new_err("give perm or n_last, not both")),
        (None, 0, None) => Ordering::Amd,
        (None, k, None) => Ordering::AmdLast(k),
        (None, k, Some(d)) => Ordering::AmdLastDense(k, d),
    })
}

/// The number of values the sparse LDL^T factor of the symmetric matrix (full CSC pattern:
/// indptr, indices) would hold with the ordering SparseLdlt would use (n_last, perm as
/// there): the ordering and symbolic analysis alone, a memory estimate before factorising.
/// Returns (factor values, flops of the supernodal factorisation).
#[pyfunction]
#[pyo3(signature = (n, indptr, indices, n_last = 0, perm = None, amd_dense = None, nd = false))]
pub(crate) fn sparse_ldlt_factor_values(
    py: Python<'_>,
    n: usize,
    indptr: Indices<'_>,
    indices: Indices<'_>,
    n_last: usize,
    perm: Option<PyReadonlyArray1<i64>>,
    amd_dense: Option<f64>,
    nd: bool,
) -> PyResult<(usize, f64)> {
    let zeros = vec![0.0; indices.len()?];
    let (cp, ri, _) = indices.lower(n, &indptr, &zeros)?;
    drop(zeros);
    let ord = ordering_arg(perm, n_last, amd_dense, nd)?;
    run(py, 1, move || crate::sparse_solve::factor_values(n, &cp, &ri, ord))?.map_err(PyValueError::new_err)
}

