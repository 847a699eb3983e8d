//! The integration tests, as one crate: one link and one process (one GPU device, pipelines
//! compiled once) on the 2-core CI instead of one per file. Each module was a file of its own
//! under tests/; run one with `cargo test --release --test it <module>::`, e.g.
//! `cargo test --release --test it golden_model::`. Tests that need the shared data outside
//! the repository are `#[ignore]`d with the reason (`-- --include-ignored` runs them).

#[path = "../common/mod.rs"]
mod common;

mod bilinear_golden;
mod cli_model;
mod cpu_memory;
mod demo;
mod dsec_layout;
mod eval;
mod events_convert;
mod events_fixtures;
mod events_formats;
mod frames_calib;
mod golden_case3;
mod golden_model;
mod golden_stereo;
mod golden_vol3d;
mod gpu_inputs;
mod hostile;
mod memory_plan;
mod pipeline;
mod pipeline_ref;
mod sequence;
mod subgroup_widths;
mod tune_cache;
mod weights_load;
mod weights_mutation;
mod weights_pth;
mod weights_seeded;
