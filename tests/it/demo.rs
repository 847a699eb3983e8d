//! `bicmp demo` end to end on the bundled sample (tests/data/dsec-mini/test/synth_00_a):
//! every promised file with its size and format, the DSEC PNG rule against the EXR, depth
//! against the calibration's Q, the warped frame against the official warp cache, the summary
//! metrics against `bicmp eval` on the written PNG and a ground-truth crop made here, the GPU
//! (lavapipe) run at its default size against the cpu backend, and the one-line errors that
//! leave nothing behind.
//!
//! Network runs: one on the cpu backend and one on the GPU backend at the software default
//! size (320x240), and one cpu run with a weights file (seeded weights whose final flow-head
//! biases are raised, so that the disparity is positive and the PNG / depth rules are tested
//! on real values: the seeded weights give disparity <= 0 everywhere).

use crate::common;
use crate::pipeline_ref;
use bicmp::io::export::{read_exr_single_channel, read_png16_raw};
use bicmp::tensor::{diff, read_safetensors, write_safetensors, RawTensor};
use common::{data, run, tmpdir};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const SAMPLE: &str = "dsec-mini/test/synth_00_a";
/// The sample the demo takes: the first csv row (`49599402840, 2`), frame 000002.
const FILE_INDEX: &str = "000002";
/// The default region of software devices: centred 320x240 of 640x480.
const W: usize = 320;
const H: usize = 240;
const X0: usize = 160;
const Y0: usize = 120;

struct Run {
    out: PathBuf,
    stdout: String,
    summary: serde_json::Value,
}

fn demo(tag: &str, extra: &[&str]) -> Run {
    let out = tmpdir(&format!("demo-{tag}")).join("out");
    let mut args = vec!["demo", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let (code, stdout, stderr) = run(&args);
    assert_eq!(code, 0, "demo {extra:?}: {stderr}\n{stdout}");
    let summary =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    Run {
        out,
        stdout,
        summary,
    }
}

/// The seeded-weights cpu run at the software size (shared by several tests), on the
/// reference path (`--cpu-conv direct`): its files are compared byte for byte with what
/// bicmp wrote before the pipeline existed.
fn cpu_run() -> &'static Run {
    static R: OnceLock<Run> = OnceLock::new();
    R.get_or_init(|| {
        demo(
            "cpu",
            &[
                "--backend",
                "cpu",
                "--cpu-conv",
                "direct",
                "--size",
                "320x240",
            ],
        )
    })
}

fn rgb8(p: &Path) -> (u32, u32, Vec<u8>) {
    let img = image::open(p).unwrap();
    assert_eq!(img.color(), image::ColorType::Rgb8, "{}", p.display());
    let (w, h) = (img.width(), img.height());
    (w, h, img.into_rgb8().into_raw())
}

/// The DSEC rule, written out here: floor(max(d, 0) * 256) saturated, NaN -> 0.
fn dsec_value(d: f32) -> u16 {
    if d.is_nan() || d <= 0.0 {
        0
    } else {
        (f64::from(d) * 256.0).floor().min(65535.0) as u16
    }
}

/// Every file, sizes and formats, and the rules that tie them to the EXR.
fn check_outputs(r: &Run) -> Vec<f32> {
    for f in [
        "disparity.exr",
        "disparity.png",
        "disparity_color.png",
        "depth.exr",
        "frame_warped.png",
        "gt_color.png",
        "overview.png",
        "summary.json",
    ] {
        let p = r.out.join(f);
        assert!(p.is_file(), "{} missing", p.display());
        assert!(
            r.stdout.contains(&format!("wrote {}", p.display())),
            "{f} not announced:\n{}",
            r.stdout
        );
    }
    // Nothing else (no temporary files left over).
    assert_eq!(std::fs::read_dir(&r.out).unwrap().count(), 8);
    check_overview(r);
    assert!(
        r.stdout
            .contains(&format!("outputs in {}", r.out.display())),
        "{}",
        r.stdout
    );
    let (d, w, h) = read_exr_single_channel(&r.out.join("disparity.exr")).unwrap();
    assert_eq!((w, h), (W, H));
    assert!(d.iter().all(|v| v.is_finite()));
    let (png, pw, ph) = read_png16_raw(&r.out.join("disparity.png")).unwrap();
    assert_eq!((pw, ph), (W, H));
    for (i, (&p, &v)) in png.iter().zip(&d).enumerate() {
        assert_eq!(p, dsec_value(v), "pixel {i}: png {p}, exr {v}");
    }
    for f in ["disparity_color.png", "gt_color.png", "frame_warped.png"] {
        let (cw, ch, _) = rgb8(&r.out.join(f));
        assert_eq!((cw as usize, ch as usize), (W, H), "{f}");
    }
    // Depth = Z / W of Q [x y d 1] at the pixel's place in the whole event camera.
    let calib =
        bicmp::io::calib::load_cam_to_cam(&data(&format!("{SAMPLE}/calibration/cam_to_cam.yaml")))
            .unwrap();
    let q = calib.q_03();
    let (z, zw, zh) = read_exr_single_channel(&r.out.join("depth.exr")).unwrap();
    assert_eq!((zw, zh), (W, H));
    for y in 0..H {
        for x in 0..W {
            let (dv, zv) = (d[y * W + x] as f64, z[y * W + x]);
            if dv > 0.0 {
                let v = [(X0 + x) as f64, (Y0 + y) as f64, dv, 1.0];
                let num: f64 = (0..4).map(|k| q[2][k] * v[k]).sum();
                let den: f64 = (0..4).map(|k| q[3][k] * v[k]).sum();
                let want = (num / den) as f32;
                assert!(
                    (zv - want).abs() <= 1e-6 * want.abs(),
                    "depth at ({x}, {y}): {zv} vs {want}"
                );
            } else {
                assert!(zv.is_nan(), "depth at ({x}, {y}) for d = {dv}: {zv}");
            }
        }
    }
    let s = &r.summary;
    assert_eq!(s["region"]["x0"], X0);
    assert_eq!(s["region"]["y0"], Y0);
    assert_eq!(s["region"]["width"], W);
    assert_eq!(s["region"]["height"], H);
    assert_eq!(s["sample"]["file_index"], 2);
    for k in [
        "frame_load_and_warp",
        "events_read",
        "events_represent",
        "network",
        "export",
        "total",
    ] {
        assert!(s["times_s"][k].as_f64().unwrap() >= 0.0, "{k}");
    }
    d
}

/// overview.png: the panels are the files they show (warped frame, ground truth colours),
/// the event panels show both polarities, the disparity panel has structure even with the
/// seeded weights, and every panel has a label drawn above it.
fn check_overview(r: &Run) {
    use bicmp::demo::{overview_panel, overview_size, OVERVIEW_LABEL, OVERVIEW_TEXT};
    let (ow, oh, o) = rgb8(&r.out.join("overview.png"));
    assert_eq!((ow as usize, oh as usize), overview_size(W, H));
    let ow = ow as usize;
    let panel = |k: usize| -> Vec<[u8; 3]> {
        let (x0, y0) = overview_panel(k, W, H);
        let mut v = Vec::with_capacity(W * H);
        for y in y0..y0 + H {
            for x in x0..x0 + W {
                let i = (y * ow + x) * 3;
                v.push([o[i], o[i + 1], o[i + 2]]);
            }
        }
        v
    };
    let file = |f: &str| -> Vec<[u8; 3]> {
        let (_, _, d) = rgb8(&r.out.join(f));
        d.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
    };
    assert!(panel(0) == file("frame_warped.png"), "warped frame panel");
    assert!(panel(4) == file("gt_color.png"), "ground truth panel");
    let stack = panel(1);
    assert!(
        stack.iter().any(|p| p[0] > 100 && p[2] < 100),
        "no ON events shown"
    );
    assert!(
        stack.iter().any(|p| p[2] > 100 && p[0] < 100),
        "no OFF events shown"
    );
    let vox = panel(2);
    assert!(vox.iter().filter(|p| **p != [0, 0, 0]).count() > W * H / 50);
    let disp = panel(3);
    let distinct: std::collections::BTreeSet<[u8; 3]> = disp.iter().copied().collect();
    assert!(distinct.len() > 20, "disparity panel without structure");
    for k in 0..6 {
        let (x0, y0) = overview_panel(k, W, H);
        let mut text = 0;
        for y in y0 - OVERVIEW_LABEL..y0 {
            for x in x0..x0 + W {
                let i = (y * ow + x) * 3;
                text += ([o[i], o[i + 1], o[i + 2]] == OVERVIEW_TEXT) as usize;
            }
        }
        assert!(text > 40, "panel {k} has no label");
    }
}

fn crop_u16(v: &[u16], fw: usize) -> Vec<u16> {
    let mut out = Vec::with_capacity(W * H);
    for y in Y0..Y0 + H {
        out.extend_from_slice(&v[y * fw + X0..y * fw + X0 + W]);
    }
    out
}

/// The summary metrics against `bicmp eval` on the written PNG and a GT crop made here.
fn check_metrics(r: &Run) {
    let dir = tmpdir(&format!(
        "demo-eval-{}",
        r.out
            .parent()
            .unwrap()
            .file_name()
            .unwrap()
            .to_str()
            .unwrap()
    ));
    let (pred, gt) = (dir.join("pred"), dir.join("gt"));
    std::fs::create_dir_all(&pred).unwrap();
    std::fs::create_dir_all(&gt).unwrap();
    let name = format!("{FILE_INDEX}.png");
    std::fs::copy(r.out.join("disparity.png"), pred.join(&name)).unwrap();
    let (full, fw, fh) =
        read_png16_raw(&data(&format!("{SAMPLE}/disparity/event/{FILE_INDEX}.png"))).unwrap();
    assert_eq!((fw, fh), (640, 480));
    let crop = crop_u16(&full, fw);
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(W as u32, H as u32, crop)
        .unwrap()
        .save(gt.join(&name))
        .unwrap();
    let json = dir.join("m.json");
    let (code, _, err) = run(&[
        "eval",
        "--pred",
        pred.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let got = &r.summary["metrics"];
    assert_eq!(got["n_valid"], e["n_valid_pixels"]);
    assert!(got["n_valid"].as_u64().unwrap() > 10_000);
    for k in ["mae", "1pe", "2pe", "3pe", "rmse"] {
        let (a, b) = (
            got[k].as_f64().unwrap(),
            e["mean_over_images"][k].as_f64().unwrap(),
        );
        assert!((a - b).abs() <= 1e-9 * b.abs().max(1.0), "{k}: {a} vs {b}");
    }
    let m = r.summary["metrics"]["mae"].as_f64().unwrap();
    assert!(r.stdout.contains(&format!("MAE {m:.3} px")), "{}", r.stdout);
}

#[test]
fn cpu_demo_writes_every_file() {
    let r = cpu_run();
    let d = check_outputs(r);
    check_metrics(r);
    // Seeded weights: said plainly before the run and again after it.
    let note = "the disparity MEANS NOTHING with these weights";
    assert_eq!(r.stdout.matches(note).count(), 2, "{}", r.stdout);
    let first = r.stdout.find(note).unwrap();
    assert!(first < r.stdout.find("network:").unwrap());
    assert!(r.stdout.rfind(note).unwrap() > r.stdout.find("outputs in").unwrap());
    assert!(r
        .stdout
        .contains("bicmp weights convert final.pth bicmp-weights.safetensors"));
    assert!(r.stdout.contains("drive.google.com"));
    assert_eq!(r.summary["weights"]["meaningful"], false);
    assert!(r.stdout.contains("network size: 320x240 at (160, 120)"));
    // With these weights the disparity is <= 0 everywhere: the PNG is all 0 (clamped, not
    // wrapped by a uint16 cast) and the depth all NaN (checked in check_outputs).
    assert!(d.iter().all(|&v| v <= 0.0));
    // The frame was warped here from images/left/rectified: it is the official OpenCV warp
    // cache (images/warp_left) of the same frame, cropped.
    let (_, _, got) = rgb8(&r.out.join("frame_warped.png"));
    let (fw, _, cache) = rgb8(&data(&format!(
        "{SAMPLE}/images/warp_left/{FILE_INDEX}.png"
    )));
    let fw = fw as usize;
    let mut want = Vec::new();
    for y in Y0..Y0 + H {
        want.extend_from_slice(&cache[(y * fw + X0) * 3..(y * fw + X0 + W) * 3]);
    }
    assert!(
        got == want,
        "frame_warped.png differs from the warp cache crop"
    );
    assert_eq!(r.summary["sample"]["frame_warped_here"], true);
    // Byte-identical to what bicmp wrote before the pipeline existed.
    if pipeline_ref::cpu_digests_apply() {
        pipeline_ref::assert_files_match("demo_cpu_320x240", &r.out);
    }
}

/// A size that is not a multiple of 16: the window is padded to 208x128 for the network and
/// the outputs cropped back; the files bicmp wrote before the pipeline existed.
#[test]
fn cpu_demo_at_a_padded_size_writes_todays_files() {
    // The reference path, whose files are recorded (see `cpu_run`).
    let r = demo(
        "padded",
        &[
            "--backend",
            "cpu",
            "--cpu-conv",
            "direct",
            "--size",
            "200x120",
        ],
    );
    assert!(
        r.stdout.contains("network size: 200x120 at (220, 180)"),
        "{}",
        r.stdout
    );
    assert_eq!(r.summary["region"]["net_width"], 208);
    assert_eq!(r.summary["region"]["net_height"], 128);
    let (_, w, h) = read_exr_single_channel(&r.out.join("disparity.exr")).unwrap();
    assert_eq!((w, h), (200, 120));
    if pipeline_ref::cpu_digests_apply() {
        pipeline_ref::assert_files_match("demo_cpu_200x120", &r.out);
    }
}

#[test]
fn cpu_demo_with_weights_file() {
    // Seeded weights with the flow heads' output biases raised: a positive disparity, so the
    // DSEC rule, the depth and the metrics see real values.
    let dir = tmpdir("weights-for-demo");
    let w = dir.join("w.safetensors");
    let (code, _, err) = run(&["weights", "seeded", "--out", w.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    let mut t = read_safetensors(&w).unwrap();
    for s in [1, 2] {
        let k = format!("stereo_matching_net.update_block_stair{s}.flow_head.conv2.bias");
        let b = t[&k].to_f32();
        let raised = bicmp::Tensor {
            shape: b.shape.clone(),
            data: b.data.iter().map(|v| v + 0.5).collect(),
        };
        t.insert(k, RawTensor::from_f32(&raised));
    }
    write_safetensors(&w, &t).unwrap();
    let r = demo(
        "weights",
        &[
            "--backend",
            "cpu",
            "--size",
            "320x240",
            "--weights",
            w.to_str().unwrap(),
        ],
    );
    let d = check_outputs(&r);
    check_metrics(&r);
    let pos = d.iter().filter(|&&v| v > 0.0).count();
    assert!(pos > W * H / 2, "{pos} positive values of {}", W * H);
    assert!(!r.stdout.contains("MEANS NOTHING"), "{}", r.stdout);
    assert!(r.stdout.contains(&format!("weights: {}", w.display())));
    assert_eq!(r.summary["weights"]["meaningful"], true);
}

#[test]
fn gpu_demo_at_its_default_size_matches_the_cpu_backend() {
    if bicmp::ops::harness::test_gpu().is_none() {
        return;
    }
    let g = demo("gpu", &["--backend", "gpu"]);
    let software = g.summary["device_type"] == "Cpu";
    if !software {
        // A real GPU runs the whole frame by default: nothing to compare at 320x240.
        eprintln!("SKIP: hardware GPU ({})", g.summary["device"]);
        return;
    }
    assert!(
        g.stdout.contains("network size: 320x240 at (160, 120)")
            && g.stdout.contains("software (CPU) Vulkan device"),
        "{}",
        g.stdout
    );
    let c = cpu_run();
    let (a, _, _) = read_exr_single_channel(&g.out.join("disparity.exr")).unwrap();
    let (b, _, _) = read_exr_single_channel(&c.out.join("disparity.exr")).unwrap();
    let d = diff(&a, &b);
    assert!(
        d.non_finite == 0 && d.rel_l2 <= 5e-6 && d.max_abs <= 5e-4,
        "gpu vs cpu disparity: {d}"
    );
    // The inputs are exact on both backends.
    assert!(
        std::fs::read(g.out.join("frame_warped.png")).unwrap()
            == std::fs::read(c.out.join("frame_warped.png")).unwrap()
    );
    // Byte-identical to what bicmp wrote on lavapipe before the pipeline existed.
    let b = bicmp::ops::harness::test_gpu().unwrap();
    if pipeline_ref::gpu_digests_apply(&b) {
        pipeline_ref::assert_files_match("demo_gpu_default", &g.out);
    }
}

fn assert_one_line_error(args: &[&str], needle: &str) -> String {
    let (code, stdout, stderr) = run(args);
    assert_eq!(code, 1, "{args:?}: {stdout}{stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{args:?}: {stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    assert!(lines[0].contains(needle), "{args:?}: {stderr}");
    stderr
}

#[test]
fn bad_inputs_are_one_line_errors_and_write_nothing() {
    let dir = tmpdir("demo-bad");
    let out = dir.join("out");
    let o = out.to_str().unwrap();
    // Missing sample folder.
    assert_one_line_error(
        &[
            "demo",
            "--backend",
            "cpu",
            "--out",
            o,
            "--sample",
            "/nonexistent/seq",
        ],
        "/nonexistent/seq: sample folder not found",
    );
    assert!(!out.exists());
    // A sample folder without its events.
    let seq = dir.join("seq");
    std::fs::create_dir_all(seq.join("calibration")).unwrap();
    std::fs::copy(
        data(&format!("{SAMPLE}/calibration/cam_to_cam.yaml")),
        seq.join("calibration/cam_to_cam.yaml"),
    )
    .unwrap();
    assert_one_line_error(
        &[
            "demo",
            "--backend",
            "cpu",
            "--out",
            o,
            "--sample",
            seq.to_str().unwrap(),
        ],
        "events.h5",
    );
    assert!(!out.exists());
    // Missing weights file: where to get the checkpoint and how to convert it.
    let e = assert_one_line_error(
        &[
            "demo",
            "--backend",
            "cpu",
            "--out",
            o,
            "--weights",
            "/nonexistent/w.safetensors",
        ],
        "/nonexistent/w.safetensors: no such weights file",
    );
    assert!(e.contains("bicmp weights convert final.pth"), "{e}");
    assert!(!out.exists());
    // The output folder is an existing file: left as it was.
    let file = dir.join("a-file");
    std::fs::write(&file, b"keep me").unwrap();
    assert_one_line_error(
        &["demo", "--backend", "cpu", "--out", file.to_str().unwrap()],
        "exists and is not a folder",
    );
    assert_eq!(std::fs::read(&file).unwrap(), b"keep me");
    // A bad --size is refused by the argument parser (status 2, nothing written).
    let (code, _, _) = run(&["demo", "--backend", "cpu", "--out", o, "--size", "16x16"]);
    assert_eq!(code, 2);
    let (code, _, err) = run(&["demo", "--backend", "cpu", "--out", o, "--size", "656x64"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("larger than the 640x480"), "{err}");
    assert!(!out.exists());
}
