//! `parse_plain_yaml`: a plain YAML document (no anchors, aliases, tags, merge keys, duplicate
//! or complex keys, one document) built into Python dicts, lists and scalars directly from
//! yaml-rust2's events: a 10^5-module geometry in about 4 s (2.6 s of it yaml-rust2's parse),
//! where the event loop in Python (kfalign.io._fast_yaml) takes 13-30 s (issue 13).
//!
//! The values must be exactly what kfalign.io's full loader (PyYAML over libyaml, YAML 1.1)
//! gives, so:
//! - a plain scalar is resolved by the caller's `resolve(text)` (kfalign.io._plain_scalar, the
//!   loader's own resolvers), once per distinct text; quoted and block scalars are str;
//! - what makes a document not plain raises `not_plain(reason)`, and a parse error raises
//!   `not_plain` too: the caller then runs the full loader, which gives the value or the error
//!   with its line and column;
//! - where yaml-rust2 (YAML 1.2) and libyaml (YAML 1.1) may read the same text differently, this
//!   raises ValueError ("unsupported: ...") before parsing: tabs, carriage returns, a BOM,
//!   the YAML 1.1 line breaks NEL/LS/PS, characters libyaml rejects, and the indicator
//!   characters `& * ! % @ ` ?` anywhere (anchors, aliases, tags, directives, reserved
//!   indicators, complex keys: rare in a geometry, and rather read by the slower readers than
//!   guessed at). Nesting deeper than MAX_DEPTH raises ValueError too. The fuzz tests
//!   (tests/test_fuzz.py) compare the result with the full loader's.
//!
//! Never panics into Python: the parse runs under catch_unwind (a panic is a RuntimeError).

use std::collections::HashMap;

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString};
use yaml_rust2::parser::{Event, Parser};
use yaml_rust2::scanner::TScalarStyle;

/// Deeper nesting is left to the Python readers.
const MAX_DEPTH: usize = 10_000;
/// A mapping key whose text (with what follows up to its value) is longer than this is left to
/// the full loader: libyaml limits a simple key to 1024 characters, counted its own way.
const MAX_KEY_SPAN: usize = 200;

/// The first character that makes the text one this reader does not take, if any.
fn unsupported_char(text: &str) -> Option<char> {
    text.chars().find(|&c| {
        !matches!(c,
            '\n' | ' '..='~' | '\u{A0}'..='\u{D7FF}' | '\u{E000}'..='\u{FFFD}' | '\u{10000}'..='\u{10FFFF}')
            || matches!(c, '&' | '*' | '!' | '%' | '@' | '`' | '?' | '\u{FEFF}' | '\u{2028}' | '\u{2029}')
    })
}

enum Frame<'py> {
    Seq(Bound<'py, PyList>),
    Map(Bound<'py, PyDict>, Option<(Bound<'py, PyAny>, usize)>),
}

enum Fail {
    NotPlain(String),
    Unsupported(String),
    Py(PyErr),
}

impl From<PyErr> for Fail {
    fn from(e: PyErr) -> Self {
        Fail::Py(e)
    }
}

fn build<'py>(py: Python<'py>, text: &str, resolve: &Bound<'py, PyAny>) -> Result<Bound<'py, PyAny>, Fail> {
    if let Some(c) = unsupported_char(text) {
        return Err(Fail::Unsupported(format!("character {c:?}")));
    }
    if text.starts_with("...") || text.contains("\n...") {
        // a document end marker: yaml-rust2 takes one with no document before it, libyaml not
        return Err(Fail::Unsupported("document end marker".into()));
    }
    let mut parser = Parser::new_from_str(text);
    let mut memo: HashMap<String, Py<PyAny>> = HashMap::new();
    let mut stack: Vec<Frame<'py>> = Vec::new();
    let mut root: Bound<'py, PyAny> = py.None().into_bound(py);
    let mut documents = 0usize;
    loop {
        let (event, mark) = parser.next_token().map_err(|e| Fail::NotPlain(format!("parse error: {e}")))?;
        if !matches!(event, Event::SequenceEnd | Event::MappingEnd) {
            if let Some(Frame::Map(_, Some((_, at)))) = stack.last() {
                if mark.index().saturating_sub(*at) > MAX_KEY_SPAN {
                    return Err(Fail::Unsupported("long key".into()));
                }
            }
        }
        let index = mark.index();
        let val: Bound<'py, PyAny> = match event {
            Event::StreamEnd => break,
            Event::StreamStart | Event::Nothing | Event::DocumentEnd => continue,
            Event::DocumentStart => {
                documents += 1;
                if documents > 1 {
                    return Err(Fail::NotPlain("several documents".into()));
                }
                continue;
            }
            Event::Alias(_) => return Err(Fail::NotPlain("alias".into())),
            Event::Scalar(value, style, anchor, tag) => {
                if anchor != 0 || tag.is_some() {
                    return Err(Fail::NotPlain("tag or anchor".into()));
                }
                if matches!(style, TScalarStyle::Literal | TScalarStyle::Folded) {
                    // libyaml and yaml-rust2 differ on some (chomping of empty ones, a root one's indent)
                    return Err(Fail::Unsupported("block scalar".into()));
                }
                if style == TScalarStyle::Plain && value.is_empty() {
                    if let Some(Frame::Map(_, None)) = stack.last() {
                        // `: a` is a mapping with a null key to yaml-rust2, an error to libyaml
                        return Err(Fail::NotPlain("empty key".into()));
                    }
                }
                if style == TScalarStyle::Plain && value.starts_with([',', '[', ']', '{', '}', '#', '|', '>', '\'', '"', ':']) {
                    // an indicator libyaml never lets start a plain scalar (yaml-rust2 does in flow
                    // collections: `{>x}`), or a `:` (a value indicator in libyaml's flow context)
                    return Err(Fail::Unsupported("plain scalar starting with an indicator".into()));
                }
                if style == TScalarStyle::Plain {
                    match memo.get(&value) {
                        Some(v) => v.bind(py).clone(),
                        None => {
                            let v = resolve.call1((value.as_str(),))?;
                            memo.insert(value, v.clone().unbind());
                            v
                        }
                    }
                } else {
                    PyString::new(py, &value).into_any()
                }
            }
            Event::SequenceStart(anchor, tag) | Event::MappingStart(anchor, tag) if anchor != 0 || tag.is_some() => {
                return Err(Fail::NotPlain("tag or anchor".into()));
            }
            Event::SequenceStart(..) | Event::MappingStart(..) => {
                if stack.len() >= MAX_DEPTH {
                    return Err(Fail::Unsupported(format!("nesting deeper than {MAX_DEPTH}")));
                }
                if let Some(Frame::Map(_, None)) = stack.last() {
                    return Err(Fail::NotPlain("complex key".into()));
                }
                stack.push(if matches!(event, Event::SequenceStart(..)) {
                    Frame::Seq(PyList::empty(py))
                } else {
                    Frame::Map(PyDict::new(py), None)
                });
                continue;
            }
            Event::SequenceEnd | Event::MappingEnd => match stack.pop() {
                Some(Frame::Seq(l)) => l.into_any(),
                Some(Frame::Map(d, None)) => d.into_any(),
                _ => return Err(Fail::Unsupported("unbalanced events".into())),
            },
        };
        match stack.last_mut() {
            None => root = val,
            Some(Frame::Seq(l)) => l.append(val)?,
            Some(Frame::Map(d, pending)) => match pending.take() {
                None => {
                    if let Ok(s) = val.cast::<PyString>() {
                        if s.to_str()? == "<<" {
                            return Err(Fail::NotPlain("merge key".into()));
                        }
                    }
                    if d.contains(&val)? {
                        return Err(Fail::NotPlain("duplicate key".into()));
                    }
                    *pending = Some((val, index));
                }
                Some((key, _)) => d.set_item(key, val)?,
            },
        }
    }
    if !stack.is_empty() {
        return Err(Fail::Unsupported("unbalanced events".into()));
    }
    Ok(root)
}

/// The plain YAML document `text` as Python values; `resolve(s)` gives a plain scalar's value;
/// `not_plain(reason)` is raised where the full loader must read the text (see the module doc).
#[pyfunction]
pub(crate) fn parse_plain_yaml<'py>(
    py: Python<'py>,
    text: &str,
    resolve: &Bound<'py, PyAny>,
    not_plain: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| build(py, text, resolve)));
    match out {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(Fail::Py(e))) => Err(e),
        Ok(Err(Fail::NotPlain(why))) => Err(PyErr::from_value(not_plain.call1((why,))?)),
        Ok(Err(Fail::Unsupported(why))) => Err(PyValueError::new_err(format!("unsupported: {why}"))),
        Err(p) => {
            let msg = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default();
            Err(PyRuntimeError::new_err(format!("internal error in kfalign's YAML reader (please report): {msg}")))
        }
    }
}
