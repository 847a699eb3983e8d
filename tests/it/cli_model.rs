//! `bicmp run-tensors` and `bicmp infer` end to end, and their bad-input behaviour: one-line
//! errors naming the file and the problem, non-zero exits, no partial outputs.

use bicmp::tensor::{diff, read_safetensors, write_safetensors, RawTensor};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bicmp-cli-model-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

use crate::common::{run as bicmp, seeded_weights};

fn one_error_line(err: &str) -> &str {
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    lines[0]
}

#[test]
fn run_tensors_on_the_case2_reference_file() {
    let w = seeded_weights();
    let d = tmp("rt");
    let out = d.join("out.safetensors");
    let input = data("golden/case2.safetensors.zst");
    let (code, stdout, err) = bicmp(&[
        "run-tensors",
        "--weights",
        w.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--backend",
        "cpu",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("13 tensors"), "{stdout}");
    let got = read_safetensors(&out).unwrap();
    let want = read_safetensors(&input).unwrap();
    for k in 0..12 {
        assert!(got.contains_key(&format!("iter.pred.{k:02}")));
    }
    let d = diff(
        &got["output.disparity"].to_f32().data,
        &want["output.disparity"].to_f32().data,
    );
    assert!(d.rel_l2 <= 5e-6 && d.max_abs <= 5e-4, "{d}");
    let d = diff(
        &got["iter.pred.03"].to_f32().data,
        &want["iter.pred.03"].to_f32().data,
    );
    assert!(d.rel_l2 <= 1e-5 && d.max_abs <= 1e-3, "{d}");
}

/// `bicmp run-tensors` on the cpu backend that must fail: the exit status is non-zero and
/// stderr is one `error:` line, which is returned.
fn run_tensors_error(weights: &Path, input: &Path, output: &Path) -> String {
    let (code, _, err) = bicmp(&[
        "run-tensors",
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
        "--backend",
        "cpu",
    ]);
    assert_ne!(code, 0, "{err}");
    one_error_line(&err).to_string()
}

#[test]
fn run_tensors_bad_inputs() {
    let w = seeded_weights();
    let d = tmp("rt-bad");
    let out = d.join("out.safetensors");
    // A missing weights file says where the official checkpoint comes from.
    let line = run_tensors_error(
        Path::new("/nonexistent/w.safetensors"),
        Path::new("x"),
        Path::new("y"),
    );
    assert!(
        line.contains("/nonexistent/w.safetensors")
            && line.contains("drive.google.com")
            && line.contains("bicmp weights convert"),
        "{line}"
    );
    // A missing input tensor names the file and the tensor.
    let mut t = BTreeMap::new();
    t.insert(
        "input.image".to_string(),
        RawTensor::from_f32(&bicmp::Tensor::zeros(&[1, 3, 64, 64])),
    );
    let inp = d.join("partial.safetensors");
    write_safetensors(&inp, &t).unwrap();
    let line = run_tensors_error(&w, &inp, &out);
    assert!(
        line.contains("partial.safetensors") && line.contains("input.event_stack"),
        "{line}"
    );
    // Sizes that disagree.
    t.insert(
        "input.event_stack".into(),
        RawTensor::from_f32(&bicmp::Tensor::zeros(&[1, 1, 64, 48, 1, 10])),
    );
    t.insert(
        "input.event_voxel".into(),
        RawTensor::from_f32(&bicmp::Tensor::zeros(&[1, 5, 64, 64])),
    );
    write_safetensors(&inp, &t).unwrap();
    let line = run_tensors_error(&w, &inp, &out);
    assert!(
        line.contains("event stack") && line.contains("same size"),
        "{line}"
    );
    // Too small.
    let mut s = BTreeMap::new();
    s.insert(
        "input.image".to_string(),
        RawTensor::from_f32(&bicmp::Tensor::zeros(&[1, 3, 16, 64])),
    );
    s.insert(
        "input.event_stack".into(),
        RawTensor::from_f32(&bicmp::Tensor::zeros(&[1, 1, 16, 64, 1, 10])),
    );
    s.insert(
        "input.event_voxel".into(),
        RawTensor::from_f32(&bicmp::Tensor::zeros(&[1, 5, 16, 64])),
    );
    write_safetensors(&inp, &s).unwrap();
    let line = run_tensors_error(&w, &inp, &out);
    assert!(
        line.contains("16x64") && line.contains("at least 32"),
        "{line}"
    );
    // A corrupt input file.
    std::fs::write(&inp, b"not a safetensors file").unwrap();
    let line = run_tensors_error(&w, &inp, &out);
    assert!(line.contains("partial.safetensors"), "{line}");
    // Weights missing keys list them.
    let mut wt = BTreeMap::new();
    wt.insert(
        "stereo_matching_net.classif.2.weight".to_string(),
        RawTensor::from_f32(&bicmp::Tensor::zeros(&[8, 16, 3, 3, 3])),
    );
    let wp = d.join("few.safetensors");
    write_safetensors(&wp, &wt).unwrap();
    let line = run_tensors_error(&wp, &inp, &out);
    assert!(
        line.contains("few.safetensors")
            && line.contains("missing")
            && line.contains("image_modality_feat.reconstration_net.conv1.block.0.weight"),
        "{line}"
    );
    assert!(
        !out.exists(),
        "no output may be left behind after a failure"
    );
}

fn mini() -> PathBuf {
    data("dsec-mini/test/synth_00_a")
}

#[test]
fn infer_bad_inputs() {
    let w = seeded_weights();
    let m = mini();
    let d = tmp("infer-bad");
    let out = d.join("d.exr");
    let arg = |p: PathBuf| p.to_str().unwrap().to_string();
    let base = |frame: PathBuf, t: &str, warped: bool| {
        let mut v = vec![
            "infer".to_string(),
            "--weights".into(),
            arg(w.clone()),
            "--frame".into(),
            arg(frame),
            "--calib".into(),
            arg(m.join("calibration/cam_to_cam.yaml")),
            "--events".into(),
            arg(m.join("events/right/events.h5")),
            "--rectify-map".into(),
            arg(m.join("events/right/rectify_map.h5")),
            "--t-us".into(),
            t.into(),
            "--out".into(),
            arg(out.clone()),
            "--backend".into(),
            "cpu".into(),
        ];
        if warped {
            v.push("--frame-warped".into());
        }
        v
    };
    let run = |v: Vec<String>| bicmp(&v.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    // A timestamp outside the recording.
    let (code, _, err) = run(base(m.join("images/warp_left/000002.png"), "1000", true));
    let line = one_error_line(&err);
    assert_ne!(code, 0);
    assert!(
        line.contains("events.h5") && line.contains("outside the recording"),
        "{line}"
    );
    // A frame in the frame camera's view passed as warped: sizes disagree.
    let (code, _, err) = run(base(
        m.join("images/left/rectified/000002.png"),
        "49599402840",
        true,
    ));
    let line = one_error_line(&err);
    assert_ne!(code, 0);
    assert!(
        line.contains("000002.png")
            && line.contains("1440x1080")
            && line.contains("--frame-warped"),
        "{line}"
    );
    // A warped frame passed as unwarped.
    let (code, _, err) = run(base(
        m.join("images/warp_left/000002.png"),
        "49599402840",
        false,
    ));
    let line = one_error_line(&err);
    assert_ne!(code, 0);
    assert!(line.contains("already warped"), "{line}");
    assert!(!out.exists());

    // Several outputs are all or nothing, and every output path (and Q for depth) is checked
    // before the network runs: nothing is written, not even the outputs that could be.
    let good = || base(m.join("images/warp_left/000002.png"), "49599402840", true);
    let png = d.join("d.png");
    let with = |extra: &[String]| {
        let mut v = good();
        v.extend(extra.iter().cloned());
        v
    };
    let dir_as_depth = d.join("a-folder");
    std::fs::create_dir_all(&dir_as_depth).unwrap();
    let a_file = d.join("a-file");
    std::fs::write(&a_file, b"x").unwrap();
    let zero_q = d.join("zero_q.yaml");
    let text = std::fs::read_to_string(m.join("calibration/cam_to_cam.yaml")).unwrap();
    let text = text.replacen(
        "  - [0.0, 0.0, 1.6666666666666667, 0.0]",
        "  - [0.0, 0.0, 0.0, 0.0]",
        1,
    );
    assert!(text.contains("[0.0, 0.0, 0.0, 0.0]"));
    std::fs::write(&zero_q, text).unwrap();
    let mut zq = with(&[
        "--png16".into(),
        arg(png.clone()),
        "--depth".into(),
        arg(d.join("z.exr")),
    ]);
    let ci = zq.iter().position(|a| a == "--calib").unwrap();
    zq[ci + 1] = arg(zero_q.clone());
    for (what, v, want) in [
        (
            "depth is a folder",
            with(&[
                "--png16".into(),
                arg(png.clone()),
                "--depth".into(),
                arg(dir_as_depth.clone()),
            ]),
            vec!["a-folder", "is a folder"],
        ),
        (
            "colour map inside a file",
            with(&[
                "--png16".into(),
                arg(png.clone()),
                "--color".into(),
                arg(a_file.join("c.png")),
            ]),
            vec!["a-file", "not a folder"],
        ),
        (
            "two outputs, one path",
            with(&["--png16".into(), arg(out.clone())]),
            vec!["d.exr", "two outputs"],
        ),
        (
            // The calibration loader refuses a singular Q itself (naming the file and the
            // matrix), before any output is planned.
            "depth without a usable Q",
            zq,
            vec!["zero_q.yaml", "disparity_to_depth", "singular"],
        ),
    ] {
        let (code, stdout, err) = run(v);
        assert_eq!(code, 1, "{what}: {stdout}{err}");
        let line = one_error_line(&err);
        for w in &want {
            assert!(line.contains(w), "{what}: {line:?} lacks {w:?}");
        }
        assert!(!stdout.contains("wrote"), "{what}: {stdout}");
        assert!(
            !out.exists() && !png.exists(),
            "{what}: an output was left behind"
        );
    }
    let mut left: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, vec!["a-file", "a-folder", "zero_q.yaml"]);
    assert_eq!(std::fs::read_dir(&dir_as_depth).unwrap().count(), 0);
}

fn bicmp_env(args: &[&str], env: &[(&str, &str)]) -> (i32, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_bicmp"))
        .args(args)
        .env("XDG_RUNTIME_DIR", "/tmp")
        .envs(env.iter().copied())
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// `--kernels` and `--precision` that the chosen backend cannot run are one-line errors
/// before anything runs or is written: the cpu backend has one family in f32, f16 is refused
/// (naming the adapter where it lacks SHADER_F16), and `--kernels subgroup` on an adapter
/// without usable subgroups (lavapipe at LP_NATIVE_VECTOR_WIDTH=64 reports 2 lanes) names
/// the adapter; `bicmp info` says what `auto` picks there and why.
#[test]
fn kernel_policy_bad_inputs() {
    let w = seeded_weights();
    let d = tmp("policy");
    let out = d.join("out.safetensors");
    let input = data("golden/case2.safetensors.zst");
    let rt = |extra: &[&str], env: &[(&str, &str)]| {
        let mut args = vec![
            "run-tensors",
            "--weights",
            w.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (code, _, err) = bicmp_env(&args, env);
        assert_ne!(code, 0, "{extra:?} succeeded");
        assert!(!out.exists(), "{extra:?} wrote an output");
        one_error_line(&err).to_string()
    };
    let e = rt(&["--backend", "cpu", "--kernels", "subgroup"], &[]);
    assert!(
        e.contains("--kernels subgroup applies to the gpu backend only"),
        "{e}"
    );
    let e = rt(&["--backend", "cpu", "--precision", "f16"], &[]);
    assert!(
        e.contains("--precision f16 applies to the gpu backend"),
        "{e}"
    );
    // f16 on the GPU: refused on one line where the adapter lacks SHADER_F16 (the message
    // itself: `gpu::policy` tests); lavapipe has it, and case 2 runs in f16 in golden_model.
    let (code, info, err) = bicmp_env(&["info"], &[]);
    assert_eq!(code, 0, "{err}");
    if info.contains("--precision f16:            no SHADER_F16") {
        let e = rt(&["--backend", "gpu", "--precision", "f16"], &[]);
        assert!(e.contains("has no SHADER_F16"), "{e}");
    } else {
        assert!(
            info.contains("--precision f16:            available (SHADER_F16"),
            "{info}"
        );
    }
    let narrow = [("LP_NATIVE_VECTOR_WIDTH", "64")];
    let e = rt(&["--backend", "gpu", "--kernels", "subgroup"], &narrow);
    assert!(
        e.contains("--kernels subgroup: adapter llvmpipe") && e.contains("subgroups of 2..2 lanes"),
        "{e}"
    );
    let (code, info, err) = bicmp_env(&["info"], &narrow);
    assert_eq!(code, 0, "{err}");
    assert!(
        info.contains("--kernels auto picks:       portable (adapter llvmpipe"),
        "{info}"
    );
    let (code, info, err) = bicmp_env(&["info"], &[("LP_NATIVE_VECTOR_WIDTH", "256")]);
    assert_eq!(code, 0, "{err}");
    assert!(
        info.contains(
            "--kernels auto picks:       subgroup (the adapter has subgroups of 8..8 lanes)"
        ),
        "{info}"
    );
    // bench takes the same flags.
    let (code, _, err) = bicmp_env(
        &[
            "bench",
            "model",
            "--backend",
            "cpu",
            "--kernels",
            "portable",
        ],
        &[],
    );
    assert_ne!(code, 0);
    assert!(
        one_error_line(&err).contains("--kernels portable applies to the gpu backend only"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// `--threads N`, a flag of every command (before or after the subcommand), sets the CPU
/// thread pool; 0, too many and non-numbers are one-line errors.
#[test]
fn threads_flag_sets_the_pool() {
    let (code, out, err) = bicmp_env(&["--threads", "3", "info"], &[]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("cpu backend: 3 threads"), "{out}");
    let (code, out, err) = bicmp_env(&["info", "--threads", "1"], &[]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("cpu backend: 1 threads"), "{out}");
    for (n, want) in [
        ("0", "out of range"),
        ("5000", "out of range"),
        ("two", "not a thread count"),
    ] {
        let (code, _, err) = bicmp_env(&["--threads", n, "info"], &[]);
        assert_ne!(code, 0, "--threads {n}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(err.starts_with("error:") && err.contains(want), "{err}");
    }
}
