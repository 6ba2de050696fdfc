//! The binding of `fit::tracks::group_rows`: a hits table grouped by track, for
//! `kfalign.fit.prepare` and the duplicate check of `kfalign.io`.

use numpy::{PyArray1, PyReadonlyArray1};
use pyo3::prelude::*;

use super::a1;
use crate::fit::tracks::group_rows;

fn view<'a>(a: &'a PyReadonlyArray1<'_, i64>) -> std::borrow::Cow<'a, [i64]> {
    match a.as_slice() {
        Ok(s) => std::borrow::Cow::Borrowed(s),
        Err(_) => std::borrow::Cow::Owned(a.as_array().to_vec()),
    }
}

/// (order, starts, duplicate_first): the rows sorted by (event, track) (stable), the
/// first sorted row of each track, and per row (in the table's order) the earliest row
/// of its track with the same module, -1 where none.
#[pyfunction]
#[allow(clippy::type_complexity)]
pub(crate) fn group_hits<'py>(
    py: Python<'py>,
    event: PyReadonlyArray1<i64>,
    track: PyReadonlyArray1<i64>,
    module: PyReadonlyArray1<i64>,
) -> PyResult<(Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>)> {
    // the arrays as they are where contiguous and aligned, copies where not
    let (ev, tr, md) = (view(&event), view(&track), view(&module));
    let (ev, tr, md) = (&ev[..], &tr[..], &md[..]);
    if tr.len() != ev.len() || md.len() != ev.len() {
        return Err(super::shape_err("group_hits: track / module", &[tr.len(), md.len()], &format!("({},) each", ev.len())));
    }
    let (order, starts, first) = py.detach(|| group_rows(ev, tr, md));
    Ok((a1(py, order), a1(py, starts), a1(py, first)))
}
