//! bicmp: Bi-CMPStereo (event-frame asymmetric stereo, CVPR 2026) on any GPU through
//! hand-written WGSL compute shaders, with a plain CPU reference backend.
//!
//! Layout: `gpu` (adapter, device, shaders, pipelines), `graph` (named tensors and ops,
//! memory plan, CPU and GPU executors), `ops` (one file per op: shape rule, CPU reference,
//! WGSL dispatch), `model` (the network from named weights), `weights`, `events`, `io`, `eval`;
//! [`pipeline::Pipeline`] is the entry point from frames and events to disparity, and
//! `sequence` runs it over DSEC sequences.

pub mod backend;
pub mod bench;
pub mod cli;
pub mod demo;
pub mod error;
pub mod eval;
pub mod events;
pub mod fuzz;
pub mod gpu;
pub mod graph;
pub mod io;
pub mod limits;
pub mod model;
pub mod ops;
pub mod pipeline;
#[cfg(feature = "python")]
mod python;
pub mod sequence;
pub mod tensor;
pub mod tune;
pub mod weights;

pub use error::{Error, Result};
pub use tensor::Tensor;
