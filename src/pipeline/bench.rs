//! `bicmp bench pipeline`: end-to-end frames per second of [`Pipeline::run_all`] on a DSEC
//! sequence, the time of every stage and the bytes moved between host and device per frame.
//!
//! Every sample of the sequence(s) (`--repeat R`: the list R times) runs through the overlapped
//! pipeline exactly as `bicmp sequence` runs it, exports included (DSEC PNGs into a temporary
//! folder, removed afterwards). `seconds_per_frame` is the wall time of the whole loop divided
//! by the frames (the pipeline build is reported apart), so work that overlaps the network
//! (reading and decoding the next sample; on the CPU backend also its representations and
//! warp; the exports) costs nothing there; `overhead_fraction` = 1 − network / total.

use super::{Pipeline, PipelineConfig, Prediction, Size, StageTimes};
use crate::error::Result;
use crate::graph::Backend;
use crate::io::staged::Staging;
use crate::sequence::{plan, PlanOptions};
use crate::weights::Weights;
use crate::{bail, err};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One benchmark run on one backend.
#[derive(Clone, Debug)]
pub struct PipelineBench {
    pub device: String,
    pub region: super::Region,
    pub frames: usize,
    pub build: Duration,
    pub wall: Duration,
    /// Per frame, in order.
    pub times: Vec<StageTimes>,
    pub to_device: Vec<u64>,
    pub from_device: Vec<u64>,
    pub budget: Vec<u64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn mean_u64(v: &[u64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64
    }
}

impl PipelineBench {
    pub fn seconds_per_frame(&self) -> f64 {
        self.wall.as_secs_f64() / self.frames.max(1) as f64
    }

    pub fn network_seconds_per_frame(&self) -> f64 {
        self.times
            .iter()
            .map(|t| t.network.as_secs_f64())
            .sum::<f64>()
            / self.frames.max(1) as f64
    }

    pub fn overhead_fraction(&self) -> f64 {
        let total = self.seconds_per_frame();
        if total > 0.0 {
            1.0 - self.network_seconds_per_frame() / total
        } else {
            0.0
        }
    }

    pub fn host_device_bytes_per_frame(&self) -> f64 {
        mean_u64(&self.to_device) + mean_u64(&self.from_device)
    }

    /// (stage, median s, mean s) per stage.
    pub fn stage_table(&self) -> Vec<(&'static str, f64, f64)> {
        let names = StageTimes::default().stages().map(|(n, _)| n);
        names
            .iter()
            .enumerate()
            .map(|(k, &name)| {
                let v: Vec<f64> = self
                    .times
                    .iter()
                    .map(|t| t.stages()[k].1.as_secs_f64())
                    .collect();
                let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
                (name, median(v), mean)
            })
            .collect()
    }

    pub fn to_json(&self) -> serde_json::Value {
        let stages: serde_json::Map<String, serde_json::Value> = self
            .stage_table()
            .into_iter()
            .map(|(n, med, mean)| {
                (
                    n.replace(['/', ' '], "_"),
                    serde_json::json!({"median": med, "mean": mean}),
                )
            })
            .collect();
        let r = &self.region;
        serde_json::json!({
            "device": self.device,
            "region": {"x0": r.x0, "y0": r.y0, "width": r.width, "height": r.height,
                       "net_width": r.net_width, "net_height": r.net_height,
                       "full_width": r.full_width, "full_height": r.full_height},
            "frames": self.frames,
            "seconds_per_frame": self.seconds_per_frame(),
            "frames_per_second": 1.0 / self.seconds_per_frame().max(1e-12),
            "network_seconds_per_frame": self.network_seconds_per_frame(),
            "overhead_fraction": self.overhead_fraction(),
            "host_device_bytes_per_frame": self.host_device_bytes_per_frame(),
            "host_to_device_bytes_per_frame": mean_u64(&self.to_device),
            "device_to_host_bytes_per_frame": mean_u64(&self.from_device),
            "traffic_budget_bytes_per_frame": mean_u64(&self.budget),
            "build_seconds": self.build.as_secs_f64(),
            "stage_seconds_per_frame": stages,
        })
    }

    pub fn print(&self) {
        let r = &self.region;
        println!("device: {}", self.device);
        println!(
            "network {}x{} at ({}, {}) of the {}x{} sensor (runs at {}x{}); {} frames; pipeline build {:.2} s",
            r.width, r.height, r.x0, r.y0, r.full_width, r.full_height, r.net_width, r.net_height,
            self.frames,
            self.build.as_secs_f64()
        );
        println!("{:<14} {:>12} {:>12}", "stage", "median ms", "mean ms");
        for (n, med, mean) in self.stage_table() {
            println!("{n:<14} {:>12.1} {:>12.1}", med * 1e3, mean * 1e3);
        }
        println!(
            "per frame: {:.3} s ({:.3} frames/s), network {:.3} s, overhead fraction {:.4}",
            self.seconds_per_frame(),
            1.0 / self.seconds_per_frame().max(1e-12),
            self.network_seconds_per_frame(),
            self.overhead_fraction()
        );
        let mib = |b: f64| b / (1u64 << 20) as f64;
        println!(
            "host<->device per frame: {:.2} MiB ({:.2} up, {:.2} down); raw event window + frame + one disparity map: {:.2} MiB",
            mib(self.host_device_bytes_per_frame()),
            mib(mean_u64(&self.to_device)),
            mib(mean_u64(&self.from_device)),
            mib(mean_u64(&self.budget))
        );
    }
}

/// Run the benchmark on every sample of the DSEC sequence(s) under `seq`.
pub fn run(
    backend: &Backend,
    weights: Arc<Weights>,
    seq: &Path,
    size: Size,
    repeat: usize,
    policy: crate::gpu::KernelPolicy,
    tuning: Option<Arc<crate::tune::TuneTable>>,
) -> Result<PipelineBench> {
    if repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    let out = std::env::temp_dir().join(format!("bicmp-bench-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let opts = PlanOptions {
        every: 1,
        overwrite: true,
        ..Default::default()
    };
    let plans = plan(seq, &out, &opts)?;
    crate::sequence::check_jobs(&plans, &out, size)?;
    let mut cfg = PipelineConfig::new(backend.clone(), weights);
    cfg.size = size;
    cfg.compile.kernels = policy;
    cfg.compile.tuning = tuning;
    let mut pipe: Option<Pipeline> = None;
    let mut bench = PipelineBench {
        device: backend.describe(),
        region: super::Region::full(640, 480)?,
        frames: 0,
        build: Duration::ZERO,
        wall: Duration::ZERO,
        times: Vec::new(),
        to_device: Vec::new(),
        from_device: Vec::new(),
        budget: Vec::new(),
    };
    let result = (|| -> Result<()> {
        for p in plans.iter().filter(|p| !p.jobs.is_empty()) {
            let t = Instant::now();
            let source = p.source()?;
            match &mut pipe {
                Some(x) => x.set_source(source)?,
                None => pipe = Some(Pipeline::new(cfg.clone(), source)?),
            }
            bench.build += t.elapsed();
            let pl = pipe.as_mut().ok_or_else(|| err!("internal: no pipeline"))?;
            let region = pl.region();
            bench.region = region;
            let samples: Vec<_> = (0..repeat)
                .flat_map(|_| p.jobs.iter().map(|j| j.sample(&p.source)))
                .collect();
            let n = p.jobs.len();
            let t = Instant::now();
            pl.run_all(samples, |k, pred: Prediction| {
                let j = &p.jobs[k % n];
                let t = Instant::now();
                let ex = super::Exports {
                    png16: Some(j.png.clone()),
                    placement: super::Placement::Sensor { fill: 0.0 },
                    ..Default::default()
                };
                let mut st = Staging::new();
                ex.stage(&mut st, &pred.disparity, &region, None, None, None)?;
                st.commit()?;
                let mut times = pred.times;
                times.export = t.elapsed();
                bench.times.push(times);
                bench.to_device.push(pred.traffic.to_device);
                bench.from_device.push(pred.traffic.from_device);
                bench.budget.push(pred.traffic_budget());
                bench.frames += 1;
                Ok(())
            })?;
            bench.wall += t.elapsed();
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&out);
    result?;
    if bench.frames == 0 {
        bail!("{}: no samples to run", seq.display());
    }
    Ok(bench)
}
