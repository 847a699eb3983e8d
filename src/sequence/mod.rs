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
//! the calibration; the two event representations of the right event camera, rectified; the
//! network. Everything runs through one [`Pipeline`] per sequence; the weights are loaded and
//! the network compiled once per run, not per frame or sequence.
//!
//! **Output** (the DSEC submission format; DSEC issue 80 is a user who got it wrong):
//! `OUT/<seq>/<file_index:06>.png`, 16-bit single-channel PNG, 640x480 (the event camera's
//! camRect0 size), value = `floor(max(d, 0) * 256)` of the **disparity** in pixels (not depth,
//! not normalised, negative values clamped to 0 rather than wrapped by a uint16 cast), one file
//! per csv row named after the row's `file_index`. `--exr` adds `<file_index:06>.exr` (float32,
//! unclamped). A sample's files are written together and atomically; a rerun skips samples
//! whose outputs exist (`--overwrite` recomputes), so an interrupted run resumes where it
//! stopped.
//!
//! **Shards.** `--shard I/N` computes part I (0..N-1) of N: the list of every selected sample
//! of every sequence given, in order, cut into N contiguous parts whose sizes differ by at most
//! one ([`Shard::range`]). N runs into one folder write exactly the files of one run without
//! `--shard`. Every run writes `OUT/bicmp-plan.json` (the sample list: sequences, counts,
//! `--every`, a digest of the samples), and a run whose list differs from the file's is refused,
//! so shards started with different `--every` or sequence sets cannot mix.
//!
//! **Checked before anything is computed or written** (also by `--dry-run`), for every
//! sequence: the timestamp file parses, every timestamp has a frame with exactly that time and
//! its PNG exists, the events, rectify map and calibration exist and load, every timestamp lies
//! inside the event recording, no two rows write the same file; the weights load; the
//! calibration is invertible where a frame is warped; every frame to compute decodes and has
//! the calibration's size; the output folder can be written and agrees with its plan file.
//! Each failure is one line naming the file (and the csv line).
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

pub mod plan;

pub use plan::{check_jobs, plan, FrameSource, Job, PlanOptions, SequencePlan, Shard, PLAN_FILE};

use crate::err;
use crate::error::Result;
use crate::io::staged::Staging;
use crate::pipeline::{self, Exports, Pipeline, PipelineConfig, Placement, Size, StageTimes};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Disparity for every sample of DSEC sequences, in the DSEC submission format.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Output: OUT/<seq>/<file_index:06>.png, 16-bit PNG, 640x480, value = \
floor(max(disparity, 0) * 256): the DSEC benchmark's submission format (zip the <seq> folders). \
A rerun skips outputs that exist. Timestamps come from <seq>/<seq>.csv, else \
disparity/timestamps.txt. --shard I/N computes part I of N (N runs into one --out give the \
files of one run). Evaluate against ground truth with: bicmp eval --pred OUT --gt ROOT \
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
    #[command(flatten)]
    pub backend: crate::cli::BackendArg,
    /// Also write OUT/<seq>/<file_index:06>.exr (float32 disparity, not clamped).
    #[arg(long)]
    pub exr: bool,
    /// Process every N-th row of each sequence's timestamp list (rows 0, N, 2N, ...).
    #[arg(long, default_value_t = 1, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub every: u64,
    /// Compute part I (0..N-1) of N disjoint, balanced parts of the sample list (all
    /// sequences together), e.g. one part per job of a Slurm array.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Warp every frame from images/left/rectified even where images/warp_left has it.
    #[arg(long)]
    pub no_warp_cache: bool,
    /// Recompute outputs that exist already (default: skip them).
    #[arg(long)]
    pub overwrite: bool,
    /// Check everything a run checks (inputs, weights, frames, outputs), list what would be
    /// computed and skipped, compute and write nothing.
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

/// Accumulated per-stage times of the computed frames.
#[derive(Debug, Default, Clone)]
struct Totals {
    frames: usize,
    stages: StageTimes,
    first_network: Duration,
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
    let shard = a.shard.as_deref().map(Shard::parse).transpose()?;
    let opts = PlanOptions {
        every,
        exr: a.exr,
        no_warp_cache: a.no_warp_cache,
        overwrite: a.overwrite,
        shard,
    };
    let size = match a.debug_crop {
        Some((width, height)) => Size::TopLeft { width, height },
        None => Size::Full,
    };
    let plans = plan(&a.seq, &a.out, &opts)?;
    let identity = plan::plan_identity(&plans, every);
    plan::check_plan_file(&a.out, &identity)?;
    check_jobs(&plans, &a.out, size)?;
    let total: usize = plans.iter().map(|p| p.jobs.len()).sum();
    let existing: usize = plans.iter().map(|p| p.existing.len()).sum();
    // The weights are checked even when nothing will be computed.
    let t_load = Instant::now();
    let weights = pipeline::load_weights(&a.weights)?;
    let load_time = t_load.elapsed();
    if let Some(s) = shard {
        let all: usize = plans.iter().map(|p| p.selected).sum();
        let (lo, hi) = s.range(all);
        println!(
            "shard {s}: samples {lo}..{hi} of the {all} selected in {} sequence(s)",
            plans.len()
        );
    }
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
            "dry run: {total} frame(s) to compute, {existing} exist already, in {} sequence(s); inputs, weights, frames and outputs checked; nothing written",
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
    let backend = a.backend.get()?;
    plan::write_plan_file(&a.out, &identity)?;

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
    let mut notices: Vec<String> = Vec::new();
    let mut tot = Totals::default();
    let mut written: BTreeMap<String, usize> = BTreeMap::new();
    let mut config = PipelineConfig::new(backend, Arc::new(weights));
    config.size = size;
    config.compile = a.backend.compile_options()?;
    let placement = Placement::Sensor { fill: 0.0 };
    let mut pipe: Option<Pipeline> = None;
    let t_run = Instant::now();
    let mut done = 0usize;
    for p in plans.iter().filter(|p| !p.jobs.is_empty()) {
        let source = p.source()?;
        match &mut pipe {
            Some(x) => x.set_source(source)?,
            None => pipe = Some(Pipeline::new(config.clone(), source)?),
        }
        let pl = pipe.as_mut().ok_or_else(|| err!("internal: no pipeline"))?;
        if let Some(n) = pl.region().padding_notice() {
            if !notices.contains(&n) {
                notices.push(n);
            }
        }
        let region = pl.region();
        let samples: Vec<_> = p.jobs.iter().map(|j| j.sample(&p.source)).collect();
        let mut t_frame = Instant::now();
        pl.run_all(samples, |k, pred| {
            let j = &p.jobs[k];
            let key = format!("{}/{:06}", p.layout.name, j.file_index);
            pb.set_message(key.clone());
            for msg in &pred.report.warnings {
                warnings.add(&key, msg);
            }
            let t = Instant::now();
            let ex = Exports {
                png16: Some(j.png.clone()),
                exr: j.exr.clone(),
                placement,
                ..Default::default()
            };
            let mut st = Staging::new();
            ex.stage(&mut st, &pred.disparity, &region, None, None, None)?;
            st.commit()?;
            let mut times = pred.times;
            times.export = t.elapsed();
            if tot.frames == 0 {
                tot.first_network = times.network;
            }
            tot.stages.add(&times);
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
            t_frame = Instant::now();
            Ok(())
        })?;
    }
    tot.wall = t_run.elapsed();
    pb.finish_and_clear();

    for n in &notices {
        eprintln!("{n}");
    }
    for l in warnings.lines() {
        eprintln!("{l}");
    }
    let pl = pipe.ok_or_else(|| err!("internal: no pipeline"))?;
    print_summary(a, &plans, &written, &tot, &pl, load_time);
    Ok(())
}

fn print_summary(
    a: &SequenceArgs,
    plans: &[SequencePlan],
    written: &BTreeMap<String, usize>,
    tot: &Totals,
    pipe: &Pipeline,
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
        pipe.backend().describe()
    );
    let s = &tot.stages;
    let later = if tot.frames > 1 {
        format!(
            ", later frames {:.2} s",
            secs(s.network.saturating_sub(tot.first_network)) / (tot.frames - 1) as f64
        )
    } else {
        String::new()
    };
    let ms = |d: Duration| secs(d / n) * 1e3;
    println!(
        "  per frame: read events {:.1} ms, decode frame {:.1} ms, represent {:.1} ms, warp {:.1} ms, crop/pad {:.1} ms, upload {:.1} ms, network {:.2} s (first frame {:.2} s{later}), readback {:.1} ms, write {:.1} ms",
        ms(s.read_events),
        ms(s.decode_frame),
        ms(s.represent),
        ms(s.warp),
        ms(s.region),
        ms(s.upload),
        secs(s.network / n),
        secs(tot.first_network),
        ms(s.readback),
        ms(s.export),
    );
    println!("  (events, frames and representations of the next sample are prepared while the network runs)");
    let (builds, build_time) = pipe.builds();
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
    fn crop_option() {
        assert_eq!(parse_crop("96x64"), Ok((96, 64)));
        assert!(parse_crop("16x64").is_err());
        assert!(parse_crop("96").is_err());
    }
}
