//! The Python extension module `bicmp` (cargo feature `python`; `pip install .` builds it with
//! maturin from `pyproject.toml`). numpy in, numpy out, on the library's public API:
//!
//! - [`events`]: `read_events`, `represent`, and in-memory event arrays as an
//!   [`crate::events::EventReader`];
//! - [`frames`]: calibrations from a path or a dict, `warp_frame`, `depth`;
//! - [`model`]: the `Model` class (the network on its own tensors, or the whole pipeline);
//! - [`eval`]: `evaluate`, `convert_checkpoint`;
//! - [`arrays`]: reading numpy arguments (in place when their layout allows, converted
//!   otherwise) and building numpy results (the data moves, no copy).
//!
//! The Python package around it is `src/python/bicmp/` (`__init__.py`, the typed stubs
//! `_bicmp.pyi`, `py.typed`).
//!
//! Rules every function keeps: computation runs with the GIL released ([`detach`]); errors are
//! the CLI's one-line messages, raised as `OSError` (its subclasses for a missing file or a
//! permission), `RuntimeError` (GPU and internal failures) or `ValueError` (everything about
//! the input) ([`to_py`]); long calls check for Ctrl-C between stages ([`Fail::Py`]).

mod arrays;
mod eval;
mod events;
mod frames;
mod model;

use crate::graph::Backend;
use pyo3::exceptions::{
    PyFileExistsError, PyFileNotFoundError, PyIsADirectoryError, PyNotADirectoryError, PyOSError,
    PyPermissionError, PyRuntimeError, PyUserWarning, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::PyString;

/// A failure inside a computation that runs without the GIL: a library error (converted to a
/// Python exception once the GIL is back) or a Python exception (Ctrl-C between stages).
pub(crate) enum Fail {
    Bicmp(crate::Error),
    Py(PyErr),
}

impl From<crate::Error> for Fail {
    fn from(e: crate::Error) -> Self {
        Fail::Bicmp(e)
    }
}

impl From<PyErr> for Fail {
    fn from(e: PyErr) -> Self {
        Fail::Py(e)
    }
}

pub(crate) type FResult<T> = std::result::Result<T, Fail>;

impl Fail {
    fn into_py(self, py: Python<'_>) -> PyErr {
        match self {
            Fail::Bicmp(e) => to_py(py, e),
            Fail::Py(e) => e,
        }
    }
}

/// Run `f` with the GIL released; its errors become Python exceptions.
pub(crate) fn detach<T, F>(py: Python<'_>, f: F) -> PyResult<T>
where
    F: FnOnce() -> FResult<T> + Send,
    T: Send,
{
    py.detach(f).map_err(|e| e.into_py(py))
}

/// Between two stages of a computation running without the GIL: take the GIL for a moment
/// and let Python run its signal handlers, so that Ctrl-C raises `KeyboardInterrupt` here.
pub(crate) fn check_signals() -> FResult<()> {
    Python::attach(|py| py.check_signals()).map_err(Fail::Py)
}

/// The errno of an I/O error the message carries (`... (os error 2)`), as std formats it.
fn os_errno(msg: &str) -> Option<i32> {
    let at = msg.rfind("(os error ")?;
    let rest = &msg[at + "(os error ".len()..];
    rest[..rest.find(')')?].parse().ok()
}

/// A library error as the Python exception a user expects, carrying the CLI's message:
/// - `OSError` when the operating system refused (the message ends in `(os error N)`; its
///   subclass for the errno, e.g. `FileNotFoundError`, with `errno` set), and
///   `FileNotFoundError` for the library's own "no such file" / "folder not found" messages;
/// - `RuntimeError` for the GPU (no adapter, device lost, out of memory, kernel failures) and
///   internal errors;
/// - `ValueError` for everything else: the message is about the input (a file's content, an
///   argument, a shape, a key).
pub(crate) fn to_py(py: Python<'_>, e: crate::Error) -> PyErr {
    let msg = e.0;
    let not_found = ["no such file", "no such weights file", "folder not found"];
    if let Some(errno) = os_errno(&msg) {
        let err = match errno {
            2 => PyFileNotFoundError::new_err(msg),
            1 | 13 => PyPermissionError::new_err(msg),
            17 => PyFileExistsError::new_err(msg),
            20 => PyNotADirectoryError::new_err(msg),
            21 => PyIsADirectoryError::new_err(msg),
            _ => PyOSError::new_err(msg),
        };
        let _ = err.value(py).setattr("errno", errno);
        return err;
    }
    let lower = msg.to_ascii_lowercase();
    if not_found.iter().any(|s| lower.contains(s)) {
        return PyFileNotFoundError::new_err(msg);
    }
    // The event readers refuse a folder before the OS would (`...: is a folder, not an event
    // file`).
    if lower.contains(": is a folder") {
        return PyIsADirectoryError::new_err(msg);
    }
    let gpu = [
        "gpu ",
        "gpu:",
        "gpu adapter",
        "gpu device",
        "shader",
        "kernel ",
        "internal:",
        "dispatch of",
    ];
    if gpu.iter().any(|s| lower.contains(s)) {
        return PyRuntimeError::new_err(msg);
    }
    PyValueError::new_err(msg)
}

/// A `ValueError` naming the argument.
pub(crate) fn value_error(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// `backend="auto"|"gpu"|"cpu"`, as the CLI's `--backend`: `auto` takes a hardware GPU when
/// there is one, else the CPU backend.
pub(crate) fn backend_arg(py: Python<'_>, name: &str) -> PyResult<Backend> {
    if !matches!(name, "auto" | "gpu" | "cpu") {
        return Err(value_error(format!(
            "backend: '{name}' is not a backend: use 'auto', 'gpu' or 'cpu'"
        )));
    }
    let name = name.to_string();
    detach(py, move || Ok(crate::cli::choose_backend(&name)?.0))
}

/// A path argument: `str` or `os.PathLike` (not bytes).
pub(crate) fn path_arg(obj: &Bound<'_, PyAny>) -> Option<std::path::PathBuf> {
    if obj.is_instance_of::<PyString>() || obj.hasattr("__fspath__").unwrap_or(false) {
        obj.extract::<std::path::PathBuf>().ok()
    } else {
        None
    }
}

/// Issue Python warnings (`category`) for the library's notices.
pub(crate) fn warn_all(
    py: Python<'_>,
    category: &Bound<'_, pyo3::types::PyType>,
    msgs: &[String],
) -> PyResult<()> {
    for m in msgs {
        let text = std::ffi::CString::new(m.replace('\0', " ")).unwrap_or_default();
        PyErr::warn(py, category, &text, 1)?;
    }
    Ok(())
}

/// A notice (e.g. the software-GPU note) as a `UserWarning`.
pub(crate) fn notice(py: Python<'_>, msg: Option<String>) -> PyResult<()> {
    if let Some(m) = msg {
        warn_all(py, &py.get_type::<PyUserWarning>(), &[m])?;
    }
    Ok(())
}

/// `set_threads(n)`: the CPU threads of every computation in this process (the CLI's
/// `--threads`); must come before the first computation, as the pool is built once.
#[pyfunction]
fn set_threads(py: Python<'_>, n: usize) -> PyResult<()> {
    crate::backend::set_threads(n).map_err(|e| to_py(py, e))
}

#[pymodule]
fn _bicmp(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(set_threads, m)?)?;
    events::register(m)?;
    frames::register(m)?;
    model::register(m)?;
    eval::register(m)?;
    Ok(())
}
