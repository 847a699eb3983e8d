//! The Bi-CMPStereo network built as a [`crate::graph::Graph`] from named weights
//! (spec: /work/shared/spec/architecture.md). One builder function per block template.

pub mod concentration;

pub use concentration::concentration_net;
