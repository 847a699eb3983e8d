//! Evaluating a folder of predictions against a folder of ground truth: pairing the files
//! ([`plan`]), computing the metrics ([`evaluate`]), and the report (table and JSON).

use super::dsec::{self, list_pngs, SequenceLayout};
use super::metrics::{image_error_sums, ErrorSums, MetricSet, Summary};
use crate::error::{Context, Result};
use crate::io::export::read_disparity_png16;
use crate::{bail, err};
use rayon::prelude::*;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// One prediction and its ground truth.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EvalPair {
    /// The sequence, or `None` for a flat pair of folders.
    pub sequence: Option<String>,
    /// File name, e.g. `000002.png`.
    pub name: String,
    pub pred: PathBuf,
    pub gt: PathBuf,
}

impl EvalPair {
    /// `<seq>/<name>` or `<name>`: the key used in reports.
    pub fn key(&self) -> String {
        match &self.sequence {
            Some(s) => format!("{s}/{}", self.name),
            None => self.name.clone(),
        }
    }
}

/// The pairs to evaluate, in order (sequences by name, files by name).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EvalPlan {
    pub pred_root: PathBuf,
    pub gt_root: PathBuf,
    /// Sequence names, empty for a flat pair of folders.
    pub sequences: Vec<String>,
    pub pairs: Vec<EvalPair>,
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Names of the PNG files in `dir`.
fn png_names(dir: &Path) -> Result<BTreeSet<String>> {
    Ok(list_pngs(dir)?.iter().map(|p| file_name(p)).collect())
}

/// Pair the ground truth files `gt` (name, path) with the predictions in `pred_dir`. Every GT
/// file needs a prediction of the same name and every prediction a GT file.
fn match_files(
    sequence: Option<&str>,
    gt: Vec<(String, PathBuf)>,
    pred_dir: &Path,
    gt_desc: &str,
) -> Result<Vec<EvalPair>> {
    let preds = png_names(pred_dir)?;
    let wanted: BTreeSet<&str> = gt.iter().map(|(n, _)| n.as_str()).collect();
    let missing: Vec<&(String, PathBuf)> = gt.iter().filter(|(n, _)| !preds.contains(n)).collect();
    if let Some((name, gt_path)) = missing.first() {
        bail!(
            "no prediction for {}: expected {} ({} of {} predictions missing)",
            gt_path.display(),
            pred_dir.join(name).display(),
            missing.len(),
            gt.len()
        );
    }
    if let Some(extra) = preds.iter().find(|p| !wanted.contains(p.as_str())) {
        let n_extra = preds
            .iter()
            .filter(|p| !wanted.contains(p.as_str()))
            .count();
        bail!(
            "{}: no ground truth for this prediction in {gt_desc} ({n_extra} such files)",
            pred_dir.join(extra).display()
        );
    }
    Ok(gt
        .into_iter()
        .map(|(name, gt)| EvalPair {
            sequence: sequence.map(str::to_owned),
            pred: pred_dir.join(&name),
            name,
            gt,
        })
        .collect())
}

/// The GT files a sequence is evaluated on: the csv's file indices when `<seq>/<seq>.csv`
/// exists (the benchmark's list), else every PNG in `disparity/event`.
fn sequence_gt_files(layout: &SequenceLayout) -> Result<(Vec<(String, PathBuf)>, String)> {
    if layout.csv.is_file() {
        let rows = dsec::read_timestamps_csv(&layout.csv)?;
        if rows.is_empty() {
            bail!("{}: no timestamp rows", layout.csv.display());
        }
        let mut out = Vec::with_capacity(rows.len());
        let mut seen = BTreeSet::new();
        for row in rows {
            let name = format!("{:06}.png", row.file_index);
            let path = layout.gt_dir.join(&name);
            if !path.is_file() {
                bail!(
                    "{}:{}: ground truth {} is missing",
                    layout.csv.display(),
                    row.line,
                    path.display()
                );
            }
            if !seen.insert(name.clone()) {
                bail!(
                    "{}:{}: file index {} is listed twice",
                    layout.csv.display(),
                    row.line,
                    row.file_index
                );
            }
            out.push((name, path));
        }
        out.sort();
        let desc = format!(
            "{} (the files listed in {})",
            layout.gt_dir.display(),
            layout.csv.display()
        );
        Ok((out, desc))
    } else {
        let out: Vec<(String, PathBuf)> = list_pngs(&layout.gt_dir)?
            .into_iter()
            .map(|p| (file_name(&p), p))
            .collect();
        if out.is_empty() {
            bail!("{}: no ground-truth PNG files", layout.gt_dir.display());
        }
        Ok((out, layout.gt_dir.display().to_string()))
    }
}

/// Pair predictions with ground truth.
///
/// * `gt_root` holding PNG files directly: a flat pair of folders; `pred_root` must hold PNGs
///   of the same names.
/// * Otherwise `gt_root` is a DSEC sequence, a `test/` folder of sequences, or a root holding
///   them ([`dsec::discover_sequences`]); the GT of sequence `<seq>` is
///   `<seq>/disparity/event/*.png` (restricted to the csv's file indices when `<seq>/<seq>.csv`
///   exists), and its predictions are `pred_root/<seq>/*.png` (or `pred_root/test/<seq>/`, or,
///   for a single sequence, PNGs directly in `pred_root`).
///
/// Sets must match exactly: a missing prediction, a prediction without GT, a missing sequence
/// folder, or a prediction folder with PNGs that is no GT sequence is an error naming the file.
pub fn plan(pred_root: &Path, gt_root: &Path) -> Result<EvalPlan> {
    if !gt_root.is_dir() {
        bail!("{}: ground-truth folder not found", gt_root.display());
    }
    if !pred_root.is_dir() {
        bail!("{}: prediction folder not found", pred_root.display());
    }
    let gt_pngs = list_pngs(gt_root)?;
    if !gt_pngs.is_empty() {
        let gt: Vec<(String, PathBuf)> = gt_pngs.into_iter().map(|p| (file_name(&p), p)).collect();
        let pairs = match_files(None, gt, pred_root, &gt_root.display().to_string())?;
        return Ok(EvalPlan {
            pred_root: pred_root.to_path_buf(),
            gt_root: gt_root.to_path_buf(),
            sequences: Vec::new(),
            pairs,
        });
    }
    let seqs = dsec::discover_sequences(gt_root).map_err(|e| {
        err!("{e}; and it holds no PNG files to compare as a flat folder of ground truth")
    })?;
    let mut layouts = Vec::new();
    for s in &seqs {
        let layout = SequenceLayout::from_dir(s)?;
        if layout.gt_dir.is_dir() {
            layouts.push(layout);
        }
    }
    if layouts.is_empty() {
        bail!(
            "{}: no ground truth: no PNG files here and no <seq>/disparity/event folder in {} \
             sequence folder(s)",
            gt_root.display(),
            seqs.len()
        );
    }
    let single = layouts.len() == 1 && !list_pngs(pred_root)?.is_empty();
    let mut pairs = Vec::new();
    let mut used_parents = BTreeSet::new();
    for layout in &layouts {
        let pred_dir = if single {
            pred_root.to_path_buf()
        } else {
            let candidates = [
                pred_root.join(&layout.name),
                pred_root.join("test").join(&layout.name),
            ];
            let found = candidates.iter().find(|c| c.is_dir()).with_context(|| {
                format!(
                    "{}: no predictions for sequence {} (expected {}/*.png)",
                    pred_root.display(),
                    layout.name,
                    candidates[0].display()
                )
            })?;
            if let Some(parent) = found.parent() {
                used_parents.insert(parent.to_path_buf());
            }
            found.clone()
        };
        let (gt, desc) = sequence_gt_files(layout)?;
        pairs.extend(match_files(Some(&layout.name), gt, &pred_dir, &desc)?);
    }
    // Prediction folders of sequences the ground truth does not have.
    let names: BTreeSet<&str> = layouts.iter().map(|l| l.name.as_str()).collect();
    for parent in &used_parents {
        let entries = std::fs::read_dir(parent)
            .with_context(|| format!("{}: cannot list folder", parent.display()))?;
        for entry in entries {
            let entry =
                entry.with_context(|| format!("{}: cannot list folder", parent.display()))?;
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if path.is_dir() && !names.contains(name.as_str()) && !list_pngs(&path)?.is_empty() {
                if let Some(seq) = seqs.iter().find(|s| s.name == name) {
                    bail!(
                        "{}: sequence {name} has predictions but no ground truth ({} is missing)",
                        seq.path.display(),
                        seq.path.join("disparity").join("event").display()
                    );
                }
                bail!(
                    "{}: prediction folder with no ground-truth sequence of that name under {}",
                    path.display(),
                    gt_root.display()
                );
            }
        }
    }
    Ok(EvalPlan {
        pred_root: pred_root.to_path_buf(),
        gt_root: gt_root.to_path_buf(),
        sequences: layouts.into_iter().map(|l| l.name).collect(),
        pairs,
    })
}

/// The result for one evaluated image.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageResult {
    pub pair: EvalPair,
    pub width: usize,
    pub height: usize,
    pub sums: ErrorSums,
}

impl ImageResult {
    /// The image's metrics; `None` when its GT has no valid pixel.
    pub fn metrics(&self) -> Option<MetricSet> {
        self.sums.metrics()
    }
}

/// Per-sequence summary; `summary` is `None` when none of its GT maps has a valid pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceSummary {
    pub name: String,
    pub summary: Option<Summary>,
}

/// Everything `bicmp eval` reports.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalReport {
    pub pred_root: PathBuf,
    pub gt_root: PathBuf,
    /// Images with at least one valid GT pixel, in plan order.
    pub images: Vec<ImageResult>,
    /// Pairs left out because their GT has no valid pixel, with the reason.
    pub skipped: Vec<(EvalPair, String)>,
    /// Per sequence, in name order; empty for a flat pair of folders.
    pub sequences: Vec<SequenceSummary>,
    /// Over all evaluated images.
    pub all: Summary,
}

/// Read one pair and compute its error sums.
pub fn evaluate_pair(pair: &EvalPair) -> Result<ImageResult> {
    let (pred, pw, ph) = read_disparity_png16(&pair.pred)?;
    let (gt, gw, gh) = read_disparity_png16(&pair.gt)?;
    if (pw, ph) != (gw, gh) {
        bail!(
            "{}: prediction is {pw}x{ph} but its ground truth {} is {gw}x{gh}",
            pair.pred.display(),
            pair.gt.display()
        );
    }
    let what = format!("{} vs {}", pair.pred.display(), pair.gt.display());
    let sums = image_error_sums(&pred, &gt, &what)?;
    Ok(ImageResult {
        pair: pair.clone(),
        width: pw,
        height: ph,
        sums,
    })
}

/// Evaluate every pair of the plan (in parallel; the first failing pair in plan order is the
/// error). GT maps with no valid pixel are skipped and listed; if every map is empty that is an
/// error.
pub fn evaluate(plan: &EvalPlan) -> Result<EvalReport> {
    let results: Vec<Result<ImageResult>> = plan.pairs.par_iter().map(evaluate_pair).collect();
    let mut images = Vec::with_capacity(results.len());
    let mut skipped = Vec::new();
    for r in results {
        let r = r?;
        if r.sums.n_valid == 0 {
            skipped.push((
                r.pair,
                "ground truth has no valid pixel (every value is 0)".to_string(),
            ));
        } else {
            images.push(r);
        }
    }
    let all = Summary::from_images(images.iter().map(|r| &r.sums)).with_context(|| {
        format!(
            "{}: no ground-truth pixel to evaluate: all {} ground-truth maps are empty (0 = invalid)",
            plan.gt_root.display(),
            plan.pairs.len()
        )
    })?;
    let sequences = plan
        .sequences
        .iter()
        .map(|name| SequenceSummary {
            name: name.clone(),
            summary: Summary::from_images(
                images
                    .iter()
                    .filter(|r| r.pair.sequence.as_deref() == Some(name.as_str()))
                    .map(|r| &r.sums),
            ),
        })
        .collect();
    Ok(EvalReport {
        pred_root: plan.pred_root.clone(),
        gt_root: plan.gt_root.clone(),
        images,
        skipped,
        sequences,
        all,
    })
}

/// [`plan`] then [`evaluate`].
pub fn evaluate_dirs(pred_root: &Path, gt_root: &Path) -> Result<EvalReport> {
    evaluate(&plan(pred_root, gt_root)?)
}

fn summary_json(s: &Summary) -> serde_json::Map<String, serde_json::Value> {
    let mut o = serde_json::Map::new();
    o.insert("n_images".into(), s.n_images.into());
    o.insert("n_valid_pixels".into(), s.n_valid_pixels.into());
    o.insert("mean_over_images".into(), s.mean_over_images.to_json());
    o.insert("mean_over_pixels".into(), s.mean_over_pixels.to_json());
    o
}

impl EvalReport {
    /// The JSON report (see the module docs of [`crate::eval`] for the keys).
    pub fn to_json(&self) -> serde_json::Value {
        let mut obj = summary_json(&self.all);
        obj.insert("pred".into(), self.pred_root.display().to_string().into());
        obj.insert("gt".into(), self.gt_root.display().to_string().into());
        let seqs: Vec<serde_json::Value> = self
            .sequences
            .iter()
            .map(|s| match &s.summary {
                Some(sum) => {
                    let mut o = summary_json(sum);
                    o.insert("name".into(), s.name.clone().into());
                    o.into()
                }
                None => serde_json::json!({
                    "name": s.name,
                    "n_images": 0,
                    "n_valid_pixels": 0,
                    "mean_over_images": null,
                    "mean_over_pixels": null,
                }),
            })
            .collect();
        obj.insert("sequences".into(), seqs.into());
        let per_image: Vec<serde_json::Value> = self
            .images
            .iter()
            .filter_map(|r| {
                let m = r.metrics()?;
                let mut v = m.to_json();
                let o = v.as_object_mut()?;
                o.insert("file".into(), r.pair.key().into());
                o.insert("n_valid".into(), r.sums.n_valid.into());
                o.insert("pred".into(), r.pair.pred.display().to_string().into());
                o.insert("gt".into(), r.pair.gt.display().to_string().into());
                Some(v)
            })
            .collect();
        obj.insert("per_image".into(), per_image.into());
        let skipped: Vec<serde_json::Value> = self
            .skipped
            .iter()
            .map(|(p, why)| {
                serde_json::json!({
                    "file": p.key(),
                    "gt": p.gt.display().to_string(),
                    "reason": why,
                })
            })
            .collect();
        obj.insert("skipped".into(), skipped.into());
        obj.into()
    }

    /// The stdout table: one block per averaging mode, a row per sequence and "All".
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let width = self
            .sequences
            .iter()
            .map(|s| s.name.len())
            .max()
            .unwrap_or(0)
            .max("sequence".len());
        let mut out = String::new();
        let header = format!(
            "{:<width$} {:>7} {:>10} {:>8} {:>8} {:>8} {:>8} {:>8}",
            "sequence", "images", "pixels", "MAE", "1PE", "2PE", "3PE", "RMSE"
        );
        let row = |out: &mut String, name: &str, s: &Option<Summary>, by_pixel: bool| match s {
            Some(s) => {
                let m = if by_pixel {
                    s.mean_over_pixels
                } else {
                    s.mean_over_images
                };
                let _ = writeln!(
                    out,
                    "{name:<width$} {:>7} {:>10} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3}",
                    s.n_images, s.n_valid_pixels, m.mae, m.pe1, m.pe2, m.pe3, m.rmse
                );
            }
            None => {
                let _ = writeln!(out, "{name:<width$} {:>7} no valid ground-truth pixel", 0);
            }
        };
        for (title, by_pixel) in [
            ("Mean over images (official average_by='image')", false),
            ("Mean over all valid pixels (average_by='pixel')", true),
        ] {
            if !out.is_empty() {
                out.push('\n');
            }
            let _ = writeln!(out, "{title}");
            let _ = writeln!(out, "{header}");
            for s in &self.sequences {
                row(&mut out, &s.name, &s.summary, by_pixel);
            }
            row(&mut out, "All", &Some(self.all), by_pixel);
        }
        let _ = writeln!(
            out,
            "\nMAE and RMSE in px; nPE = % of valid pixels with |error| > n px; valid = ground truth > 0."
        );
        out
    }
}
