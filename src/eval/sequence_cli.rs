//! `bicmp sequence`: disparity for every sample of one or many DSEC sequences, written in the
//! DSEC benchmark's submission format, so that the paper's Table 1 is one command away:
//!
//! ```text
//! bicmp sequence --weights W --seq DSEC/test --out OUT     # OUT/<seq>/<file_index:06>.png
//! bicmp eval --pred OUT --gt DSEC                          # needs the GT (train/val or own split)
//! ```
//!
//! **What it computes.** `--seq` is a sequence folder, a `test/` folder of them or a dataset
//! root holding `test/` ([`dsec::discover_sequences`]). The samples of a sequence are the rows of
//! `<seq>/<seq>.csv`, else `disparity/timestamps.txt` ([`SequenceLayout::timestamps`]); `--every
//! N` keeps rows 0, N, 2N, ... (the official `sampling_ratio`). For each sample: the left frame
//! matched by exact timestamp, taken from the official warp cache `images/warp_left/<k>.png`
//! when it exists, else `images/left/rectified/<k>.png` warped into the left event camera with
//! the calibration ([`pipeline::prepare_frame`]); the two event representations of the right
//! event camera, rectified ([`pipeline::prepare_events`]); the network. Weights are loaded and
//! the network compiled once per run ([`Session`]), not per frame.
//!
//! **Output** (the DSEC submission format; DSEC issue 80 is a user who got it wrong):
//! `OUT/<seq>/<file_index:06>.png`, 16-bit single-channel PNG, 640x480 (the event camera's
//! camRect0 size), value = `floor(max(d, 0) * 256)` of the **disparity** in pixels (not depth,
//! not normalised, negative values clamped to 0 rather than wrapped by a uint16 cast), one file
//! per csv row named after the row's `file_index`. `--exr` adds `<file_index:06>.exr` (float32,
//! unclamped). Every file is written atomically; a rerun skips samples whose outputs exist
//! (`--overwrite` recomputes), so an interrupted run resumes where it stopped.
//!
//! **Checked before anything is computed**, for every sequence: the timestamp file parses, every
//! timestamp has a frame with exactly that time and its PNG exists, the events, rectify map and
//! calibration exist and load, every timestamp lies inside the event recording, and no two rows
//! write the same file. Each failure is one line naming the file (and the csv line).
//!
//! **Timestamps before the first event** (the official loaders' behaviour, decided here):
//! the official *test* loader uses every csv row as it is; its event cache only holds timestamps
//! from the time of the 5,000,000-th event on, so a csv row before that would crash it — DSEC's
//! test csvs have none. We compute every csv row too, and a row at or before the first event is
//! an error naming the line (its representations would be empty; there is no meaningful
//! disparity to submit). The official *train/validation* loader drops the GT timestamps before
//! the 5,000,000-th event's time (`EventSlicer.min_time`); without a csv we drop only the ones at
//! or before the first event (DSEC's first GT map of every sequence) and say so; the others have
//! events and get a prediction.

use super::dsec::{self, SequenceLayout, TimestampRow, TimestampSource};
use crate::error::Result;
use crate::graph::Backend;
use crate::io::calib::Calibration;
use crate::model::{Inputs, ModelOptions};
use crate::pipeline::{self, Session};
use crate::{bail, err, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Disparity for every sample of DSEC sequences, in the DSEC submission format.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Output: OUT/<seq>/<file_index:06>.png, 16-bit PNG, 640x480, value = \
floor(max(disparity, 0) * 256): the DSEC benchmark's submission format (zip the <seq> folders). \
A rerun skips outputs that exist. Timestamps come from <seq>/<seq>.csv, else \
disparity/timestamps.txt. Evaluate against ground truth with: bicmp eval --pred OUT --gt ROOT \
(it needs every sample, so not after --every N > 1)."
)]
pub struct SequenceArgs {
    /// Weights (safetensors; `bicmp weights convert` makes one from the official final.pth).
    #[arg(long)]
    pub weights: PathBuf,
    /// A DSEC sequence folder, a test/ folder of sequences, or a dataset root holding test/.
    #[arg(long, value_name = "DIR")]
    pub seq: PathBuf,
    /// Output root: predictions go to OUT/<seq>/<file_index:06>.png.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// gpu: a real GPU if present, else lavapipe (BICMP_ADAPTER=<name> picks an adapter);
    /// cpu: the plain reference implementation.
    #[arg(long, default_value = "gpu", value_parser = ["gpu", "cpu"])]
    pub backend: String,
    /// Also write OUT/<seq>/<file_index:06>.exr (float32 disparity, not clamped).
    #[arg(long)]
    pub exr: bool,
    /// Process every N-th row of each sequence's timestamp list (rows 0, N, 2N, ...).
    #[arg(long, default_value_t = 1, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub every: u64,
    /// Warp every frame from images/left/rectified even where images/warp_left has it.
    #[arg(long)]
    pub no_warp_cache: bool,
    /// Recompute outputs that exist already (default: skip them).
    #[arg(long)]
    pub overwrite: bool,
    /// List what would be computed and skipped, check the inputs, compute nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Test/debug only: run the network on the top-left WxH of every input and write zeros
    /// (invalid) elsewhere. The outputs are NOT a valid prediction.
    #[arg(long, value_name = "WxH", hide = true, value_parser = parse_crop)]
    pub debug_crop: Option<(usize, usize)>,
}

fn parse_crop(s: &str) -> std::result::Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("'{s}': expected WxH, e.g. 96x64"))?;
    let w: usize = w.parse().map_err(|_| format!("'{s}': bad width"))?;
    let h: usize = h.parse().map_err(|_| format!("'{s}': bad height"))?;
    if w < 32 || h < 32 {
        return Err(format!("'{s}': the network needs at least 32x32"));
    }
    Ok((w, h))
}

/// Where a sample's left frame comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSource {
    /// `images/warp_left/<k>.png`, already in the event camera's view.
    WarpCache,
    /// `images/left/rectified/<k>.png`, warped here with the calibration.
    Warped,
}

/// One prediction to make.
#[derive(Debug, Clone)]
pub struct Job {
    pub timestamp_us: i64,
    pub file_index: u32,
    /// Line of the row in the timestamp file.
    pub line: usize,
    pub frame: PathBuf,
    pub frame_source: FrameSource,
    pub png: PathBuf,
    pub exr: Option<PathBuf>,
}

/// What will be done for one sequence.
#[derive(Debug, Clone)]
pub struct SequencePlan {
    pub layout: SequenceLayout,
    pub calib: Calibration,
    pub source: TimestampSource,
    /// Rows in the timestamp file.
    pub rows: usize,
    /// File indices of rows left out because no event precedes them (no csv only).
    pub dropped_before_events: Vec<u32>,
    /// Rows kept by `--every`.
    pub selected: usize,
    /// Selected samples whose outputs exist (skipped).
    pub existing: Vec<Job>,
    /// Selected samples to compute.
    pub jobs: Vec<Job>,
    pub out_dir: PathBuf,
}

impl SequencePlan {
    fn count(&self, src: FrameSource) -> usize {
        self.jobs.iter().filter(|j| j.frame_source == src).count()
    }

    /// One line: rows, selection, existing, frame sources.
    pub fn describe(&self) -> String {
        let src = match &self.source {
            TimestampSource::Csv(_) => format!("{}.csv", self.layout.name),
            TimestampSource::DisparityTimestamps(_) => "disparity/timestamps.txt".to_string(),
        };
        let mut s = format!("{}: {} rows in {src}", self.layout.name, self.rows);
        if !self.dropped_before_events.is_empty() {
            s += &format!(
                ", {} before the first event left out",
                self.dropped_before_events.len()
            );
        }
        if self.selected != self.rows - self.dropped_before_events.len() {
            s += &format!(", {} selected", self.selected);
        }
        s += &format!(
            "; {} to compute, {} exist",
            self.jobs.len(),
            self.existing.len()
        );
        let (c, w) = (
            self.count(FrameSource::WarpCache),
            self.count(FrameSource::Warped),
        );
        if !self.jobs.is_empty() {
            let mut parts = Vec::new();
            if c > 0 {
                parts.push(format!("{c} from the warp cache images/warp_left"));
            }
            if w > 0 {
                parts.push(format!(
                    "{w} warped from images/left/rectified with the calibration"
                ));
            }
            s += &format!("; frames: {}", parts.join(", "));
        }
        s
    }
}

/// Options of [`plan`].
#[derive(Debug, Clone, Default)]
pub struct PlanOptions {
    pub every: usize,
    pub exr: bool,
    pub no_warp_cache: bool,
    pub overwrite: bool,
}

/// Find the sequences under `root`, check their inputs and list the predictions to make into
/// `out` (see the module docs for what is checked).
pub fn plan(root: &Path, out: &Path, o: &PlanOptions) -> Result<Vec<SequencePlan>> {
    let seqs = dsec::discover_sequences(root)?;
    let mut plans = Vec::with_capacity(seqs.len());
    for s in &seqs {
        plans.push(plan_sequence(&SequenceLayout::from_dir(s)?, out, o)?);
    }
    Ok(plans)
}

fn plan_sequence(layout: &SequenceLayout, out: &Path, o: &PlanOptions) -> Result<SequencePlan> {
    layout.check_event_inputs()?;
    let (rows, source) = layout.timestamps()?;
    let calib = crate::io::calib::load_cam_to_cam(&layout.calibration)?;
    crate::events::dsec::load_rectify_map(&layout.rectify_map_h5)?;
    let reader = crate::events::open(&layout.events_h5)?;
    let info = reader.info().clone();
    drop(reader);
    let src_path = source.path().to_path_buf();
    let is_csv = matches!(source, TimestampSource::Csv(_));
    // Rows without events before them (see the module docs), then --every (the official order:
    // filter, then sampling_ratio).
    let mut kept: Vec<TimestampRow> = Vec::with_capacity(rows.len());
    let mut dropped = Vec::new();
    for row in &rows {
        let t = row.timestamp_us;
        if let (Some(a0), Some(a1)) = (info.t_first, info.t_last) {
            if t <= a0 {
                if is_csv {
                    bail!(
                        "{}:{}: timestamp {t} µs is at or before the first event of {} ({a0} µs): no events to predict from",
                        src_path.display(),
                        row.line,
                        layout.events_h5.display()
                    );
                }
                dropped.push(row.file_index);
                continue;
            }
            // The same bound as pipeline::prepare_events: at most 1 s after the last event.
            if t > a1.saturating_add(1_000_000) {
                bail!(
                    "{}:{}: timestamp {t} µs is more than 1 s after the last event of {} ({a1} µs)",
                    src_path.display(),
                    row.line,
                    layout.events_h5.display()
                );
            }
        }
        kept.push(*row);
    }
    let step = o.every.max(1);
    let selected: Vec<TimestampRow> = kept.iter().step_by(step).copied().collect();
    // Frames are matched (and must exist) for the selected rows only.
    let samples = layout.samples_for(&selected, &source)?;
    let out_dir = out.join(&layout.name);
    let mut seen: HashMap<u32, usize> = HashMap::new();
    let mut existing = Vec::new();
    let mut jobs = Vec::new();
    for (row, sample) in selected.iter().zip(&samples) {
        if let Some(prev) = seen.insert(row.file_index, row.line) {
            bail!(
                "{}:{}: file index {} is also on line {prev}: both would write {}",
                src_path.display(),
                row.line,
                row.file_index,
                out_dir.join(sample.output_name()).display()
            );
        }
        let cache = if o.no_warp_cache {
            None
        } else {
            sample.warp_cache_png.clone()
        };
        let (frame, frame_source) = match (cache, &sample.frame_png) {
            (Some(c), _) => (c, FrameSource::WarpCache),
            (None, Some(f)) => (f.clone(), FrameSource::Warped),
            (None, None) => bail!(
                "{}:{}: no frame for timestamp {}: {} does not exist (--no-warp-cache ignores {})",
                src_path.display(),
                row.line,
                row.timestamp_us,
                layout
                    .frames_dir
                    .join(format!("{:06}.png", sample.frame_index))
                    .display(),
                layout.warp_cache_dir.display()
            ),
        };
        let png = out_dir.join(sample.output_name());
        let exr = o
            .exr
            .then(|| out_dir.join(format!("{:06}.exr", row.file_index)));
        let done = png.is_file() && exr.as_ref().is_none_or(|e| e.is_file());
        let job = Job {
            timestamp_us: row.timestamp_us,
            file_index: row.file_index,
            line: row.line,
            frame,
            frame_source,
            png,
            exr,
        };
        if done && !o.overwrite {
            existing.push(job);
        } else {
            jobs.push(job);
        }
    }
    Ok(SequencePlan {
        layout: layout.clone(),
        calib,
        source,
        rows: rows.len(),
        dropped_before_events: dropped,
        selected: selected.len(),
        existing,
        jobs,
        out_dir,
    })
}

/// Representation warnings collected over a run, grouped by message shape (numbers ignored)
/// so that one kind of warning is printed once with a count, not once per frame.
#[derive(Debug, Default)]
pub struct WarningLog {
    groups: BTreeMap<String, (String, Vec<String>)>,
}

fn shape_of(msg: &str) -> String {
    let mut out = String::with_capacity(msg.len());
    let mut in_num = false;
    for c in msg.chars() {
        if c.is_ascii_digit() {
            if !in_num {
                out.push('#');
            }
            in_num = true;
        } else {
            out.push(c);
            in_num = false;
        }
    }
    out
}

impl WarningLog {
    /// Record `msg` for the sample `what` (e.g. `seq/000002.png`).
    pub fn add(&mut self, what: &str, msg: &str) {
        let g = self
            .groups
            .entry(shape_of(msg))
            .or_insert_with(|| (msg.to_string(), Vec::new()));
        g.1.push(what.to_string());
    }

    pub fn is_empty(&self) -> bool {
        self.groups.is_empty()
    }

    /// One line per kind: the first message, where, and how many more frames had it.
    pub fn lines(&self) -> Vec<String> {
        self.groups
            .values()
            .map(|(first, at)| {
                let more = match at.len() {
                    1 => String::new(),
                    n => {
                        let list: Vec<&str> =
                            at.iter().skip(1).take(5).map(|s| s.as_str()).collect();
                        let etc = if n > 6 { ", ..." } else { "" };
                        format!(" (and {} more frames: {}{etc})", n - 1, list.join(", "))
                    }
                };
                format!("warning: {}: {first}{more}", at[0])
            })
            .collect()
    }
}

/// Top-left `h x w` of the last two axes (H, W at axes `r-2, r-1`).
fn crop_last2(t: &Tensor, h: usize, w: usize) -> Tensor {
    let r = t.shape.len();
    let (th, tw) = (t.shape[r - 2], t.shape[r - 1]);
    let planes = t.data.len() / (th * tw);
    let mut data = Vec::with_capacity(planes * h * w);
    for p in 0..planes {
        for y in 0..h {
            let o = (p * th + y) * tw;
            data.extend_from_slice(&t.data[o..o + w]);
        }
    }
    let mut shape = t.shape.clone();
    shape[r - 2] = h;
    shape[r - 1] = w;
    Tensor { shape, data }
}

/// The network inputs cropped to the top-left `h x w` (`--debug-crop`).
fn crop_inputs(inp: Inputs, h: usize, w: usize) -> Inputs {
    // The stack is [1,1,H,W,1,10]: H, W at axes 2, 3 with 10 values per pixel.
    let s = &inp.event_stack;
    let (sh, sw) = (s.shape[2], s.shape[3]);
    let mut stack = Vec::with_capacity(h * w * 10);
    for y in 0..h.min(sh) {
        stack.extend_from_slice(&s.data[y * sw * 10..(y * sw + w) * 10]);
    }
    Inputs {
        image: crop_last2(&inp.image, h, w),
        event_stack: Tensor {
            shape: vec![1, 1, h, w, 1, 10],
            data: stack,
        },
        event_voxel: crop_last2(&inp.event_voxel, h, w),
    }
}

/// `d` (`h x w`) placed at the top-left of a zero `full_h x full_w` map.
fn uncrop(d: &[f32], h: usize, w: usize, full_h: usize, full_w: usize) -> Vec<f32> {
    let mut out = vec![0f32; full_h * full_w];
    for y in 0..h {
        out[y * full_w..y * full_w + w].copy_from_slice(&d[y * w..(y + 1) * w]);
    }
    out
}

/// Accumulated per-stage times of the computed frames.
#[derive(Debug, Default, Clone)]
struct Totals {
    frames: usize,
    frame: Duration,
    events_read: Duration,
    events_represent: Duration,
    network: Duration,
    first_network: Duration,
    write: Duration,
    wall: Duration,
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

/// Run `bicmp sequence`.
pub fn run(a: &SequenceArgs) -> Result<()> {
    if !a.weights.exists() {
        // The same helpful message as every other command (where to get the checkpoint).
        pipeline::load_weights(&a.weights)?;
    }
    let every = usize::try_from(a.every).map_err(|_| err!("--every {}: too large", a.every))?;
    let opts = PlanOptions {
        every,
        exr: a.exr,
        no_warp_cache: a.no_warp_cache,
        overwrite: a.overwrite,
    };
    let plans = plan(&a.seq, &a.out, &opts)?;
    for p in &plans {
        println!("{}", p.describe());
        if !p.dropped_before_events.is_empty() {
            let idx: Vec<String> = p
                .dropped_before_events
                .iter()
                .map(|i| format!("{i:06}"))
                .collect();
            eprintln!(
                "note: {}: no event precedes the timestamps of {} in {}: left out, as the official loader does",
                p.layout.name,
                idx.join(", "),
                p.source.path().display()
            );
        }
        let k0 = p.calib.cam_rect0();
        if (k0.width, k0.height) != (640, 480) {
            eprintln!(
                "warning: {}: the event camera (camRect0 in {}) is {}x{}, not DSEC's 640x480: the outputs are not in the DSEC submission size",
                p.layout.name,
                p.layout.calibration.display(),
                k0.width,
                k0.height
            );
        }
    }
    let total: usize = plans.iter().map(|p| p.jobs.len()).sum();
    let existing: usize = plans.iter().map(|p| p.existing.len()).sum();
    if a.dry_run {
        for p in &plans {
            for j in &p.jobs {
                let src = match j.frame_source {
                    FrameSource::WarpCache => "warp cache",
                    FrameSource::Warped => "warped here",
                };
                println!(
                    "would write {} (t = {} µs, frame {} [{src}])",
                    j.png.display(),
                    j.timestamp_us,
                    j.frame.display()
                );
            }
        }
        println!(
            "dry run: {total} frame(s) to compute, {existing} exist already, in {} sequence(s); nothing written",
            plans.len()
        );
        return Ok(());
    }
    if total == 0 {
        println!(
            "nothing to compute: all {existing} output(s) exist in {} (--overwrite recomputes them)",
            a.out.display()
        );
        return Ok(());
    }
    if let Some((cw, ch)) = a.debug_crop {
        eprintln!(
            "note: --debug-crop {cw}x{ch}: the network sees only the top-left {cw}x{ch} of each input; the outputs are zero elsewhere and NOT a valid prediction"
        );
    }

    let t_load = Instant::now();
    let weights = pipeline::load_weights(&a.weights)?;
    let backend = Backend::from_name(&a.backend)?;
    if let Some(n) = backend.software_notice() {
        eprintln!("{n}");
    }
    let load_time = t_load.elapsed();
    let mut session = Session::new(backend, weights, ModelOptions::default());

    let pb = indicatif::ProgressBar::new(total as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} frames {elapsed_precise} eta {eta_precise} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_prefix("sequence");
    let plain = pb.is_hidden();
    let mut warnings = WarningLog::default();
    let mut tot = Totals::default();
    let mut written: BTreeMap<String, usize> = BTreeMap::new();
    let t_run = Instant::now();
    let mut done = 0usize;
    for p in &plans {
        let events = &p.layout.events_h5;
        let map = &p.layout.rectify_map_h5;
        for j in &p.jobs {
            let key = format!("{}/{:06}", p.layout.name, j.file_index);
            pb.set_message(key.clone());
            let t_frame = Instant::now();
            let image = pipeline::prepare_frame(
                &session.backend,
                &j.frame,
                &p.calib,
                j.frame_source == FrameSource::WarpCache,
            )?;
            tot.frame += t_frame.elapsed();
            let (h, w) = (image.shape[2], image.shape[3]);
            let (event_stack, event_voxel, report) =
                pipeline::prepare_events(&session.backend, events, Some(map), j.timestamp_us, h, w)
                    .map_err(|e| e.context(format!("{}:{}", p.source.path().display(), j.line)))?;
            tot.events_read += report.read_time;
            tot.events_represent += report.represent_time;
            for msg in &report.warnings {
                warnings.add(&key, msg);
            }
            let mut inputs = Inputs {
                image,
                event_stack,
                event_voxel,
            };
            let mut crop = None;
            if let Some((cw, ch)) = a.debug_crop {
                let (ch, cw) = (ch.min(h), cw.min(w));
                inputs = crop_inputs(inputs, ch, cw);
                crop = Some((ch, cw));
            }
            let t_net = Instant::now();
            let out = session
                .run(&inputs)
                .map_err(|e| e.context(format!("{key}: network")))?;
            let dt = t_net.elapsed();
            if tot.frames == 0 {
                tot.first_network = dt;
            }
            tot.network += dt;
            let disparity = match crop {
                Some((ch, cw)) => uncrop(&out.disparity.data, ch, cw, h, w),
                None => out.disparity.data,
            };
            let t_write = Instant::now();
            if let Some(exr) = &j.exr {
                crate::io::export::write_disparity_exr(exr, &disparity, w, h)?;
            }
            crate::io::export::write_disparity_png16(&j.png, &disparity, w, h)?;
            tot.write += t_write.elapsed();
            tot.frames += 1;
            done += 1;
            *written.entry(p.layout.name.clone()).or_default() += 1;
            pb.inc(1);
            if plain {
                eprintln!(
                    "[{done}/{total}] wrote {} ({:.1} s)",
                    j.png.display(),
                    secs(t_frame.elapsed())
                );
            }
        }
    }
    tot.wall = t_run.elapsed();
    pb.finish_and_clear();

    for n in &session.notices {
        eprintln!("{n}");
    }
    for l in warnings.lines() {
        eprintln!("{l}");
    }
    print_summary(a, &plans, &written, &tot, &session, load_time);
    Ok(())
}

fn print_summary(
    a: &SequenceArgs,
    plans: &[SequencePlan],
    written: &BTreeMap<String, usize>,
    tot: &Totals,
    session: &Session,
    load_time: Duration,
) {
    let width = plans
        .iter()
        .map(|p| p.layout.name.len())
        .max()
        .unwrap_or(8)
        .max(8);
    println!("{:<width$}  written  skipped", "sequence");
    for p in plans {
        println!(
            "{:<width$}  {:>7}  {:>7}",
            p.layout.name,
            written.get(&p.layout.name).copied().unwrap_or(0),
            p.existing.len()
        );
    }
    let n = tot.frames.max(1) as u32;
    let skipped: usize = plans.iter().map(|p| p.existing.len()).sum();
    println!(
        "wrote {} frame(s) to {}, skipped {skipped} that existed; {:.1} s in all, {:.2} s per frame, on {}",
        tot.frames,
        a.out.display(),
        secs(tot.wall),
        secs(tot.wall / n),
        session.backend.describe()
    );
    let later = if tot.frames > 1 {
        format!(
            ", later frames {:.2} s",
            secs(tot.network.saturating_sub(tot.first_network)) / (tot.frames - 1) as f64
        )
    } else {
        String::new()
    };
    println!(
        "  per frame: frame {:.1} ms, events read {:.1} ms, represent {:.1} ms, network {:.2} s (first frame {:.2} s{later}), write {:.1} ms",
        secs(tot.frame / n) * 1e3,
        secs(tot.events_read / n) * 1e3,
        secs(tot.events_represent / n) * 1e3,
        secs(tot.network / n),
        secs(tot.first_network),
        secs(tot.write / n) * 1e3,
    );
    let (builds, build_time) = session.builds();
    println!(
        "  weights loaded once ({:.2} s); network built and compiled {builds} time(s) ({:.2} s)",
        secs(load_time),
        secs(build_time)
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warnings_are_grouped_by_shape() {
        let mut w = WarningLog::default();
        w.add(
            "s/000002",
            "no events before t = 12 µs: the representations are zero",
        );
        w.add(
            "s/000004",
            "no events before t = 345 µs: the representations are zero",
        );
        w.add("s/000006", "something else");
        let lines = w.lines();
        assert_eq!(lines.len(), 2, "{lines:?}");
        let ev = lines.iter().find(|l| l.contains("no events")).unwrap();
        assert!(ev.contains("s/000002") && ev.contains("t = 12 µs"), "{ev}");
        assert!(ev.contains("and 1 more frames: s/000004"), "{ev}");
    }

    #[test]
    fn crop_and_uncrop() {
        let mut rng = crate::ops::Rng::new(3);
        let inp = Inputs {
            image: rng.tensor(&[1, 3, 6, 7], 1.0),
            event_stack: rng.tensor(&[1, 1, 6, 7, 1, 10], 1.0),
            event_voxel: rng.tensor(&[1, 5, 6, 7], 1.0),
        };
        let keep = Inputs {
            image: inp.image.clone(),
            event_stack: inp.event_stack.clone(),
            event_voxel: inp.event_voxel.clone(),
        };
        let c = crop_inputs(keep, 4, 5);
        assert_eq!(c.image.shape, vec![1, 3, 4, 5]);
        assert_eq!(c.event_stack.shape, vec![1, 1, 4, 5, 1, 10]);
        assert_eq!(c.event_voxel.shape, vec![1, 5, 4, 5]);
        // channel 2, y 3, x 4
        assert_eq!(
            c.image.data[(2 * 4 + 3) * 5 + 4],
            inp.image.data[(2 * 6 + 3) * 7 + 4]
        );
        assert_eq!(
            c.event_stack.data[(3 * 5 + 4) * 10 + 9],
            inp.event_stack.data[(3 * 7 + 4) * 10 + 9]
        );
        assert_eq!(
            c.event_voxel.data[(4 * 4 + 1) * 5 + 2],
            inp.event_voxel.data[(4 * 6 + 1) * 7 + 2]
        );
        let u = uncrop(&[1.0, 2.0, 3.0, 4.0], 2, 2, 3, 3);
        assert_eq!(u, vec![1.0, 2.0, 0.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn crop_option() {
        assert_eq!(parse_crop("96x64"), Ok((96, 64)));
        assert!(parse_crop("16x64").is_err());
        assert!(parse_crop("96").is_err());
    }
}
