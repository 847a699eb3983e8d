//! `bicmp demo`: the whole pipeline on the small DSEC-style sample bundled with the sources
//! (`tests/data/dsec-mini/test/synth_00_a`), in about a minute on any machine.
//!
//! One sample (the first row of the sequence csv) goes through every step of a real run,
//! through the same [`Pipeline`] as `bicmp infer` and `bicmp sequence`: the left frame
//! `images/left/rectified/<k>.png` is warped into the left event camera with the calibration,
//! the right event camera's events are rectified and turned into both event representations,
//! the network runs, and the disparity is written as float EXR, DSEC 16-bit PNG, magma colour
//! map and metric depth, with the warped frame, a colour map of the ground truth, an
//! `overview.png` (warped frame, event stack, voxel grid, disparity and ground truth side by
//! side, each labelled) and a `summary.json` (device, size, per-stage times, metrics against
//! the ground truth). Every input is checked before anything is computed, and the outputs are
//! written together after the network has run: a failure leaves nothing behind.
//!
//! **Size.** The frame warp and the representations are always computed on the whole sensor
//! (camRect0, 640x480 for DSEC: the representations' normalisation is defined on it). The
//! network then runs on a centred crop of the three inputs, and the outputs (and the ground
//! truth it is scored against) are that crop: pixel (x, y) of every output is pixel
//! (x0 + x, y0 + y) of the event camera, with (x0, y0) printed and in the summary. The default
//! keeps the demo near a minute: the whole frame on a hardware GPU and on the cpu backend
//! (the default `--backend auto` takes the cpu backend where there is no hardware GPU),
//! [`SOFTWARE_CROP`] (320x240) on a software Vulkan device (`--backend gpu` on lavapipe, any
//! `DeviceType::Cpu` adapter: several times slower than the cpu backend on the same cores).
//! `--full` runs the whole frame anywhere, `--size WxH` any centred crop.
//!
//! **Weights.** Without `--weights` the demo runs on the deterministic seeded test weights
//! ([`Weights::seeded`]): everything is computed for real but the disparity is meaningless,
//! which the demo says before and after the run, with how to get the official checkpoint. The
//! overview then shows the disparity with its own range, so that its structure stays visible.

use crate::error::{Context, Result};
use crate::eval::dsec::SequenceLayout;
use crate::eval::metrics::{image_error_sums, MetricSet};
use crate::graph::Backend;
use crate::io::draw::{Canvas, CELL_H};
use crate::io::export as x;
use crate::io::frames::Frame;
use crate::io::staged::Staging;
use crate::pipeline::{
    self, Exports, FrameInput, Layout, Pipeline, PipelineConfig, Prediction, Readback, Region,
    Sample, Size, Source,
};
use crate::weights::format::{OFFICIAL_DRIVE, OFFICIAL_REPO};
use crate::weights::Weights;
use crate::{bail, err};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The sample bundled with the sources (located at compile time).
pub const BUNDLED_SAMPLE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/data/dsec-mini/test/synth_00_a"
);

/// Width x height of the centred crop the network runs on by default on a software Vulkan
/// device (lavapipe). Measured on a shared 2-core machine (see the README's Demo section).
pub const SOFTWARE_CROP: (usize, usize) = (320, 240);

/// The output file names, in the order they are written.
pub const FILES: [&str; 8] = [
    "disparity.exr",
    "disparity.png",
    "disparity_color.png",
    "depth.exr",
    "frame_warped.png",
    "gt_color.png",
    "overview.png",
    "summary.json",
];

/// Run the network on a bundled DSEC-style sample and write every output to a folder.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Writes DIR/disparity.exr (float32 px), disparity.png (DSEC 16-bit: \
value/256), disparity_color.png (magma), depth.exr (metres), frame_warped.png (the left frame \
warped into the event camera), gt_color.png (the ground truth, same colours), overview.png \
(warped frame, event stack, voxel grid, disparity and ground truth, labelled) and summary.json \
(device, size, times, metrics against the ground truth). Without --weights the seeded test \
weights are used and the disparity means nothing: get the official checkpoint with \
`bicmp weights convert final.pth bicmp-weights.safetensors` (see weights/README.md)."
)]
pub struct DemoArgs {
    /// Weights (safetensors from `bicmp weights convert final.pth W`); default: the seeded
    /// test weights (the disparity then means nothing).
    #[arg(long, value_name = "W")]
    pub weights: Option<PathBuf>,
    #[command(flatten)]
    pub backend: crate::cli::BackendArg,
    /// Output folder (created; files in it are replaced).
    #[arg(long, value_name = "DIR", default_value = "bicmp-demo-out")]
    pub out: PathBuf,
    /// Run the network on the whole 640x480 frame, even on a software Vulkan device.
    #[arg(long, conflicts_with = "size")]
    pub full: bool,
    /// Run the network on a centred WxH crop (default: the whole frame on a hardware GPU and
    /// on the cpu backend, 320x240 on a software Vulkan device such as lavapipe).
    #[arg(long, value_name = "WxH", value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// Colour-map range in px, `lo:hi` or `auto` (default 0:100, the official visualisation).
    #[arg(long, value_name = "LO:HI")]
    pub color_range: Option<String>,
    /// A DSEC sequence folder to take the sample from (default: the bundled one,
    /// tests/data/dsec-mini/test/synth_00_a of the bicmp sources).
    #[arg(long, value_name = "DIR")]
    pub sample: Option<PathBuf>,
}

fn parse_size(s: &str) -> std::result::Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("'{s}': expected WxH, e.g. 256x192"))?;
    let w: usize = w.trim().parse().map_err(|_| format!("'{s}': bad width"))?;
    let h: usize = h.trim().parse().map_err(|_| format!("'{s}': bad height"))?;
    if w < 32 || h < 32 {
        return Err(format!("'{s}': the network needs at least 32x32"));
    }
    Ok((w, h))
}

/// The network's window and why: `--full`, `--size`, else by device kind (see the module
/// docs).
pub fn choose_region(
    backend: &Backend,
    full: bool,
    size: Option<(usize, usize)>,
    fw: usize,
    fh: usize,
) -> Result<(Size, String)> {
    let whole = Size::Centred {
        width: fw,
        height: fh,
    };
    if full {
        return Ok((whole, format!("the whole {fw}x{fh} frame (--full)")));
    }
    if let Some((w, h)) = size {
        if w > fw || h > fh {
            bail!("--size {w}x{h} is larger than the {fw}x{fh} event camera");
        }
        return Ok((
            Size::Centred {
                width: w,
                height: h,
            },
            format!("a centred {w}x{h} crop of the {fw}x{fh} frame (--size)"),
        ));
    }
    match backend {
        Backend::Gpu(g) if backend.is_software_gpu() => {
            let (w, h) = (SOFTWARE_CROP.0.min(fw), SOFTWARE_CROP.1.min(fh));
            Ok((
                Size::Centred {
                    width: w,
                    height: h,
                },
                format!(
                    "a centred {w}x{h} crop of the {fw}x{fh} frame, because {} is a software (CPU) Vulkan device, on which the whole frame takes several minutes (--full runs it anyway; --backend cpu is faster on a CPU)",
                    g.info.name
                ),
            ))
        }
        Backend::Gpu(g) => Ok((
            whole,
            format!(
                "the whole {fw}x{fh} frame: {} is a hardware GPU",
                g.info.name
            ),
        )),
        Backend::Cpu => Ok((
            whole,
            format!(
                "the whole {fw}x{fh} frame on the cpu backend (--size WxH runs a centred crop)"
            ),
        )),
    }
}

/// The seeded-weights disclaimer (printed before and after the run).
pub fn seeded_disclaimer() -> String {
    format!(
        "NOTE: no --weights given: running on bicmp's seeded test weights. Every step is computed for real, but the disparity MEANS NOTHING with these weights. For real disparity, download the official checkpoint final.pth (Google Drive link in the README of {OFFICIAL_REPO}: {OFFICIAL_DRIVE}), convert it once with `bicmp weights convert final.pth bicmp-weights.safetensors` and rerun with `--weights bicmp-weights.safetensors` (see weights/README.md)."
    )
}

/// The sample the demo runs on.
struct DemoSample {
    layout: SequenceLayout,
    timestamp_us: i64,
    file_index: u32,
    /// The frame to warp, or the warp cache when the rectified frame is missing.
    frame: PathBuf,
    frame_warped: bool,
    gt: Option<PathBuf>,
}

fn find_sample(a: &DemoArgs) -> Result<DemoSample> {
    let dir = match &a.sample {
        Some(d) => {
            if !d.is_dir() {
                bail!(
                    "{}: sample folder not found (--sample takes a DSEC sequence folder)",
                    d.display()
                );
            }
            d.clone()
        }
        None => {
            let d = PathBuf::from(BUNDLED_SAMPLE);
            if !d.is_dir() {
                bail!(
                    "{}: the bundled demo sample is not there (the demo reads it from the bicmp source tree it was built from, tests/data/dsec-mini/test/synth_00_a); run from a checkout or pass --sample DIR with a DSEC sequence folder",
                    d.display()
                );
            }
            d
        }
    };
    let layout = SequenceLayout::new(&dir)?;
    layout.check_event_inputs()?;
    let (rows, source) = layout.timestamps()?;
    let row = *rows
        .first()
        .with_context(|| format!("{}: no samples", source.path().display()))?;
    let s = layout
        .samples_for(&[row], &source)?
        .pop()
        .ok_or_else(|| err!("internal: no sample"))?;
    let (frame, frame_warped) = match (&s.frame_png, &s.warp_cache_png) {
        (Some(f), _) => (f.clone(), false),
        (None, Some(c)) => (c.clone(), true),
        (None, None) => bail!("{}: no frame for the first sample", dir.display()),
    };
    Ok(DemoSample {
        layout,
        timestamp_us: s.timestamp_us,
        file_index: s.file_index,
        frame,
        frame_warped,
        gt: s.gt_png,
    })
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

// ---------------------------------------------------------------------------------------------
// overview.png
// ---------------------------------------------------------------------------------------------

/// Gap between panels and the height of a panel's label strip (two lines at scale 2), px.
pub const OVERVIEW_GAP: usize = 8;
pub const OVERVIEW_LABEL: usize = 2 * 2 * CELL_H + 6;
const BACKGROUND: [u8; 3] = [24, 24, 24];
/// The colour of the labels.
pub const OVERVIEW_TEXT: [u8; 3] = [235, 235, 235];

/// Size of the overview of a `w x h` window: 3 x 2 panels.
pub fn overview_size(w: usize, h: usize) -> (usize, usize) {
    (
        3 * w + 4 * OVERVIEW_GAP,
        2 * (OVERVIEW_LABEL + h) + 3 * OVERVIEW_GAP,
    )
}

/// Top-left pixel of panel `k` (0 warped frame, 1 event stack, 2 voxel grid, 3 disparity, 4
/// ground truth, 5 summary text) of the overview of a `w x h` window; its label strip is the
/// `OVERVIEW_LABEL` rows above it.
pub fn overview_panel(k: usize, w: usize, h: usize) -> (usize, usize) {
    let (col, row) = (k % 3, k / 3);
    (
        OVERVIEW_GAP + col * (w + OVERVIEW_GAP),
        OVERVIEW_GAP + row * (OVERVIEW_LABEL + h + OVERVIEW_GAP) + OVERVIEW_LABEL,
    )
}

/// Signed values as red (positive) / blue (negative) on black, brightness `sqrt(|v| / scale)`.
fn diverging(v: f32, scale: f32) -> [u8; 3] {
    if !v.is_finite() || v == 0.0 || scale <= 0.0 {
        return [0, 0, 0];
    }
    let t = (v.abs() / scale).min(1.0).sqrt();
    let c = |a: f32| (a * t * 255.0).round() as u8;
    if v > 0.0 {
        [c(1.0), c(0.25), c(0.2)]
    } else {
        [c(0.2), c(0.45), c(1.0)]
    }
}

fn magma_rgb(idx: Vec<u8>) -> Vec<u8> {
    let t = x::magma_table();
    idx.iter().flat_map(|&i| t[i as usize]).collect()
}

/// The 1st and 99th percentile of the finite values (a robust signed range).
fn robust_range(v: &[f32]) -> (f32, f32) {
    let mut f: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if f.is_empty() {
        return (0.0, 1.0);
    }
    f.sort_by(|a, b| a.total_cmp(b));
    let at = |p: f64| f[((f.len() - 1) as f64 * p).round() as usize];
    let (lo, hi) = (at(0.01), at(0.99));
    if hi > lo {
        (lo, hi)
    } else {
        (lo, lo + 1.0)
    }
}

/// What the overview shows.
struct OverviewData<'a> {
    region: Region,
    warped: &'a Frame,
    /// Whole-sensor network inputs.
    stack: &'a crate::Tensor,
    voxel: &'a crate::Tensor,
    disparity: &'a [f32],
    gt: Option<&'a [f32]>,
    seeded: bool,
    color_range: (f32, f32),
    info: Vec<String>,
}

/// Panel labels, drawn at one size once all are known.
type Labels = Vec<(usize, Vec<String>)>;

fn label(v: &mut Labels, k: usize, lines: &[&str]) {
    v.push((k, lines.iter().map(|s| s.to_string()).collect()));
}

fn draw_label(c: &mut Canvas, k: usize, w: usize, h: usize, lines: &[String], scale: usize) {
    let (x0, y0) = overview_panel(k, w, h);
    let top = y0 - OVERVIEW_LABEL + 2;
    for (i, l) in lines.iter().enumerate() {
        c.text(x0, top + i * (CELL_H * scale + 2), l, scale, OVERVIEW_TEXT);
    }
}

fn overview(o: &OverviewData) -> Result<Canvas> {
    let r = o.region;
    let (w, h) = (r.width, r.height);
    let (cw, ch) = overview_size(w, h);
    let mut c = Canvas::new(cw, ch, BACKGROUND);
    let mut labels = Labels::new();
    let put = |c: &mut Canvas, k: usize, rgb: &[u8]| {
        let (x0, y0) = overview_panel(k, w, h);
        c.blit(x0, y0, w, h, rgb);
    };
    // 0. The warped frame (16-bit frames shown by their high byte).
    let rgb: Vec<u8> = match r.crop_frame(o.warped) {
        Frame::Rgb8(i) => i.data,
        Frame::Rgb16(i) => i.data.iter().map(|&v| (v >> 8) as u8).collect(),
    };
    put(&mut c, 0, &rgb);
    label(
        &mut labels,
        0,
        &["warped frame", "(left frame in the event camera)"],
    );
    // 1. The event stack, its 10 levels summed: -10..10.
    let s = r.crop_tensor(o.stack, Layout::Stack)?;
    let sums: Vec<f32> = s.data.chunks(10).map(|p| p.iter().sum()).collect();
    put(
        &mut c,
        1,
        &sums
            .iter()
            .flat_map(|&v| diverging(v, 10.0))
            .collect::<Vec<_>>(),
    );
    label(
        &mut labels,
        1,
        &[
            "event stack, 10 levels summed",
            "red: ON, blue: OFF (-10..10)",
        ],
    );
    // 2. The voxel grid, its 5 bins summed, scaled by the 99th percentile of |sum|.
    let v = r.crop_tensor(o.voxel, Layout::Planar)?;
    let plane = w * h;
    let vs: Vec<f32> = (0..plane)
        .map(|p| (0..5).map(|b| v.data[b * plane + p]).sum())
        .collect();
    let mut mags: Vec<f32> = vs.iter().filter(|x| **x != 0.0).map(|x| x.abs()).collect();
    mags.sort_by(|a, b| a.total_cmp(b));
    let scale = mags
        .get(((mags.len() as f64 - 1.0) * 0.99).max(0.0) as usize)
        .copied()
        .unwrap_or(1.0)
        .max(1e-6);
    put(
        &mut c,
        2,
        &vs.iter()
            .flat_map(|&x| diverging(x, scale))
            .collect::<Vec<_>>(),
    );
    let vlab = format!("red: +, blue: -, |sum| to {scale:.2}");
    label(&mut labels, 2, &["voxel grid, 5 bins summed", &vlab]);
    // 3. The disparity: with seeded weights on its own range (it means nothing, and it is
    // negative), else with the colour map of disparity_color.png.
    let (lo, hi) = if o.seeded {
        robust_range(o.disparity)
    } else {
        o.color_range
    };
    let idx: Vec<u8> = if o.seeded {
        o.disparity
            .iter()
            .map(|&d| {
                if d.is_finite() {
                    (((d - lo) / (hi - lo)).clamp(0.0, 1.0) * 255.0) as u8
                } else {
                    0
                }
            })
            .collect()
    } else {
        o.disparity
            .iter()
            .map(|&d| x::colormap_index(d, lo, hi))
            .collect()
    };
    put(&mut c, 3, &magma_rgb(idx));
    let dl1 = if o.seeded {
        "disparity: SEEDED weights,".to_string()
    } else {
        format!("disparity, magma {lo:.1}..{hi:.1} px")
    };
    let dl2 = if o.seeded {
        format!("meaningless; own range {lo:.1}..{hi:.1} px")
    } else {
        "(as disparity_color.png)".to_string()
    };
    label(&mut labels, 3, &[&dl1, &dl2]);
    // 4. The ground truth with disparity_color.png's colours.
    let (glo, ghi) = o.color_range;
    match o.gt {
        Some(g) => {
            let idx = g.iter().map(|&d| x::colormap_index(d, glo, ghi)).collect();
            put(&mut c, 4, &magma_rgb(idx));
            let l1 = format!("ground truth, magma {glo:.1}..{ghi:.1} px");
            label(&mut labels, 4, &[&l1, "black: no ground truth"]);
        }
        None => label(&mut labels, 4, &["ground truth", "(none for this sample)"]),
    }
    label(&mut labels, 5, &["bicmp demo", "what ran"]);
    // One label size for all panels: the largest at which every label fits its panel.
    let all: Vec<&str> = labels
        .iter()
        .flat_map(|(_, l)| l.iter().map(|s| s.as_str()))
        .collect();
    let scale = Canvas::fit_scale(&all, w, 2);
    for (k, l) in &labels {
        draw_label(&mut c, *k, w, h, l, scale);
    }
    // 5. The run, in words.
    let (x0, y0) = overview_panel(5, w, h);
    let lines: Vec<&str> = o.info.iter().map(|s| s.as_str()).collect();
    let longest = lines.iter().map(|l| l.chars().count()).max().unwrap_or(1);
    let scale = if longest * 6 * 2 <= w && lines.len() * (2 * CELL_H + 2) <= h {
        2
    } else {
        1
    };
    for (i, l) in lines.iter().enumerate() {
        let y = y0 + i * (CELL_H * scale + 2);
        if y + CELL_H * scale > y0 + h {
            break;
        }
        // Cut lines that do not fit the panel.
        let max = w / (6 * scale);
        let cut: String = l.chars().take(max).collect();
        c.text(x0, y, &cut, scale, OVERVIEW_TEXT);
    }
    Ok(c)
}

/// Run `bicmp demo`.
pub fn run(a: &DemoArgs) -> Result<()> {
    let t_all = Instant::now();
    // Everything is checked before anything is computed or written.
    crate::io::staged::check_output_dir(&a.out)?;
    let color_range = match &a.color_range {
        Some(text) => x::parse_color_range(text)?,
        None => Some(x::OFFICIAL_COLOR_RANGE),
    };
    let sample = find_sample(a)?;
    let lay = &sample.layout;
    let cal_name = lay.calibration.display().to_string();
    let source = Source::open(&lay.calibration, &lay.events_h5, Some(&lay.rectify_map_h5))?;
    let k0 = source.calibration.cam_rect0();
    let (fw, fh) = (k0.width as usize, k0.height as usize);
    let gt_full = match &sample.gt {
        Some(p) => {
            let (g, w, h) = x::read_disparity_png16(p)?;
            if (w, h) != (fw, fh) {
                bail!(
                    "{}: the ground truth is {w}x{h} but the event camera (camRect0 in {cal_name}) is {fw}x{fh}",
                    p.display()
                );
            }
            Some(g)
        }
        None => None,
    };
    let frame = if sample.frame_warped {
        FrameInput::Warped(sample.frame.clone())
    } else {
        FrameInput::Rectified(sample.frame.clone())
    };
    pipeline::check_time(source.events.info(), sample.timestamp_us)?;
    pipeline::check_frame(&source, &frame)?;
    let path = |name: &str| a.out.join(name);
    let ex = Exports {
        exr: Some(path(FILES[0])),
        png16: Some(path(FILES[1])),
        color: Some(path(FILES[2])),
        color_range,
        depth: Some(path(FILES[3])),
        warped_frame: Some(path(FILES[4])),
        gt_color: gt_full.as_ref().map(|_| path(FILES[5])),
        ..Default::default()
    };
    ex.check(
        Some(&source.calibration.q_03()),
        &cal_name,
        &[&path(FILES[6]), &path(FILES[7])],
    )?;

    let t_setup = Instant::now();
    let seeded = a.weights.is_none();
    let weights = match &a.weights {
        Some(p) => pipeline::load_weights(p)?,
        None => Weights::seeded(),
    };
    let (backend, why_backend) = a.backend.get_with_reason()?;
    let setup = t_setup.elapsed();
    let (size, why) = choose_region(&backend, a.full, a.size, fw, fh)?;
    let region = Region::from_size(size, fw, fh).map_err(|e| e.context(&cal_name))?;

    println!(
        "bicmp demo: sample {} of {} (t = {} us)",
        sample.file_index,
        lay.root.display(),
        sample.timestamp_us
    );
    if seeded {
        println!("{}", seeded_disclaimer());
    } else if let Some(p) = &a.weights {
        println!("weights: {}", p.display());
    }
    match &why_backend {
        Some(w) => println!("backend: {} ({w})", backend.describe()),
        None => println!("backend: {}", backend.describe()),
    }
    if let Some(n) = backend.software_notice() {
        eprintln!("{n}");
    }
    println!(
        "network size: {}x{} at ({}, {}), {why}",
        region.width, region.height, region.x0, region.y0
    );

    let mut cfg = PipelineConfig::new(backend.clone(), Arc::new(weights));
    cfg.size = size;
    cfg.compile = a.backend.compile_options(&cfg.backend)?;
    cfg.readback = Readback {
        warped_frame: true,
        inputs: true,
    };
    let mut pipe = Pipeline::new(cfg, source)?;
    let (_, build_time) = pipe.builds();
    if let Some(n) = region.padding_notice() {
        eprintln!("{n}");
    }
    let p: Prediction = pipe.run(&Sample {
        t_us: sample.timestamp_us,
        frame,
        label: String::new(),
    })?;
    let t = &p.times;
    let how = if sample.frame_warped {
        "taken from the warp cache images/warp_left (no images/left/rectified frame)"
    } else {
        "warped into the left event camera with the calibration"
    };
    let (src_w, src_h) = if sample.frame_warped {
        (fw, fh)
    } else {
        let k1 = pipe.calibration().cam_rect[1];
        (k1.width as usize, k1.height as usize)
    };
    println!(
        "frame: {} ({src_w}x{src_h}), {how}: {:.2} s",
        sample.frame.display(),
        secs(t.decode_frame + t.warp)
    );
    println!(
        "events: {} ({} events in the voxel grid, {} in the stack after rectification): read {:.2} s, representations {:.2} s",
        lay.events_h5.display(),
        p.report.voxel_kept,
        p.report.stack_kept,
        secs(t.read_events),
        secs(t.represent)
    );
    for w in &p.report.warnings {
        eprintln!("warning: {w}");
    }
    println!(
        "network: {:.2} s (build and compile before it: {:.2} s)",
        secs(t.network),
        secs(build_time)
    );
    let (w, h) = (region.width, region.height);
    let d = &p.disparity;
    if d.len() != w * h {
        bail!("internal: the network gave {} values for {w}x{h}", d.len());
    }

    // Metrics against the ground truth, on the PNG values as `bicmp eval` reads them.
    let gt = gt_full.as_ref().map(|g| region.crop_map(g));
    let metrics = match (&gt, &sample.gt) {
        (Some(g), Some(gp)) => {
            let pred: Vec<f32> = d
                .iter()
                .map(|&v| x::disparity_to_png16_value(v) as f32 / 256.0)
                .collect();
            let sums = image_error_sums(&pred, g, &format!("disparity.png vs {}", gp.display()))?;
            sums.metrics().map(|m| (m, sums.n_valid))
        }
        _ => None,
    };

    // The outputs, all or none.
    let t_export = Instant::now();
    let q = pipe.calibration().q_03();
    let mut st = Staging::new();
    let warped = p
        .warped_frame
        .as_ref()
        .ok_or_else(|| err!("internal: no warped frame"))?;
    let written = ex.stage(&mut st, d, &region, Some(&q), gt.as_deref(), Some(warped))?;
    let (lo, hi) = written
        .color_range
        .ok_or_else(|| err!("internal: no colour range"))?;
    let inputs = p
        .inputs
        .as_ref()
        .ok_or_else(|| err!("internal: no representations"))?;
    let mut info = vec![
        format!("sample {} of {}", sample.file_index, lay.name),
        format!("t = {} us", sample.timestamp_us),
        format!("on {}", pipe.backend().describe()),
        format!(
            "network {}x{} at ({}, {})",
            region.width, region.height, region.x0, region.y0
        ),
        format!(
            "{} + {} events (voxel, stack)",
            p.report.voxel_kept, p.report.stack_kept
        ),
        format!("network {:.2} s", secs(t.network)),
    ];
    info.push(if seeded {
        "weights: SEEDED (test only)".to_string()
    } else {
        "weights: from file".to_string()
    });
    match &metrics {
        Some((m, _)) => {
            info.push(format!("MAE {:.3} px, 1PE {:.2} %", m.mae, m.pe1));
            info.push(format!("3PE {:.2} %, RMSE {:.3} px", m.pe3, m.rmse));
        }
        None => info.push("no metrics (no ground truth)".into()),
    }
    let ov = overview(&OverviewData {
        region,
        warped,
        stack: &inputs.event_stack,
        voxel: &inputs.event_voxel,
        disparity: d,
        gt: gt.as_deref(),
        seeded,
        color_range: (lo, hi),
        info,
    })?;
    let ov_frame = ov.into_frame();
    st.write_with(&path(FILES[6]), |f| {
        crate::io::frames::save_png(f, &ov_frame)
    })?;
    let mut files = written.files.clone();
    files.push((
        path(FILES[6]),
        "warped frame, event stack, voxel grid, disparity and ground truth, labelled".into(),
    ));
    let export_time = t_export.elapsed();

    let ms = |m: &MetricSet, n: u64| {
        serde_json::json!({
            "n_valid": n, "mae": m.mae, "1pe": m.pe1, "2pe": m.pe2, "3pe": m.pe3, "rmse": m.rmse,
        })
    };
    let device_type = match pipe.backend() {
        Backend::Cpu => "cpu backend".to_string(),
        Backend::Gpu(g) => format!("{:?}", g.info.device_type),
    };
    let stages: serde_json::Map<String, serde_json::Value> = t
        .stages()
        .iter()
        .map(|(n, dt)| (n.replace(['/', ' '], "_"), secs(*dt).into()))
        .collect();
    let total = t_all.elapsed();
    let summary = serde_json::json!({
        "sample": {
            "folder": lay.root.display().to_string(),
            "sequence": lay.name,
            "file_index": sample.file_index,
            "timestamp_us": sample.timestamp_us,
            "frame": sample.frame.display().to_string(),
            "frame_warped_here": !sample.frame_warped,
            "events": lay.events_h5.display().to_string(),
            "ground_truth": sample.gt.as_ref().map(|p| p.display().to_string()),
        },
        "weights": match &a.weights {
            Some(p) => serde_json::json!({"source": p.display().to_string(), "meaningful": true}),
            None => serde_json::json!({"source": "seeded", "meaningful": false}),
        },
        "backend": if pipe.backend().is_gpu() { "gpu" } else { "cpu" },
        "backend_requested": a.backend.backend,
        "backend_choice": why_backend,
        "kernels": a.backend.kernels,
        "precision": a.backend.precision,
        "device": pipe.backend().describe(),
        "device_type": device_type,
        "region": {
            "x0": region.x0, "y0": region.y0, "width": w, "height": h,
            "full_width": fw, "full_height": fh, "why": why,
            "net_width": region.net_width, "net_height": region.net_height,
        },
        "events": {"voxel_events": p.report.voxel_kept, "stack_events": p.report.stack_kept},
        "color_range_px": [lo, hi],
        "times_s": {
            "setup_weights_and_device": secs(setup),
            "frame_load_and_warp": secs(t.decode_frame + t.warp),
            "events_read": secs(t.read_events),
            "events_represent": secs(t.represent),
            "network": secs(t.network),
            "network_build": secs(build_time),
            "export": secs(export_time),
            "total": secs(total),
            "stages": stages,
        },
        "host_device_bytes": {"to_device": p.traffic.to_device, "from_device": p.traffic.from_device},
        "metrics": metrics.as_ref().map(|(m, n)| ms(m, *n)),
        "metrics_note": "against disparity/event/<file_index>.png over the region, pixels with ground truth > 0, on the disparity.png values (as bicmp eval); nPE in %",
        "files": FILES
            .iter()
            .filter(|f| **f != FILES[5] || gt.is_some())
            .collect::<Vec<_>>(),
    });
    let text = serde_json::to_string_pretty(&summary).map_err(|e| {
        err!(
            "{}: cannot serialise the summary: {e}",
            path(FILES[7]).display()
        )
    })?;
    st.write(&path(FILES[7]), format!("{text}\n").as_bytes())?;
    files.push((path(FILES[7]), "device, size, times, metrics".into()));
    st.commit()?;
    if gt.is_none() {
        // A stale one from an earlier run would be taken for this sample's.
        let _ = std::fs::remove_file(path(FILES[5]));
    }

    match &metrics {
        Some((m, n)) => println!(
            "metrics vs {} over the {w}x{h} region ({n} pixels with GT): MAE {:.3} px, 1PE {:.2} %, 2PE {:.2} %, 3PE {:.2} %, RMSE {:.3} px",
            sample.gt.as_ref().map(|p| p.display().to_string()).unwrap_or_default(),
            m.mae, m.pe1, m.pe2, m.pe3, m.rmse
        ),
        None if gt.is_some() => println!("metrics: the ground truth has no valid pixel in the region"),
        None => println!("metrics: no ground truth for this sample"),
    }
    for (f, what) in &files {
        println!("wrote {} ({what})", f.display());
    }
    let abs = match std::fs::canonicalize(&a.out) {
        Ok(p) if a.out.is_relative() => format!(" ({})", p.display()),
        _ => String::new(),
    };
    println!(
        "done in {:.1} s on {}: outputs in {}{abs}",
        secs(t_all.elapsed()),
        pipe.backend().describe(),
        a.out.display()
    );
    if seeded {
        println!("{}", seeded_disclaimer());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_option() {
        assert_eq!(parse_size("256x192"), Ok((256, 192)));
        assert!(parse_size("16x64").is_err());
        assert!(parse_size("256").is_err());
    }

    #[test]
    fn region_choice() {
        let (s, why) = choose_region(&Backend::Cpu, false, None, 640, 480).unwrap();
        assert!(Region::from_size(s, 640, 480).unwrap().is_full());
        assert!(why.contains("cpu backend"), "{why}");
        let (s, _) = choose_region(&Backend::Cpu, true, None, 640, 480).unwrap();
        assert!(Region::from_size(s, 640, 480).unwrap().is_full());
        let (s, _) = choose_region(&Backend::Cpu, false, Some((96, 64)), 640, 480).unwrap();
        let r = Region::from_size(s, 640, 480).unwrap();
        assert_eq!((r.x0, r.y0, r.width, r.height), (272, 208, 96, 64));
        assert!(choose_region(&Backend::Cpu, false, Some((656, 64)), 640, 480).is_err());
    }

    #[test]
    fn overview_layout_and_colours() {
        let (w, h) = (40usize, 32usize);
        let (cw, ch) = overview_size(w, h);
        // Panels do not overlap and fit the canvas.
        for k in 0..6 {
            let (x, y) = overview_panel(k, w, h);
            assert!(x + w <= cw && y + h <= ch, "panel {k}");
            assert!(y >= OVERVIEW_LABEL);
            for j in 0..k {
                let (a, b) = overview_panel(j, w, h);
                assert!(a + w <= x || x + w <= a || b + h <= y || y + h <= b);
            }
        }
        assert_eq!(diverging(0.0, 1.0), [0, 0, 0]);
        assert_eq!(diverging(5.0, 1.0), [255, 64, 51]);
        assert!(diverging(-0.25, 1.0)[2] > diverging(-0.01, 1.0)[2]);
        assert_eq!(robust_range(&[f32::NAN, 1.0, 1.0]), (1.0, 2.0));
    }
}
