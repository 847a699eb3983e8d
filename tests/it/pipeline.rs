//! The pipeline as a library and its commands' new behaviour: decoded frames and files give
//! the same result, `run_all` (overlapped) equals `run` sample by sample, errors carry the
//! sample's label and stop the run after the finished samples were delivered; sharded runs
//! (`--shard I/N`) together write exactly the files of one run, shards that disagree are
//! refused; the GPU pipeline with device-side padding writes what bicmp wrote before the
//! pipeline existed; `bench pipeline` reports its stages and the host<->device traffic.
//!
//! Network runs are at small sizes (a 64x48 window, or `--debug-crop 100x70`, padded to
//! 112x80 on the device): seconds each on the CPU backend.

use crate::common;
use crate::pipeline_ref;

use bicmp::graph::Backend;
use bicmp::pipeline::{FrameInput, Pipeline, PipelineConfig, Sample, Size, Source};
use common::{data, run, tmpdir};
use std::path::{Path, PathBuf};
use std::sync::Arc;

const SEQ: &str = "dsec-mini/test/synth_00_a";
const T2: i64 = 49599402840;
const T4: i64 = 49599502840;

fn seq_dir() -> PathBuf {
    data(SEQ)
}

fn source() -> Source {
    let s = seq_dir();
    Source::open(
        &s.join("calibration/cam_to_cam.yaml"),
        &s.join("events/right/events.h5"),
        Some(&s.join("events/right/rectify_map.h5")),
    )
    .unwrap()
}

fn small_pipeline(backend: Backend) -> Pipeline {
    let mut cfg = PipelineConfig::new(backend, Arc::new(bicmp::weights::Weights::seeded()));
    cfg.size = Size::Centred {
        width: 64,
        height: 48,
    };
    Pipeline::new(cfg, source()).unwrap()
}

fn warped(k: u32) -> FrameInput {
    FrameInput::Warped(seq_dir().join(format!("images/warp_left/{k:06}.png")))
}

fn sample(t_us: i64, frame: FrameInput, label: &str) -> Sample {
    Sample {
        t_us,
        frame,
        label: label.into(),
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn library_run_run_all_and_decoded_frames_agree() {
    let mut p = small_pipeline(Backend::Cpu);
    assert_eq!(p.builds().0, 1, "the network is built with the pipeline");
    let a = p.run(&sample(T2, warped(2), "")).unwrap();
    let b = p.run(&sample(T4, warped(4), "")).unwrap();
    assert_eq!(a.disparity.len(), 64 * 48);
    assert_ne!(bits(&a.disparity), bits(&b.disparity));
    // The rectified frame warped here (the warp map) is the warp cache exactly.
    let r = p
        .run(&sample(
            T2,
            FrameInput::Rectified(seq_dir().join("images/left/rectified/000002.png")),
            "",
        ))
        .unwrap();
    assert_eq!(bits(&r.disparity), bits(&a.disparity));
    // A decoded frame is the file.
    let f = bicmp::io::frames::load_frame(&seq_dir().join("images/warp_left/000004.png")).unwrap();
    let d = p
        .run(&sample(
            T4,
            FrameInput::Decoded {
                frame: Arc::new(f),
                warped: true,
                name: "frame 4".into(),
            },
            "",
        ))
        .unwrap();
    assert_eq!(bits(&d.disparity), bits(&b.disparity));
    // Overlapped: the same values in the same order.
    let mut got = Vec::new();
    p.run_all(
        vec![
            sample(T2, warped(2), "a"),
            sample(T4, warped(4), "b"),
            sample(T2, warped(2), "c"),
        ],
        |k, pred| {
            got.push((k, bits(&pred.disparity)));
            Ok(())
        },
    )
    .unwrap();
    let want = vec![
        (0, bits(&a.disparity)),
        (1, bits(&b.disparity)),
        (2, bits(&a.disparity)),
    ];
    assert!(got == want, "run_all differs from run");
    // A bad sample stops the run with its label; the samples before it were delivered.
    let mut delivered = Vec::new();
    let e = p
        .run_all(
            vec![
                sample(T2, warped(2), "row 1"),
                sample(T4, warped(4), "row 2"),
                sample(1, warped(2), "row 3"),
                sample(T4, warped(4), "row 4"),
            ],
            |k, _| {
                delivered.push(k);
                Ok(())
            },
        )
        .unwrap_err();
    assert!(
        e.0.starts_with("row 3: ") && e.0.contains("outside the recording"),
        "{e}"
    );
    assert_eq!(delivered, vec![0, 1]);
    // An error of the sink stops the run too.
    let e = p
        .run_all(
            vec![sample(T2, warped(2), ""), sample(T4, warped(4), "")],
            |_, _| Err(bicmp::err!("disk full")),
        )
        .unwrap_err();
    assert_eq!(e.0, "disk full");
    // A frame of the wrong size names the file and the calibration.
    let e = p
        .run(&sample(
            T2,
            FrameInput::Warped(seq_dir().join("images/left/rectified/000002.png")),
            "",
        ))
        .err()
        .unwrap();
    assert!(
        e.0.contains("rectified/000002.png") && e.0.contains("cam_to_cam.yaml"),
        "{e}"
    );
    // Another rig of the same size keeps the compiled network.
    p.set_source(source()).unwrap();
    let again = p.run(&sample(T2, warped(2), "")).unwrap();
    assert_eq!(bits(&again.disparity), bits(&a.disparity));
    assert_eq!(p.builds().0, 1);
}

/// On the GPU the inputs stay on the device: the same disparity as the CPU pipeline within
/// the golden tolerance, and host<->device traffic within the raw event window + frame + one
/// disparity map.
#[test]
fn gpu_library_pipeline_keeps_data_on_the_device() {
    let Some(g) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    let mut p = small_pipeline(g);
    let mut c = small_pipeline(Backend::Cpu);
    let a = p.run(&sample(T4, warped(4), "")).unwrap();
    let b = c.run(&sample(T4, warped(4), "")).unwrap();
    let d = bicmp::tensor::diff(&a.disparity, &b.disparity);
    assert!(d.rel_l2 <= 5e-6 && d.max_abs <= 5e-4, "{d}");
    assert_eq!(b.traffic.total(), 0);
    let t = a.traffic;
    assert!(t.to_device > 0 && t.from_device > 0);
    // Down: the disparity (the network's 64x48) and two status blocks of the representer.
    assert_eq!(t.from_device, 64 * 48 * 4 + 2 * 128);
    assert!(
        t.total() <= a.traffic_budget(),
        "{t:?} over the budget {}",
        a.traffic_budget()
    );
    assert_eq!(a.report.stack_kept, b.report.stack_kept);
    assert_eq!(a.report.warnings, b.report.warnings);
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

/// Two sequences (copies of the fixture) under `root/test`.
fn two_sequences(root: &Path) {
    for name in ["synth_00_a", "synth_00_b"] {
        let dst = root.join("test").join(name);
        copy_dir(&seq_dir(), &dst);
        if name != "synth_00_a" {
            std::fs::rename(dst.join("synth_00_a.csv"), dst.join(format!("{name}.csv"))).unwrap();
        }
    }
}

/// Relative path -> bytes of every file under `dir`.
fn tree(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    fn walk(base: &Path, d: &Path, out: &mut std::collections::BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                let rel = p.strip_prefix(base).unwrap().display().to_string();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = Default::default();
    walk(dir, dir, &mut out);
    out
}

use crate::common::seeded_weights as weights;

fn sequence(root: &Path, out: &Path, extra: &[&str]) -> (i32, String, String) {
    let w = weights();
    let mut args = vec![
        "sequence",
        "--weights",
        w.to_str().unwrap(),
        "--seq",
        root.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--backend",
        "cpu",
        // the reference path: its files are compared with the recorded ones
        "--cpu-conv",
        "direct",
        "--exr",
        "--debug-crop",
        "100x70",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

fn one_error_line(err: &str) -> &str {
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    lines[0]
}

#[test]
fn shards_together_write_exactly_the_files_of_one_run() {
    let root = tmpdir("shards");
    two_sequences(&root);
    let whole = root.join("whole");
    let (code, stdout, err) = sequence(&root, &whole, &[]);
    assert_eq!(code, 0, "{stdout}{err}");
    assert!(stdout.contains("wrote 4 frame(s)"), "{stdout}");
    // Byte-identical to bicmp before the pipeline (the network padded to 112x80 on the host
    // then; its crop, padding and zero embedding are the pipeline's now).
    if pipeline_ref::cpu_digests_apply() {
        for s in ["synth_00_a", "synth_00_b"] {
            pipeline_ref::assert_files_match("sequence_cpu_crop100x70", &whole.join(s));
        }
    }
    // Three shards of the four samples: 1, 1 and 2 of them, in any order.
    let parts = root.join("parts");
    let mut counts = Vec::new();
    for shard in ["2/3", "0/3", "1/3"] {
        let (code, stdout, err) = sequence(&root, &parts, &["--shard", shard]);
        assert_eq!(code, 0, "{shard}: {stdout}{err}");
        let n: usize = stdout
            .split("wrote ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("{stdout}"));
        counts.push(n);
        assert!(
            stdout.contains(&format!("shard {shard}: samples")),
            "{stdout}"
        );
    }
    assert_eq!(counts, vec![2, 1, 1]);
    let (a, b) = (tree(&whole), tree(&parts));
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "file lists differ"
    );
    for (k, v) in &a {
        assert!(&b[k] == v, "{k} differs");
    }
    assert!(a.contains_key("bicmp-plan.json"));
    // Rerunning a shard resumes: nothing to compute.
    let (code, stdout, _) = sequence(&root, &parts, &["--shard", "1/3"]);
    assert_eq!(code, 0);
    assert!(stdout.contains("nothing to compute"), "{stdout}");
    // A dry run lists the shard's samples only.
    let fresh = root.join("fresh");
    let (code, stdout, err) = sequence(&root, &fresh, &["--shard", "0/3", "--dry-run"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(stdout.matches("would write").count(), 1, "{stdout}");
    assert!(stdout.contains("synth_00_a/000002.png"), "{stdout}");
    assert!(!fresh.exists());

    // A shard with another sample list is refused by the plan file; nothing is written.
    let before = tree(&parts);
    let (code, stdout, err) = sequence(&root, &parts, &["--shard", "0/2", "--every", "2"]);
    assert_ne!(code, 0, "{stdout}");
    let line = one_error_line(&err);
    assert!(
        line.contains("bicmp-plan.json") && line.contains("another sample list"),
        "{line}"
    );
    assert!(tree(&parts) == before);
    // Another sequence set too.
    let one = root.join("one");
    copy_dir(&root.join("test/synth_00_a"), &one.join("test/synth_00_a"));
    let (code, _, err) = sequence(&one, &parts, &["--shard", "0/2", "--overwrite"]);
    assert_ne!(code, 0);
    assert!(one_error_line(&err).contains("bicmp-plan.json"), "{err}");
    assert!(tree(&parts) == before);
    // Bad --shard values: one line, nothing written.
    for (bad, why) in [
        ("3/3", "I must be below N"),
        ("0/0", "N must be at least 1"),
        ("1:2", "expected I/N"),
        ("x/2", "not a non-negative integer"),
    ] {
        let out = root.join("bad");
        let (code, _, err) = sequence(&root, &out, &["--shard", bad]);
        assert_eq!(code, 1, "{bad}");
        let line = one_error_line(&err);
        assert!(line.contains(why) && line.contains(bad), "{bad}: {line}");
        assert!(!out.exists(), "{bad}: output written");
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// The GPU pipeline through `bicmp sequence`, with the inputs cut and padded (100x70 ->
/// 112x80) on the device: the files bicmp wrote before the pipeline existed.
#[test]
fn gpu_sequence_with_device_padding_writes_todays_files() {
    let Some(g) = bicmp::ops::harness::test_gpu() else {
        return;
    };
    let root = tmpdir("gpu-seq");
    let out = root.join("out");
    // One row (a lavapipe forward pass takes about a minute even at this size).
    let seq = root.join("synth_00_a");
    copy_dir(&seq_dir(), &seq);
    std::fs::write(
        seq.join("synth_00_a.csv"),
        format!("# timestamp_us, file_index\n{T2}, 2\n"),
    )
    .unwrap();
    let w = weights();
    let (code, stdout, err) = run(&[
        "sequence",
        "--weights",
        w.to_str().unwrap(),
        "--seq",
        seq.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--backend",
        "gpu",
        "--exr",
        "--debug-crop",
        "100x70",
    ]);
    assert_eq!(code, 0, "{stdout}{err}");
    assert!(stdout.contains("wrote 1 frame(s)"), "{stdout}");
    assert!(err.contains("padded to 80x112"), "{err}");
    if pipeline_ref::gpu_digests_apply(&g) {
        pipeline_ref::assert_some_files_match(
            "sequence_gpu_crop100x70",
            &out.join("synth_00_a"),
            Some("000002"),
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// `bench pipeline` on the CPU backend (the GPU backend's traffic is checked above; a
/// lavapipe forward pass costs a minute even at this size).
#[test]
fn bench_pipeline_reports_stages_and_traffic() {
    let dir = tmpdir("bench-pipeline");
    let json = dir.join("b.json");
    let backend = "cpu";
    let (code, stdout, err) = run(&[
        "bench",
        "pipeline",
        "--seq",
        seq_dir().to_str().unwrap(),
        "--size",
        "64x48",
        "--backend",
        backend,
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{err}");
    for stage in [
        "read events",
        "decode frame",
        "represent",
        "warp",
        "upload",
        "network",
        "readback",
        "export",
    ] {
        assert!(stdout.contains(stage), "{stage}: {stdout}");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let runs: Vec<serde_json::Value> = match v.get("runs") {
        Some(r) => r.as_array().unwrap().clone(),
        None => vec![v.clone()],
    };
    assert_eq!(runs.len(), 1);
    for r in &runs {
        let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k}: {r}"));
        assert_eq!(r["frames"], 2);
        let (total, net) = (f("seconds_per_frame"), f("network_seconds_per_frame"));
        assert!(total > 0.0 && net > 0.0 && net <= total, "{r}");
        assert!((f("overhead_fraction") - (1.0 - net / total)).abs() < 1e-9);
        assert_eq!(r["region"]["width"], 64);
        let bytes = f("host_device_bytes_per_frame");
        let device = r["device"].as_str().unwrap();
        if device.starts_with("cpu") {
            assert_eq!(bytes, 0.0);
        } else {
            // The events, the frame and the disparity at least; within the aim.
            assert!(bytes > 1e6, "{r}");
            assert!(bytes <= f("traffic_budget_bytes_per_frame"), "{r}");
        }
        assert!(
            r["stage_seconds_per_frame"]["network"]["median"]
                .as_f64()
                .unwrap()
                > 0.0
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Without XDG_RUNTIME_DIR (containers, plain ssh) Mesa's drivers would print
/// "XDG_RUNTIME_DIR is invalid or not set" at every Vulkan instance: bicmp gives itself a
/// private runtime folder first, so only its own lines show.
#[test]
fn no_mesa_runtime_dir_noise_without_xdg_runtime_dir() {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_bicmp"))
        .arg("info")
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("XDG_RUNTIME_DIR"), "{err}");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("adapters found"), "{out}");
}
