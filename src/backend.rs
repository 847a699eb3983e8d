//! Where computation runs: the CPU backend or a GPU device. The graph executor, the event
//! representations and the frame warp all take a [`Backend`]; it depends on the device layer
//! ([`crate::gpu`]) only, not on the graph.

use crate::bail;
use crate::error::Result;
use crate::gpu::Gpu;
use std::sync::Arc;

/// Most CPU threads [`set_threads`] accepts.
pub const MAX_THREADS: usize = 1024;

/// Set the number of CPU threads every CPU computation uses (the CPU backend's ops and
/// gemm, the event representations, the frame warp): the global rayon pool, built once per
/// process. Call it once at the program's edge (the CLI's `--threads`, the Python module's
/// `set_threads`) before anything runs; without it the pool has one thread per core. Fails
/// (one line) for 0, more than [`MAX_THREADS`], or when the pool already exists with another
/// size.
pub fn set_threads(n: usize) -> Result<()> {
    if n == 0 || n > MAX_THREADS {
        bail!("threads: {n} is out of range (1..={MAX_THREADS})");
    }
    match rayon::ThreadPoolBuilder::new().num_threads(n).build_global() {
        Ok(()) => Ok(()),
        Err(_) if rayon::current_num_threads() == n => Ok(()),
        Err(_) => bail!(
            "threads: the CPU thread pool already runs {} threads and cannot be resized to {n} in this process (set the threads before the first computation)",
            rayon::current_num_threads()
        ),
    }
}

/// Where a graph runs.
#[derive(Clone)]
pub enum Backend {
    /// Every op's CPU implementation (banded im2col + gemm for the convolutions; also the
    /// oracle the GPU kernels are tested against).
    Cpu,
    /// WGSL kernels on a wgpu device.
    Gpu(Arc<Gpu>),
}

impl Backend {
    /// `gpu` (the shared device: a real GPU, else lavapipe) or `cpu`.
    pub fn from_name(name: &str) -> Result<Backend> {
        match name {
            "cpu" => Ok(Backend::Cpu),
            "gpu" => Ok(Backend::Gpu(Gpu::shared()?)),
            other => bail!("unknown backend '{other}' (use gpu or cpu)"),
        }
    }
    pub fn describe(&self) -> String {
        match self {
            Backend::Cpu => format!("cpu ({} threads)", rayon::current_num_threads()),
            Backend::Gpu(g) => format!("gpu: {}", g.name()),
        }
    }
    pub fn is_gpu(&self) -> bool {
        matches!(self, Backend::Gpu(_))
    }
    /// A GPU backend on a software Vulkan adapter (lavapipe and other `DeviceType::Cpu`
    /// devices): correct, but much slower than the CPU backend on the same cores.
    pub fn is_software_gpu(&self) -> bool {
        matches!(self, Backend::Gpu(g) if g.info.device_type == wgpu::DeviceType::Cpu)
    }
    /// A one-line notice for commands that run the network: on a software adapter, say so
    /// and point at `--backend cpu`.
    pub fn software_notice(&self) -> Option<String> {
        match self {
            Backend::Gpu(g) if self.is_software_gpu() => Some(format!(
                "note: the gpu backend is running on {}, a software Vulkan device (no hardware GPU was found or chosen): results are the same, but the network takes minutes per 640x480 frame there; --backend cpu is several times faster on this machine",
                g.info.name
            )),
            _ => None,
        }
    }
}
