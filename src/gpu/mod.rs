//! GPU context: adapter selection, device with the adapter's own limits, shader modules and
//! compute pipelines cached by (shader, entry point, defines), buffers and readback.
//!
//! Adapter choice: [`DeviceOptions::adapter`] (the CLI maps `BICMP_ADAPTER=<substring>` to it)
//! picks an adapter by name; otherwise a real GPU is preferred
//! (`PowerPreference::HighPerformance`, no fallback) and lavapipe (Vulkan on the CPU, the
//! fallback adapter) is used when there is none. Nothing here reads the environment: the
//! process's edge (the CLI, the test harness) hands [`configure`] the options once.

pub mod policy;
pub mod shaders;
pub mod softfloat;

pub use policy::{AdapterClass, KernelFamily, KernelPolicy, Kernels, Precision};
pub use shaders::EntryLayout;

use crate::error::Result;
use crate::{bail, err};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// Environment variable that selects an adapter by (case-insensitive) name substring (read
/// by the CLI and the test harness, see `cli::device_options_from_env`).
pub const ADAPTER_ENV: &str = "BICMP_ADAPTER";

/// How the process's device is opened, given once by the edge (CLI, tests) to [`configure`].
#[derive(Clone, Debug, Default)]
pub struct DeviceOptions {
    /// Pick the adapter whose name contains this (case-insensitive).
    pub adapter: Option<String>,
    /// Kernel development: read shaders from this folder instead of the embedded copies.
    pub shader_dir: Option<std::path::PathBuf>,
    /// Kernel development: run every batched dispatch on its own and print its wall time.
    pub profile_dispatches: bool,
}

static OPTIONS: OnceLock<DeviceOptions> = OnceLock::new();

/// Set the process's device options (before the shared device opens; later calls are
/// ignored, the first wins).
pub fn configure(opts: DeviceOptions) {
    let _ = OPTIONS.set(opts);
}

/// The process's device options ([`configure`], else the defaults).
pub fn options() -> &'static DeviceOptions {
    OPTIONS.get_or_init(DeviceOptions::default)
}

const NO_ADAPTER_HELP: &str = "no usable GPU adapter found (install a Vulkan driver; on Debian/Ubuntu \
`apt-get install mesa-vulkan-drivers` gives lavapipe, a CPU Vulkan driver), or run with --backend cpu";

fn backends() -> wgpu::Backends {
    wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12
}

/// Where no login session set `XDG_RUNTIME_DIR` (containers, plain ssh), Mesa's Vulkan
/// drivers (through libwayland) print `error: XDG_RUNTIME_DIR is invalid or not set in the
/// environment.` every time an instance is created. Before the first instance, a missing or
/// relative `XDG_RUNTIME_DIR` is pointed at a private folder of this user,
/// `$TMPDIR/bicmp-runtime-<uid>` (mode 0700, created if needed; left unset if that folder is
/// not a private folder of this user), so that a terminal shows only bicmp's own lines.
pub fn ensure_runtime_dir() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let ok = std::env::var_os("XDG_RUNTIME_DIR")
            .is_some_and(|v| std::path::Path::new(&v).is_absolute());
        if !ok {
            if let Some(dir) = private_runtime_dir() {
                std::env::set_var("XDG_RUNTIME_DIR", dir);
            }
        }
    });
}

#[cfg(unix)]
fn private_runtime_dir() -> Option<std::path::PathBuf> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt};
    // The uid of this process: the owner of its /proc entry (Linux, where Mesa's message
    // comes from); elsewhere nothing is done.
    let uid = std::fs::metadata("/proc/self").ok()?.uid();
    let dir = std::env::temp_dir().join(format!("bicmp-runtime-{uid}"));
    let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
    let m = std::fs::symlink_metadata(&dir).ok()?;
    (m.is_dir() && m.uid() == uid && m.mode() & 0o077 == 0).then_some(dir)
}

#[cfg(not(unix))]
fn private_runtime_dir() -> Option<std::path::PathBuf> {
    None
}

fn instance() -> wgpu::Instance {
    ensure_runtime_dir();
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends();
    desc.flags = wgpu::InstanceFlags::empty();
    wgpu::Instance::new(desc)
}

/// Description of every adapter wgpu can see (for `bicmp info`).
pub fn list_adapters() -> Vec<wgpu::AdapterInfo> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(backends()))
        .iter()
        .map(|a| a.get_info())
        .collect()
}

pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!(
        "{} ({:?}, {:?}, driver {} {})",
        info.name, info.device_type, info.backend, info.driver, info.driver_info
    )
}

/// A GPU device plus the caches every program shares.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    /// Why this adapter was chosen (for `bicmp info`).
    pub choice: String,
    pipelines: Mutex<HashMap<PipelineKey, wgpu::ComputePipeline>>,
    /// The launch contract of each kernel (see [`Gpu::entry_layout`]).
    layouts: Mutex<HashMap<PipelineKey, Arc<EntryLayout>>>,
    errors: Arc<Mutex<Vec<String>>>,
}

#[derive(Clone, PartialEq, Eq, Hash, Debug)]
struct PipelineKey {
    shader: &'static str,
    entry: &'static str,
    defines: Vec<(&'static str, i64)>,
}

/// A kernel: shader file, entry point and compile-time defines (see `shaders.rs`).
#[derive(Clone, Debug)]
pub struct Kernel {
    pub shader: &'static str,
    pub entry: &'static str,
    pub defines: Vec<(&'static str, i64)>,
}

impl Kernel {
    pub fn new(shader: &'static str, entry: &'static str) -> Kernel {
        Kernel {
            shader,
            entry,
            defines: Vec::new(),
        }
    }
    pub fn define(mut self, name: &'static str, v: i64) -> Kernel {
        self.defines.push((name, v));
        self
    }
    /// The storage type of a binding: the shader's `alias name = f32;` line becomes
    /// `alias name = f16;` for [`DType::F16`] (see `shaders.rs`). F32 adds no define, so
    /// f32 programs compile exactly the shaders they always did.
    pub fn dtype(self, name: &'static str, t: crate::graph::DType) -> Kernel {
        match t {
            crate::graph::DType::F32 => self,
            crate::graph::DType::F16 => self.define(name, t.define()),
        }
    }
}

impl Gpu {
    /// Select an adapter (see module docs) and open a device with the adapter's limits.
    pub fn new() -> Result<Gpu> {
        let inst = instance();
        let filter = options().adapter.clone();
        let (adapter, choice) = if let Some(f) = filter {
            let all = pollster::block_on(inst.enumerate_adapters(backends()));
            let fl = f.to_lowercase();
            let names: Vec<String> = all.iter().map(|a| a.get_info().name).collect();
            match all
                .into_iter()
                .find(|a| a.get_info().name.to_lowercase().contains(&fl))
            {
                Some(a) => (a, format!("{ADAPTER_ENV}={f}")),
                None => bail!(
                    "{ADAPTER_ENV}={f} matches no adapter (found: {})",
                    if names.is_empty() {
                        "none".to_string()
                    } else {
                        names.join(", ")
                    }
                ),
            }
        } else {
            let hp = pollster::block_on(inst.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                force_fallback_adapter: false,
                compatible_surface: None,
                apply_limit_buckets: false,
            }));
            match hp {
                Ok(a) if a.get_info().device_type != wgpu::DeviceType::Cpu => {
                    (a, "high-performance GPU".to_string())
                }
                other => {
                    let fb =
                        pollster::block_on(inst.request_adapter(&wgpu::RequestAdapterOptions {
                            power_preference: wgpu::PowerPreference::HighPerformance,
                            force_fallback_adapter: true,
                            compatible_surface: None,
                            apply_limit_buckets: false,
                        }));
                    match (fb, other) {
                        (Ok(a), _) => (a, "fallback adapter (no real GPU found)".to_string()),
                        (Err(_), Ok(a)) => (a, "only adapter found".to_string()),
                        (Err(_), Err(_)) => bail!("{NO_ADAPTER_HELP}"),
                    }
                }
            }
        };
        Self::from_adapter(adapter, choice)
    }

    fn from_adapter(adapter: wgpu::Adapter, choice: String) -> Result<Gpu> {
        let info = adapter.get_info();
        let limits = adapter.limits();
        let wanted =
            wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP;
        let features = adapter.features() & wanted;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("bicmp"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| err!("cannot open GPU device {}: {e}", info.name))?;
        let errors: Arc<Mutex<Vec<String>>> = Arc::default();
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut v) = sink.lock() {
                v.push(e.to_string().lines().next().unwrap_or("").to_string());
            }
        }));
        Ok(Gpu {
            device,
            queue,
            info,
            limits,
            features,
            choice,
            pipelines: Mutex::default(),
            layouts: Mutex::default(),
            errors,
        })
    }

    /// One device for the whole process (tests, benchmarks and the CLI share it).
    pub fn shared() -> Result<Arc<Gpu>> {
        static GPU: OnceLock<std::result::Result<Arc<Gpu>, String>> = OnceLock::new();
        GPU.get_or_init(|| Gpu::new().map(Arc::new).map_err(|e| e.0))
            .clone()
            .map_err(crate::Error)
    }

    pub fn name(&self) -> String {
        describe(&self.info)
    }

    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// Errors wgpu reported outside an error scope since the last call.
    pub fn take_errors(&self) -> Vec<String> {
        self.errors
            .lock()
            .map(|mut v| std::mem::take(&mut *v))
            .unwrap_or_default()
    }

    /// Fail with the first uncaptured wgpu error, if any.
    pub fn check_errors(&self, what: &str) -> Result<()> {
        let e = self.take_errors();
        if let Some(first) = e.first() {
            bail!("GPU error during {what}: {first}");
        }
        Ok(())
    }

    /// What a kernel binds (naga reflection: the uniform `Params` words at binding 0 and the
    /// storage buffers of group 0 with their access), cached like pipelines. WebGPU forbids
    /// binding one buffer both read-only and read-write in a dispatch, so the memory plan
    /// keeps such values in different buffers.
    pub fn entry_layout(&self, k: &Kernel) -> Result<Arc<EntryLayout>> {
        let key = PipelineKey {
            shader: k.shader,
            entry: k.entry,
            defines: k.defines.clone(),
        };
        if let Some(a) = self.layouts.lock().unwrap().get(&key) {
            return Ok(a.clone());
        }
        let (module, info, _) = shaders::validate(k.shader, &k.defines)?;
        let a = Arc::new(
            shaders::entry_layout(&module, &info, k.entry)
                .map_err(|e| e.context(format!("shaders/{}", k.shader)))?,
        );
        self.layouts.lock().unwrap().insert(key, a.clone());
        Ok(a)
    }

    /// The one launch path: every dispatch (the compiled graph's [`crate::graph::Encoder`],
    /// the [`Batch`]es of the event and warp preprocessing, one-off kernels) is checked here
    /// before it is recorded, and its pipeline created (with `build`). `params` are the
    /// uniform words written at binding 0, `bindings` the storage binding numbers given.
    /// Errors name the shader and the entry point: a grid over the adapter's limit, uniform
    /// words that are not the size of the WGSL `Params` struct (never zeros read silently),
    /// storage bindings that are not the ones the entry point uses.
    pub fn launch(
        &self,
        k: &Kernel,
        params: &[u32],
        bindings: &[u32],
        workgroups: [u32; 3],
        build: bool,
    ) -> Result<(Option<wgpu::ComputePipeline>, Arc<EntryLayout>)> {
        let at = || format!("shaders/{} entry {}", k.shader, k.entry);
        let maxd = self.limits.max_compute_workgroups_per_dimension;
        if workgroups.iter().any(|&w| w > maxd) {
            bail!(
                "{}: dispatch {workgroups:?} exceeds {maxd} workgroups per dimension",
                at()
            );
        }
        let layout = self.entry_layout(k)?;
        match layout.params_words {
            Some(n) if n != params.len() => bail!(
                "{}: the launch writes {} uniform words, its Params struct has {n}",
                at(),
                params.len()
            ),
            None if !params.is_empty() => bail!(
                "{}: the launch writes {} uniform words, the entry point uses no uniform",
                at(),
                params.len()
            ),
            _ => {}
        }
        let mut given = bindings.to_vec();
        given.sort_unstable();
        let used: Vec<u32> = layout.storage.iter().map(|&(b, _)| b).collect();
        if given != used {
            bail!(
                "{}: the launch binds storage buffers at {given:?}, the entry point uses {used:?}",
                at()
            );
        }
        let pipe = if build { Some(self.pipeline(k)?) } else { None };
        Ok((pipe, layout))
    }

    /// The compute pipeline for a kernel, compiled once and cached.
    pub fn pipeline(&self, k: &Kernel) -> Result<wgpu::ComputePipeline> {
        let key = PipelineKey {
            shader: k.shader,
            entry: k.entry,
            defines: k.defines.clone(),
        };
        if let Some(p) = self.pipelines.lock().unwrap().get(&key) {
            return Ok(p.clone());
        }
        let (module, info, pp) = shaders::validate(k.shader, &k.defines)?;
        shaders::check_portable(k.shader, k.entry, &module, &info)?;
        let (inv, bytes) = shaders::entry_resources(&module, &info, k.entry)?;
        if inv > self.limits.max_compute_invocations_per_workgroup
            || bytes > self.limits.max_compute_workgroup_storage_size
        {
            bail!("shaders/{} entry {}: needs {inv} invocations and {bytes} B of workgroup memory, over this adapter's limits", k.shader, k.entry);
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let sm = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(k.shader),
                source: wgpu::ShaderSource::Wgsl(pp.text.into()),
            });
        let pipe = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(k.entry),
                layout: None,
                module: &sm,
                entry_point: Some(k.entry),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            bail!(
                "shaders/{} entry {}: pipeline creation failed: {e}",
                k.shader,
                k.entry
            );
        }
        self.pipelines.lock().unwrap().insert(key, pipe.clone());
        Ok(pipe)
    }

    /// Number of distinct pipelines compiled so far.
    pub fn pipeline_count(&self) -> usize {
        self.pipelines.lock().unwrap().len()
    }

    /// A storage buffer of `bytes` bytes (rounded up to 16). Out-of-memory is an error.
    pub fn storage_buffer(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
        let size = bytes.max(16).div_ceil(16) * 16;
        if size > self.limits.max_buffer_size {
            bail!(
                "buffer '{label}' of {} is over this adapter's max buffer size of {}",
                fmt_bytes(size),
                fmt_bytes(self.limits.max_buffer_size)
            );
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let b = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        if pollster::block_on(scope.pop()).is_some() {
            bail!(
                "GPU out of memory allocating '{label}' ({}): try --backend cpu or a smaller size",
                fmt_bytes(size)
            );
        }
        Ok(b)
    }

    /// Upload f32 data into a new storage buffer.
    pub fn upload(&self, label: &str, data: &[f32]) -> Result<wgpu::Buffer> {
        let b = self.storage_buffer(label, (data.len() * 4) as u64)?;
        if !data.is_empty() {
            self.queue.write_buffer(&b, 0, bytemuck::cast_slice(data));
        }
        Ok(b)
    }

    /// Upload f32 data into a new storage buffer holding it as `dtype` (f16: rounded to
    /// nearest even, padded to a whole word).
    pub fn upload_as(
        &self,
        label: &str,
        data: &[f32],
        dtype: crate::graph::DType,
    ) -> Result<wgpu::Buffer> {
        match dtype {
            crate::graph::DType::F32 => self.upload(label, data),
            crate::graph::DType::F16 => self.upload_u32(label, &f16_words(data)),
        }
    }

    /// Upload raw 32-bit words into a new storage buffer.
    pub fn upload_u32(&self, label: &str, data: &[u32]) -> Result<wgpu::Buffer> {
        let b = self.storage_buffer(label, (data.len() * 4) as u64)?;
        if !data.is_empty() {
            self.queue.write_buffer(&b, 0, bytemuck::cast_slice(data));
        }
        Ok(b)
    }

    /// Read `len` 32-bit words starting at word `offset` of a buffer (waits for the GPU).
    pub fn read_u32(&self, buf: &wgpu::Buffer, offset: usize, len: usize) -> Result<Vec<u32>> {
        if len == 0 {
            return Ok(Vec::new());
        }
        let bytes = (len * 4) as u64;
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.div_ceil(4) * 4,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buf, (offset * 4) as u64, &staging, 0, bytes);
        self.queue.submit([enc.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => bail!("GPU readback failed: {e}"),
            Err(_) => bail!("GPU readback failed: no map callback"),
        }
        let view = slice
            .get_mapped_range()
            .map_err(|e| err!("GPU readback failed: {e}"))?;
        let out: Vec<u32> = bytemuck::cast_slice(&view[..]).to_vec();
        drop(view);
        staging.unmap();
        Ok(out)
    }

    pub fn read_f32(&self, buf: &wgpu::Buffer, offset: usize, len: usize) -> Result<Vec<f32>> {
        Ok(self
            .read_u32(buf, offset, len)?
            .into_iter()
            .map(f32::from_bits)
            .collect())
    }

    /// Read `len` f16 values starting at value `offset` (even) of a buffer, as f32.
    pub fn read_f16(&self, buf: &wgpu::Buffer, offset: usize, len: usize) -> Result<Vec<f32>> {
        if offset % 2 != 0 {
            bail!("internal: f16 readback at odd offset {offset}");
        }
        let words = self.read_u32(buf, offset / 2, len.div_ceil(2))?;
        Ok(f16_values(&words, len))
    }

    /// Block until all submitted work is done.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| err!("GPU wait failed: {e}"))?;
        Ok(())
    }

    /// Run one kernel now, outside any graph (one-off kernels): binding 0 is the uniform
    /// `params`, bindings 1.. are `buffers` in order; a batch of one dispatch, through the
    /// same checks as every launch ([`Gpu::launch`]).
    pub fn run_kernel(
        &self,
        k: &Kernel,
        params: &[u32],
        buffers: &[&wgpu::Buffer],
        workgroups: [u32; 3],
    ) -> Result<()> {
        let mut b = self.batch();
        b.dispatch(k, params, buffers, workgroups)?;
        b.submit()
            .map_err(|e| e.context(format!("kernel {}::{}", k.shader, k.entry)))
    }

    /// Start recording several dispatches (and buffer clears/copies) for one submission.
    pub fn batch(&self) -> Batch<'_> {
        Batch {
            gpu: self,
            enc: self
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("batch"),
                }),
            scope: Some(self.device.push_error_scope(wgpu::ErrorFilter::Validation)),
            keep: Vec::new(),
            dispatches: 0,
        }
    }

    /// Write raw bytes at `offset` of a buffer, padding the tail to a multiple of 4 bytes
    /// (the queue's copy alignment) with zeros.
    pub fn write_bytes(&self, buf: &wgpu::Buffer, offset: u64, bytes: &[u8]) {
        let whole = bytes.len() / 4 * 4;
        if whole > 0 {
            self.queue.write_buffer(buf, offset, &bytes[..whole]);
        }
        if whole < bytes.len() {
            let mut tail = [0u8; 4];
            tail[..bytes.len() - whole].copy_from_slice(&bytes[whole..]);
            self.queue.write_buffer(buf, offset + whole as u64, &tail);
        }
    }

    /// A uniform buffer holding `params` (padded to 16 bytes).
    pub fn uniform_buffer(&self, params: &[u32]) -> Result<wgpu::Buffer> {
        let mut words = params.to_vec();
        while words.len() % 4 != 0 || words.is_empty() {
            words.push(0);
        }
        let b = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: (words.len() * 4) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.queue.write_buffer(&b, 0, bytemuck::cast_slice(&words));
        Ok(b)
    }

    /// Text for `bicmp info`: the chosen adapter, its limits and features.
    pub fn report(&self) -> String {
        let l = &self.limits;
        let mut s = String::new();
        s.push_str(&format!(
            "chosen adapter: {} [{}]\n",
            self.name(),
            self.choice
        ));
        s.push_str(&format!(
            "  max storage buffer binding: {}\n",
            fmt_bytes(l.max_storage_buffer_binding_size)
        ));
        s.push_str(&format!(
            "  max buffer size:            {}\n",
            fmt_bytes(l.max_buffer_size)
        ));
        s.push_str(&format!(
            "  max storage buffers/stage:  {}\n",
            l.max_storage_buffers_per_shader_stage
        ));
        s.push_str(&format!(
            "  max workgroup memory:       {}\n",
            fmt_bytes(l.max_compute_workgroup_storage_size as u64)
        ));
        s.push_str(&format!(
            "  max invocations/workgroup:  {}\n",
            l.max_compute_invocations_per_workgroup
        ));
        s.push_str(&format!(
            "  max workgroups/dimension:   {}\n",
            l.max_compute_workgroups_per_dimension
        ));
        s.push_str(&format!(
            "  min storage offset align:   {}\n",
            l.min_storage_buffer_offset_alignment
        ));
        s.push_str(&format!(
            "  features requested:         {:?}\n",
            self.features
        ));
        if let Some((min, max)) = self.subgroup_sizes() {
            s.push_str(&format!(
                "  subgroup sizes:             {min}..{max} lanes\n"
            ));
        }
        s.push_str(&self.policy_report());
        s
    }
}

/// A float32 tensor in a device buffer (e.g. a representation made on the GPU, ready to be
/// copied into a program's input). The buffer may be larger than the tensor.
#[derive(Clone, Debug)]
pub struct DeviceTensor {
    pub buffer: wgpu::Buffer,
    pub shape: Vec<usize>,
}

impl DeviceTensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    /// Read it back (waits for the GPU).
    pub fn read(&self, gpu: &Gpu) -> Result<crate::tensor::Tensor> {
        Ok(crate::tensor::Tensor {
            shape: self.shape.clone(),
            data: gpu.read_f32(&self.buffer, 0, self.numel())?,
        })
    }
}

/// Dispatches recorded into one command buffer (see [`Gpu::batch`]); each dispatch gets its
/// own compute pass, so clears and copies can sit between them. Validation errors of the
/// whole batch are reported by [`Batch::submit`].
pub struct Batch<'a> {
    gpu: &'a Gpu,
    enc: wgpu::CommandEncoder,
    scope: Option<wgpu::ErrorScopeGuard>,
    keep: Vec<wgpu::Buffer>,
    dispatches: usize,
}

impl Batch<'_> {
    /// Record one dispatch: binding 0 = `params` (uniform), bindings 1.. = `buffers` in order.
    /// A dispatch with zero workgroups in any dimension is skipped.
    pub fn dispatch(
        &mut self,
        k: &Kernel,
        params: &[u32],
        buffers: &[&wgpu::Buffer],
        workgroups: [u32; 3],
    ) -> Result<()> {
        let at: Vec<(u32, &wgpu::Buffer)> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| (i as u32 + 1, *b))
            .collect();
        self.dispatch_at(k, params, &at, workgroups)
    }

    /// [`Batch::dispatch`] with explicit binding numbers, for files whose entry points use
    /// different subsets of the bindings they declare.
    pub fn dispatch_at(
        &mut self,
        k: &Kernel,
        params: &[u32],
        buffers: &[(u32, &wgpu::Buffer)],
        workgroups: [u32; 3],
    ) -> Result<()> {
        let numbers: Vec<u32> = buffers.iter().map(|&(i, _)| i).collect();
        let (pipe, _) = self.gpu.launch(k, params, &numbers, workgroups, true)?;
        let pipe = pipe.ok_or_else(|| err!("internal: no pipeline"))?;
        if workgroups.contains(&0) {
            return Ok(());
        }
        let ubuf = self.gpu.uniform_buffer(params)?;
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: ubuf.as_entire_binding(),
        }];
        for (i, b) in buffers {
            entries.push(wgpu::BindGroupEntry {
                binding: *i,
                resource: b.as_entire_binding(),
            });
        }
        let bg = self
            .gpu
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(k.entry),
                layout: &pipe.get_bind_group_layout(0),
                entries: &entries,
            });
        {
            let mut pass = self.enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(k.entry),
                timestamp_writes: None,
            });
            pass.set_pipeline(&pipe);
            pass.set_bind_group(0, &bg, &[]);
            pass.dispatch_workgroups(workgroups[0], workgroups[1], workgroups[2]);
        }
        self.keep.push(ubuf);
        self.dispatches += 1;
        if options().profile_dispatches {
            // Kernel development: run each dispatch on its own and print its wall time.
            let enc = std::mem::replace(
                &mut self.enc,
                self.gpu.device.create_command_encoder(&Default::default()),
            );
            let t = std::time::Instant::now();
            self.gpu.queue.submit([enc.finish()]);
            self.gpu.wait()?;
            eprintln!(
                "{:>9.3} ms  {}::{} {workgroups:?}",
                t.elapsed().as_secs_f64() * 1e3,
                k.shader,
                k.entry
            );
        }
        Ok(())
    }

    /// Zero `bytes` bytes (a multiple of 4) from the start of `buf`.
    pub fn clear(&mut self, buf: &wgpu::Buffer, bytes: u64) {
        if bytes > 0 {
            self.enc.clear_buffer(buf, 0, Some(bytes));
        }
    }

    /// Copy `bytes` bytes (a multiple of 4) between buffers.
    pub fn copy(
        &mut self,
        src: &wgpu::Buffer,
        src_offset: u64,
        dst: &wgpu::Buffer,
        dst_offset: u64,
        bytes: u64,
    ) {
        if bytes > 0 {
            self.enc
                .copy_buffer_to_buffer(src, src_offset, dst, dst_offset, bytes);
        }
    }

    /// Number of dispatches recorded so far.
    pub fn dispatches(&self) -> usize {
        self.dispatches
    }

    /// Submit everything recorded; fails on a validation error. Does not wait for the GPU
    /// (a later readback or [`Gpu::wait`] does).
    pub fn submit(mut self) -> Result<()> {
        let enc = std::mem::replace(
            &mut self.enc,
            self.gpu.device.create_command_encoder(&Default::default()),
        );
        self.gpu.queue.submit([enc.finish()]);
        if let Some(scope) = self.scope.take() {
            if let Some(e) = pollster::block_on(scope.pop()) {
                bail!("GPU batch failed: {}", error_text(&e));
            }
        }
        Ok(())
    }
}

/// A wgpu error with its causes on one line.
pub fn error_text(e: &wgpu::Error) -> String {
    let mut parts = vec![e
        .to_string()
        .lines()
        .next()
        .unwrap_or("")
        .trim()
        .to_string()];
    let mut src = std::error::Error::source(e);
    while let Some(s) = src {
        parts.push(
            s.to_string()
                .lines()
                .next()
                .unwrap_or("")
                .trim()
                .to_string(),
        );
        src = s.source();
    }
    parts.retain(|p| !p.is_empty());
    parts.dedup();
    parts.join(": ")
}

/// `data` as f16 (round to nearest even), two values per little-endian word, the last word
/// padded with zero.
pub fn f16_words(data: &[f32]) -> Vec<u32> {
    data.chunks(2)
        .map(|c| {
            let lo = half::f16::from_f32(c[0]).to_bits() as u32;
            let hi = c
                .get(1)
                .map_or(0, |&v| half::f16::from_f32(v).to_bits() as u32);
            lo | (hi << 16)
        })
        .collect()
}

/// The first `len` f16 values of `words` (see [`f16_words`]) as f32 (exact).
pub fn f16_values(words: &[u32], len: usize) -> Vec<f32> {
    words
        .iter()
        .flat_map(|&w| [w as u16, (w >> 16) as u16])
        .take(len)
        .map(|b| half::f16::from_bits(b).to_f32())
        .collect()
}

pub fn fmt_bytes(b: u64) -> String {
    if b >= 1 << 30 {
        format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)
    } else if b >= 1 << 20 {
        format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64)
    } else if b >= 1 << 10 {
        format!("{:.1} KiB", b as f64 / 1024.0)
    } else {
        format!("{b} B")
    }
}

/// Split a number of workgroups over x and y so that neither exceeds 65,535.
/// Shaders recover the linear index with `linear_wg(wid, nwg)` from common.wgsl.
pub fn grid(n: u64) -> Result<[u32; 3]> {
    const MAXD: u64 = 65_535;
    if n == 0 {
        return Ok([0, 1, 1]);
    }
    if n <= MAXD {
        return Ok([n as u32, 1, 1]);
    }
    let y = n.div_ceil(MAXD);
    if y > MAXD {
        bail!("dispatch of {n} workgroups is too large");
    }
    let x = n.div_ceil(y);
    Ok([x as u32, y as u32, 1])
}

/// Exclusive prefix sum of the first `n` u32 words of `buf`, in place (`shaders/scan.wgsl`:
/// blocks of 2048, the block totals scanned recursively, then added back).
pub fn scan_exclusive(b: &mut Batch, buf: &wgpu::Buffer, n: usize) -> Result<()> {
    const BLOCK: usize = 2048;
    if n == 0 {
        return Ok(());
    }
    if n > u32::MAX as usize {
        bail!("prefix sum of {n} values is too large");
    }
    let blocks = n.div_ceil(BLOCK);
    let sums = b.gpu.storage_buffer("scan sums", blocks as u64 * 4)?;
    let wg = grid(blocks as u64)?;
    b.dispatch(
        &Kernel::new("scan.wgsl", "scan_blocks"),
        &[n as u32],
        &[buf, &sums],
        wg,
    )?;
    if blocks > 1 {
        scan_exclusive(b, &sums, blocks)?;
        b.dispatch(
            &Kernel::new("scan.wgsl", "scan_add"),
            &[n as u32],
            &[buf, &sums],
            wg,
        )?;
    }
    b.keep.push(sums);
    Ok(())
}

/// Builder for the uniform words of a dispatch (u32, i32 and f32 bit patterns).
#[derive(Default, Clone, Debug)]
pub struct Params(pub Vec<u32>);

impl Params {
    pub fn new() -> Params {
        Params(Vec::new())
    }
    pub fn u(mut self, v: usize) -> Params {
        self.0.push(v as u32);
        self
    }
    pub fn i(mut self, v: i64) -> Params {
        self.0.push(v as i32 as u32);
        self
    }
    pub fn f(mut self, v: f32) -> Params {
        self.0.push(v.to_bits());
        self
    }
    pub fn words(&self) -> &[u32] {
        &self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deliberately wrong launches of scan.wgsl (Params = one word, storage at 1 and 2) fail
    /// before anything is recorded, naming the shader and the entry point, on every launch
    /// path: a batch, a one-off kernel and the compiled graph (`graph::gpu` tests the last).
    #[test]
    fn launches_that_do_not_match_the_shader_are_errors() {
        let Some(crate::backend::Backend::Gpu(g)) = crate::ops::harness::test_gpu() else {
            return;
        };
        let k = Kernel::new("scan.wgsl", "scan_blocks");
        let buf = g.upload_u32("scan", &[1, 2, 3, 4]).unwrap();
        let at = "shaders/scan.wgsl entry scan_blocks: ";
        let mut b = g.batch();
        for (words, want) in [
            (
                &[][..],
                "the launch writes 0 uniform words, its Params struct has 1",
            ),
            (
                &[4, 0][..],
                "the launch writes 2 uniform words, its Params struct has 1",
            ),
        ] {
            let e = b
                .dispatch(&k, words, &[&buf, &buf], [1, 1, 1])
                .unwrap_err()
                .0;
            assert_eq!(e, format!("{at}{want}"));
        }
        let e = b.dispatch(&k, &[4], &[&buf], [1, 1, 1]).unwrap_err().0;
        assert_eq!(
            e,
            format!("{at}the launch binds storage buffers at [1], the entry point uses [1, 2]")
        );
        let e = g
            .run_kernel(&k, &[4, 4], &[&buf, &buf], [1, 1, 1])
            .unwrap_err()
            .0;
        assert!(
            e.contains(&format!("{at}the launch writes 2 uniform words")),
            "{e}"
        );
        assert_eq!(b.dispatches(), 0);
        // The right launch passes.
        b.dispatch(&k, &[4], &[&buf, &buf], [1, 1, 1]).unwrap();
        b.submit().unwrap();
    }

    #[test]
    fn exclusive_scan_matches_the_cpu() {
        let Some(crate::backend::Backend::Gpu(g)) = crate::ops::harness::test_gpu() else {
            return;
        };
        let mut rng = crate::ops::Rng::new(5);
        for n in [1usize, 2, 255, 2047, 2048, 2049, 5000, 2048 * 2048 + 17] {
            let v: Vec<u32> = (0..n).map(|_| (rng.next_u64() % 7) as u32).collect();
            let buf = g.upload_u32("scan", &v).unwrap();
            let mut b = g.batch();
            scan_exclusive(&mut b, &buf, n).unwrap();
            b.submit().unwrap();
            let got = g.read_u32(&buf, 0, n).unwrap();
            let mut acc = 0u32;
            let bad = v.iter().zip(&got).position(|(&x, &y)| {
                let ok = y == acc;
                acc += x;
                !ok
            });
            assert_eq!(bad, None, "n = {n}: first wrong prefix at {bad:?}");
        }
    }
}
