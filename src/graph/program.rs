//! A compiled graph for one backend, with one interface for both.

use super::cpu::{Groups, Prep};
use super::gpu::GpuProgram;
use super::{Graph, TensorId, TensorKind};
use crate::backend::Backend;
use crate::bail;
use crate::error::Result;
use crate::tensor::Tensor;
use std::collections::HashMap;
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct CompileOptions {
    /// GPU: place values with disjoint lifetimes in shared memory (the memory plan: ranges of
    /// a few arena buffers); false: every value gets a buffer of its own.
    pub reuse: bool,
    /// GPU only: guard words after every activation buffer, sentinel fill before runs (op
    /// tests, with `reuse: false` so that every value is checked).
    pub guard: bool,
    /// Tensors to keep readable after a run, besides the graph outputs.
    pub keep: Vec<TensorId>,
    /// GPU only: cap on each arena buffer (default: the adapter's max buffer size); a plan
    /// that needs more opens further arenas.
    pub max_arena_bytes: Option<u64>,
    /// GPU only: the kernel family and precision (resolved on the adapter when compiling; a
    /// policy it cannot run is an error). The CPU backend ignores it.
    pub kernels: crate::gpu::KernelPolicy,
    /// GPU only: measured convolution configurations for this adapter (`bicmp tune`'s cache,
    /// loaded at the CLI edge by [`crate::tune::load_for`]); `None`: the adapter class's
    /// defaults. Entries that the adapter or the policy cannot run are not used.
    pub tuning: Option<Arc<crate::tune::TuneTable>>,
    /// CPU only: let ops derive data from their constants once, at compile time, and run
    /// their fast paths on it ([`super::Op::cpu_prepare`]: the Winograd convolutions); false:
    /// every op runs its reference path (the direct convolutions; before/after measurements).
    pub cpu_prepare: bool,
    /// CPU only, with `cpu_prepare`: prepare in every run (the default) instead of once at
    /// compile time, each prepared value made when the first node that uses it runs and
    /// dropped after the last ([`super::cpu::Prep::PerRun`]). The program then holds no
    /// transformed weights between runs or outside the layers that use them (296 MiB at
    /// any input size: 887 -> 590 MiB peak resident set at 480x640, benches/README.md) and
    /// redoes the transforms in each run (what compiling took, ~0.2-0.5 s, once per
    /// forward). Results are bit-identical either way.
    pub cpu_prepare_per_run: bool,
    /// GPU only, with `reuse`: producers write the inputs of a concatenation in place, inside
    /// its output, where the memory plan allows it ([`super::plan::lifetimes_in_place`]), so
    /// the concatenation copies only the rest; false: every input is copied (before/after
    /// measurements and tests). Results are bit-identical either way.
    pub concat_in_place: bool,
}

impl Default for CompileOptions {
    fn default() -> Self {
        CompileOptions {
            reuse: true,
            guard: false,
            keep: Vec::new(),
            max_arena_bytes: None,
            kernels: Default::default(),
            tuning: None,
            cpu_prepare: true,
            cpu_prepare_per_run: true,
            concat_in_place: true,
        }
    }
}

#[derive(Clone, Debug, Default)]
pub struct ProgramStats {
    /// Bytes of activation buffers. GPU: the memory plan's total (arena buffers). CPU: the peak
    /// live tensor bytes of the last run, every tensor being freed after its last reader (not
    /// counted: the program's own copy of the inputs, kept for the next run, and temporaries
    /// inside an op).
    pub activation_bytes: u64,
    /// Lower bound: largest sum of simultaneously live values.
    pub live_peak_bytes: u64,
    pub constant_bytes: u64,
    /// CPU: bytes of what the ops prepared ([`super::Op::cpu_prepare`]: transformed weights):
    /// at compile time, all of it (counted once per shared value); per run
    /// (`cpu_prepare_per_run`), the most held at once in the last run; 0 on the GPU.
    pub prepared_bytes: u64,
    /// CPU, preparing at compile time: bytes of the graph constants that only prepared nodes
    /// read (the raw weights of the Winograd layers, which a CPU run does not touch); else 0.
    pub prepared_raw_bytes: u64,
    /// CPU: the most bytes the executor's buffer pool held during the last run.
    pub pool_peak_bytes: u64,
    /// CPU: how many times the last run gave malloc's freed heap memory back
    /// ([`super::cpu`]'s module docs).
    pub heap_trims: usize,
    pub dispatches: usize,
    /// GPU: bytes of activations the nodes read and write per run (see
    /// [`super::plan::PlanReport::traffic_bytes`]); 0 on the CPU.
    pub traffic_bytes: u64,
    /// GPU: concatenation inputs their producers write in place; 0 on the CPU.
    pub in_place_values: usize,
    pub pipelines: usize,
    /// GPU: distinct convolution shapes, and how many a tuning cache's entry served.
    pub conv_shapes: usize,
    pub conv_shapes_tuned: usize,
}

enum Inner {
    Cpu {
        inputs: HashMap<TensorId, Tensor>,
        /// What the nodes run with (prepared at compile time, in each run, or nothing).
        prepared: Prep,
        values: HashMap<TensorId, Tensor>,
        peak: u64,
        pool_peak: u64,
        heap_trims: usize,
        /// Prep::PerRun: the most bytes of prepared values held at once in the last run.
        prepared_peak: u64,
    },
    Gpu(GpuProgram),
}

/// Bytes of the distinct prepared values (a value shared by several nodes counts once).
fn prepared_bytes(graph: &Graph, prepared: &[Option<super::Prepared>]) -> u64 {
    let mut seen = std::collections::HashSet::new();
    graph
        .nodes
        .iter()
        .zip(prepared)
        .filter_map(|(n, p)| p.as_ref().map(|p| (n, p)))
        .filter(|(_, p)| seen.insert(Arc::as_ptr(p) as *const () as usize))
        .map(|(n, p)| n.op.cpu_prepared_bytes(p))
        .sum()
}

/// Constants that a CPU run never reads: every node reading them runs prepared and does not
/// read that input ([`super::Op::cpu_prepared_reads`]). Empty `prepared`: none.
pub(super) fn unread_constants(graph: &Graph, prepared: &[Option<super::Prepared>]) -> Vec<bool> {
    let mut unread: Vec<bool> = graph
        .tensors
        .iter()
        .map(|t| !prepared.is_empty() && matches!(t.kind, TensorKind::Constant(_)))
        .collect();
    for (ni, n) in graph.nodes.iter().enumerate() {
        let p = prepared.get(ni).and_then(Option::as_ref);
        for (k, &i) in n.inputs.iter().enumerate() {
            if p.is_none() || n.op.cpu_prepared_reads(k) {
                unread[i.idx()] = false;
            }
        }
    }
    unread
}

fn prepared_raw_bytes(graph: &Graph, prepared: &[Option<super::Prepared>]) -> u64 {
    unread_constants(graph, prepared)
        .iter()
        .zip(&graph.tensors)
        .filter(|(u, _)| **u)
        .map(|(_, t)| t.bytes())
        .sum()
}

pub struct Program {
    graph: Arc<Graph>,
    /// The graph the backend runs: `graph` itself, or its f16 lowering
    /// ([`super::precision::lower_f16`]: the same tensor ids, casts added).
    exec: Arc<Graph>,
    /// Per node of `exec`: the node of `graph` it belongs to (`None`: the same nodes).
    origin: Option<Vec<usize>>,
    keep: Vec<TensorId>,
    inner: Inner,
}

impl Program {
    pub fn compile(backend: &Backend, graph: Arc<Graph>, opts: CompileOptions) -> Result<Program> {
        let (mut exec, mut origin) = (graph.clone(), None);
        if let Backend::Gpu(gpu) = backend {
            if let Some(l) = super::precision::lowered_for(gpu, &graph, &opts)? {
                exec = Arc::new(l.graph);
                origin = Some(l.origin);
            }
        }
        let inner = match backend {
            Backend::Cpu => Inner::Cpu {
                inputs: HashMap::new(),
                prepared: match (opts.cpu_prepare, opts.cpu_prepare_per_run) {
                    (false, _) => Prep::Off,
                    (true, false) => Prep::Kept(Groups::of(&graph).prepare_all(&graph)),
                    (true, true) => Prep::PerRun(Groups::of(&graph)),
                },
                values: HashMap::new(),
                peak: 0,
                pool_peak: 0,
                heap_trims: 0,
                prepared_peak: 0,
            },
            Backend::Gpu(gpu) => Inner::Gpu(GpuProgram::compile(gpu.clone(), &exec, &opts)?),
        };
        Ok(Program {
            graph,
            exec,
            origin,
            keep: opts.keep,
            inner,
        })
    }

    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// The graph the backend runs: [`Program::graph`], or in an f16 GPU program its lowering
    /// (every tensor's storage type set, casts inserted; see [`super::precision`]).
    pub fn executed_graph(&self) -> &Graph {
        &self.exec
    }

    pub fn gpu_program(&self) -> Option<&GpuProgram> {
        match &self.inner {
            Inner::Gpu(p) => Some(p),
            Inner::Cpu { .. } => None,
        }
    }

    pub fn set_input(&mut self, id: TensorId, t: &Tensor) -> Result<()> {
        self.graph.check_input(id, &t.shape)?;
        match &mut self.inner {
            Inner::Cpu { inputs, .. } => {
                inputs.insert(id, t.clone());
            }
            Inner::Gpu(p) => p.set_input(id, &t.data)?,
        }
        Ok(())
    }

    /// [`Self::set_input`], moving `t` into the program on the CPU (no copy).
    pub fn set_input_owned(&mut self, id: TensorId, t: Tensor) -> Result<()> {
        self.graph.check_input(id, &t.shape)?;
        match &mut self.inner {
            Inner::Cpu { inputs, .. } => {
                inputs.insert(id, t);
            }
            Inner::Gpu(p) => p.set_input(id, &t.data)?,
        }
        Ok(())
    }

    /// Set an input from a tensor on the device (see [`crate::gpu::DeviceTensor`]): a
    /// device-to-device copy, no CPU round trip (GPU backend only).
    pub fn set_input_device(&mut self, id: TensorId, t: &crate::gpu::DeviceTensor) -> Result<()> {
        self.graph.check_input(id, &t.shape)?;
        match &mut self.inner {
            Inner::Gpu(p) => p.set_input_buffer(id, &t.buffer),
            Inner::Cpu { .. } => bail!(
                "input '{}': a device tensor cannot feed the CPU backend (read it back first)",
                self.graph.tensors[id.idx()].name
            ),
        }
    }

    /// A CPU run: every node's CPU implementation in order (`observe` sees each node's
    /// outputs); the values and the peak are kept. Returns the seconds of every node.
    fn run_cpu(
        &mut self,
        observe: Option<&mut dyn FnMut(usize, &[(TensorId, &Tensor)])>,
    ) -> Result<Vec<f64>> {
        let Inner::Cpu {
            inputs,
            prepared,
            values,
            peak,
            pool_peak,
            heap_trims,
            prepared_peak,
        } = &mut self.inner
        else {
            bail!("internal: a CPU run of a GPU program");
        };
        let r = super::cpu::run(&self.graph, inputs, prepared, &self.keep, observe)?;
        *values = r.values;
        *peak = r.peak_bytes;
        *pool_peak = r.pool_peak_bytes;
        *heap_trims = r.heap_trims;
        *prepared_peak = r.prepared_peak_bytes;
        Ok(r.node_seconds)
    }

    /// Run the forward pass.
    pub fn run(&mut self) -> Result<()> {
        match &mut self.inner {
            Inner::Cpu { .. } => self.run_cpu(None).map(|_| ()),
            Inner::Gpu(p) => p.run(),
        }
    }

    /// Debug mode: run step by step and hand every tensor in `want` to `sink` as soon as it
    /// has been produced (so the memory plan is unchanged).
    pub fn run_observed(
        &mut self,
        want: &[TensorId],
        sink: &mut dyn FnMut(TensorId, Tensor),
    ) -> Result<()> {
        let graph = self.exec.clone();
        match &mut self.inner {
            Inner::Cpu { .. } => {
                let mut obs = |_: usize, outs: &[(TensorId, &Tensor)]| {
                    for (id, t) in outs {
                        if want.contains(id) {
                            sink(*id, (*t).clone());
                        }
                    }
                };
                self.run_cpu(Some(&mut obs)).map(|_| ())
            }
            Inner::Gpu(p) => p.run_nodes(|ni| {
                for &o in &graph.nodes[ni].outputs {
                    if want.contains(&o) {
                        let data = p.read(o)?;
                        sink(
                            o,
                            Tensor {
                                shape: graph.shape(o).to_vec(),
                                data,
                            },
                        );
                    }
                }
                Ok(())
            }),
        }
    }

    /// Run once and time every node (GPU: timestamp queries where available, one pass per
    /// node; CPU: wall clock). Returns seconds per node, in graph order (an f16 program's
    /// casts count to the node that reads them).
    pub fn profile(&mut self) -> Result<Vec<f64>> {
        let t = match &mut self.inner {
            Inner::Cpu { .. } => self.run_cpu(None)?,
            Inner::Gpu(p) => p.profile()?,
        };
        Ok(match &self.origin {
            None => t,
            Some(origin) => {
                let mut out = vec![0.0; self.graph.nodes.len()];
                for (s, &o) in t.iter().zip(origin) {
                    out[o] += s;
                }
                out
            }
        })
    }

    /// Read an output (or kept) tensor after a run.
    pub fn read(&self, id: TensorId) -> Result<Tensor> {
        let shape = self.graph.shape(id).to_vec();
        if !self.graph.outputs.contains(&id)
            && !self.keep.contains(&id)
            && !matches!(self.graph.tensors[id.idx()].kind, TensorKind::Input)
        {
            bail!(
                "tensor '{}' is not an output of the program (mark it or keep it)",
                self.graph.name(id)
            );
        }
        match &self.inner {
            Inner::Cpu { values, inputs, .. } => {
                match values.get(&id).or_else(|| inputs.get(&id)) {
                    Some(t) => Ok(t.clone()),
                    None => bail!(
                        "tensor '{}' has not been computed (run first)",
                        self.graph.name(id)
                    ),
                }
            }
            Inner::Gpu(p) => {
                // The memory plan reuses an input's range after its last reader: after a run
                // it may hold another value, so only outputs and kept inputs read back.
                if !self.graph.outputs.contains(&id) && !self.keep.contains(&id) {
                    bail!(
                        "input '{}' cannot be read back from the GPU program: its memory is reused after its last reader (keep it with CompileOptions::keep)",
                        self.graph.name(id)
                    );
                }
                Ok(Tensor {
                    shape,
                    data: p.read(id)?,
                })
            }
        }
    }

    pub fn stats(&self) -> ProgramStats {
        match &self.inner {
            Inner::Cpu {
                peak,
                pool_peak,
                heap_trims,
                prepared,
                prepared_peak,
                ..
            } => ProgramStats {
                activation_bytes: *peak,
                live_peak_bytes: *peak,
                constant_bytes: self.graph.constant_bytes(),
                prepared_bytes: match prepared {
                    Prep::Kept(p) => prepared_bytes(&self.graph, p),
                    Prep::PerRun(_) => *prepared_peak,
                    Prep::Off => 0,
                },
                prepared_raw_bytes: match prepared {
                    Prep::Kept(p) => prepared_raw_bytes(&self.graph, p),
                    _ => 0,
                },
                pool_peak_bytes: *pool_peak,
                heap_trims: *heap_trims,
                dispatches: self.graph.nodes.len(),
                traffic_bytes: 0,
                in_place_values: 0,
                pipelines: 0,
                conv_shapes: 0,
                conv_shapes_tuned: 0,
            },
            Inner::Gpu(p) => ProgramStats {
                activation_bytes: p.stats.activation_bytes,
                live_peak_bytes: p.stats.live_peak_bytes,
                constant_bytes: p.stats.constant_bytes,
                prepared_bytes: 0,
                prepared_raw_bytes: 0,
                pool_peak_bytes: 0,
                heap_trims: 0,
                dispatches: p.stats.dispatches,
                traffic_bytes: p.stats.traffic_bytes,
                in_place_values: p.stats.in_place_values,
                pipelines: p.stats.pipelines,
                conv_shapes: p.stats.conv_shapes,
                conv_shapes_tuned: p.stats.conv_shapes_tuned,
            },
        }
    }
}
