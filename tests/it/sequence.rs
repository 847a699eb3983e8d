//! `bicmp sequence` end to end on the DSEC-layout fixture (tests/data/dsec-mini): the output
//! files, names and format, agreement with `bicmp infer` on the same sample, the warp cache vs
//! warping with the calibration, skip-on-rerun, several sequences at once, `bicmp eval` on the
//! output, and the one-line errors for bad sequence folders.
//!
//! A 480x640 forward pass takes 30-60 s on this machine's CPU, so only two run at full size
//! (one `sequence`, one `infer` to compare with); the other runs use the hidden
//! `--debug-crop 96x64` (the network on the top-left 96x64 of the same inputs).

use crate::pipeline_ref;

use bicmp::io::export::{disparity_to_png16_value, read_exr_single_channel, read_png16_raw};
use std::path::{Path, PathBuf};

const SEQ: &str = "synth_00_a";
const T2: &str = "49599402840"; // file index 2 (image 2)
const T4: &str = "49599502840"; // file index 4 (image 4)

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bicmp-sequence-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn bicmp(args: &[String]) -> (i32, String, String) {
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    crate::common::run(&args)
}

use crate::common::seeded_weights;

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

/// A copy of the fixture's test split as `<root>/test/<name>` (the csv renamed to match).
fn copy_sequence(root: &Path, name: &str) -> PathBuf {
    let dst = root.join("test").join(name);
    copy_dir(&data(&format!("dsec-mini/test/{SEQ}")), &dst);
    if name != SEQ {
        std::fs::rename(
            dst.join(format!("{SEQ}.csv")),
            dst.join(format!("{name}.csv")),
        )
        .unwrap();
    }
    dst
}

fn write_csv(seq: &Path, rows: &[&str]) {
    let name = seq.file_name().unwrap().to_str().unwrap();
    let mut text = String::from("# timestamp_us, file_index\n");
    for r in rows {
        text += r;
        text += "\n";
    }
    std::fs::write(seq.join(format!("{name}.csv")), text).unwrap();
}

fn sequence_args(seq: &Path, out: &Path, extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = vec![
        "sequence".into(),
        "--weights".into(),
        s(&seeded_weights()),
        "--seq".into(),
        s(seq),
        "--out".into(),
        s(out),
        "--backend".into(),
        "cpu".into(),
        // the reference path: its files are compared with the recorded ones
        "--cpu-conv".into(),
        "direct".into(),
    ];
    v.extend(extra.iter().map(|x| x.to_string()));
    v
}

fn one_error_line(err: &str) -> &str {
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    lines[0]
}

/// A DSEC submission PNG: 16-bit grayscale 640x480; returns the raw values.
fn submission_png(p: &Path) -> Vec<u16> {
    let (v, w, h) = read_png16_raw(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    assert_eq!((w, h), (640, 480), "{}", p.display());
    v
}

fn png_names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn mtime(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

/// The one full-size run: a one-row csv (file index 2), with --exr. The PNG is the EXR in the
/// DSEC format, both are byte-identical to what bicmp wrote before the pipeline existed, the
/// EXR equals `bicmp infer` on the same sample (independent CLI path: frame, timestamp and
/// event files given by hand; the frame warped here instead of taken from the cache, and its
/// four outputs byte-identical to the old ones too), eval accepts the layout, a rerun
/// computes nothing.
#[test]
fn full_size_run_writes_the_submission_format_and_matches_infer() {
    let root = tmp("full");
    let seq = copy_sequence(&root, SEQ);
    write_csv(&seq, &[&format!("{T2}, 2")]);
    let out = root.join("out");
    let (code, stdout, err) = bicmp(&sequence_args(&seq, &out, &["--exr"]));
    assert_eq!(code, 0, "{stdout}{err}");
    assert!(stdout.contains("1 from the warp cache"), "{stdout}");
    assert!(stdout.contains("wrote 1 frame(s)"), "{stdout}");
    assert!(stdout.contains("compiled 1 time(s)"), "{stdout}");
    assert!(stdout.contains("cpu ("), "{stdout}");
    let dir = out.join(SEQ);
    assert_eq!(png_names(&dir), vec!["000002.exr", "000002.png"]);
    let png = submission_png(&dir.join("000002.png"));
    let (d, w, h) = read_exr_single_channel(&dir.join("000002.exr")).unwrap();
    assert_eq!((w, h), (640, 480));
    assert!(d.iter().all(|v| v.is_finite()));
    for (i, (&p, &x)) in png.iter().zip(&d).enumerate() {
        assert_eq!(p, disparity_to_png16_value(x), "pixel {i}: d = {x}");
    }
    if pipeline_ref::cpu_digests_apply() {
        pipeline_ref::assert_some_files_match("sequence_cpu_full", &dir, Some("000002"));
    }
    // Not a constant map: the network ran on real inputs.
    let (lo, hi) = d
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(hi > lo, "constant disparity {lo}");

    // bicmp infer on the same sample, the frame warped here, every output.
    let inf = root.join("infer");
    let infer_exr = inf.join("d.exr");
    let args: Vec<String> = [
        "infer",
        "--weights",
        &s(&seeded_weights()),
        "--frame",
        &s(&seq.join("images/left/rectified/000002.png")),
        "--png16",
        &s(&inf.join("d.png")),
        "--color",
        &s(&inf.join("c.png")),
        "--depth",
        &s(&inf.join("z.exr")),
        "--calib",
        &s(&seq.join("calibration/cam_to_cam.yaml")),
        "--events",
        &s(&seq.join("events/right/events.h5")),
        "--rectify-map",
        &s(&seq.join("events/right/rectify_map.h5")),
        "--t-us",
        T2,
        "--out",
        &s(&infer_exr),
        "--backend",
        "cpu",
        "--cpu-conv",
        "direct",
    ]
    .iter()
    .map(|x| x.to_string())
    .collect();
    let (code, _, err) = bicmp(&args);
    assert_eq!(code, 0, "{err}");
    if pipeline_ref::cpu_digests_apply() {
        pipeline_ref::assert_files_match("infer_cpu_full", &inf);
    }
    let (di, _, _) = read_exr_single_channel(&infer_exr).unwrap();
    let max_diff = d
        .iter()
        .zip(&di)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert_eq!(
        max_diff, 0.0,
        "sequence and infer differ on the same sample"
    );

    // bicmp eval accepts OUT against the dataset root.
    let (code, table, err) = bicmp(&[
        "eval".into(),
        "--pred".into(),
        s(&out),
        "--gt".into(),
        s(&root),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(table.contains(SEQ) && table.contains("All"), "{table}");

    // A rerun skips the existing outputs and loads nothing.
    let before = (
        mtime(&dir.join("000002.png")),
        mtime(&dir.join("000002.exr")),
    );
    let t = std::time::Instant::now();
    let (code, stdout, err) = bicmp(&sequence_args(&seq, &out, &["--exr"]));
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("nothing to compute: all 1 output(s) exist"),
        "{stdout}"
    );
    assert!(t.elapsed().as_secs() < 20, "the rerun recomputed?");
    assert_eq!(
        before,
        (
            mtime(&dir.join("000002.png")),
            mtime(&dir.join("000002.exr"))
        )
    );
    // Asking for EXR where only the PNG exists recomputes that sample: checked by dry run.
    std::fs::remove_file(dir.join("000002.exr")).unwrap();
    let (code, stdout, err) = bicmp(&sequence_args(&seq, &out, &["--exr", "--dry-run"]));
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("1 frame(s) to compute, 0 exist"),
        "{stdout}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// Several sequences in one run (reduced size): names, sizes, zeros outside the crop, one
/// network build for all frames, eval on the whole output, resuming after a deleted output.
#[test]
fn several_sequences_resume_and_eval() {
    let root = tmp("multi");
    copy_sequence(&root, SEQ);
    copy_sequence(&root, "synth_00_b");
    let out = root.join("out");
    // The dataset root: discovery finds test/ and both sequences in it.
    let args = sequence_args(&root, &out, &["--debug-crop", "96x64", "--exr"]);
    let (code, stdout, err) = bicmp(&args);
    assert_eq!(code, 0, "{stdout}{err}");
    assert!(err.contains("NOT a valid prediction"), "{err}");
    assert!(stdout.contains("wrote 4 frame(s)"), "{stdout}");
    assert!(stdout.contains("compiled 1 time(s)"), "{stdout}");
    assert!(
        stdout.contains("synth_00_a: 2 rows in synth_00_a.csv"),
        "{stdout}"
    );
    assert!(
        stdout.contains("synth_00_b: 2 rows in synth_00_b.csv"),
        "{stdout}"
    );
    let mut first = Vec::new();
    for name in [SEQ, "synth_00_b"] {
        let dir = out.join(name);
        assert_eq!(
            png_names(&dir),
            vec!["000002.exr", "000002.png", "000004.exr", "000004.png"],
            "{name}"
        );
        for f in ["000002", "000004"] {
            let v = submission_png(&dir.join(format!("{f}.png")));
            let (d, _, _) = read_exr_single_channel(&dir.join(format!("{f}.exr"))).unwrap();
            let mut inside = Vec::new();
            for y in 0..480 {
                for x in 0..640 {
                    let i = y * 640 + x;
                    assert_eq!(v[i], disparity_to_png16_value(d[i]), "{name}/{f} ({x},{y})");
                    if x >= 96 || y >= 64 {
                        assert_eq!(d[i], 0.0, "{name}/{f} ({x},{y}) outside the crop");
                    } else {
                        inside.push(d[i]);
                    }
                }
            }
            assert!(
                inside.iter().any(|&x| x != inside[0]),
                "{name}/{f}: constant inside the crop"
            );
            first.push(d);
        }
    }
    if pipeline_ref::cpu_digests_apply() {
        for name in [SEQ, "synth_00_b"] {
            pipeline_ref::assert_files_match("sequence_cpu_crop96x64", &out.join(name));
        }
    }
    // Same inputs in both sequences: same outputs; different samples: different outputs.
    assert_eq!(first[0], first[2]);
    assert_eq!(first[1], first[3]);
    assert_ne!(first[0], first[1]);

    let (code, table, err) = bicmp(&[
        "eval".into(),
        "--pred".into(),
        s(&out),
        "--gt".into(),
        s(&root),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        table.contains(SEQ) && table.contains("synth_00_b"),
        "{table}"
    );

    // Delete one output: the rerun computes exactly that one, the same values, and leaves the
    // others untouched.
    let gone = out.join("synth_00_b/000004.png");
    std::fs::remove_file(&gone).unwrap();
    std::fs::remove_file(gone.with_extension("exr")).unwrap();
    let kept = out.join("synth_00_a/000004.png");
    let t_kept = mtime(&kept);
    let (code, stdout, err) = bicmp(&args);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("wrote 1 frame(s)"), "{stdout}");
    assert!(stdout.contains("skipped 3 that existed"), "{stdout}");
    let (d, _, _) = read_exr_single_channel(&gone.with_extension("exr")).unwrap();
    assert_eq!(d, first[3]);
    submission_png(&gone);
    assert_eq!(mtime(&kept), t_kept);
    // --overwrite recomputes everything (dry run: nothing is spent).
    let mut ow = args.clone();
    ow.extend(["--overwrite".to_string(), "--dry-run".to_string()]);
    let (code, stdout, err) = bicmp(&ow);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("4 frame(s) to compute, 0 exist"),
        "{stdout}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// The warp cache is used when present and said so; without it (or with --no-warp-cache) the
/// rectified frame is warped with the calibration, and the result is the same (the fixture's
/// cache equals the closed-form warp exactly).
#[test]
fn warp_cache_and_warping_agree() {
    let root = tmp("warp");
    let seq = copy_sequence(&root, SEQ);
    write_csv(&seq, &[&format!("{T2}, 2")]);
    let crop = ["--debug-crop", "96x64", "--exr"];
    let (code, stdout, err) = bicmp(&sequence_args(&seq, &root.join("a"), &crop));
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("1 from the warp cache images/warp_left"),
        "{stdout}"
    );
    let mut flag = crop.to_vec();
    flag.push("--no-warp-cache");
    let (code, stdout, err) = bicmp(&sequence_args(&seq, &root.join("b"), &flag));
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("1 warped from images/left/rectified with the calibration"),
        "{stdout}"
    );
    std::fs::remove_file(seq.join("images/warp_left/000002.png")).unwrap();
    let (code, stdout, err) = bicmp(&sequence_args(&seq, &root.join("c"), &crop));
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("1 warped from images/left/rectified"),
        "{stdout}"
    );
    let exr = |run: &str| {
        read_exr_single_channel(&root.join(run).join(SEQ).join("000002.exr"))
            .unwrap()
            .0
    };
    let a = exr("a");
    assert!(a.iter().any(|&x| x != a[0]), "constant output");
    assert_eq!(a, exr("b"));
    assert_eq!(a, exr("c"));
    let _ = std::fs::remove_dir_all(&root);
}

/// --every, --dry-run and the disparity/timestamps.txt fallback, without running the network.
#[test]
fn dry_runs_every_and_the_timestamps_fallback() {
    let root = tmp("dry");
    let seq = copy_sequence(&root, SEQ);
    let out = root.join("out");
    let (code, stdout, err) = bicmp(&sequence_args(&seq, &out, &["--every", "2", "--dry-run"]));
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("1 selected"), "{stdout}");
    assert!(
        stdout.contains(&format!(
            "would write {}",
            s(&out.join(SEQ).join("000002.png"))
        )),
        "{stdout}"
    );
    assert!(!stdout.contains("000004.png"), "{stdout}");
    assert!(
        stdout.contains("1 frame(s) to compute, 0 exist"),
        "{stdout}"
    );
    assert!(!out.exists(), "a dry run wrote something");
    // --every 0 is refused by the argument parser.
    let (code, _, _) = bicmp(&sequence_args(&seq, &out, &["--every", "0", "--dry-run"]));
    assert_ne!(code, 0);

    // No csv: disparity/timestamps.txt numbered by the GT files (0, 2, 4); timestamp 0 has no
    // event before it and is left out with a note.
    std::fs::remove_file(seq.join(format!("{SEQ}.csv"))).unwrap();
    let (code, stdout, err) = bicmp(&sequence_args(&seq, &out, &["--dry-run"]));
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("3 rows in disparity/timestamps.txt"),
        "{stdout}"
    );
    assert!(
        stdout.contains("1 before the first event left out"),
        "{stdout}"
    );
    assert!(
        err.contains("note: synth_00_a: no event precedes the timestamps of 000000"),
        "{err}"
    );
    assert!(
        stdout.contains("000002.png") && stdout.contains("000004.png"),
        "{stdout}"
    );
    assert!(!stdout.contains("000000.png"), "{stdout}");
    // The weights are checked even when nothing will be computed.
    let mut args = sequence_args(&seq, &out, &["--dry-run"]);
    args[2] = s(&root.join("missing.safetensors"));
    let (code, _, err) = bicmp(&args);
    assert_ne!(code, 0);
    assert!(
        one_error_line(&err).contains("no such weights file"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// Bad sequence folders: one error line naming the file, non-zero exit, nothing written.
#[test]
fn bad_sequences_fail_with_one_line_naming_the_file() {
    let root = tmp("bad");
    let case = |tag: &str, edit: &dyn Fn(&Path), want: &[&str]| {
        let base = root.join(tag);
        let seq = copy_sequence(&base, SEQ);
        edit(&seq);
        let out = base.join("out");
        let (code, stdout, err) = bicmp(&sequence_args(&seq, &out, &[]));
        assert_ne!(code, 0, "{tag}: {stdout}");
        let line = one_error_line(&err);
        for w in want {
            assert!(line.contains(w), "{tag}: {line:?} lacks {w:?}");
        }
        assert!(!out.exists(), "{tag}: output written");
    };
    let csv = format!("{SEQ}.csv");
    case(
        "csv",
        &|s| write_csv(s, &[&format!("{T2}, 2"), &format!("{T4}, four")]),
        &[&format!("{csv}:3:"), "bad row"],
    );
    case(
        "events",
        &|s| std::fs::remove_file(s.join("events/right/events.h5")).unwrap(),
        &["missing", "events/right/events.h5"],
    );
    case(
        "rectify",
        &|s| std::fs::remove_file(s.join("events/right/rectify_map.h5")).unwrap(),
        &["missing", "rectify_map.h5"],
    );
    case(
        "calib",
        &|s| std::fs::remove_file(s.join("calibration/cam_to_cam.yaml")).unwrap(),
        &["missing", "cam_to_cam.yaml"],
    );
    case(
        "calib-bad",
        &|s| std::fs::write(s.join("calibration/cam_to_cam.yaml"), "intrinsics: 3\n").unwrap(),
        &["cam_to_cam.yaml"],
    );
    case(
        "frame",
        &|s| std::fs::remove_file(s.join("images/warp_left/000004.png")).unwrap(),
        &[&format!("{csv}:3:"), "no frame", "000004.png"],
    );
    case(
        "frames-txt",
        &|s| std::fs::remove_file(s.join("images/timestamps.txt")).unwrap(),
        &["images/timestamps.txt"],
    );
    case(
        "no-match",
        &|s| write_csv(s, &["49599402841, 2"]),
        &[
            &format!("{csv}:2:"),
            "49599402841",
            "no frame with exactly that time",
            "nearest frame 2",
        ],
    );
    // Image 0 exists in images/timestamps.txt but no event precedes it.
    case(
        "before-events",
        &|s| {
            write_csv(s, &["49599302840, 0"]);
            std::fs::copy(
                s.join("images/warp_left/000002.png"),
                s.join("images/warp_left/000000.png"),
            )
            .unwrap();
        },
        &[&format!("{csv}:2:"), "before the first event", "events.h5"],
    );
    case(
        "duplicate",
        &|s| {
            write_csv(s, &[&format!("{T2}, 2"), &format!("{T4}, 2")]);
        },
        &[&format!("{csv}:3:"), "file index 2", "000002.png"],
    );
    // A folder with no sequence in it.
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (code, _, err) = bicmp(&sequence_args(&empty, &root.join("o"), &[]));
    assert_ne!(code, 0);
    assert!(
        one_error_line(&err).contains("no DSEC sequence found"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// `--dry-run` checks everything the real run checks, and the real run checks it before
/// computing anything: a garbage weights file, a corrupt frame PNG, a singular calibration
/// where frames are warped (--no-warp-cache), an --out that is a regular file. Each is one
/// error line naming the file, non-zero exit, nothing written, with and without --dry-run.
#[test]
fn dry_run_checks_everything_the_run_checks() {
    let root = tmp("dry-checks");
    let case = |tag: &str, edit: &dyn Fn(&Path, &Path) -> Vec<String>, want: &[&str]| {
        let base = root.join(tag);
        let seq = copy_sequence(&base, SEQ);
        let out = base.join("out");
        let extra = edit(&seq, &out);
        for dry in [true, false] {
            let mut args = sequence_args(&seq, &out, &[]);
            match extra.first().map(|a| a.as_str()) {
                Some("--weights") => args[2] = extra[1].clone(),
                _ => args.extend(extra.iter().cloned()),
            }
            if dry {
                args.push("--dry-run".into());
            }
            let (code, stdout, err) = bicmp(&args);
            assert_ne!(code, 0, "{tag} (dry run {dry}): {stdout}");
            let line = one_error_line(&err);
            for w in want {
                assert!(
                    line.contains(w),
                    "{tag} (dry run {dry}): {line:?} lacks {w:?}"
                );
            }
            if out.is_dir() {
                let n = std::fs::read_dir(&out).unwrap().count();
                assert_eq!(n, 0, "{tag}: output written");
            }
        }
    };
    case(
        "weights",
        &|_, out| {
            let w = out.parent().unwrap().join("garbage.safetensors");
            std::fs::write(&w, vec![0x5a; 4096]).unwrap();
            vec!["--weights".into(), s(&w)]
        },
        &["garbage.safetensors"],
    );
    case(
        "frame",
        &|seq, _| {
            let p = seq.join("images/warp_left/000004.png");
            let b = std::fs::read(&p).unwrap();
            std::fs::write(&p, &b[..b.len() / 2]).unwrap();
            vec![]
        },
        &[&format!("{SEQ}.csv:3"), "warp_left/000004.png"],
    );
    case(
        "singular",
        &|seq, _| {
            write_csv(seq, &[&format!("{T2}, 2")]);
            let p = seq.join("calibration/cam_to_cam.yaml");
            let text = std::fs::read_to_string(&p).unwrap();
            let mut out = String::new();
            let mut in_r0 = false;
            for line in text.lines() {
                if line.trim_start().starts_with("R_rect0:") {
                    in_r0 = true;
                    out += line;
                } else if in_r0 && line.trim_start().starts_with("- [") {
                    out += "  - [0.0, 0.0, 0.0]";
                } else {
                    in_r0 = false;
                    out += line;
                }
                out += "\n";
            }
            std::fs::write(&p, out).unwrap();
            vec!["--no-warp-cache".into()]
        },
        &["cam_to_cam.yaml"],
    );
    case(
        "out-file",
        &|_, out| {
            std::fs::create_dir_all(out.parent().unwrap()).unwrap();
            std::fs::write(out, b"keep").unwrap();
            vec![]
        },
        &["out", "not a folder"],
    );
    assert_eq!(std::fs::read(root.join("out-file/out")).unwrap(), b"keep");
    let _ = std::fs::remove_dir_all(&root);
}
