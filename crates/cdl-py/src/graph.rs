//! Bindings for `cdl-graph`.

use cdl_graph::CausalGraph;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray2};
use pyo3::prelude::*;

use crate::errors::CoreError;

fn to_graph(graph: &PyReadonlyArray2<'_, bool>) -> Result<CausalGraph, CoreError> {
    let view = graph.as_array();
    let (rows, cols) = view.dim();
    let data: Vec<bool> = match view.as_slice() {
        Some(slice) => slice.to_vec(),
        None => view.iter().copied().collect(),
    };
    Ok(CausalGraph::from_dense(rows, cols, &data)?)
}

fn to_array<'py>(py: Python<'py>, graph: &CausalGraph) -> Bound<'py, PyArray2<bool>> {
    let d = graph.num_variables();
    Array2::from_shape_vec((d, d + 1), graph.to_dense())
        .expect("dense graph has d * (d + 1) entries")
        .into_pyarray(py)
}

/// Boolean graph from a float score matrix: edge iff `score >= threshold`.
#[pyfunction]
fn graph_from_scores<'py>(
    py: Python<'py>,
    scores: PyReadonlyArray2<'py, f64>,
    threshold: f64,
) -> PyResult<Bound<'py, PyArray2<bool>>> {
    let view = scores.as_array();
    let (rows, cols) = view.dim();
    let data: Vec<f64> = view.iter().copied().collect();
    let graph = CausalGraph::from_scores(rows, cols, &data, threshold).map_err(CoreError::from)?;
    Ok(to_array(py, &graph))
}

type IndexArray<'py> = Bound<'py, PyArray1<i64>>;

/// Partition of the variables as three sorted index arrays
/// `(controllable, action_relevant, action_irrelevant)`.
#[pyfunction]
fn graph_partition<'py>(
    py: Python<'py>,
    graph: PyReadonlyArray2<'py, bool>,
) -> PyResult<(IndexArray<'py>, IndexArray<'py>, IndexArray<'py>)> {
    let graph = to_graph(&graph)?;
    let partition = py.detach(|| graph.partition());
    let to_py = |v: Vec<usize>| {
        v.into_iter()
            .map(|i| i as i64)
            .collect::<Vec<_>>()
            .into_pyarray(py)
    };
    Ok((
        to_py(partition.controllable),
        to_py(partition.action_relevant),
        to_py(partition.action_irrelevant),
    ))
}

/// Kept variable indices and the abstract graph `(k, k + 1)`.
#[pyfunction]
fn graph_abstraction<'py>(
    py: Python<'py>,
    graph: PyReadonlyArray2<'py, bool>,
) -> PyResult<(IndexArray<'py>, Bound<'py, PyArray2<bool>>)> {
    let graph = to_graph(&graph)?;
    let (kept, sub) = py.detach(|| graph.abstraction());
    let kept = kept
        .into_iter()
        .map(|i| i as i64)
        .collect::<Vec<_>>()
        .into_pyarray(py);
    Ok((kept, to_array(py, &sub)))
}

/// Multi-step influence `(steps, d, d + 1)`.
#[pyfunction]
fn graph_influence<'py>(
    py: Python<'py>,
    graph: PyReadonlyArray2<'py, bool>,
    steps: usize,
) -> PyResult<Bound<'py, PyArray3<bool>>> {
    let graph = to_graph(&graph)?;
    let d = graph.num_variables();
    let data = py.detach(|| {
        graph
            .influence(steps)
            .iter()
            .flat_map(|g| g.to_dense())
            .collect::<Vec<bool>>()
    });
    Ok(Array3::from_shape_vec((steps, d, d + 1), data)
        .expect("influence has steps * d * (d + 1) entries")
        .into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(graph_from_scores, m)?)?;
    m.add_function(wrap_pyfunction!(graph_partition, m)?)?;
    m.add_function(wrap_pyfunction!(graph_abstraction, m)?)?;
    m.add_function(wrap_pyfunction!(graph_influence, m)?)?;
    Ok(())
}
