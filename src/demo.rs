//! `bicmp demo`: the whole pipeline on the small DSEC-style sample bundled with the sources
//! (`tests/data/dsec-mini/test/synth_00_a`), in about a minute on any machine.
//!
//! One sample (the first row of the sequence csv) goes through every step of a real run: the
//! left frame `images/left/rectified/<k>.png` is warped into the left event camera with the
//! calibration, the right event camera's events are rectified and turned into both event
//! representations, the network runs, and the disparity is written as float EXR, DSEC 16-bit
//! PNG, magma colour map and metric depth, with the warped frame, a colour map of the ground
//! truth and a `summary.json` (device, size, per-stage times, metrics against the ground
//! truth). Every output is written atomically, after every input has been checked and the
//! network has run: a failure leaves nothing behind.
//!
//! **Size.** The frame warp and the representations are always computed on the whole sensor
//! (camRect0, 640x480 for DSEC: the representations' normalisation is defined on it). The
//! network then runs on a centred crop of the three inputs, and the outputs (and the ground
//! truth it is scored against) are that crop: pixel (x, y) of every output is pixel
//! (x0 + x, y0 + y) of the event camera, with (x0, y0) printed and in the summary. The default
//! keeps the demo near a minute: the whole frame on a hardware GPU and on the cpu backend
//! (20-55 s for the network on 2 shared cores), [`SOFTWARE_CROP`] (320x240) on a software
//! Vulkan device (lavapipe, any `DeviceType::Cpu` adapter: about 10x slower than the cpu
//! backend here, about 40 s at that size, several minutes for the whole frame). `--full`
//! runs the whole frame anywhere, `--size WxH` any centred crop.
//!
//! **Weights.** Without `--weights` the demo runs on the deterministic seeded test weights
//! ([`Weights::seeded`]): everything is computed for real but the disparity is meaningless,
//! which the demo says before and after the run, with how to get the official checkpoint.

use crate::error::{Context, Result};
use crate::eval::dsec::SequenceLayout;
use crate::eval::metrics::{image_error_sums, MetricSet};
use crate::graph::Backend;
use crate::io::export as x;
use crate::io::frames::{load_frame, save_png, Frame, Image};
use crate::model::{Inputs, ModelOptions};
use crate::pipeline::{self, Session};
use crate::weights::format::{OFFICIAL_DRIVE, OFFICIAL_REPO};
use crate::weights::Weights;
use crate::{bail, err, Tensor};
use std::path::PathBuf;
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
pub const FILES: [&str; 7] = [
    "disparity.exr",
    "disparity.png",
    "disparity_color.png",
    "depth.exr",
    "frame_warped.png",
    "gt_color.png",
    "summary.json",
];

/// Run the network on a bundled DSEC-style sample and write every output to a folder.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Writes DIR/disparity.exr (float32 px), disparity.png (DSEC 16-bit: \
value/256), disparity_color.png (magma), depth.exr (metres), frame_warped.png (the left frame \
warped into the event camera), gt_color.png (the ground truth, same colours) and summary.json \
(device, size, times, metrics against the ground truth). Without --weights the seeded test \
weights are used and the disparity means nothing: get the official checkpoint with \
`bicmp weights convert final.pth bicmp-weights.safetensors` (see weights/README.md)."
)]
pub struct DemoArgs {
    /// Weights (safetensors from `bicmp weights convert final.pth W`); default: the seeded
    /// test weights (the disparity then means nothing).
    #[arg(long, value_name = "W")]
    pub weights: Option<PathBuf>,
    /// gpu: a real GPU if present, else lavapipe (BICMP_ADAPTER=<name> picks an adapter);
    /// cpu: the plain reference implementation.
    #[arg(long, default_value = "gpu", value_parser = ["gpu", "cpu"])]
    pub backend: String,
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

/// The region the network runs on: `width x height` at `(x0, y0)` of the `full_width x
/// full_height` event camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Region {
    pub x0: usize,
    pub y0: usize,
    pub width: usize,
    pub height: usize,
    pub full_width: usize,
    pub full_height: usize,
}

impl Region {
    /// The centred `w x h` region of a `fw x fh` frame (clamped to the frame).
    pub fn centred(w: usize, h: usize, fw: usize, fh: usize) -> Region {
        let (w, h) = (w.min(fw), h.min(fh));
        Region {
            x0: (fw - w) / 2,
            y0: (fh - h) / 2,
            width: w,
            height: h,
            full_width: fw,
            full_height: fh,
        }
    }

    pub fn is_full(&self) -> bool {
        (self.width, self.height) == (self.full_width, self.full_height)
    }

    /// The region of the last two axes of a `[.., H, W]` tensor (or of `[1,1,H,W,1,10]` with
    /// `inner = 10` values per pixel: the event stack).
    fn crop(&self, t: &Tensor, h_axis: usize, inner: usize) -> Tensor {
        let (th, tw) = (t.shape[h_axis], t.shape[h_axis + 1]);
        let planes = t.data.len() / (th * tw * inner);
        let row = self.width * inner;
        let mut data = Vec::with_capacity(planes * self.height * row);
        for p in 0..planes {
            for y in self.y0..self.y0 + self.height {
                let o = ((p * th + y) * tw + self.x0) * inner;
                data.extend_from_slice(&t.data[o..o + row]);
            }
        }
        let mut shape = t.shape.clone();
        shape[h_axis] = self.height;
        shape[h_axis + 1] = self.width;
        Tensor { shape, data }
    }

    /// The region of a row-major `full_width x full_height` map.
    pub fn crop_map(&self, m: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.width * self.height);
        for y in self.y0..self.y0 + self.height {
            let o = y * self.full_width + self.x0;
            out.extend_from_slice(&m[o..o + self.width]);
        }
        out
    }

    /// `m` (the region) placed in a `full_width x full_height` map filled with `fill`.
    pub fn embed(&self, m: &[f32], fill: f32) -> Vec<f32> {
        let mut out = vec![fill; self.full_width * self.full_height];
        for y in 0..self.height {
            let o = (self.y0 + y) * self.full_width + self.x0;
            out[o..o + self.width].copy_from_slice(&m[y * self.width..(y + 1) * self.width]);
        }
        out
    }

    fn crop_frame(&self, f: &Frame) -> Frame {
        fn c<T: Copy>(r: &Region, i: &Image<T>) -> Image<T> {
            let mut data = Vec::with_capacity(r.width * r.height * 3);
            for y in r.y0..r.y0 + r.height {
                let o = (y * i.width + r.x0) * 3;
                data.extend_from_slice(&i.data[o..o + r.width * 3]);
            }
            Image {
                width: r.width,
                height: r.height,
                data,
            }
        }
        match f {
            Frame::Rgb8(i) => Frame::Rgb8(c(self, i)),
            Frame::Rgb16(i) => Frame::Rgb16(c(self, i)),
        }
    }

    fn inputs(&self, inp: Inputs) -> Inputs {
        if self.is_full() {
            return inp;
        }
        Inputs {
            image: self.crop(&inp.image, 2, 1),
            event_stack: self.crop(&inp.event_stack, 2, 10),
            event_voxel: self.crop(&inp.event_voxel, 2, 1),
        }
    }
}

/// The network's region and why: `--full`, `--size`, else by device kind (see the module
/// docs).
pub fn choose_region(
    backend: &Backend,
    full: bool,
    size: Option<(usize, usize)>,
    fw: usize,
    fh: usize,
) -> Result<(Region, String)> {
    if full {
        return Ok((
            Region::centred(fw, fh, fw, fh),
            format!("the whole {fw}x{fh} frame (--full)"),
        ));
    }
    if let Some((w, h)) = size {
        if w > fw || h > fh {
            bail!("--size {w}x{h} is larger than the {fw}x{fh} event camera");
        }
        return Ok((
            Region::centred(w, h, fw, fh),
            format!("a centred {w}x{h} crop of the {fw}x{fh} frame (--size)"),
        ));
    }
    match backend {
        Backend::Gpu(g) if backend.is_software_gpu() => {
            let (w, h) = SOFTWARE_CROP;
            let r = Region::centred(w, h, fw, fh);
            Ok((
                r,
                format!(
                    "a centred {}x{} crop of the {fw}x{fh} frame, because {} is a software (CPU) Vulkan device, on which the whole frame takes several minutes (--full runs it anyway; --backend cpu is faster on a CPU)",
                    r.width, r.height, g.info.name
                ),
            ))
        }
        Backend::Gpu(g) => Ok((
            Region::centred(fw, fh, fw, fh),
            format!(
                "the whole {fw}x{fh} frame: {} is a hardware GPU",
                g.info.name
            ),
        )),
        Backend::Cpu => Ok((
            Region::centred(fw, fh, fw, fh),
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
struct Sample {
    layout: SequenceLayout,
    timestamp_us: i64,
    file_index: u32,
    /// The frame to warp, or the warp cache when the rectified frame is missing.
    frame: PathBuf,
    frame_warped: bool,
    gt: Option<PathBuf>,
}

fn find_sample(a: &DemoArgs) -> Result<Sample> {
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
    Ok(Sample {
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

/// Run `bicmp demo`.
pub fn run(a: &DemoArgs) -> Result<()> {
    let t_all = Instant::now();
    // Everything is checked before anything is computed or written.
    if a.out.exists() && !a.out.is_dir() {
        bail!(
            "{}: exists and is not a folder (--out takes the folder to write into)",
            a.out.display()
        );
    }
    let color_range = match &a.color_range {
        Some(text) => x::parse_color_range(text)?,
        None => Some(x::OFFICIAL_COLOR_RANGE),
    };
    let sample = find_sample(a)?;
    let lay = &sample.layout;
    let calib = crate::io::calib::load_cam_to_cam(&lay.calibration)?;
    let k0 = calib.cam_rect0();
    let (fw, fh) = (k0.width as usize, k0.height as usize);
    let gt_full = match &sample.gt {
        Some(p) => {
            let (g, w, h) = x::read_disparity_png16(p)?;
            if (w, h) != (fw, fh) {
                bail!(
                    "{}: the ground truth is {w}x{h} but the event camera (camRect0 in {}) is {fw}x{fh}",
                    p.display(),
                    lay.calibration.display()
                );
            }
            Some(g)
        }
        None => None,
    };

    let t_setup = Instant::now();
    let seeded = a.weights.is_none();
    let weights = match &a.weights {
        Some(p) => pipeline::load_weights(p)?,
        None => Weights::seeded(),
    };
    let backend = Backend::from_name(&a.backend)?;
    let setup = t_setup.elapsed();
    let (region, why) = choose_region(&backend, a.full, a.size, fw, fh)?;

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
    println!("backend: {}", backend.describe());
    println!(
        "network size: {}x{} at ({}, {}), {why}",
        region.width, region.height, region.x0, region.y0
    );

    // 1. The frame, warped into the event camera on the whole sensor.
    let t = Instant::now();
    let f = load_frame(&sample.frame)?;
    let (src_w, src_h) = (f.width(), f.height());
    let (image, warped) = if sample.frame_warped {
        if (f.width(), f.height()) != (fw, fh) {
            bail!(
                "{}: the warp cache frame is {}x{} but the event camera is {fw}x{fh}",
                sample.frame.display(),
                f.width(),
                f.height()
            );
        }
        (crate::io::frames::frame_tensor_bgr(&f), f)
    } else {
        let k1 = calib.cam_rect[1];
        if (f.width(), f.height()) != (k1.width as usize, k1.height as usize) {
            bail!(
                "{}: the frame is {}x{} but the frame camera (camRect1 in {}) is {}x{}",
                sample.frame.display(),
                f.width(),
                f.height(),
                lay.calibration.display(),
                k1.width,
                k1.height
            );
        }
        let hl = calib.h_left()?;
        crate::io::warp_gpu::warp_on(&backend, &f, &hl, fw, fh)
            .map_err(|e| e.context(sample.frame.display()))?
    };
    let frame_time = t.elapsed();
    let how = if sample.frame_warped {
        "taken from the warp cache images/warp_left (no images/left/rectified frame)"
    } else {
        "warped into the left event camera with the calibration"
    };
    println!(
        "frame: {} ({}x{}), {how}: {:.2} s",
        sample.frame.display(),
        src_w,
        src_h,
        secs(frame_time)
    );

    // 2. Both event representations on the whole sensor.
    let (event_stack, event_voxel, report) = pipeline::prepare_events(
        &backend,
        &lay.events_h5,
        Some(&lay.rectify_map_h5),
        sample.timestamp_us,
        fh,
        fw,
    )?;
    println!(
        "events: {} ({} events in the voxel grid, {} in the stack after rectification): read {:.2} s, representations {:.2} s",
        lay.events_h5.display(),
        report.voxel_kept,
        report.stack_kept,
        secs(report.read_time),
        secs(report.represent_time)
    );
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }

    // 3. The network on the region.
    let inputs = region.inputs(Inputs {
        image,
        event_stack,
        event_voxel,
    });
    let mut session = Session::new(backend, weights, ModelOptions::default());
    let t = Instant::now();
    let out = session.run(&inputs).context("network")?;
    let network_time = t.elapsed();
    let (_, build_time) = session.builds();
    for n in &session.notices {
        eprintln!("{n}");
    }
    println!(
        "network: {:.2} s (of which build and compile {:.2} s)",
        secs(network_time),
        secs(build_time)
    );
    let (w, h) = (region.width, region.height);
    let d = out.disparity.data;
    if d.len() != w * h {
        bail!("internal: the network gave {} values for {w}x{h}", d.len());
    }

    // 4. Metrics against the ground truth, on the PNG values as `bicmp eval` reads them.
    let gt = gt_full.as_ref().map(|g| region.crop_map(g));
    let metrics = match (&gt, &sample.gt) {
        (Some(g), Some(p)) => {
            let pred: Vec<f32> = d
                .iter()
                .map(|&v| x::disparity_to_png16_value(v) as f32 / 256.0)
                .collect();
            let sums = image_error_sums(&pred, g, &format!("disparity.png vs {}", p.display()))?;
            sums.metrics().map(|m| (m, sums.n_valid))
        }
        _ => None,
    };

    // 5. The outputs.
    let t = Instant::now();
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create the output folder", a.out.display()))?;
    let path = |name: &str| a.out.join(name);
    let mut written: Vec<(PathBuf, String)> = Vec::new();
    x::write_disparity_exr(&path(FILES[0]), &d, w, h)?;
    written.push((path(FILES[0]), "float32 disparity, px".into()));
    x::write_disparity_png16(&path(FILES[1]), &d, w, h)?;
    written.push((
        path(FILES[1]),
        "DSEC 16-bit disparity: value / 256 px, 0 = invalid".into(),
    ));
    let (lo, hi) = x::write_colormap_png(&path(FILES[2]), &d, w, h, color_range)?;
    let range_how = if color_range.is_some() {
        ""
    } else {
        "automatic range "
    };
    written.push((
        path(FILES[2]),
        format!("magma colour map, {range_how}{lo:.2}..{hi:.2} px"),
    ));
    // Depth on the whole sensor's pixel grid (Q is defined there), then the region.
    let depth_full = x::disparity_to_depth(&region.embed(&d, f32::NAN), fw, fh, &calib.q_03())?;
    x::write_disparity_exr(&path(FILES[3]), &region.crop_map(&depth_full), w, h)?;
    written.push((
        path(FILES[3]),
        "float32 metric depth, m, from disparity_to_depth.cams_03; NaN where d <= 0".into(),
    ));
    save_png(&path(FILES[4]), &region.crop_frame(&warped))?;
    written.push((
        path(FILES[4]),
        "the left frame in the event camera, as the network saw it".into(),
    ));
    match &gt {
        Some(g) => {
            x::write_colormap_png(&path(FILES[5]), g, w, h, Some((lo, hi)))?;
            written.push((
                path(FILES[5]),
                format!("ground truth, same colours ({lo:.2}..{hi:.2} px), black = no GT"),
            ));
        }
        None => {
            // A stale one from an earlier run would be taken for this sample's.
            let _ = std::fs::remove_file(path(FILES[5]));
        }
    }
    let export_time = t.elapsed();

    let ms = |m: &MetricSet, n: u64| {
        serde_json::json!({
            "n_valid": n, "mae": m.mae, "1pe": m.pe1, "2pe": m.pe2, "3pe": m.pe3, "rmse": m.rmse,
        })
    };
    let device_type = match &session.backend {
        Backend::Cpu => "cpu backend".to_string(),
        Backend::Gpu(g) => format!("{:?}", g.info.device_type),
    };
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
        "backend": a.backend,
        "device": session.backend.describe(),
        "device_type": device_type,
        "region": {
            "x0": region.x0, "y0": region.y0, "width": w, "height": h,
            "full_width": fw, "full_height": fh, "why": why,
        },
        "events": {"voxel_events": report.voxel_kept, "stack_events": report.stack_kept},
        "color_range_px": [lo, hi],
        "times_s": {
            "setup_weights_and_device": secs(setup),
            "frame_load_and_warp": secs(frame_time),
            "events_read": secs(report.read_time),
            "events_represent": secs(report.represent_time),
            "network": secs(network_time),
            "network_build": secs(build_time),
            "export": secs(export_time),
            "total": secs(total),
        },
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
            path(FILES[6]).display()
        )
    })?;
    crate::io::atomic_write(&path(FILES[6]), format!("{text}\n").as_bytes())?;
    written.push((path(FILES[6]), "device, size, times, metrics".into()));

    match &metrics {
        Some((m, n)) => println!(
            "metrics vs {} over the {w}x{h} region ({n} pixels with GT): MAE {:.3} px, 1PE {:.2} %, 2PE {:.2} %, 3PE {:.2} %, RMSE {:.3} px",
            sample.gt.as_ref().map(|p| p.display().to_string()).unwrap_or_default(),
            m.mae, m.pe1, m.pe2, m.pe3, m.rmse
        ),
        None if gt.is_some() => println!("metrics: the ground truth has no valid pixel in the region"),
        None => println!("metrics: no ground truth for this sample"),
    }
    for (p, what) in &written {
        println!("wrote {} ({what})", p.display());
    }
    let abs = match std::fs::canonicalize(&a.out) {
        Ok(p) if a.out.is_relative() => format!(" ({})", p.display()),
        _ => String::new(),
    };
    println!(
        "done in {:.1} s on {}: outputs in {}{abs}",
        secs(t_all.elapsed()),
        session.backend.describe(),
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
    fn regions_are_centred_and_consistent() {
        let r = Region::centred(256, 192, 640, 480);
        assert_eq!((r.x0, r.y0, r.width, r.height), (192, 144, 256, 192));
        assert!(!r.is_full());
        assert!(Region::centred(640, 480, 640, 480).is_full());
        // Tensors, maps and frames are cut the same way.
        let (fw, fh) = (7usize, 5usize);
        let r = Region::centred(3, 2, fw, fh);
        assert_eq!((r.x0, r.y0), (2, 1));
        let map: Vec<f32> = (0..fw * fh).map(|v| v as f32).collect();
        let c = r.crop_map(&map);
        assert_eq!(c, vec![9.0, 10.0, 11.0, 16.0, 17.0, 18.0]);
        let e = r.embed(&c, -1.0);
        for (i, v) in e.iter().enumerate() {
            let (x, y) = (i % fw, i / fw);
            let inside = (2..5).contains(&x) && (1..3).contains(&y);
            assert_eq!(*v, if inside { map[i] } else { -1.0 });
        }
        let t = Tensor {
            shape: vec![1, 2, fh, fw],
            data: (0..2 * fw * fh).map(|v| v as f32).collect(),
        };
        let ct = r.crop(&t, 2, 1);
        assert_eq!(ct.shape, vec![1, 2, 2, 3]);
        assert_eq!(&ct.data[..6], &c[..]);
        assert_eq!(ct.data[6], (35 + 9) as f32);
        let s = Tensor {
            shape: vec![1, 1, fh, fw, 1, 10],
            data: (0..fw * fh * 10).map(|v| v as f32).collect(),
        };
        let cs = r.crop(&s, 2, 10);
        assert_eq!(cs.shape, vec![1, 1, 2, 3, 1, 10]);
        assert_eq!(cs.data[0], 90.0);
        assert_eq!(cs.data[59], 189.0);
        let f = Frame::Rgb8(Image {
            width: fw,
            height: fh,
            data: (0..fw * fh * 3).map(|v| v as u8).collect(),
        });
        let Frame::Rgb8(cf) = r.crop_frame(&f) else {
            panic!()
        };
        assert_eq!((cf.width, cf.height), (3, 2));
        assert_eq!(cf.data[0], 27);
        assert_eq!(cf.data[17], 56);
    }

    #[test]
    fn size_option() {
        assert_eq!(parse_size("256x192"), Ok((256, 192)));
        assert!(parse_size("16x64").is_err());
        assert!(parse_size("256").is_err());
    }

    #[test]
    fn region_choice() {
        let (r, why) = choose_region(&Backend::Cpu, false, None, 640, 480).unwrap();
        assert!(r.is_full());
        assert!(why.contains("cpu backend"), "{why}");
        let (r, _) = choose_region(&Backend::Cpu, true, None, 640, 480).unwrap();
        assert!(r.is_full());
        let r = Region::centred(SOFTWARE_CROP.0, SOFTWARE_CROP.1, 640, 480);
        assert_eq!((r.x0, r.y0, r.width, r.height), (160, 120, 320, 240));
        let (r, _) = choose_region(&Backend::Cpu, false, Some((96, 64)), 640, 480).unwrap();
        assert_eq!((r.x0, r.y0, r.width, r.height), (272, 208, 96, 64));
        assert!(choose_region(&Backend::Cpu, false, Some((656, 64)), 640, 480).is_err());
    }
}
