//! pyo3 bindings (feature `python`): convert, release the GIL, call, convert back.
//! One submodule per room of the crate; `convert` holds the shared plumbing.

use pyo3::prelude::*;

mod battery;
mod convert;
mod lq;
mod theory;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    lq::register(m)?;
    battery::register(m)?;
    theory::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
