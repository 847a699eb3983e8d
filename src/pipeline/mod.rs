//! [`Pipeline`]: frames and events in, disparity out. The library entry point that `bicmp
//! infer`, `bicmp sequence`, `bicmp demo` and `bicmp bench pipeline` run through.
//!
//! A pipeline is built once per sequence (camera rig) from the weights, the calibration, the
//! event file, the rectify map, the backend and the size ([`PipelineConfig`], [`Source`]). It
//! owns:
//! - the event reader and its index (DSEC: `ms_to_idx`), kept open between samples;
//! - the rectify map, uploaded once;
//! - the GPU representer and its buffers, reused between samples;
//! - the frame-warp source map, computed once per calibration and exactly on the CPU
//!   ([`WarpMap`]: OpenCV's float64 arithmetic), so the per-frame warp is a plain gather;
//! - the compiled network ([`Network`]), which survives [`Pipeline::set_source`] (a new
//!   sequence) as long as the network size stays the same.
//!
//! [`Pipeline::run`] computes one [`Sample`]. On the GPU backend the representations, the
//! warped frame and the padded/cropped network inputs stay on the device
//! (`Program::set_input_device`); the host uploads the event window and the frame and reads
//! back only the disparity. [`Pipeline::run_all`] runs many samples with a CPU thread that
//! reads and decodes sample k+1 (and, on the CPU backend, computes its representations and
//! warp) while sample k is on the device: at most two samples are in flight.
//!
//! The network runs on a [`Region`] of the sensor (see [`region`] for crop, padding and
//! cropping back); outputs are written by [`Exports`].
//!
//! ```
//! use bicmp::graph::Backend;
//! use bicmp::pipeline::{FrameInput, Pipeline, PipelineConfig, Sample, Size, Source};
//! use std::sync::Arc;
//!
//! # fn main() -> bicmp::Result<()> {
//! let seq = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
//!     .join("tests/data/dsec-mini/test/synth_00_a");
//! let source = Source::open(
//!     &seq.join("calibration/cam_to_cam.yaml"),
//!     &seq.join("events/right/events.h5"),
//!     Some(&seq.join("events/right/rectify_map.h5")),
//! )?;
//! // The seeded test weights (the disparity means nothing); a small centred window keeps
//! // this example fast.
//! let mut config = PipelineConfig::new(Backend::Cpu, Arc::new(bicmp::weights::Weights::seeded()));
//! config.size = Size::Centred { width: 64, height: 48 };
//! let mut pipeline = Pipeline::new(config, source)?;
//! let sample = Sample {
//!     t_us: 49599402840,
//!     frame: FrameInput::Warped(seq.join("images/warp_left/000002.png")),
//!     label: String::new(),
//! };
//! let p = pipeline.run(&sample)?;
//! assert_eq!(p.disparity.len(), 64 * 48);
//! assert_eq!((p.region.x0, p.region.y0), (288, 216));
//! # Ok(())
//! # }
//! ```

pub mod bench;
pub mod exports;
pub mod region;

pub use exports::{Exports, Placement, Written};
pub use region::{padded_size, Layout, Pad, Region, Size};

use crate::error::{Context, Result};
use crate::events::repr::{
    finish_report, read_sample, represent_events, Report, RepresentOptions, SampleWindows,
};
use crate::events::{EventReader, Events, RectifyMap};
use crate::gpu::{DeviceTensor, Gpu};
use crate::graph::{Backend, CompileOptions, Program};
use crate::io::calib::Calibration;
use crate::io::frames::{frame_tensor_bgr, load_frame, Frame};
use crate::io::warp_gpu::{frame_upload_bytes, DeviceFrames, WarpMap};
use crate::model::{check_size, Inputs, Model, ModelOptions, Outputs, Runner};
use crate::weights::Weights;
use crate::{bail, err};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Load weights; a missing file gets the way to the official checkpoint.
pub fn load_weights(path: &Path) -> Result<Weights> {
    if !path.exists() {
        bail!(
            "{}: no such weights file. Get the official checkpoint final.pth from {} (linked from {}), then convert it once: bicmp weights convert final.pth {}",
            path.display(),
            crate::weights::format::OFFICIAL_DRIVE,
            crate::weights::format::OFFICIAL_REPO,
            path.display()
        );
    }
    Weights::load(path)
}

/// Check the three inputs agree on H x W; returns it.
pub fn input_size(inp: &Inputs) -> Result<(usize, usize)> {
    let s = &inp.image.shape;
    if s.len() != 4 || s[0] != 1 || s[1] != 3 {
        bail!(
            "image must be [1,3,H,W], got {}",
            crate::tensor::shape_str(s)
        );
    }
    let (h, w) = (s[2], s[3]);
    crate::limits::check_image_size("the network input", w as u64, h as u64)?;
    if inp.event_stack.shape != [1, 1, h, w, 1, 10] {
        bail!(
            "event stack is {} but the image is {h}x{w}: expected [1,1,{h},{w},1,10] (frame and events must be the same size)",
            crate::tensor::shape_str(&inp.event_stack.shape)
        );
    }
    if inp.event_voxel.shape != [1, 5, h, w] {
        bail!(
            "event voxel grid is {} but the image is {h}x{w}: expected [1,5,{h},{w}] (frame and events must be the same size)",
            crate::tensor::shape_str(&inp.event_voxel.shape)
        );
    }
    Ok((h, w))
}

/// The network compiled for a backend, rebuilt only when the input size changes.
pub struct Network {
    backend: Backend,
    weights: Arc<Weights>,
    model: ModelOptions,
    compile: CompileOptions,
    runner: Option<Runner>,
    builds: usize,
    build_time: Duration,
}

impl Network {
    pub fn new(
        backend: Backend,
        weights: Arc<Weights>,
        model: ModelOptions,
        compile: CompileOptions,
    ) -> Network {
        Network {
            backend,
            weights,
            model,
            compile,
            runner: None,
            builds: 0,
            build_time: Duration::ZERO,
        }
    }

    pub fn backend(&self) -> &Backend {
        &self.backend
    }

    pub fn weights(&self) -> &Weights {
        &self.weights
    }

    /// How many times a network was built and its pipelines compiled (once per input size),
    /// and the total time spent doing it.
    pub fn builds(&self) -> (usize, Duration) {
        (self.builds, self.build_time)
    }

    /// The compiled network for a valid size `h x w` (built on first use).
    pub fn runner(&mut self, h: usize, w: usize) -> Result<&mut Runner> {
        let stale = self
            .runner
            .as_ref()
            .is_none_or(|r| r.model.height != h || r.model.width != w);
        if stale {
            self.runner = None;
            let t = Instant::now();
            let model = Model::build(&self.weights, h, w, &self.model)?;
            let program =
                Program::compile(&self.backend, model.graph.clone(), self.compile.clone())?;
            self.runner = Some(Runner { model, program });
            self.builds += 1;
            self.build_time += t.elapsed();
        }
        self.runner
            .as_mut()
            .ok_or_else(|| err!("internal: no network"))
    }

    /// Activation bytes of the compiled program (0 before the first build).
    pub fn activation_bytes(&self) -> u64 {
        self.runner
            .as_ref()
            .map(|r| r.program.stats().activation_bytes)
            .unwrap_or(0)
    }

    /// Run on host tensors of any size of at least 32x32: other sizes than multiples of 16
    /// are padded ([`Region::full`]) and the outputs cropped back. Returns the padding
    /// notice when there was one.
    pub fn run_any_size(&mut self, inp: &Inputs) -> Result<(Outputs, Option<String>)> {
        let (h, w) = input_size(inp)?;
        let r = Region::full(w, h)?;
        if !r.is_padded() {
            check_size(h, w)?;
            return Ok((self.runner(h, w)?.run(inp)?, None));
        }
        let padded = r.inputs_to_network(inp)?;
        let mut out = self.runner(r.net_height, r.net_width)?.run(&padded)?;
        out.disparity = r.from_network(&out.disparity)?;
        out.predictions = out
            .predictions
            .iter()
            .map(|p| r.from_network(p))
            .collect::<Result<_>>()?;
        Ok((out, r.padding_notice()))
    }
}

/// The left frame of a sample.
#[derive(Clone, Debug)]
pub enum FrameInput {
    /// A rectified frame-camera PNG (camRect1, DSEC `images/left/rectified`), warped into the
    /// left event camera with the calibration.
    Rectified(PathBuf),
    /// A PNG already in the left event camera's view (camRect0, DSEC `images/warp_left`).
    Warped(PathBuf),
    /// A decoded frame (streaming users); `warped` as for the PNG variants, `name` for
    /// messages.
    Decoded {
        frame: Arc<Frame>,
        warped: bool,
        name: String,
    },
}

impl FrameInput {
    fn warped(&self) -> bool {
        match self {
            FrameInput::Rectified(_) => false,
            FrameInput::Warped(_) => true,
            FrameInput::Decoded { warped, .. } => *warped,
        }
    }

    pub fn name(&self) -> String {
        match self {
            FrameInput::Rectified(p) | FrameInput::Warped(p) => p.display().to_string(),
            FrameInput::Decoded { name, .. } => name.clone(),
        }
    }
}

/// One prediction to make: the frame and the time of the event window's end (µs, the event
/// file's time base: absolute for DSEC, as in the sequence csv).
#[derive(Clone, Debug)]
pub struct Sample {
    pub t_us: i64,
    pub frame: FrameInput,
    /// Prefixed to this sample's errors when not empty (e.g. `seq.csv:3`).
    pub label: String,
}

impl Sample {
    fn tag(&self, e: crate::Error) -> crate::Error {
        if self.label.is_empty() {
            e
        } else {
            e.context(&self.label)
        }
    }
}

/// What the pipeline reads from: one camera rig (sequence).
pub struct Source {
    pub calibration: Calibration,
    /// The calibration file, for messages.
    pub calibration_name: String,
    /// The right event camera's recording.
    pub events: Box<dyn EventReader>,
    /// Maps raw event coordinates into the rectified event camera (`None`: the events are
    /// rectified already).
    pub rectify_map: Option<RectifyMap>,
}

impl Source {
    /// Open the files of a rig (each error names its file).
    pub fn open(calibration: &Path, events: &Path, rectify_map: Option<&Path>) -> Result<Source> {
        Ok(Source {
            calibration: crate::io::calib::load_cam_to_cam(calibration)?,
            calibration_name: calibration.display().to_string(),
            events: crate::events::open(events)?,
            rectify_map: match rectify_map {
                Some(p) => Some(crate::events::dsec::load_rectify_map(p)?),
                None => None,
            },
        })
    }
}

/// What is read back besides the disparity (`bicmp demo` shows them).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Readback {
    /// The warped frame (whole sensor).
    pub warped_frame: bool,
    /// The whole-sensor image tensor and both event representations.
    pub inputs: bool,
}

/// How a pipeline is built (everything except the rig, [`Source`]).
#[derive(Clone)]
pub struct PipelineConfig {
    pub backend: Backend,
    pub weights: Arc<Weights>,
    /// The part of the sensor the network runs on.
    pub size: Size,
    pub model: ModelOptions,
    /// How the network is compiled; the place for kernel choices such as precision.
    pub compile: CompileOptions,
    /// The newest events of the voxel grid and the event stack (the official 800,000 and
    /// 5,000,000).
    pub voxel_events: usize,
    pub stack_events: usize,
    pub readback: Readback,
}

impl PipelineConfig {
    /// The official pipeline on the whole sensor.
    pub fn new(backend: Backend, weights: Arc<Weights>) -> PipelineConfig {
        let r = RepresentOptions::default();
        PipelineConfig {
            backend,
            weights,
            size: Size::Full,
            model: ModelOptions::default(),
            compile: CompileOptions::default(),
            voxel_events: r.voxel_events,
            stack_events: r.stack_events,
            readback: Readback::default(),
        }
    }
}

/// Wall time of each step of one sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// Reading the event window from the file.
    pub read_events: Duration,
    /// Loading and decoding the frame PNG.
    pub decode_frame: Duration,
    /// The two event representations (GPU: without the upload).
    pub represent: Duration,
    /// The frame warp and the image tensor.
    pub warp: Duration,
    /// Crop and padding of the network inputs.
    pub region: Duration,
    /// Handing the event window and the frame to the device (CPU: copying the inputs into
    /// the program).
    pub upload: Duration,
    /// The forward pass.
    pub network: Duration,
    /// Reading the disparity (and what [`Readback`] asks for) back.
    pub readback: Duration,
    /// Writing the outputs (filled in by the caller, [`Exports`]).
    pub export: Duration,
}

impl StageTimes {
    /// Stage names and times, in pipeline order.
    pub fn stages(&self) -> [(&'static str, Duration); 9] {
        [
            ("read events", self.read_events),
            ("decode frame", self.decode_frame),
            ("represent", self.represent),
            ("warp", self.warp),
            ("crop/pad", self.region),
            ("upload", self.upload),
            ("network", self.network),
            ("readback", self.readback),
            ("export", self.export),
        ]
    }

    pub fn total(&self) -> Duration {
        self.stages().iter().map(|(_, d)| *d).sum()
    }

    pub fn add(&mut self, o: &StageTimes) {
        self.read_events += o.read_events;
        self.decode_frame += o.decode_frame;
        self.represent += o.represent;
        self.warp += o.warp;
        self.region += o.region;
        self.upload += o.upload;
        self.network += o.network;
        self.readback += o.readback;
        self.export += o.export;
    }
}

/// Bytes moved between host and device for one sample (0 on the CPU backend).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Traffic {
    pub to_device: u64,
    pub from_device: u64,
}

impl Traffic {
    pub fn total(&self) -> u64 {
        self.to_device + self.from_device
    }
}

/// The result of one sample.
pub struct Prediction {
    /// Disparity (px) of the region's window, row-major `region.height x region.width`.
    pub disparity: Vec<f32>,
    pub region: Region,
    /// Event windows, counts and warnings of the representations.
    pub report: Report,
    pub times: StageTimes,
    pub traffic: Traffic,
    /// Events read for the sample (the union of both windows) and bytes of the frame's
    /// samples: with one disparity map, the traffic aim of a GPU ([`Prediction::traffic_budget`]).
    pub window_events: usize,
    pub frame_bytes: u64,
    /// [`Readback::warped_frame`]: the frame in the event camera's view, whole sensor.
    pub warped_frame: Option<Frame>,
    /// [`Readback::inputs`]: the whole-sensor image tensor and representations.
    pub inputs: Option<Inputs>,
}

/// Bytes of one event as the host holds it (t i64, x u16, y u16, p u8).
pub const RAW_EVENT_BYTES: u64 = 13;

impl Prediction {
    /// The raw event window (13 bytes an event as held on the host) plus the frame plus one
    /// disparity map of the network: what a sample has to move at least.
    pub fn traffic_budget(&self) -> u64 {
        self.window_events as u64 * RAW_EVENT_BYTES
            + self.frame_bytes
            + (self.region.net_width * self.region.net_height * 4) as u64
    }
}

/// A timestamp before the first event or more than a second after the last is an error: a
/// window of nothing would silently give a meaningless disparity.
pub fn check_time(info: &crate::events::EventFileInfo, t_us: i64) -> Result<()> {
    if let (Some(a0), Some(a1)) = (info.t_first, info.t_last) {
        if t_us <= a0 || t_us > a1.saturating_add(1_000_000) {
            bail!(
                "{}: timestamp {t_us} us is outside the recording ({a0}..{a1} us{}); pass a time inside it",
                info.name(),
                if info.t_offset != 0 { ", absolute: t + t_offset" } else { "" }
            );
        }
    }
    Ok(())
}

/// The frame's size against the calibration: camRect0 for a warped frame, camRect1 for one
/// to warp.
fn check_frame_size(source: &Source, f: &FrameInput, frame: &Frame) -> Result<()> {
    let cal = &source.calibration_name;
    let k0 = source.calibration.cam_rect0();
    let k1 = source.calibration.cam_rect[1];
    let (w, h) = (k0.width as usize, k0.height as usize);
    let name = f.name();
    let got = (frame.width(), frame.height());
    if f.warped() {
        if got != (w, h) {
            bail!(
                "{name}: the frame is {}x{} but the event camera (camRect0 in {cal}) is {w}x{h}: a warped frame (DSEC images/warp_left; infer --frame-warped) must already be in the event camera's view",
                got.0,
                got.1
            );
        }
    } else if got != (k1.width as usize, k1.height as usize) {
        let hint = if got == (w, h) {
            ": is it already warped? (DSEC images/warp_left; infer: --frame-warped)"
        } else {
            ""
        };
        bail!(
            "{name}: the frame is {}x{} but the frame camera (camRect1 in {cal}) is {}x{}{hint}",
            got.0,
            got.1,
            k1.width,
            k1.height
        );
    }
    Ok(())
}

/// Check a sample's frame before anything is computed: it decodes, has the calibration's
/// size, and (a frame to warp) the calibration's warp is invertible.
pub fn check_frame(source: &Source, f: &FrameInput) -> Result<()> {
    let frame = match f {
        FrameInput::Rectified(p) | FrameInput::Warped(p) => Arc::new(load_frame(p)?),
        FrameInput::Decoded { frame, .. } => frame.clone(),
    };
    check_frame_size(source, f, &frame)?;
    if !f.warped() {
        let cal = &source.calibration_name;
        let h = source.calibration.h_left().map_err(|e| e.context(cal))?;
        WarpMap::new(&h, frame.width(), frame.height(), 1, 1).map_err(|e| e.context(cal))?;
    }
    Ok(())
}

/// The host side: the event reader and what the CPU thread needs to prepare a sample.
struct Host {
    source: Source,
    events_name: String,
    map: Option<Arc<RectifyMap>>,
    /// Computed on the first rectified frame (a rig used only with the warp cache needs no
    /// invertible calibration).
    warp: Option<Arc<WarpMap>>,
    /// Sensor (camRect0) and frame camera (camRect1) sizes.
    sensor: (usize, usize),
    frame_cam: (usize, usize),
    opts: RepresentOptions,
    /// CPU backend: representations and warp are computed here too.
    cpu: bool,
    readback: Readback,
}

/// A sample ready for the device ([`Pipeline::prepare`]).
pub struct Prepared {
    t_us: i64,
    label: String,
    report: Report,
    times: StageTimes,
    window_events: usize,
    frame_bytes: u64,
    work: Work,
}

enum Work {
    /// GPU: the events and the frame, for the device.
    Gpu {
        events: Events,
        windows: SampleWindows,
        frame: Frame,
        warp: Option<Arc<WarpMap>>,
    },
    /// CPU: the whole-sensor network inputs, computed on the host thread.
    Cpu {
        inputs: Inputs,
        warped: Option<Frame>,
    },
}

impl Host {
    fn new(mut source: Source, cfg: &PipelineConfig) -> Result<Host> {
        let k0 = source.calibration.cam_rect0();
        let k1 = source.calibration.cam_rect[1];
        let sensor = (k0.width as usize, k0.height as usize);
        let events_name = source.events.info().name();
        let map = source.rectify_map.take_arc();
        Ok(Host {
            events_name,
            map,
            warp: None,
            sensor,
            frame_cam: (k1.width as usize, k1.height as usize),
            opts: RepresentOptions {
                height: sensor.1,
                width: sensor.0,
                voxel_events: cfg.voxel_events,
                stack_events: cfg.stack_events,
            },
            cpu: !cfg.backend.is_gpu(),
            readback: cfg.readback,
            source,
        })
    }

    fn warp_map(&mut self) -> Result<Arc<WarpMap>> {
        if let Some(w) = &self.warp {
            return Ok(w.clone());
        }
        let h = self
            .source
            .calibration
            .h_left()
            .map_err(|e| e.context(&self.source.calibration_name))?;
        let (fw, fh) = self.frame_cam;
        let (w, hh) = self.sensor;
        let m = Arc::new(
            WarpMap::new(&h, fw, fh, w, hh)
                .map_err(|e| e.context(&self.source.calibration_name))?,
        );
        self.warp = Some(m.clone());
        Ok(m)
    }

    /// Load the frame and check its size against the calibration.
    fn frame(&self, f: &FrameInput) -> Result<Frame> {
        let frame = match f {
            FrameInput::Rectified(p) | FrameInput::Warped(p) => load_frame(p)?,
            FrameInput::Decoded { frame, .. } => frame.as_ref().clone(),
        };
        check_frame_size(&self.source, f, &frame)?;
        Ok(frame)
    }

    fn prepare(&mut self, s: &Sample) -> Result<Prepared> {
        let mut times = StageTimes::default();
        check_time(self.source.events.info(), s.t_us)?;
        // read_sample checks the map against the sensor; it only needs the map's size.
        let size_only = self.map.as_ref().map(|m| RectifyMap {
            name: m.name.clone(),
            width: m.width,
            height: m.height,
            data: Vec::new(),
        });
        let (events, windows, mut report) = read_sample(
            self.source.events.as_mut(),
            size_only.as_ref(),
            s.t_us,
            &self.opts,
        )
        .map_err(|e| e.context(&self.events_name))?;
        times.read_events = report.read_time;
        let t = Instant::now();
        let frame = self.frame(&s.frame)?;
        times.decode_frame = t.elapsed();
        let warp = if s.frame.warped() {
            None
        } else {
            Some(self.warp_map()?)
        };
        let window_events = events.len();
        let frame_bytes = frame_upload_bytes(&frame);
        let work = if self.cpu {
            let t = Instant::now();
            let (h, w) = (self.opts.height, self.opts.width);
            let (stack, voxel, counts) =
                represent_events(&events, windows.ks, windows.kv, self.map.as_deref(), h, w)
                    .map_err(|e| e.context(&self.events_name))?;
            finish_report(
                &mut report,
                &windows,
                events.len(),
                &counts,
                self.map.is_some(),
                s.t_us,
            );
            times.represent = t.elapsed();
            report.represent_time = times.represent;
            let t = Instant::now();
            let warped = match &warp {
                Some(m) => m.apply(&frame).map_err(|e| e.context(s.frame.name()))?,
                None => frame,
            };
            let image = frame_tensor_bgr(&warped);
            times.warp = t.elapsed();
            Work::Cpu {
                inputs: Inputs {
                    image,
                    event_stack: stack,
                    event_voxel: voxel,
                },
                warped: self.readback.warped_frame.then_some(warped),
            }
        } else {
            Work::Gpu {
                events,
                windows,
                frame,
                warp,
            }
        };
        Ok(Prepared {
            t_us: s.t_us,
            label: s.label.clone(),
            report,
            times,
            window_events,
            frame_bytes,
            work,
        })
    }
}

/// `Option<RectifyMap>` -> `Option<Arc<RectifyMap>>`, leaving `None` behind.
trait TakeArc {
    fn take_arc(&mut self) -> Option<Arc<RectifyMap>>;
}

impl TakeArc for Option<RectifyMap> {
    fn take_arc(&mut self) -> Option<Arc<RectifyMap>> {
        self.take().map(Arc::new)
    }
}

/// The GPU side's buffers, kept between samples.
struct GpuStage {
    gpu: Arc<Gpu>,
    repr: crate::events::GpuRepresenter,
    frames: DeviceFrames,
    /// Network-size image, stack and voxel tensors (crop/pad targets).
    region_bufs: [Option<wgpu::Buffer>; 3],
}

/// The device side: the network and (GPU) the device stages.
struct Device {
    net: Network,
    region: Region,
    readback: Readback,
    events_name: String,
    rectified: bool,
    gpu: Option<GpuStage>,
}

impl Device {
    fn compute(&mut self, p: Prepared) -> Result<Prediction> {
        let label = p.label.clone();
        self.compute_inner(p).map_err(|e| {
            if label.is_empty() {
                e
            } else {
                e.context(&label)
            }
        })
    }

    fn compute_inner(&mut self, p: Prepared) -> Result<Prediction> {
        let Prepared {
            t_us,
            label: _,
            mut report,
            mut times,
            window_events,
            frame_bytes,
            work,
        } = p;
        let region = self.region;
        let mut traffic = Traffic::default();
        let (hp, wp) = (region.net_height, region.net_width);
        let runner = self.net.runner(hp, wp)?;
        let m = (
            runner.model.image,
            runner.model.event_stack,
            runner.model.event_voxel,
        );
        let disparity_id = runner.model.disparity;
        let (warped_frame, mut inputs);
        match work {
            Work::Cpu {
                inputs: full,
                warped,
            } => {
                let t = Instant::now();
                let net_in = if region.is_identity() {
                    None
                } else {
                    Some(region.inputs_to_network(&full)?)
                };
                times.region = t.elapsed();
                let t = Instant::now();
                // Moved into the program where nothing else needs them (no second host copy
                // on the CPU backend).
                let keep = self.readback.inputs;
                inputs = match net_in {
                    Some(n) => {
                        runner.set_inputs_owned(n).context("network")?;
                        keep.then_some(full)
                    }
                    None if keep => {
                        runner.set_inputs(&full).context("network")?;
                        Some(full)
                    }
                    None => {
                        runner.set_inputs_owned(full).context("network")?;
                        None
                    }
                };
                times.upload = t.elapsed();
                warped_frame = warped;
            }
            Work::Gpu {
                events,
                windows,
                frame,
                warp,
            } => {
                let st = self
                    .gpu
                    .as_mut()
                    .ok_or_else(|| err!("internal: no GPU stage"))?;
                let (h, w) = (region.full_height, region.full_width);
                let t = Instant::now();
                let s = st
                    .repr
                    .represent_events(&events, windows.ks, windows.kv, h, w)
                    .map_err(|e| e.context(&self.events_name))?;
                let dt = t.elapsed();
                finish_report(
                    &mut report,
                    &windows,
                    events.len(),
                    &s.counts,
                    self.rectified,
                    t_us,
                );
                drop(events);
                times.upload += s.upload_time;
                times.represent = dt.saturating_sub(s.upload_time);
                report.represent_time = times.represent;
                traffic.to_device += s.to_device;
                traffic.from_device += s.from_device;
                let t = Instant::now();
                let (image, warped) =
                    st.frames
                        .prepare(&frame, warp.as_ref(), self.readback.warped_frame)?;
                st.gpu.wait()?;
                times.warp = t.elapsed();
                traffic.to_device += st.frames.last_to_device;
                traffic.from_device += st.frames.last_from_device;
                warped_frame = warped;
                inputs = None;
                if self.readback.inputs {
                    let t = Instant::now();
                    inputs = Some(Inputs {
                        image: image.read(&st.gpu)?,
                        event_stack: s.stack.read(&st.gpu)?,
                        event_voxel: s.voxel.read(&st.gpu)?,
                    });
                    times.readback += t.elapsed();
                    traffic.from_device +=
                        (image.numel() + s.stack.numel() + s.voxel.numel()) as u64 * 4;
                }
                let t = Instant::now();
                let net_in = if region.is_identity() {
                    [image, s.stack, s.voxel]
                } else {
                    let layouts = [
                        (Layout::Planar, Pad::Edge, &image, 3usize),
                        (Layout::Stack, Pad::Zero, &s.stack, 10),
                        (Layout::Planar, Pad::Zero, &s.voxel, 5),
                    ];
                    let mut b = st.gpu.batch();
                    let mut outs = Vec::with_capacity(3);
                    for (k, (layout, pad, src, planes)) in layouts.into_iter().enumerate() {
                        let bytes = (planes * hp * wp * 4) as u64;
                        let buf = match &st.region_bufs[k] {
                            Some(b) if b.size() >= bytes => b.clone(),
                            _ => {
                                let b = st.gpu.storage_buffer("network input", bytes)?;
                                st.region_bufs[k] = Some(b.clone());
                                b
                            }
                        };
                        outs.push(region.to_network_device(&mut b, src, &buf, layout, pad)?);
                        traffic.to_device += 48;
                    }
                    b.submit()?;
                    st.gpu.wait()?;
                    let mut it = outs.into_iter();
                    let mut next = || it.next().ok_or_else(|| err!("internal: region"));
                    [next()?, next()?, next()?]
                };
                times.region = t.elapsed();
                let [img, stack, voxel]: [DeviceTensor; 3] = net_in;
                let prog = &mut runner.program;
                prog.set_input_device(m.0, &img).context("network")?;
                prog.set_input_device(m.1, &stack).context("network")?;
                prog.set_input_device(m.2, &voxel).context("network")?;
            }
        }
        let t = Instant::now();
        runner.program.run().context("network")?;
        times.network = t.elapsed();
        let t = Instant::now();
        let d = runner.program.read(disparity_id).context("network")?;
        if self.gpu.is_some() {
            traffic.from_device += d.data.len() as u64 * 4;
        }
        let d = region.from_network(&d)?;
        times.readback += t.elapsed();
        Ok(Prediction {
            disparity: d.data,
            region,
            report,
            times,
            traffic,
            window_events,
            frame_bytes,
            warped_frame,
            inputs,
        })
    }
}

/// Frames and events in, disparity out: see the module docs.
pub struct Pipeline {
    cfg: PipelineConfig,
    host: Host,
    device: Device,
    build_time: Duration,
}

impl Pipeline {
    /// Build the pipeline for one rig: the network is compiled here (and kept by
    /// [`Self::set_source`] while its size stays the same).
    pub fn new(cfg: PipelineConfig, source: Source) -> Result<Pipeline> {
        let net = Network::new(
            cfg.backend.clone(),
            cfg.weights.clone(),
            cfg.model.clone(),
            cfg.compile.clone(),
        );
        Self::with_network(cfg, source, net)
    }

    /// [`Self::new`] with a network built earlier, made for `cfg`'s backend and weights (the
    /// Python module's `Model` keeps one between calls): it is rebuilt only when its size is
    /// not the region's. [`Self::into_network`] gives it back.
    pub fn with_network(cfg: PipelineConfig, source: Source, net: Network) -> Result<Pipeline> {
        let t = Instant::now();
        let host = Host::new(source, &cfg)?;
        let region = Region::from_size(cfg.size, host.sensor.0, host.sensor.1)
            .map_err(|e| e.context(&host.source.calibration_name))?;
        let gpu = match &cfg.backend {
            Backend::Gpu(g) => Some(GpuStage {
                gpu: g.clone(),
                repr: crate::events::GpuRepresenter::new(g.clone(), host.map.as_deref())
                    .map_err(|e| e.context("rectify map"))?,
                frames: DeviceFrames::new(g.clone()),
                region_bufs: [None, None, None],
            }),
            Backend::Cpu => None,
        };
        let mut device = Device {
            net,
            region,
            readback: cfg.readback,
            events_name: host.events_name.clone(),
            rectified: host.map.is_some(),
            gpu,
        };
        device.net.runner(region.net_height, region.net_width)?;
        Ok(Pipeline {
            cfg,
            host,
            device,
            build_time: t.elapsed(),
        })
    }

    /// Switch to another rig (the next sequence): the reader, rectify map and warp map are
    /// replaced; the compiled network is kept unless the network size changes.
    pub fn set_source(&mut self, source: Source) -> Result<()> {
        let t = Instant::now();
        let host = Host::new(source, &self.cfg)?;
        let region = Region::from_size(self.cfg.size, host.sensor.0, host.sensor.1)
            .map_err(|e| e.context(&host.source.calibration_name))?;
        if let Some(st) = &mut self.device.gpu {
            st.repr = crate::events::GpuRepresenter::new(st.gpu.clone(), host.map.as_deref())
                .map_err(|e| e.context("rectify map"))?;
        }
        self.device.region = region;
        self.device.events_name = host.events_name.clone();
        self.device.rectified = host.map.is_some();
        self.device
            .net
            .runner(region.net_height, region.net_width)?;
        self.host = host;
        self.build_time += t.elapsed();
        Ok(())
    }

    pub fn backend(&self) -> &Backend {
        &self.cfg.backend
    }

    pub fn config(&self) -> &PipelineConfig {
        &self.cfg
    }

    pub fn region(&self) -> Region {
        self.device.region
    }

    pub fn calibration(&self) -> &Calibration {
        &self.host.source.calibration
    }

    /// Network builds and their time (see [`Network::builds`]).
    pub fn builds(&self) -> (usize, Duration) {
        self.device.net.builds()
    }

    /// Time spent building the pipeline (network build included) so far.
    pub fn build_time(&self) -> Duration {
        self.build_time
    }

    pub fn activation_bytes(&self) -> u64 {
        self.device.net.activation_bytes()
    }

    /// The compiled network, for a later [`Self::with_network`].
    pub fn into_network(self) -> Network {
        self.device.net
    }

    /// One sample.
    pub fn run(&mut self, s: &Sample) -> Result<Prediction> {
        let p = self.prepare(s)?;
        self.compute(p)
    }

    /// The host half of [`Self::run`]: checks the time, reads the event window and the frame
    /// (CPU backend: also the representations and the warp). A caller can stop between the
    /// halves (the Python module checks for Ctrl-C there).
    pub fn prepare(&mut self, s: &Sample) -> Result<Prepared> {
        self.host.prepare(s).map_err(|e| s.tag(e))
    }

    /// The device half of [`Self::run`]: (GPU: representations and warp,) crop/pad, the
    /// network, the readback.
    pub fn compute(&mut self, p: Prepared) -> Result<Prediction> {
        self.device.compute(p)
    }

    /// Every sample, in order, overlapped: a CPU thread reads and decodes sample k+1 (CPU
    /// backend: also its representations and warp) while sample k is computed; at most two
    /// samples are in flight. `sink` gets each prediction with its position in `samples`, in
    /// order, as soon as it is ready (exports run while the next sample computes). The first
    /// error (of a sample or of `sink`) stops the run; predictions finished before it have
    /// been handed to `sink`.
    pub fn run_all<I, F>(&mut self, samples: I, mut sink: F) -> Result<()>
    where
        I: IntoIterator<Item = Sample>,
        F: FnMut(usize, Prediction) -> Result<()>,
    {
        use std::sync::mpsc::sync_channel;
        let host = &mut self.host;
        let device = &mut self.device;
        std::thread::scope(|scope| {
            // Rendezvous: the device takes sample k+1 only when it is done with k.
            let (tx, rx) = sync_channel::<(usize, Prepared)>(0);
            let (rtx, rrx) = sync_channel::<(usize, Result<Prediction>)>(1);
            let worker = scope.spawn(move || {
                for (k, p) in rx {
                    let r = device.compute(p);
                    let failed = r.is_err();
                    if rtx.send((k, r)).is_err() || failed {
                        break;
                    }
                }
            });
            let mut first_err: Option<crate::Error> = None;
            let mut deliver = |r: (usize, Result<Prediction>), err: &mut Option<crate::Error>| {
                if err.is_some() {
                    return;
                }
                match r.1 {
                    Ok(p) => {
                        if let Err(e) = sink(r.0, p) {
                            *err = Some(e);
                        }
                    }
                    Err(e) => *err = Some(e),
                }
            };
            let mut later_err: Option<crate::Error> = None;
            let (mut sent, mut received) = (0usize, 0usize);
            for (k, sample) in samples.into_iter().enumerate() {
                let prep = match host.prepare(&sample) {
                    Ok(p) => p,
                    Err(e) => {
                        later_err = Some(sample.tag(e));
                        break;
                    }
                };
                if tx.send((k, prep)).is_err() {
                    break; // the worker stopped on an error: collected below
                }
                sent += 1;
                // The worker took sample k, so sample k-1 is finished (or failed).
                while received + 1 < sent {
                    let Ok(r) = rrx.recv() else { break };
                    received += 1;
                    deliver(r, &mut first_err);
                }
                if first_err.is_some() {
                    break;
                }
            }
            drop(tx);
            for r in rrx.iter() {
                deliver(r, &mut first_err);
            }
            if first_err.is_none() {
                first_err = later_err;
            }
            if worker.join().is_err() {
                first_err.get_or_insert(err!("internal: the device thread panicked"));
            }
            match first_err {
                Some(e) => Err(e),
                None => Ok(()),
            }
        })
    }
}

#[allow(dead_code)]
fn assert_send() {
    fn is_send<T: Send>() {}
    is_send::<Device>();
    is_send::<Prepared>();
    is_send::<Prediction>();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes() {
        assert_eq!(padded_size(480, 640).unwrap(), (480, 640));
        assert_eq!(padded_size(470, 633).unwrap(), (480, 640));
        assert!(padded_size(31, 640).unwrap_err().0.contains("at least 32"));
    }
}
