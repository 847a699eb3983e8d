//! `bicmp tune` and its cache through the binary, on the test adapter (lavapipe in CI): tuning
//! one small shape writes the cache, the next compile uses it (`bench model --plan-only`
//! counts the tuned shapes, `bicmp info` names the file), and a corrupt, stale, foreign or
//! unreadable cache is ignored with one notice line on stderr, never an error.

use crate::common::{run, tmpdir};
use bicmp::tune::{TuneKey, TuneTable};

/// A tiny shape of the network at 64x48 (256 -> 1 channels on 6x8), so that tuning it costs
/// two pipelines.
const SHAPE: &str = "conv n1 ci256 co1 i1x6x8 k1x3x3 s1x1x1 p0x1x1";

fn gpu() -> Option<std::sync::Arc<bicmp::gpu::Gpu>> {
    match bicmp::ops::harness::test_gpu()? {
        bicmp::graph::Backend::Gpu(g) => Some(g),
        _ => None,
    }
}

/// `bench model --plan-only` at 64x48 with `args`: (status, stdout, stderr).
fn plan(args: &[&str]) -> (i32, String, String) {
    let mut a = vec![
        "bench",
        "model",
        "--backend",
        "gpu",
        "--plan-only",
        "--height",
        "48",
        "--width",
        "64",
    ];
    a.extend_from_slice(args);
    run(&a)
}

/// "N distinct shapes, M tuned" of a plan's output.
fn tuned(out: &str) -> (usize, usize) {
    let l = out
        .lines()
        .find(|l| l.contains("convolutions:"))
        .unwrap_or_else(|| panic!("no convolutions line in:\n{out}"));
    let nums: Vec<usize> = l
        .split(|c: char| !c.is_ascii_digit())
        .filter_map(|w| w.parse().ok())
        .collect();
    (nums[0], nums[1])
}

#[test]
fn tune_writes_the_cache_and_the_next_compile_uses_it() {
    if gpu().is_none() {
        return;
    }
    let d = tmpdir("tune-cache");
    let cache = d.join("sub").join("tune.json");
    let c = cache.to_str().unwrap();
    let (code, out, err) = run(&[
        "tune",
        "--size",
        "64x48",
        "--filter",
        SHAPE,
        "--kernels",
        "portable",
        "--max-candidates",
        "2",
        "--reps",
        "1",
        "--cache",
        c,
    ]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(
        out.contains(&format!("[1/1] {SHAPE}: portable tiled")),
        "{out}"
    );
    assert!(out.contains("x the default"), "{out}");
    assert!(
        out.contains(&format!("wrote {c} (1 entries measured now)")),
        "{out}"
    );
    let t = TuneTable::parse(&std::fs::read_to_string(&cache).unwrap()).unwrap();
    assert_eq!(t.len(), 1);
    assert_eq!(t.size, "64x48");
    // The next compile uses it: exactly the one shape tuned, none without the cache.
    let (code, out, err) = plan(&["--tune-cache", c]);
    assert_eq!(code, 0, "{err}");
    assert!(err.is_empty(), "{err}");
    let (shapes, n) = tuned(&out);
    assert!(shapes > 50, "{out}");
    assert_eq!(n, 1, "{out}");
    let (_, out, _) = plan(&["--no-tune-cache"]);
    assert_eq!(tuned(&out).1, 0, "{out}");
    // The environment variable names it too (read at the edge).
    let o = crate::common::bicmp()
        .env("BICMP_TUNE_CACHE", &cache)
        .args(["info"])
        .output()
        .unwrap();
    let info = String::from_utf8_lossy(&o.stdout);
    assert!(
        info.contains(&format!(
            "tuning cache:               in use: {c} (1 entries, tuned at 64x48)"
        )),
        "{info}"
    );
    assert!(info.contains("adapter class:"), "{info}");
    let (_, info, _) = run(&["info", "--tune-cache", c, "--no-tune-cache"]);
    assert!(info.is_empty(), "both flags: {info}");
    let (_, info, _) = run(&["info", "--no-tune-cache"]);
    assert!(info.contains("not used (--no-tune-cache)"), "{info}");
    // Tuning again keeps the other entries of a valid cache.
    let mut t2 = t.clone();
    let e = *t2.entries.values().next().unwrap();
    t2.entries.insert(
        (
            "convt n1 ci64 co32 i16x6x8".into(),
            bicmp::gpu::KernelFamily::Portable,
        ),
        e,
    );
    t2.save(&cache).unwrap();
    let (code, out, err) = run(&[
        "tune",
        "--size",
        "64x48",
        "--filter",
        SHAPE,
        "--kernels",
        "portable",
        "--max-candidates",
        "1",
        "--reps",
        "1",
        "--cache",
        c,
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("1 kept from the cache there"), "{out}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn corrupt_stale_foreign_or_unreadable_caches_are_ignored_with_a_notice() {
    let Some(g) = gpu() else { return };
    let d = tmpdir("tune-bad");
    let key = TuneKey::of(&g);
    let table = |key: TuneKey| {
        let mut t = TuneTable::new(key, "64x48".into());
        let c = bicmp::ops::conv::ConvConfig::parse("tiled tm1 tn64 rq2 cq1 bk8 w4").unwrap();
        t.entries.insert(
            (SHAPE.into(), bicmp::gpu::KernelFamily::Portable),
            bicmp::tune::TuneEntry {
                config: c,
                seconds: 1e-3,
                default_seconds: 2e-3,
            },
        );
        t.to_json()
    };
    let good = table(key.clone());
    let stale = table(TuneKey {
        bicmp: "0.0.1".into(),
        ..key.clone()
    });
    let foreign = table(TuneKey {
        adapter: "Some Other GPU".into(),
        ..key.clone()
    });
    let driver = table(TuneKey {
        driver_info: "another driver".into(),
        ..key.clone()
    });
    let kernels = table(TuneKey {
        kernels: "0123456789abcdef".into(),
        ..key.clone()
    });
    // Written before the kernels' hash was recorded: stale too.
    let unhashed = good.replace(&format!("\"kernels\": \"{}\",", key.kernels), "");
    assert_ne!(unhashed, good);
    let bad_config = good.replace("tiled tm1 tn64 rq2 cq1 bk8 w4", "tiled tm1 tn64 rq2");
    let bad_shape = good.replace(SHAPE, "conv n1 ci256");
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "corrupt.json",
            b"{\"format\": \"bicmp tune cache 1\", \"entr".to_vec(),
            "(corrupt: not JSON",
        ),
        ("empty.json", Vec::new(), "(corrupt: not JSON"),
        ("binary.json", vec![0xff, 0xfe, 0, 1], "(corrupt: not UTF-8"),
        (
            "other.json",
            b"{\"format\": \"something else\"}".to_vec(),
            "(corrupt: format 'something else'",
        ),
        (
            "config.json",
            bad_config.into_bytes(),
            "(corrupt: entry 0: bad portable config",
        ),
        (
            "shape.json",
            bad_shape.into_bytes(),
            "(corrupt: entry 0: bad shape",
        ),
        (
            "stale.json",
            stale.into_bytes(),
            "(stale: made by bicmp 0.0.1",
        ),
        (
            "foreign.json",
            foreign.into_bytes(),
            "(foreign: measured on Some Other GPU",
        ),
        ("driver.json", driver.into_bytes(), "(foreign: measured on"),
        (
            "kernels.json",
            kernels.into_bytes(),
            "(stale: timed with other convolution kernels (sources 0123456789abcdef, these are",
        ),
        (
            "unhashed.json",
            unhashed.into_bytes(),
            "(stale: timed with other convolution kernels (sources unrecorded",
        ),
    ];
    for (name, bytes, want) in &cases {
        let p = d.join(name);
        std::fs::write(&p, bytes).unwrap();
        let ps = p.to_str().unwrap();
        let (code, out, err) = plan(&["--tune-cache", ps]);
        assert_eq!(code, 0, "{name}: {err}");
        let lines: Vec<&str> = err.lines().collect();
        assert_eq!(lines.len(), 1, "{name}: one notice line, got:\n{err}");
        assert!(
            lines[0].starts_with(&format!("notice: tuning cache {ps} ignored {want}")),
            "{name}: {err}"
        );
        assert_eq!(tuned(&out).1, 0, "{name}: {out}");
        let (code, info, _) = run(&["info", "--tune-cache", ps]);
        assert_eq!(code, 0);
        assert!(info.contains(&format!("ignored {want}")), "{name}: {info}");
    }
    // A folder where the file should be: unreadable. An absent file: no notice at all.
    let (code, _, err) = plan(&["--tune-cache", d.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("ignored (unreadable:") && err.lines().count() == 1,
        "{err}"
    );
    let absent = d.join("absent.json");
    let (code, out, err) = plan(&["--tune-cache", absent.to_str().unwrap()]);
    assert_eq!((code, err.as_str()), (0, ""), "{out}");
    // The same file with the present key is used (the test's control).
    let p = d.join("good.json");
    std::fs::write(&p, good).unwrap();
    let (code, out, err) = plan(&["--tune-cache", p.to_str().unwrap()]);
    assert_eq!((code, err.as_str()), (0, ""));
    assert_eq!(tuned(&out).1, 1, "{out}");
    let _ = std::fs::remove_dir_all(&d);
}
