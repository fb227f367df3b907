#![allow(clippy::unwrap_used)] // a panic is how a test fails

//! Integration tests: the real MuJoCo backend through the real pyo3 bridge, the generated data
//! set, and the `stbooster` binary. One test binary (`cargo test --test integration`).

mod bridge;
mod cli;
mod common;
mod dataset;
mod eval;
mod model;
mod mpi;
mod train;
