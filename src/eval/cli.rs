//! `bicmp eval`: metrics of a folder of predicted disparity PNGs against DSEC ground truth.

use super::sequence::{evaluate, plan};
use crate::error::{Context, Result};
use crate::io::atomic_write;
use std::path::PathBuf;

/// Compare predicted disparity maps with ground truth (16-bit PNGs, disparity = value/256).
///
/// Metrics on the pixels with ground truth > 0: MAE, 1PE/2PE/3PE (% of pixels with error > n
/// px) and RMSE, as a mean over images (the official protocol) and over all valid pixels.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Predictions: a folder of 16-bit PNGs, or a folder of <seq>/ folders of them.
    #[arg(long, value_name = "DIR")]
    pub pred: PathBuf,
    /// Ground truth: a folder of 16-bit PNGs, or a DSEC sequence (<seq>/disparity/event), a
    /// test/ folder of sequences, or a DSEC root holding them.
    #[arg(long, value_name = "DIR")]
    pub gt: PathBuf,
    /// Also write the metrics, per sequence and per image, as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// Run `bicmp eval`: the table goes to stdout, notes about skipped maps to stderr.
pub fn run(args: &EvalArgs) -> Result<()> {
    let plan = plan(&args.pred, &args.gt)?;
    let report = evaluate(&plan)?;
    for (pair, why) in &report.skipped {
        eprintln!("note: skipped {}: {why}", pair.gt.display());
    }
    print!("{}", report.table());
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report.to_json())
            .with_context(|| format!("{}: cannot serialise the report", path.display()))?;
        atomic_write(path, format!("{text}\n").as_bytes())?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
