//! `cdl._core`: the thin Python face of the cdl engines.
//!
//! This crate only converts arrays and maps engine errors to Python exceptions; every algorithm
//! lives in a pure-Rust crate under `crates/`. One module here mirrors one engine crate.

use pyo3::prelude::*;

mod buffers;
mod chemical;
mod errors;
mod graph;
mod nn;
mod physical;
mod plan;
mod tabletop;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    graph::register(m)?;
    chemical::register(m)?;
    nn::register(m)?;
    physical::register(m)?;
    plan::register(m)?;
    tabletop::register(m)?;
    Ok(())
}
