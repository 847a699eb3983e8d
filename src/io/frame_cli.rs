//! `bicmp frame warp`: warp a rectified left frame (camRect1) into the left event camera
//! (camRect0) like the official `images/warp_left` cache.

use crate::error::Result;
use crate::io::{calib, frames};
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum FrameCmd {
    /// Nearest-neighbour warp with the rotation-only homography of cam_to_cam.yaml.
    Warp(WarpArgs),
}

#[derive(Args, Debug)]
pub struct WarpArgs {
    /// Rectified left frame (PNG, 8 or 16 bit).
    #[arg(long)]
    pub frame: PathBuf,
    /// DSEC calibration/cam_to_cam.yaml.
    #[arg(long)]
    pub calib: PathBuf,
    /// Output PNG (camRect0 size, same bit depth as the input).
    #[arg(long)]
    pub out: PathBuf,
    /// gpu: the WGSL kernel (a real GPU, else lavapipe); cpu: the reference. Both give
    /// OpenCV's pixels exactly.
    #[arg(long, default_value = "gpu", value_parser = ["gpu", "cpu"])]
    pub backend: String,
}

pub fn run(cmd: FrameCmd) -> Result<()> {
    match cmd {
        FrameCmd::Warp(a) => {
            let cal = calib::load_cam_to_cam(&a.calib)?;
            let h = cal.h_left()?;
            let f = frames::load_frame(&a.frame)?;
            let r0 = cal.cam_rect0();
            let backend = crate::graph::Backend::from_name(&a.backend)?;
            let (_, out) = crate::io::warp_gpu::warp_on(
                &backend,
                &f,
                &h,
                r0.width as usize,
                r0.height as usize,
            )?;
            frames::save_png(&a.out, &out)?;
            println!(
                "{} -> {} ({}x{})",
                a.frame.display(),
                a.out.display(),
                r0.width,
                r0.height
            );
            Ok(())
        }
    }
}
