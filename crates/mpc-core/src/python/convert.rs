//! Shared binding plumbing: numpy input → float64 buffers (any dtype that is real, any
//! strides), shape checks naming the argument, `impl From<MpcError> for PyErr` (each variant its
//! own Python class, imported once),
//! and running a closure with the GIL released and panics caught.

use std::borrow::Cow;
use std::panic::{catch_unwind, AssertUnwindSafe};

use crate::MpcError;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

// The Python classes of `instructmpc.errors`, imported once (on first use) and cached.
mod exc {
    pyo3::import_exception!(instructmpc.errors, ShapeError);
    pyo3::import_exception!(instructmpc.errors, NonFiniteError);
    pyo3::import_exception!(instructmpc.errors, NotPositiveDefiniteError);
    pyo3::import_exception!(instructmpc.errors, InvalidHorizonError);
    pyo3::import_exception!(instructmpc.errors, InvalidParameterError);
    pyo3::import_exception!(instructmpc.errors, NumericalOverflowError);
    pyo3::import_exception!(instructmpc.errors, NotStabilizableError);
    pyo3::import_exception!(instructmpc.errors, ConvergenceError);
    pyo3::import_exception!(instructmpc.errors, SolverError);
    pyo3::import_exception!(instructmpc.errors, InternalError);
}

/// Each variant becomes an instance of its own class, built lazily (when raised) with the
/// package's constructor convention `Cls(argument, message, *details)`: `argument` the name of
/// the offending argument (`None` when there is none), `message` without that name, then the
/// structured details (`index`, `value`, `residual`, ...).
impl From<MpcError> for PyErr {
    fn from(e: MpcError) -> PyErr {
        let whole = e.to_string();
        match e {
            MpcError::Shape { arg, msg } => exc::ShapeError::new_err((arg, msg)),
            MpcError::NonFinite { arg, index } => {
                exc::NonFiniteError::new_err((arg, format!("contains NaN or inf at flat index {index}"), index))
            }
            MpcError::NotPositiveDefinite { arg, msg } => exc::NotPositiveDefiniteError::new_err((arg, msg)),
            MpcError::InvalidHorizon { arg, value } => {
                exc::InvalidHorizonError::new_err((arg, format!("horizon must be >= 1, got {value}"), value))
            }
            MpcError::InvalidParameter { arg, msg } => exc::InvalidParameterError::new_err((arg, msg)),
            MpcError::Overflow { arg, msg } => exc::NumericalOverflowError::new_err((arg, msg)),
            MpcError::NotStabilizable {
                residual,
                spectral_radius,
                ..
            } => exc::NotStabilizableError::new_err((None::<String>, whole, residual, spectral_radius)),
            MpcError::NoConvergence { iterations, change, .. } => {
                exc::ConvergenceError::new_err((None::<String>, whole, iterations, change))
            }
            MpcError::Solver { status } => exc::SolverError::new_err((None::<String>, whole, status)),
            MpcError::Internal(_) => exc::InternalError::new_err((None::<String>, whole)),
        }
    }
}

/// Runs `f` with the GIL released; a panic becomes `InternalError`, never an abort.
pub fn detached<T, F>(py: Python<'_>, f: F) -> PyResult<T>
where
    T: Send,
    F: FnOnce() -> crate::Result<T> + Send,
{
    let out = py.detach(|| catch_unwind(AssertUnwindSafe(f)));
    match out {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(e.into()),
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "panic".to_string());
            Err(MpcError::Internal(what).into())
        }
    }
}

pub fn shape_err(arg: &str, msg: impl Into<String>) -> PyErr {
    MpcError::shape(arg, msg).into()
}

/// A float64 view of any array-like: float64 input is borrowed, anything real is converted.
pub fn readonly<'py>(obj: &Bound<'py, PyAny>, arg: &str) -> PyResult<PyReadonlyArrayDyn<'py, f64>> {
    let py = obj.py();
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'py, f64>>() {
        return Ok(a);
    }
    let np = py.import("numpy")?;
    let arr = np
        .call_method1("asarray", (obj,))
        .map_err(|e| shape_err(arg, format!("cannot be converted to an array: {e}")))?;
    let kind: String = arr.getattr("dtype")?.getattr("kind")?.extract()?;
    if !matches!(kind.as_str(), "b" | "i" | "u" | "f") {
        let dtype = arr.getattr("dtype")?.str()?.to_string();
        return Err(MpcError::param(arg, format!("must hold real numbers, got dtype {dtype}")).into());
    }
    let arr = arr.call_method1("astype", ("float64",))?;
    arr.extract::<PyReadonlyArrayDyn<'py, f64>>()
        .map_err(|e| shape_err(arg, format!("cannot be read as float64: {e}")))
}

/// An input array as a row-major float64 buffer plus its shape. C-contiguous float64 input is
/// not copied; Fortran-ordered or strided input is copied in logical order.
pub struct Input<'py> {
    view: PyReadonlyArrayDyn<'py, f64>,
    pub shape: Vec<usize>,
}

impl<'py> Input<'py> {
    pub fn new(obj: &Bound<'py, PyAny>, arg: &str, ndim: usize) -> PyResult<Self> {
        let view = readonly(obj, arg)?;
        let shape = view.shape().to_vec();
        if shape.len() != ndim {
            return Err(shape_err(
                arg,
                format!("must be {ndim}-dimensional, got shape {shape:?}"),
            ));
        }
        Ok(Input { view, shape })
    }

    /// Checks each axis against `expected` (None = any), naming `what` the axis must match.
    pub fn expect(&self, arg: &str, expected: &[(Option<usize>, &str)]) -> PyResult<()> {
        for (axis, ((want, what), got)) in expected.iter().zip(&self.shape).enumerate() {
            if let Some(want) = want {
                if want != got {
                    return Err(shape_err(
                        arg,
                        format!(
                            "axis {axis} has length {got}, expected {want} ({what}); shape {:?}",
                            self.shape
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    pub fn data(&self) -> Cow<'_, [f64]> {
        if self.view.is_c_contiguous() {
            if let Ok(s) = self.view.as_slice() {
                return Cow::Borrowed(s);
            }
        }
        Cow::Owned(self.view.as_array().iter().copied().collect())
    }
}

pub fn vec1<'py>(py: Python<'py>, v: Vec<f64>) -> Bound<'py, PyArray1<f64>> {
    Array1::from_vec(v).into_pyarray(py)
}

pub fn mat2<'py>(py: Python<'py>, v: Vec<f64>, rows: usize, cols: usize) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_vec((rows, cols), v)
        .expect("buffer length matches shape")
        .into_pyarray(py)
}

pub fn arr3<'py>(py: Python<'py>, v: Vec<f64>, d0: usize, d1: usize, d2: usize) -> Bound<'py, PyArray3<f64>> {
    Array3::from_shape_vec((d0, d1, d2), v)
        .expect("buffer length matches shape")
        .into_pyarray(py)
}

pub fn dmatrix<'py>(py: Python<'py>, m: &nalgebra::DMatrix<f64>) -> Bound<'py, PyArray2<f64>> {
    mat2(py, crate::linalg::to_row_major(m), m.nrows(), m.ncols())
}

/// Reads a 2-D array-like into an nalgebra matrix.
pub fn matrix(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<nalgebra::DMatrix<f64>> {
    let input = Input::new(obj, arg, 2)?;
    let data = input.data();
    Ok(nalgebra::DMatrix::from_row_slice(input.shape[0], input.shape[1], &data))
}

fn shown(obj: &Bound<'_, PyAny>) -> String {
    obj.repr().map(|r| r.to_string()).unwrap_or_default()
}

fn bad_param(arg: &str, msg: String) -> PyErr {
    MpcError::param(arg, msg).into()
}

/// An integer argument: bools, floats and values outside the 64-bit range are
/// `InvalidParameterError`s naming the argument.
pub fn int_arg(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<i64> {
    if obj.is_instance_of::<pyo3::types::PyBool>() || obj.is_instance_of::<pyo3::types::PyFloat>() {
        return Err(bad_param(arg, format!("must be an integer, got {}", shown(obj))));
    }
    obj.extract::<i64>().map_err(|_| {
        bad_param(
            arg,
            format!("must be an integer in the 64-bit range, got {}", shown(obj)),
        )
    })
}

/// A real scalar argument (bools rejected), as f64.
pub fn float_arg(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<f64> {
    if obj.is_instance_of::<pyo3::types::PyBool>() {
        return Err(bad_param(arg, "must be a real number, got bool".into()));
    }
    obj.extract::<f64>()
        .map_err(|_| bad_param(arg, format!("must be a real number, got {}", shown(obj))))
}

/// `threads`: None (the global rayon pool) or an integer in 1..=1024.
pub fn threads_arg(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Option<usize>> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(None);
    };
    match int_arg(obj, "threads")? {
        t @ 1..=1024 => Ok(Some(t as usize)),
        t => Err(bad_param("threads", format!("must be between 1 and 1024, got {t}"))),
    }
}
