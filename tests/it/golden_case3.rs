//! Case 3: the whole pipeline at DSEC's full 480x640 against the official PyTorch code
//! (seeded weights), through `bicmp::pipeline::Pipeline` as every command runs it. The inputs
//! are rebuilt from files, not read from the reference: the event representations come from
//! case 1's `events.h5` (5,290,804 events, DSEC Blosc layout) through the pipeline's reader
//! and rectification (on the GPU backend: the GPU representer, inputs kept on the device), the
//! image from the stored BGR bytes given as a decoded, already warped frame. Checked:
//! - the representations the network saw equal the official ones (case 1's digests);
//! - the final disparity against the official one, with the reference README's tolerances
//!   (official float32 vs float64 drift at 480x640: rel_l2 3.9e-7, max_abs 4.7e-5):
//!   rel_l2 <= 5e-6, max_abs <= 5e-4;
//! - the final disparity is byte-identical to what bicmp computed before the pipeline
//!   existed (`tests/data/pipeline/reference.json`, `case3` digests: the same inputs through
//!   `bicmp run-tensors` of commit 8807e9c).
//!
//! The CPU backend runs twice (Winograd convolutions: the bounds; the direct reference path:
//! the bounds and the recorded bytes), about a minute each. The lavapipe run is the slowest test of the suite
//! (several minutes on 2 cores); it runs in CI like every other test.

use crate::common;
use crate::pipeline_ref;

use bicmp::graph::Backend;
use bicmp::io::frames::{Frame, Image};
use bicmp::pipeline::{FrameInput, Pipeline, PipelineConfig, Readback, Sample, Source};
use bicmp::tensor::{diff, read_safetensors};
use bicmp::weights::Weights;
use bicmp::Tensor;
use common::data;
use pipeline_ref::reference;
use std::sync::Arc;

fn sha_f32(t: &[f32]) -> String {
    common::sha_bytes(&common::f32_bytes(t))
}

/// Case 3 on `backend`; `cpu_prepare: false`: the CPU backend's reference path (direct
/// convolutions), whose disparity is the recorded one byte for byte.
/// Case 3 through the pipeline on `backend` compiled with `compile`: the final disparity,
/// the reference and the seconds it took; the event representations are checked against
/// their recorded digests.
fn case3_run(backend: &Backend, compile: bicmp::graph::CompileOptions) -> (Vec<f32>, Tensor, f64) {
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("case1/expected.json")).unwrap())
            .unwrap();
    let t_end = expected["t_end"].as_i64().unwrap();
    let r = read_safetensors(&data("golden/case3.safetensors.zst")).unwrap();
    let bgr = &r["input.image_bgr_u8"];
    // [H, W, 3] in B, G, R order (the official loader's PIL RGB flipped to BGR): as an RGB
    // frame already in the event camera's view.
    assert_eq!(bgr.shape, vec![480, 640, 3]);
    let rgb: Vec<u8> = bgr
        .bytes
        .chunks(3)
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect();
    let frame = Frame::Rgb8(Image {
        width: 640,
        height: 480,
        data: rgb,
    });
    let want: Tensor = r["output.disparity"].to_f32();
    assert_eq!(want.shape, vec![1, 1, 480, 640]);

    // Case 1 has no calibration: any with a 640x480 camRect0 serves (the frame is given
    // warped, so only the event camera's size is used).
    let calib = data("dsec-mini/test/synth_00_a/calibration/cam_to_cam.yaml");
    let source = Source {
        calibration: bicmp::io::calib::load_cam_to_cam(&calib).unwrap(),
        calibration_name: calib.display().to_string(),
        events: bicmp::events::open(&data("case1/events.h5")).unwrap(),
        rectify_map: Some(common::case1_map_formula()),
    };
    let mut cfg = PipelineConfig::new(backend.clone(), Arc::new(Weights::seeded()));
    cfg.compile = compile;
    cfg.readback = Readback {
        warped_frame: false,
        inputs: true,
    };
    let mut pipe = Pipeline::new(cfg, source).unwrap();
    let t = std::time::Instant::now();
    let p = pipe
        .run(&Sample {
            t_us: t_end,
            frame: FrameInput::Decoded {
                frame: Arc::new(frame),
                warped: true,
                name: "case 3 image".into(),
            },
            label: String::new(),
        })
        .unwrap();
    // The event path is exact: the official representations.
    let inputs = p.inputs.as_ref().unwrap();
    assert_eq!(
        sha_f32(&inputs.event_stack.data),
        expected["event_stack_sha256"].as_str().unwrap()
    );
    assert_eq!(
        sha_f32(&inputs.event_voxel.data),
        expected["event_voxel_sha256"].as_str().unwrap()
    );
    (p.disparity.clone(), want, t.elapsed().as_secs_f64())
}

fn case3(backend: Backend, cpu_prepare: bool, digest_key: Option<&str>) {
    let mut compile = PipelineConfig::new(backend.clone(), Arc::new(Weights::seeded())).compile;
    compile.cpu_prepare = cpu_prepare;
    let (got, want, secs) = case3_run(&backend, compile);
    let got = &got;
    let d = diff(got, &want.data);
    eprintln!(
        "case 3 on {}{}: {d} ({secs:.1} s)",
        backend.describe(),
        if cpu_prepare { "" } else { ", direct" },
    );
    assert_eq!(got.len(), 480 * 640);
    assert!(
        d.non_finite == 0 && d.rel_l2 <= 5e-6 && d.max_abs <= 5e-4,
        "case 3 final disparity on {}: {d} (bounds rel_l2 5e-6, max_abs 5e-4)",
        backend.describe()
    );
    match digest_key {
        Some(k) => {
            let (sha, want) = (sha_f32(got), reference()["case3"][k].clone());
            let want = want.as_str().unwrap();
            if sha != want && pipeline_ref::record("case3", k, want, &sha) {
                return;
            }
            assert_eq!(
                sha,
                want,
                "case 3 on {}: not byte-identical to bicmp before the pipeline",
                backend.describe()
            )
        }
        None => eprintln!(
            "note: case 3 byte-identity not checked (no recorded digest applies to this backend and path here)"
        ),
    }
}

/// The CPU backend as users run it (Winograd convolutions): the bounds.
#[test]
fn case3_final_disparity_cpu() {
    case3(Backend::Cpu, true, None);
}

/// The CPU backend's reference path: the bounds and the recorded bytes.
#[test]
fn case3_final_disparity_cpu_direct() {
    let apply = pipeline_ref::cpu_digests_apply();
    case3(Backend::Cpu, false, apply.then_some("cpu_disparity_sha256"));
}

#[test]
fn case3_final_disparity_gpu() {
    let Some(b) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    // The digest is lavapipe's (other devices round differently: the bounds hold them).
    let apply = pipeline_ref::gpu_digests_apply(&b);
    case3(b, true, apply.then_some("lavapipe_disparity_sha256"));
}

/// Case 3 in f16 on the GPU (`--precision f16`), measured once for the drift table of
/// benches/README.md ("f16 on lavapipe"): the final disparity's mean and max |Δ| in pixels
/// against the official f32 output, held to about 2.5x the drift measured on lavapipe. Not in
/// CI: a 480x640 lavapipe run of ~10 minutes.
#[test]
#[ignore = "a 480x640 lavapipe run of ~10 min; measured once for benches/README.md"]
fn case3_f16_drift_gpu() {
    let Some(b) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    let mut compile = PipelineConfig::new(b.clone(), Arc::new(Weights::seeded())).compile;
    compile.kernels.precision = bicmp::gpu::Precision::F16;
    let (got, want, secs) = case3_run(&b, compile);
    let d = diff(&got, &want.data);
    let (mut sum, mut max) = (0f64, 0f64);
    for (g, w) in got.iter().zip(&want.data) {
        let e = (*g as f64 - *w as f64).abs();
        sum += e;
        max = max.max(e);
    }
    let mean = sum / got.len() as f64;
    eprintln!(
        "case 3 f16 on {}: {d}, mean |d| {mean:.4} px, max |d| {max:.4} px ({secs:.1} s)",
        b.describe()
    );
    // Measured on lavapipe (benches/README.md "f16 on lavapipe"): mean |Δ| 0.0137 px, max
    // |Δ| 0.078 px. Bounds: about 2.5x those, as for case 2 (the aims are 0.05, 1).
    assert!(
        d.non_finite == 0 && mean <= 0.035 && max <= 0.2,
        "case 3 f16: mean |d| {mean:.4} px, max |d| {max:.4} px (bounds 0.035, 0.2)"
    );
}
