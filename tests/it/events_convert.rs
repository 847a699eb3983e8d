//! `events convert` round trips, bad input decisions, and the CLI end to end.

use crate::common;
use bicmp::events::{self, h5write, read_all, write};
use common::*;
use std::path::Path;
use std::process::Command;

const SUB_SHA: &str = "d75b539a25ec8133614d2dc998f3794715e340249946fc8554a1fa3f56a3aa93";
const T_OFFSET: i64 = 49599300523;

fn all(p: &Path) -> (bicmp::events::Events, i64) {
    let mut r = events::open(p).unwrap_or_else(|e| panic!("{e}"));
    let off = r.info().t_offset;
    (read_all(r.as_mut()).unwrap_or_else(|e| panic!("{e}")), off)
}

fn convert(input: &Path, out: &Path) -> write::ConvertReport {
    let mut r = events::open(input).unwrap();
    write::convert(r.as_mut(), out, &mut |_, _, _| {}).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn every_input_converts_to_txt_npz_h5_losslessly() {
    let d = tmpdir("convert");
    let inputs = [
        "synth_00_a_first20k.evt2.raw",
        "synth_00_a_first20k.evt3.raw",
        "synth_00_a_first20k.dat",
        "synth_00_a_first20k.txt",
        "synth_00_a_first20k_e2vid.txt",
        "synth_00_a_first20k_cd.npy",
        "synth_00_a_first20k_xytp_f64.npy",
        "synth_00_a_first20k_compressed.npz",
        "synth_00_a_first20k_dsec_blosc.h5",
    ];
    for inp in inputs {
        let src = data(&format!("formats/{inp}"));
        let (want, woff) = all(&src);
        assert_eq!(sha(&want, woff), SUB_SHA);
        for ext in ["txt", "npz", "h5"] {
            let out = d.join(format!("{inp}.{ext}"));
            convert(&src, &out);
            let (got, off) = all(&out);
            // Same absolute times (file time base) and same events.
            assert_eq!(got, want, "{inp} -> {ext}");
            if ext == "h5" {
                let expect_off = if inp.ends_with(".h5") { T_OFFSET } else { 0 };
                assert_eq!(off, expect_off, "{inp} -> h5 t_offset");
                assert_eq!(sha(&got, off), SUB_SHA);
            }
        }
    }
}

#[test]
fn dsec_text_output_is_absolute_seconds() {
    let d = tmpdir("abs");
    let out = d.join("a.txt");
    convert(&data("formats/synth_00_a_first20k_dsec_plain.h5"), &out);
    let text = std::fs::read_to_string(&out).unwrap();
    assert_eq!(text.lines().next().unwrap(), "49599.303304 478 300 1");
}

#[test]
fn written_h5_has_dsec_layout_and_windows() {
    let d = tmpdir("h5win");
    let out = d.join("e.h5");
    convert(
        &data("dsec-mini/test/synth_00_a/events/right/events.h5"),
        &out,
    );
    let mut a = events::open(&data("dsec-mini/test/synth_00_a/events/right/events.h5")).unwrap();
    let mut b = events::open(&out).unwrap();
    for t in [49599402840i64, 49599502840] {
        assert_eq!(
            a.window_before(t, 800_000).unwrap(),
            b.window_before(t, 800_000).unwrap()
        );
    }
    // ms_to_idx equals the original (same np.unique/cumsum rule).
    let fa =
        bicmp::events::dsec::open_h5(&data("dsec-mini/test/synth_00_a/events/right/events.h5"))
            .unwrap();
    let fb = bicmp::events::dsec::open_h5(&out).unwrap();
    let ma: Vec<u64> = fa
        .dataset("/ms_to_idx")
        .unwrap()
        .read_array::<u64>()
        .unwrap()
        .into_iter()
        .collect();
    let mb: Vec<u64> = fb
        .dataset("/ms_to_idx")
        .unwrap()
        .read_array::<u64>()
        .unwrap()
        .into_iter()
        .collect();
    assert_eq!(ma, mb);
}

#[test]
fn h5py_reads_our_h5_when_available() {
    let ok = Command::new("python3")
        .args(["-c", "import h5py"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        eprintln!("SKIP h5py_reads_our_h5_when_available: python3 with h5py not installed");
        return;
    }
    let d = tmpdir("h5py");
    let out = d.join("e.h5");
    convert(&data("formats/synth_00_a_first20k.evt3.raw"), &out);
    let script = format!(
        "import h5py, hashlib, numpy as np\nf = h5py.File('{}', 'r')\nt = f['events/t'][:].astype('<i8') + int(f['t_offset'][()])\nh = hashlib.sha256(t.tobytes() + f['events/x'][:].astype('<u2').tobytes() + f['events/y'][:].astype('<u2').tobytes() + f['events/p'][:].astype('u1').tobytes())\nprint(h.hexdigest(), len(f['ms_to_idx']))",
        out.display()
    );
    let o = Command::new("python3")
        .args(["-c", &script])
        .output()
        .unwrap();
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(s.split_whitespace().next(), Some(SUB_SHA));
    assert_eq!(s.split_whitespace().nth(1), Some("9"));
}

fn err_of(p: &Path) -> String {
    match events::open(p) {
        Err(e) => e.0,
        Ok(mut r) => read_all(r.as_mut())
            .err()
            .map(|e| e.0)
            .unwrap_or_else(|| "no error".into()),
    }
}

fn truncated(src: &str, keep: usize, name: &str) -> std::path::PathBuf {
    let d = tmpdir(&format!("trunc-{name}"));
    let b = std::fs::read(data(src)).unwrap();
    let p = d.join(name);
    std::fs::write(&p, &b[..keep.min(b.len())]).unwrap();
    p
}

#[test]
fn truncated_files_are_errors() {
    let raw = truncated("formats/synth_00_a_first20k.evt2.raw", 80412 - 1, "a.raw");
    assert!(err_of(&raw).contains("truncated"), "{}", err_of(&raw));
    let dat = truncated("formats/synth_00_a_first20k.dat", 160039 - 3, "a.dat");
    assert!(err_of(&dat).contains("truncated"), "{}", err_of(&dat));
    let npy = truncated("formats/synth_00_a_first20k_cd.npy", 200000, "a.npy");
    assert!(err_of(&npy).contains("truncated"), "{}", err_of(&npy));
    let npz = truncated("formats/synth_00_a_first20k.npz", 100000, "a.npz");
    assert!(err_of(&npz).contains("zip"), "{}", err_of(&npz));
    let h5 = truncated("formats/synth_00_a_first20k_dsec_blosc.h5", 50000, "a.h5");
    let e = err_of(&h5);
    assert!(e.contains("a.h5"), "{e}");
}

#[test]
fn unknown_and_misdetected_formats() {
    let d = tmpdir("fmt");
    let p = d.join("x.bin");
    std::fs::write(&p, b"\x00\x01garbage").unwrap();
    assert!(
        err_of(&p).contains("unknown event file format"),
        "{}",
        err_of(&p)
    );
    let p = d.join("x.h5");
    std::fs::write(&p, b"0.1 1 2 1\n").unwrap();
    let e = err_of(&p);
    assert!(
        e.contains("extension says HDF5") || e.contains("not"),
        "{e}"
    );
    let p = d.join("x.raw");
    std::fs::write(&p, b"% date today\n\x00\x00\x00\x00").unwrap();
    assert!(err_of(&p).contains("no '% evt'"), "{}", err_of(&p));
    // A real text file with an unknown extension is sniffed.
    let p = d.join("events.log");
    std::fs::copy(data("formats/synth_00_a_first20k.txt"), &p).unwrap();
    assert_eq!(all(&p).0.len(), 20000);
}

#[test]
fn unsorted_timestamps() {
    let d = tmpdir("unsorted");
    let p = d.join("u.txt");
    std::fs::write(
        &p,
        "0.000010 1 1 1\n0.000020 2 2 0\n0.000015 3 3 1\n0.000030 4 4 1\n",
    )
    .unwrap();
    let mut r = events::open(&p).unwrap();
    let e = r.window_before(100, 10).unwrap_err().0;
    assert!(e.contains("not sorted") && e.contains("event 2"), "{e}");
    // Conversion to text keeps order with a warning; to h5 refuses.
    let rep = {
        let mut r = events::open(&p).unwrap();
        write::convert(r.as_mut(), &d.join("o.txt"), &mut |_, _, _| {}).unwrap()
    };
    assert!(rep.warnings.iter().any(|w| w.contains("decrease")));
    let mut r = events::open(&p).unwrap();
    let e = write::convert(r.as_mut(), &d.join("o.h5"), &mut |_, _, _| {})
        .unwrap_err()
        .0;
    assert!(e.contains("sorted"), "{e}");
    assert!(!d.join("o.h5").exists());
}

#[test]
fn coordinates_outside_the_sensor() {
    let d = tmpdir("coords");
    let p = d.join("e.txt");
    std::fs::write(&p, "4 3\n0.000010 1 1 1\n0.000020 4 2 0\n").unwrap();
    let e = err_of(&p);
    assert!(
        e.contains("outside the 4x3 sensor") && e.contains("line 3"),
        "{e}"
    );
    // Without a declared geometry, represent drops events outside the frame and says so.
    let p = d.join("f.txt");
    std::fs::write(&p, "0.000010 1 1 1\n0.000020 700 2 0\n").unwrap();
    let (s, _, rep) = events::represent(&p, None, 100, 16, 16).unwrap();
    assert!(rep.warnings.iter().any(|w| w.contains("outside")));
    assert_eq!(s.data.iter().filter(|&&v| v != 0.0).count(), 10);
    // Raw coordinates outside the rectify map.
    let mut map = events::RectifyMap {
        name: String::new(),
        width: 2,
        height: 2,
        data: vec![0.5; 8],
    };
    let mut r = events::open(&p).unwrap();
    let e = events::repr::represent_with(r.as_mut(), Some(&map), 100, &Default::default())
        .unwrap_err()
        .0;
    assert!(e.contains("outside the rectify map (2x2; wrong map"), "{e}");
    // A map read from a file is named by the error (the map is what is wrong).
    map.name = "maps/rectify_map.h5".into();
    let mut r = events::open(&p).unwrap();
    let e = events::repr::represent_with(r.as_mut(), Some(&map), 100, &Default::default())
        .unwrap_err()
        .0;
    assert!(
        e.contains("outside the rectify map maps/rectify_map.h5 (2x2; wrong map"),
        "{e}"
    );
}

#[test]
fn empty_window_gives_zeros_and_a_warning() {
    let (s, v, rep) = events::represent(
        &data("dsec-mini/test/synth_00_a/events/right/events.h5"),
        None,
        49599302840,
        480,
        640,
    )
    .unwrap();
    assert!(s.data.iter().all(|&x| x == 0.0) && v.data.iter().all(|&x| x == 0.0));
    assert!(
        rep.warnings.iter().any(|w| w.contains("no events before")),
        "{:?}",
        rep.warnings
    );
}

/// An HDF5 file of contiguous datasets `(path, type, shape, raw bytes)` at `p`.
fn write_h5(p: &Path, sets: &[(&str, h5write::H5Type, Vec<u64>, Vec<u8>)]) {
    std::fs::write(p, common::evfiles::h5(sets)).unwrap();
}

#[test]
fn h5_missing_dataset_and_bad_rectify_map() {
    use h5write::H5Type::*;
    let d = tmpdir("h5bad");
    let p = d.join("e.h5");
    write_h5(
        &p,
        &[
            ("events/x", U16, vec![2], vec![0; 4]),
            ("events/y", U16, vec![2], vec![0; 4]),
            ("events/t", U32, vec![2], vec![0; 8]),
        ],
    );
    let e = err_of(&p);
    assert!(e.contains("/events/p is missing"), "{e}");
    // Without ms_to_idx/t_offset it still works, with notes.
    let p = d.join("f.h5");
    write_h5(
        &p,
        &[
            ("events/x", U16, vec![2], vec![1, 0, 2, 0]),
            ("events/y", U16, vec![2], vec![0; 4]),
            ("events/p", U8, vec![2], vec![1, 0]),
            (
                "events/t",
                U32,
                vec![2],
                [5u32.to_le_bytes(), 9u32.to_le_bytes()].concat(),
            ),
        ],
    );
    let mut r = events::open(&p).unwrap();
    assert!(r.info().notes.iter().any(|n| n.contains("ms_to_idx")));
    let (ev, w) = r.window_before(9, 10).unwrap();
    assert_eq!((ev.len(), w.end), (1, 1));
    // Rectify map of the wrong shape.
    let m = d.join("m.h5");
    write_h5(&m, &[("rectify_map", F32, vec![4, 5, 3], vec![0; 240])]);
    let e = events::load_rectify_map(&m).unwrap_err().0;
    assert!(e.contains("shape [4, 5, 3]"), "{e}");
    let m2 = d.join("m2.h5");
    write_h5(&m2, &[("other", F32, vec![1], vec![0; 4])]);
    assert!(events::load_rectify_map(&m2)
        .unwrap_err()
        .0
        .contains("/rectify_map is missing"));
    // A map smaller than the sensor.
    let m3 = d.join("m3.h5");
    write_h5(&m3, &[("rectify_map", F32, vec![2, 2, 2], vec![0; 32])]);
    let e = events::represent(
        &data("formats/synth_00_a_first20k.evt3.raw"),
        Some(&m3),
        9000,
        480,
        640,
    )
    .unwrap_err()
    .0;
    assert!(
        e.contains(&format!("the rectify map {} is 2x2", m3.display())),
        "{e}"
    );
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bicmp"))
}

#[test]
fn cli_info_represent_convert_warp() {
    let d = tmpdir("cli");
    let o = bin()
        .args(["events", "info"])
        .arg(data("formats/synth_00_a_first20k.evt3.raw"))
        .output()
        .unwrap();
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && s.contains("events:     20000") && s.contains("640x480"),
        "{s}"
    );

    let out = d.join("r.safetensors");
    let o = bin()
        .args(["events", "represent", "--events"])
        .arg(data("dsec-mini/test/synth_00_a/events/right/events.h5"))
        .arg("--rectify-map")
        .arg(data(
            "dsec-mini/test/synth_00_a/events/right/rectify_map.h5",
        ))
        .args(["--t-us", "49599502840", "--timings", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        s.contains("[274588, 1074588) -> 794280 kept")
            && s.contains("[0, 1074588) -> 1067265 kept"),
        "{s}"
    );
    let m = bicmp::tensor::read_safetensors(&out).unwrap();
    assert_eq!(m["output.event_stack"].shape, vec![1, 1, 480, 640, 1, 10]);
    assert_eq!(m["output.event_voxel"].shape, vec![1, 5, 480, 640]);

    let o = bin()
        .args(["events", "convert"])
        .arg(data("formats/synth_00_a_first20k.dat"))
        .arg(d.join("c.npz"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(sha(&all(&d.join("c.npz")).0, 0), SUB_SHA);

    let w = d.join("w.png");
    let o = bin()
        .args(["frame", "warp", "--frame"])
        .arg(data(
            "dsec-mini/test/synth_00_a/images/left/rectified/000002.png",
        ))
        .arg("--calib")
        .arg(data(
            "dsec-mini/test/synth_00_a/calibration/cam_to_cam.yaml",
        ))
        .arg("--out")
        .arg(&w)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let a = bicmp::io::frames::load_frame(&w).unwrap();
    let b = bicmp::io::frames::load_frame(&data(
        "dsec-mini/test/synth_00_a/images/warp_left/000002.png",
    ))
    .unwrap();
    assert!(a == b);

    let o = bin()
        .args(["events", "info"])
        .arg(d.join("missing.raw"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.starts_with("error: ") && e.lines().count() == 1,
        "{e}"
    );
}
