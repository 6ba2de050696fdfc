//! `SparseLdlt`: the sparse LDL^T of `sparse_solve`, held for many solves.

use numpy::ndarray::{Array1, Array2, ShapeBuilder};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::shape_err;
use crate::sparse_solve::SparseLdlt;

/// Sparse LDL^T of a symmetric (indefinite) matrix, held for many solves (see sparse_solve.rs).
#[pyclass(frozen, name = "SparseLdlt", module = "kfalign._core")]
pub(crate) struct PySparseLdlt {
    inner: SparseLdlt,
}

fn usize_vec(a: &[i64], what: &str) -> PyResult<Vec<usize>> {
    a.iter()
        .map(|&v| usize::try_from(v).map_err(|_| PyValueError::new_err(format!("{what}: negative entry {v}"))))
        .collect()
}

#[pymethods]
impl PySparseLdlt {
    /// Factorise the n x n symmetric matrix given in full as CSC (indptr, indices, data;
    /// no duplicates). signs: expected pivot sign per row (+1/-1); a pivot of the wrong sign
    /// or below eps in magnitude is replaced by +-delta. threads <= 1: sequential.
    #[new]
    #[pyo3(signature = (n, indptr, indices, data, signs, eps, delta, threads = 1))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        n: usize,
        indptr: PyReadonlyArray1<i64>,
        indices: PyReadonlyArray1<i64>,
        data: PyReadonlyArray1<f64>,
        signs: PyReadonlyArray1<i8>,
        eps: f64,
        delta: f64,
        threads: usize,
    ) -> PyResult<Self> {
        let cp = usize_vec(indptr.as_slice()?, "indptr")?;
        let ri = usize_vec(indices.as_slice()?, "indices")?;
        let v = data.as_slice()?.to_vec();
        let sg = signs.as_slice()?.to_vec();
        let inner = py
            .detach(move || SparseLdlt::factorize(n, cp, ri, v, &sg, eps, delta, threads))
            .map_err(PyValueError::new_err)?;
        Ok(Self { inner })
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
        let (x, res) = py.detach(|| inner.solve(&data, k, refine, tol)).map_err(PyValueError::new_err)?;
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

    /// D, in the factor's (permuted) order
    #[getter]
    fn pivots<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray1<f64>> {
        Array1::from_vec(self.inner.pivots().to_vec()).into_pyarray(py)
    }
}

