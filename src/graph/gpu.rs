//! GPU executor. `GpuProgram::compile` turns a graph into a flat schedule of dispatches
//! (pipeline, prepared bind group, workgroup counts) over buffers from the memory plan; a run
//! encodes them all into one compute pass and one submission, with no readback in between.
//! Debug runs submit node by node so any intermediate can be read back.
//!
//! Memory: every activation value (graph inputs, node outputs, scratch buffers) is a range
//! `(arena, offset, size)` of one of a few large "arena" buffers, placed by the memory plan
//! ([`plan`]) so that values live at the same time never overlap; kernels see their range as a
//! binding starting at 0 (sizes come from their parameters, never from `arrayLength`). Inputs
//! and outputs live in the arenas like every other value: `set_input`, `set_input_buffer` and
//! `read` use their offsets. An input's range is reused once its last reader has run, so inputs
//! must be set before every run. Constants keep one buffer each. With `reuse == false` (the op
//! tests) every value gets its own buffer, followed by guard words when `guard` is set.

use super::plan::{self, Interval, MemoryPlan, PlanLimits};
use super::{BufRef, CompileOptions, GpuIo, GpuTensor, Graph, TensorId, TensorKind};
use crate::error::Result;
use crate::gpu::{fmt_bytes, Gpu, Kernel};
use crate::tensor::shape_str;
use crate::{bail, err};
use std::num::NonZeroU64;
use std::sync::Arc;

/// Words of uniform parameters each dispatch may use (one 256-byte slot).
pub const MAX_PARAM_WORDS: usize = 64;
const UNIFORM_SLOT: u64 = 256;
/// Guard words appended after every buffer in guard mode, and their pattern.
pub const GUARD_WORDS: usize = 64;
pub const GUARD_PATTERN: u32 = 0x7fc0_beef;
/// Pattern written into every buffer before a guarded run (a NaN: unwritten outputs show up).
pub const SENTINEL: u32 = 0x7fc0_dead;

struct PendingStep {
    node: usize,
    /// `None` when only planning ([`plan_report`]).
    pipeline: Option<wgpu::ComputePipeline>,
    label: &'static str,
    params: Vec<u32>,
    bindings: Vec<BufRef>,
    /// The kernel's storage bindings as `(binding, read_only)`.
    access: Arc<[(u32, bool)]>,
    workgroups: [u32; 3],
}

struct Step {
    node: usize,
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    workgroups: [u32; 3],
}

/// Handed to `Op::gpu`: records the dispatches of one node.
pub struct Encoder<'a> {
    gpu: &'a Gpu,
    node: usize,
    node_name: &'a str,
    dummy: BufRef,
    steps: &'a mut Vec<PendingStep>,
    /// Create the pipelines (false: only record bindings, for planning).
    pipelines: bool,
}

impl<'a> Encoder<'a> {
    pub fn gpu(&self) -> &Gpu {
        self.gpu
    }
    pub fn limits(&self) -> &wgpu::Limits {
        &self.gpu.limits
    }
    /// A small buffer to bind where a kernel's optional input is absent.
    pub fn dummy(&self) -> BufRef {
        self.dummy
    }
    pub fn node_name(&self) -> &str {
        self.node_name
    }

    /// Record one dispatch: binding 0 = `params` (uniform), bindings 1.. = `bindings`.
    /// A dispatch with zero workgroups in any dimension is skipped.
    pub fn dispatch(
        &mut self,
        k: &Kernel,
        params: &[u32],
        bindings: &[BufRef],
        workgroups: [u32; 3],
    ) -> Result<()> {
        if params.len() > MAX_PARAM_WORDS {
            bail!(
                "node '{}': {} parameter words, over {MAX_PARAM_WORDS}",
                self.node_name,
                params.len()
            );
        }
        let maxd = self.gpu.limits.max_compute_workgroups_per_dimension;
        if workgroups.iter().any(|&w| w > maxd) {
            bail!(
                "node '{}': dispatch {:?} exceeds {maxd} workgroups per dimension",
                self.node_name,
                workgroups
            );
        }
        if bindings.len() as u32 > self.gpu.limits.max_storage_buffers_per_shader_stage {
            bail!(
                "node '{}': {} storage bindings, over the adapter limit",
                self.node_name,
                bindings.len()
            );
        }
        if workgroups.contains(&0) {
            return Ok(());
        }
        let ctx = |e: crate::Error| e.context(format!("node '{}'", self.node_name));
        let pipeline = match self.pipelines {
            true => Some(self.gpu.pipeline(k).map_err(ctx)?),
            false => None,
        };
        let access = self.gpu.storage_access(k).map_err(ctx)?;
        self.steps.push(PendingStep {
            node: self.node,
            pipeline,
            label: k.entry,
            params: params.to_vec(),
            bindings: bindings.to_vec(),
            access,
            workgroups,
        });
        Ok(())
    }
}

/// Memory and schedule statistics of a compiled program.
#[derive(Clone, Debug, Default)]
pub struct GpuStats {
    /// Bytes of the activation buffers (the memory plan's total, guard words not counted).
    pub activation_bytes: u64,
    /// Lower bound: the largest sum of simultaneously live values.
    pub live_peak_bytes: u64,
    pub constant_bytes: u64,
    /// Activation buffers (arenas; one per value without reuse).
    pub arenas: usize,
    /// All buffers: arenas, constants and the dummy.
    pub buffers: usize,
    pub dispatches: usize,
    pub pipelines: usize,
}

/// A value's range of a buffer. `size == None`: the whole buffer (constants, the dummy).
#[derive(Clone, Copy, Debug)]
struct View {
    buffer: usize,
    offset: u64,
    size: Option<NonZeroU64>,
}

pub struct GpuProgram {
    gpu: Arc<Gpu>,
    buffers: Vec<wgpu::Buffer>,
    /// Data words of each buffer (guard words, if any, follow).
    buffer_words: Vec<usize>,
    /// What each `BufRef` designates.
    views: Vec<View>,
    tensor_buf: Vec<Option<BufRef>>,
    tensor_numel: Vec<usize>,
    tensor_names: Vec<String>,
    node_names: Vec<String>,
    steps: Vec<Step>,
    guard: bool,
    /// Buffers [0, n_arenas) hold the activations; constants and the dummy follow.
    n_arenas: usize,
    pub stats: GpuStats,
}

/// The dispatches of a graph, recorded with `BufRef(k)` = value `k` of its [`Lifetimes`],
/// then the constants, then the dummy.
struct Recorded {
    pending: Vec<PendingStep>,
    /// Uploaded constants (empty when only planning) and their words.
    constants: Vec<(wgpu::Buffer, usize)>,
    constant_bytes: u64,
    tensor_buf: Vec<Option<BufRef>>,
}

/// Record every node's dispatches. With `build`, constants are uploaded and pipelines created;
/// without, only the bindings and their access modes are recorded (for planning).
fn record(gpu: &Arc<Gpu>, g: &Graph, lt: &Lifetimes, build: bool) -> Result<Recorded> {
    let max_bind = gpu.limits.max_storage_buffer_binding_size;
    let nv = lt.intervals.len();
    let mut tensor_buf: Vec<Option<BufRef>> = vec![None; g.tensors.len()];
    for (k, o) in lt.owner.iter().enumerate() {
        if let Owner::Tensor(ti) = o {
            tensor_buf[*ti] = Some(BufRef(k));
        }
    }
    // Constants: uploaded once, in the layout each consumer asks for (raw unless the op
    // re-lays it out, e.g. packed conv weights); a layout shared by several nodes (the
    // update blocks' 6 iterations) is uploaded once.
    let mut constants = Vec::new();
    let mut n_constants = 0;
    let mut constant_bytes = 0;
    let mut uploaded: std::collections::HashMap<(usize, String), BufRef> =
        std::collections::HashMap::new();
    let mut input_buf: Vec<Vec<(BufRef, bool)>> = Vec::with_capacity(g.nodes.len());
    for n in &g.nodes {
        let mut bufs = Vec::with_capacity(n.inputs.len());
        for (k, &i) in n.inputs.iter().enumerate() {
            let t = &g.tensors[i.idx()];
            let TensorKind::Constant(c) = &t.kind else {
                let b = tensor_buf[i.idx()]
                    .ok_or_else(|| err!("node '{}': input '{}' has no buffer", n.name, t.name))?;
                bufs.push((b, false));
                continue;
            };
            let (key, data) = match n.op.gpu_constant_layout(k, c, gpu) {
                Some((key, data)) => (key, Some(data)),
                None => (String::new(), None),
            };
            if let Some(&b) = uploaded.get(&(i.idx(), key.clone())) {
                bufs.push((b, data.is_some()));
                continue;
            }
            let values = data.as_deref().unwrap_or(&c.data);
            let bytes = values.len() as u64 * 4;
            if bytes > max_bind {
                bail!(
                    "constant '{}' {} is {}, over this adapter's max storage binding size of {}",
                    t.name,
                    shape_str(&t.shape),
                    fmt_bytes(bytes),
                    fmt_bytes(max_bind)
                );
            }
            let b = BufRef(nv + n_constants);
            n_constants += 1;
            if build {
                constants.push((gpu.upload(&t.name, values)?, values.len()));
            }
            constant_bytes += bytes;
            uploaded.insert((i.idx(), key), b);
            if data.is_none() {
                tensor_buf[i.idx()] = Some(b);
            }
            bufs.push((b, data.is_some()));
        }
        input_buf.push(bufs);
    }
    let dummy = BufRef(nv + n_constants);
    let mut pending: Vec<PendingStep> = Vec::new();
    for (ni, n) in g.nodes.iter().enumerate() {
        let outputs = n
            .outputs
            .iter()
            .map(|&o| {
                Ok(GpuTensor {
                    buf: tensor_buf[o.idx()]
                        .ok_or_else(|| err!("node '{}': output has no buffer", n.name))?,
                    shape: g.shape(o).to_vec(),
                    relaid: false,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let io = GpuIo {
            inputs: n
                .inputs
                .iter()
                .zip(&input_buf[ni])
                .map(|(&i, &(buf, relaid))| GpuTensor {
                    buf,
                    shape: g.shape(i).to_vec(),
                    relaid,
                })
                .collect(),
            outputs,
            scratch: lt.scratch_of[ni].iter().map(|&k| BufRef(k)).collect(),
        };
        let mut enc = Encoder {
            gpu,
            node: ni,
            node_name: &n.name,
            dummy,
            steps: &mut pending,
            pipelines: build,
        };
        n.op.gpu(&mut enc, &io).map_err(|e| {
            if e.0.contains(&n.name) {
                e
            } else {
                e.context(format!("node '{}' ({})", n.name, n.op.kind()))
            }
        })?;
    }
    Ok(Recorded {
        pending,
        constants,
        constant_bytes,
        tensor_buf,
    })
}

/// Pairs of values that one dispatch binds with different access (one read-only, one
/// read-write): WebGPU forbids that for one buffer, so they must be in different arenas.
fn conflicts(g: &Graph, lt: &Lifetimes, pending: &[PendingStep]) -> Result<Vec<(usize, usize)>> {
    let nv = lt.intervals.len();
    let mut out = Vec::new();
    let (mut ro, mut rw) = (Vec::new(), Vec::new());
    for p in pending {
        ro.clear();
        rw.clear();
        for (i, b) in p.bindings.iter().enumerate() {
            if b.0 >= nv {
                continue; // a constant or the dummy: a buffer of its own
            }
            let binding = i as u32 + 1;
            if let Ok(j) = p.access.binary_search_by_key(&binding, |&(b, _)| b) {
                if p.access[j].1 {
                    ro.push(b.0);
                } else {
                    rw.push(b.0);
                }
            }
        }
        for &r in &ro {
            for &w in &rw {
                if r == w {
                    bail!(
                        "node '{}': kernel {} binds {} both read-only and read-write",
                        g.nodes[p.node].name,
                        p.label,
                        owner_name(g, lt.owner[r])
                    );
                }
                out.push((r.min(w), r.max(w)));
            }
        }
    }
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// Bytes a value occupies in its arena and its binding size: its bytes rounded up to 16, at
/// least 16 (a binding is never empty, and `array<vec4<f32>>` views of a tensor whose length
/// is not a multiple of 4 keep their last vector in bounds).
fn binding_bytes(bytes: u64) -> u64 {
    bytes.max(16).div_ceil(16) * 16
}

fn guard_bytes(guard: bool) -> u64 {
    if guard {
        GUARD_WORDS as u64 * 4
    } else {
        0
    }
}

/// The memory plan of `lt` within the adapter's limits (see the module docs).
fn memory_plan(
    limits: &wgpu::Limits,
    g: &Graph,
    lt: &Lifetimes,
    conflicts: &[(usize, usize)],
    opts: &CompileOptions,
) -> Result<(MemoryPlan, PlanLimits)> {
    let padded: Vec<Interval> = lt
        .intervals
        .iter()
        .map(|v| Interval {
            bytes: binding_bytes(v.bytes),
            ..*v
        })
        .collect();
    let align = (limits.min_storage_buffer_offset_alignment as u64).max(16);
    if !opts.reuse {
        return Ok((
            plan::separate(&padded),
            PlanLimits {
                align,
                max_arena: u64::MAX,
            },
        ));
    }
    // Gpu::storage_buffer rounds sizes up to 16: keep arena + guard words under the limit.
    let mut cap = limits
        .max_buffer_size
        .saturating_sub(guard_bytes(opts.guard))
        / 16
        * 16;
    if let Some(c) = opts.max_arena_bytes {
        cap = cap.min(c);
    }
    let pl = PlanLimits {
        align,
        max_arena: cap,
    };
    let mp = plan::plan(&padded, conflicts, pl).map_err(|plan::TooLarge(i)| {
        err!(
            "{} of {} does not fit in an activation buffer of at most {} (max buffer size {})",
            owner_name(g, lt.owner[i]),
            fmt_bytes(lt.intervals[i].bytes),
            fmt_bytes(cap),
            fmt_bytes(limits.max_buffer_size)
        )
    })?;
    plan::verify(&padded, conflicts, &mp, pl)
        .map_err(|e| err!("internal: bad memory plan: {e}"))?;
    Ok((mp, pl))
}

impl GpuProgram {
    /// Compile `g` with `opts` (see [`CompileOptions`] and the module docs). Tensors in
    /// `opts.keep` stay readable after a run, like the graph outputs.
    pub fn compile(gpu: Arc<Gpu>, g: &Graph, opts: &CompileOptions) -> Result<GpuProgram> {
        // 1. Lifetimes, dispatches (with value indices as buffer handles), the memory plan.
        let lt = lifetimes(g, &opts.keep, gpu.limits.max_storage_buffer_binding_size)?;
        let nv = lt.intervals.len();
        let rec = record(&gpu, g, &lt, true)?;
        let conflicts = conflicts(g, &lt, &rec.pending)?;
        let (mp, _) = memory_plan(&gpu.limits, g, &lt, &conflicts, opts)?;
        // 2. Buffers: arenas, then constants, then the dummy; a view per handle.
        let extra = guard_bytes(opts.guard);
        let mut buffers = Vec::new();
        let mut buffer_words = Vec::new();
        for (a, &b) in mp.arena_bytes.iter().enumerate() {
            // Without reuse the guard words follow the value's own bytes.
            let data = if opts.reuse { b } else { lt.intervals[a].bytes };
            buffers.push(gpu.storage_buffer(&format!("arena{a}"), b.max(data + extra))?);
            buffer_words.push((data / 4) as usize);
        }
        let n_arenas = buffers.len();
        let mut views: Vec<View> = lt
            .intervals
            .iter()
            .zip(&mp.place)
            .map(|(v, p)| View {
                buffer: p.arena,
                offset: p.offset,
                size: NonZeroU64::new(binding_bytes(v.bytes)),
            })
            .collect();
        for (buf, words) in rec.constants {
            views.push(View {
                buffer: buffers.len(),
                offset: 0,
                size: None,
            });
            buffers.push(buf);
            buffer_words.push(words);
        }
        views.push(View {
            buffer: buffers.len(),
            offset: 0,
            size: None,
        });
        buffers.push(gpu.storage_buffer("dummy", 16)?);
        buffer_words.push(4);
        debug_assert_eq!(views.len(), buffers.len() - n_arenas + nv);
        // 3. One uniform buffer for all parameters, then the bind groups.
        let pending = rec.pending;
        let mut words: Vec<u32> = Vec::with_capacity(pending.len() * 64);
        for p in &pending {
            let mut w = p.params.clone();
            w.resize(UNIFORM_SLOT as usize / 4, 0);
            words.extend(w);
        }
        if words.is_empty() {
            words.resize(64, 0);
        }
        let uniform = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: (words.len() * 4) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        gpu.queue
            .write_buffer(&uniform, 0, bytemuck::cast_slice(&words));
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut steps = Vec::with_capacity(pending.len());
        for (k, p) in pending.into_iter().enumerate() {
            let Some(pipeline) = p.pipeline else {
                bail!("internal: dispatch {} recorded without a pipeline", p.label);
            };
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &uniform,
                    offset: k as u64 * UNIFORM_SLOT,
                    size: NonZeroU64::new(UNIFORM_SLOT),
                }),
            }];
            for (i, b) in p.bindings.iter().enumerate() {
                let v = views[b.0];
                entries.push(wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &buffers[v.buffer],
                        offset: v.offset,
                        size: v.size,
                    }),
                });
            }
            let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(p.label),
                layout: &pipeline.get_bind_group_layout(0),
                entries: &entries,
            });
            steps.push(Step {
                node: p.node,
                pipeline,
                bind_group,
                workgroups: p.workgroups,
            });
        }
        if let Some(e) = pollster::block_on(scope.pop()) {
            let first = e.to_string();
            bail!(
                "GPU program setup failed: {}",
                first.lines().next().unwrap_or("")
            );
        }
        let stats = GpuStats {
            activation_bytes: mp.total_bytes(),
            live_peak_bytes: plan::live_peak(&lt.intervals),
            constant_bytes: rec.constant_bytes,
            arenas: n_arenas,
            buffers: buffers.len(),
            dispatches: steps.len(),
            pipelines: gpu.pipeline_count(),
        };
        Ok(GpuProgram {
            gpu,
            buffers,
            buffer_words,
            views,
            tensor_buf: rec.tensor_buf,
            tensor_numel: g.tensors.iter().map(|t| t.numel()).collect(),
            tensor_names: g.tensors.iter().map(|t| t.name.clone()).collect(),
            node_names: g.nodes.iter().map(|n| n.name.clone()).collect(),
            steps,
            guard: opts.guard,
            n_arenas,
            stats,
        })
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// The buffer and byte offset of a tensor.
    fn view_of(&self, id: TensorId) -> Result<(&wgpu::Buffer, u64)> {
        let b = self
            .tensor_buf
            .get(id.idx())
            .copied()
            .flatten()
            .ok_or_else(|| err!("tensor id {} has no buffer", id.0))?;
        let v = self.views[b.0];
        Ok((&self.buffers[v.buffer], v.offset))
    }

    /// Upload an input tensor (call before every run: an input's memory is reused once its
    /// last reader has run).
    pub fn set_input(&self, id: TensorId, data: &[f32]) -> Result<()> {
        let n = self.tensor_numel[id.idx()];
        if data.len() != n {
            bail!(
                "input '{}' needs {n} values, got {}",
                self.tensor_names[id.idx()],
                data.len()
            );
        }
        let (buf, offset) = self.view_of(id)?;
        if !data.is_empty() {
            self.gpu
                .queue
                .write_buffer(buf, offset, bytemuck::cast_slice(data));
        }
        Ok(())
    }

    /// Copy an input from a device buffer (e.g. an event representation made on the GPU):
    /// no CPU round trip. `src` must hold at least the input's values.
    pub fn set_input_buffer(&self, id: TensorId, src: &wgpu::Buffer) -> Result<()> {
        let n = self.tensor_numel[id.idx()];
        let bytes = n as u64 * 4;
        if src.size() < bytes {
            bail!(
                "input '{}' needs {n} values, the device buffer holds {}",
                self.tensor_names[id.idx()],
                src.size() / 4
            );
        }
        let (buf, offset) = self.view_of(id)?;
        let mut enc = self.gpu.device.create_command_encoder(&Default::default());
        if bytes > 0 {
            enc.copy_buffer_to_buffer(src, 0, buf, offset, bytes);
        }
        self.gpu.queue.submit([enc.finish()]);
        Ok(())
    }

    /// Read a tensor back (only meaningful for outputs/kept tensors after `run`, or for the
    /// outputs of the node just run in `run_nodes`).
    pub fn read(&self, id: TensorId) -> Result<Vec<f32>> {
        let (buf, offset) = self.view_of(id)?;
        self.gpu
            .read_f32(buf, (offset / 4) as usize, self.tensor_numel[id.idx()])
    }

    fn encode(&self, enc: &mut wgpu::CommandEncoder, steps: &[Step]) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("forward"),
            timestamp_writes: None,
        });
        for s in steps {
            pass.set_pipeline(&s.pipeline);
            pass.set_bind_group(0, &s.bind_group, &[]);
            pass.dispatch_workgroups(s.workgroups[0], s.workgroups[1], s.workgroups[2]);
        }
    }

    /// Run the whole schedule: one compute pass, one submission; waits for completion.
    pub fn run(&self) -> Result<()> {
        let scope = self
            .gpu
            .device
            .push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = self.gpu.device.create_command_encoder(&Default::default());
        self.encode(&mut enc, &self.steps);
        self.gpu.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            bail!(
                "GPU run failed: {}",
                e.to_string().lines().next().unwrap_or("")
            );
        }
        self.gpu.wait()?;
        self.gpu.check_errors("the forward pass")
    }

    /// Run node by node (one submission each); `after(node_index)` runs once each node's
    /// work has finished, so it can read that node's outputs.
    pub fn run_nodes(&self, mut after: impl FnMut(usize) -> Result<()>) -> Result<()> {
        let mut k = 0;
        for ni in 0..self.node_names.len() {
            let start = k;
            while k < self.steps.len() && self.steps[k].node == ni {
                k += 1;
            }
            let mut enc = self.gpu.device.create_command_encoder(&Default::default());
            self.encode(&mut enc, &self.steps[start..k]);
            self.gpu.queue.submit([enc.finish()]);
            self.gpu.wait()?;
            self.gpu
                .check_errors(&format!("node '{}'", self.node_names[ni]))?;
            after(ni)?;
        }
        Ok(())
    }

    /// Time every node: GPU timestamp queries where the adapter has them (one pass per node),
    /// else wall-clock time per node submission. Returns seconds per node.
    pub fn profile(&self) -> Result<Vec<f64>> {
        let nn = self.node_names.len();
        let mut times = vec![0.0; nn];
        if !self.gpu.has_timestamps() {
            let mut t0 = std::time::Instant::now();
            self.run_nodes(|ni| {
                times[ni] = t0.elapsed().as_secs_f64();
                t0 = std::time::Instant::now();
                Ok(())
            })?;
            return Ok(times);
        }
        let period = self.gpu.queue.get_timestamp_period() as f64 * 1e-9;
        let chunk = 2048usize;
        let mut k = 0;
        let mut node0 = 0;
        while node0 < nn {
            let node1 = (node0 + chunk).min(nn);
            let qs = self.gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("profile"),
                ty: wgpu::QueryType::Timestamp,
                count: ((node1 - node0) * 2) as u32,
            });
            let resolve = self.gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamps"),
                size: ((node1 - node0) * 16) as u64,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let mut enc = self.gpu.device.create_command_encoder(&Default::default());
            for ni in node0..node1 {
                let start = k;
                while k < self.steps.len() && self.steps[k].node == ni {
                    k += 1;
                }
                let q = ((ni - node0) * 2) as u32;
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: None,
                    timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                        query_set: &qs,
                        beginning_of_pass_write_index: Some(q),
                        end_of_pass_write_index: Some(q + 1),
                    }),
                });
                for s in &self.steps[start..k] {
                    pass.set_pipeline(&s.pipeline);
                    pass.set_bind_group(0, &s.bind_group, &[]);
                    pass.dispatch_workgroups(s.workgroups[0], s.workgroups[1], s.workgroups[2]);
                }
            }
            enc.resolve_query_set(&qs, 0..((node1 - node0) * 2) as u32, &resolve, 0);
            self.gpu.queue.submit([enc.finish()]);
            let words = self.gpu.read_u32(&resolve, 0, (node1 - node0) * 4)?;
            for ni in node0..node1 {
                let j = (ni - node0) * 4;
                let t0 = words[j] as u64 | ((words[j + 1] as u64) << 32);
                let t1 = words[j + 2] as u64 | ((words[j + 3] as u64) << 32);
                times[ni] = t1.saturating_sub(t0) as f64 * period;
            }
            node0 = node1;
        }
        self.gpu.check_errors("profiling")?;
        Ok(times)
    }

    pub fn node_names(&self) -> &[String] {
        &self.node_names
    }

    /// Fill every activation buffer (data and guard words) with the sentinel / guard patterns.
    pub fn fill_sentinels(&self) -> Result<()> {
        for (buf, &w) in self
            .buffers
            .iter()
            .zip(&self.buffer_words)
            .take(self.n_arenas)
        {
            let mut v = vec![SENTINEL; w];
            if self.guard {
                v.extend(std::iter::repeat_n(GUARD_PATTERN, GUARD_WORDS));
            }
            self.gpu
                .queue
                .write_buffer(buf, 0, bytemuck::cast_slice(&v));
        }
        Ok(())
    }

    /// Verify that no kernel wrote past the end of any activation buffer (guard mode only;
    /// without reuse every value has its own buffer, so this checks every value).
    pub fn check_guards(&self) -> Result<()> {
        if !self.guard {
            return Ok(());
        }
        for (b, (buf, &w)) in self
            .buffers
            .iter()
            .zip(&self.buffer_words)
            .enumerate()
            .take(self.n_arenas)
        {
            let g = self.gpu.read_u32(buf, w, GUARD_WORDS)?;
            if let Some(k) = g.iter().position(|&v| v != GUARD_PATTERN) {
                let names: Vec<&str> = self
                    .tensor_buf
                    .iter()
                    .enumerate()
                    .filter(|(_, tb)| tb.is_some_and(|r| self.views[r.0].buffer == b))
                    .map(|(i, _)| self.tensor_names[i].as_str())
                    .collect();
                bail!(
                    "out-of-bounds write: guard word {k} after buffer {b} ({}) was overwritten",
                    names.join(", ")
                );
            }
        }
        Ok(())
    }
}

/// The memory plan of a graph for a device, without creating any buffer or pipeline
/// (`bicmp bench model --plan-only`): the dispatches are recorded for their bindings only.
#[derive(Clone, Debug)]
pub struct PlanReport {
    /// Every value planned (tensors and scratch buffers): its name and lifetime (step 0 =
    /// inputs, node i = step i + 1).
    pub values: Vec<(String, Interval)>,
    /// Bytes of all activation buffers of the plan.
    pub plan_bytes: u64,
    /// Lower bound: the largest sum of simultaneously live values.
    pub live_peak_bytes: u64,
    /// Size of every activation buffer (arena).
    pub arenas: Vec<u64>,
    /// Offset alignment and arena cap the plan was made for.
    pub limits: PlanLimits,
    /// Value pairs that may not share an arena (read-only and read-write in one dispatch).
    pub conflicts: usize,
    /// What the plan would need if those pairs could share an arena (for comparison only).
    pub plan_without_conflicts_bytes: u64,
}

impl PlanReport {
    /// Live bytes at every step.
    pub fn live_by_step(&self) -> Vec<u64> {
        let iv: Vec<Interval> = self.values.iter().map(|(_, v)| *v).collect();
        plan::live_bytes(&iv)
    }

    /// The values live at `step`, largest first: (name, bytes).
    pub fn live_at(&self, step: usize) -> Vec<(&str, u64)> {
        let mut live: Vec<(&str, u64)> = self
            .values
            .iter()
            .filter(|(_, v)| v.first <= step && step <= v.last)
            .map(|(n, v)| (n.as_str(), v.bytes))
            .collect();
        live.sort_by_key(|&(_, b)| std::cmp::Reverse(b));
        live
    }
}

pub fn plan_report(gpu: &Arc<Gpu>, g: &Graph, opts: &CompileOptions) -> Result<PlanReport> {
    let lt = lifetimes(g, &opts.keep, gpu.limits.max_storage_buffer_binding_size)?;
    let rec = record(gpu, g, &lt, false)?;
    let conflicts = conflicts(g, &lt, &rec.pending)?;
    let (mp, limits) = memory_plan(&gpu.limits, g, &lt, &conflicts, opts)?;
    let (free, _) = memory_plan(&gpu.limits, g, &lt, &[], opts)?;
    Ok(PlanReport {
        values: lt
            .owner
            .iter()
            .zip(&lt.intervals)
            .map(|(o, v)| (owner_name(g, *o), *v))
            .collect(),
        plan_bytes: mp.total_bytes(),
        live_peak_bytes: plan::live_peak(&lt.intervals),
        arenas: mp.arena_bytes.clone(),
        limits,
        conflicts: conflicts.len(),
        plan_without_conflicts_bytes: free.total_bytes(),
    })
}

fn owner_name(g: &Graph, o: Owner) -> String {
    match o {
        Owner::Tensor(t) => format!("tensor '{}'", g.tensors[t].name),
        Owner::Scratch { node, k } => {
            format!("scratch buffer {k} of node '{}'", g.nodes[node].name)
        }
    }
}

/// What a memory-plan value is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Owner {
    /// A graph tensor (index into `Graph::tensors`): an input or a node's output.
    Tensor(usize),
    /// Scratch buffer `k` of node `node`, live only while that node runs.
    Scratch { node: usize, k: usize },
}

/// The activation values of a graph (inputs, node outputs, scratch buffers; not constants)
/// and their lifetimes. Step 0 writes the inputs, node `i` runs at step `i + 1`; graph outputs
/// and kept tensors live to the end.
pub struct Lifetimes {
    pub intervals: Vec<Interval>,
    pub owner: Vec<Owner>,
    /// Per node: the interval indices of its scratch buffers.
    pub scratch_of: Vec<Vec<usize>>,
}

/// The values of `g` and their lifetimes. A value over `max_bind` bytes (the adapter's max
/// storage binding size) is refused with a message naming it, its size and the limit.
pub fn lifetimes(g: &Graph, keep: &[TensorId], max_bind: u64) -> Result<Lifetimes> {
    let last = super::cpu::last_uses(g, keep);
    let end = g.nodes.len() + 1;
    let mut iv: Vec<Interval> = Vec::new();
    let mut owner: Vec<Owner> = Vec::new();
    for (ti, t) in g.tensors.iter().enumerate() {
        let first = match t.kind {
            TensorKind::Constant(_) => continue,
            TensorKind::Input => 0,
            TensorKind::Value => t.producer.unwrap_or(0) + 1,
        };
        if binding_bytes(t.bytes()) > max_bind {
            bail!(
                "tensor '{}' {} is {}, over this adapter's max storage binding size of {}",
                t.name,
                shape_str(&t.shape),
                fmt_bytes(t.bytes()),
                fmt_bytes(max_bind)
            );
        }
        let l = if last[ti] == usize::MAX {
            end
        } else {
            last[ti] + 1
        };
        iv.push(Interval {
            bytes: t.bytes(),
            first,
            last: l.max(first),
        });
        owner.push(Owner::Tensor(ti));
    }
    let mut scratch_of: Vec<Vec<usize>> = vec![Vec::new(); g.nodes.len()];
    for (ni, n) in g.nodes.iter().enumerate() {
        let shapes: Vec<&[usize]> = n.inputs.iter().map(|&i| g.shape(i)).collect();
        for (k, words) in n.op.scratch(&shapes).into_iter().enumerate() {
            let bytes = words as u64 * 4;
            if binding_bytes(bytes) > max_bind {
                bail!(
                    "node '{}': scratch buffer {k} of {} is over this adapter's max storage binding size of {}",
                    n.name,
                    fmt_bytes(bytes),
                    fmt_bytes(max_bind)
                );
            }
            scratch_of[ni].push(iv.len());
            iv.push(Interval {
                bytes,
                first: ni + 1,
                last: ni + 1,
            });
            owner.push(Owner::Scratch { node: ni, k });
        }
    }
    Ok(Lifetimes {
        intervals: iv,
        owner,
        scratch_of,
    })
}

#[cfg(test)]
mod tests {
    use crate::graph::{Backend, CompileOptions, Graph, Program, TensorId};
    use crate::ops::{harness::test_gpu, Act, BinOp, Binary, Concat, Conv2d, InstanceNorm, Rng};
    use crate::ops::{Slice, Unary};
    use crate::Tensor;
    use std::sync::Arc;

    /// A small graph: a concat `p` of the inputs cut into four slices, whose tanh `t0..t3`
    /// fill the memory `p` frees (at offsets 0, 1920, 3840, 5760), summed pairwise into `v`;
    /// a residual conv, an instance norm (scratch buffers), a concat, a slice and an input read
    /// again at the end; outputs `e` and `y`.
    fn graph() -> (Arc<Graph>, Vec<(TensorId, Tensor)>, Vec<TensorId>) {
        let mut rng = Rng::new(7);
        let mut g = Graph::new();
        let x = g.input("x", &[1, 4, 10, 12]);
        let z = g.input("z", &[1, 4, 10, 12]);
        let p = g.op1("p", Concat { axis: 1 }, &[x, z, x, z]).unwrap();
        let s: Vec<TensorId> = (0..4)
            .map(|k| {
                let sl = Slice {
                    axis: 1,
                    start: 4 * k,
                    len: 4,
                };
                g.op1(&format!("s{k}"), sl, &[p]).unwrap()
            })
            .collect();
        let t: Vec<TensorId> = (0..4)
            .map(|k| g.op1(&format!("t{k}"), Unary(Act::Tanh), &[s[k]]).unwrap())
            .collect();
        let add = || Binary::new(BinOp::Add);
        let u0 = g.op1("u0", add(), &[t[0], t[1]]).unwrap();
        let u1 = g.op1("u1", add(), &[t[2], t[3]]).unwrap();
        let v = g.op1("v", add(), &[u0, u1]).unwrap();
        let w = g.constant("w", rng.tensor(&[4, 4, 3, 3], 0.3));
        let a = g
            .op1("a", Conv2d::new(1, 1).with_residual(), &[v, w, v])
            .unwrap();
        let b = g.op1("b", InstanceNorm::new(Act::Relu), &[a]).unwrap();
        let c = g.op1("c", Concat { axis: 1 }, &[a, b]).unwrap();
        let d = g
            .op1(
                "d",
                Slice {
                    axis: 1,
                    start: 2,
                    len: 4,
                },
                &[c],
            )
            .unwrap();
        let e = g.op1("e", Binary::new(BinOp::Add), &[d, z]).unwrap();
        let y = g.op1("y", Unary(Act::Tanh), &[e]).unwrap();
        g.mark_output(e);
        g.mark_output(y);
        let inputs = vec![
            (x, rng.tensor(&[1, 4, 10, 12], 1.0)),
            (z, rng.tensor(&[1, 4, 10, 12], 1.0)),
        ];
        (Arc::new(g), inputs, vec![e, y, b, t[1], t[3]])
    }

    /// An input whose memory the plan reuses is not readable after a run (it would return
    /// whatever value took its place); kept inputs are.
    #[test]
    fn reused_inputs_are_not_read_back() {
        let Some(b) = test_gpu() else { return };
        let (g, inputs, _) = graph();
        let x = inputs[0].0;
        let mut p = Program::compile(&b, g.clone(), CompileOptions::default()).unwrap();
        for (id, t) in &inputs {
            p.set_input(*id, t).unwrap();
        }
        p.run().unwrap();
        let e = p.read(x).unwrap_err().0;
        assert!(e.contains("'x'") && e.contains("reused"), "{e}");
        let opts = CompileOptions {
            keep: vec![x],
            ..CompileOptions::default()
        };
        let mut p = Program::compile(&b, g, opts).unwrap();
        for (id, t) in &inputs {
            p.set_input(*id, t).unwrap();
        }
        p.run().unwrap();
        assert_eq!(p.read(x).unwrap().data, inputs[0].1.data);
    }

    /// Outputs, stats, whether some value / input / tensor read back sits at a nonzero offset
    /// of its arena, and the largest arena's data bytes.
    fn run(b: &Backend, opts: CompileOptions) -> (Vec<Tensor>, super::GpuStats, [bool; 3], u64) {
        let (g, inputs, read) = graph();
        let mut p = Program::compile(b, g, opts).unwrap();
        if let Some(gp) = p.gpu_program() {
            gp.fill_sentinels().unwrap();
        }
        let mut out = Vec::new();
        for round in 0..2 {
            for (id, t) in &inputs {
                match p.gpu_program() {
                    // The second run copies the inputs from device buffers.
                    Some(gp) if round == 1 => {
                        let src = gp.gpu().upload("test input", &t.data).unwrap();
                        gp.set_input_buffer(*id, &src).unwrap();
                    }
                    _ => p.set_input(*id, t).unwrap(),
                }
            }
            p.run().unwrap();
            out = read.iter().map(|&id| p.read(id).unwrap()).collect();
        }
        if let Some(gp) = p.gpu_program() {
            gp.check_guards().unwrap();
        }
        let stats = p
            .gpu_program()
            .map(|gp| gp.stats.clone())
            .unwrap_or_default();
        let offsets = p
            .gpu_program()
            .is_some_and(|gp| gp.views.iter().any(|v| v.offset > 0));
        // Whether an input, and a tensor read back, sit at nonzero offsets.
        let at_offset = |ids: &[TensorId]| {
            p.gpu_program().is_some_and(|gp| {
                ids.iter()
                    .any(|id| gp.tensor_buf[id.idx()].is_some_and(|b| gp.views[b.0].offset > 0))
            })
        };
        let input_ids: Vec<TensorId> = inputs.iter().map(|(id, _)| *id).collect();
        let offsets = [offsets, at_offset(&input_ids), at_offset(&read)];
        let largest = p.gpu_program().map_or(0, |gp| {
            gp.buffer_words[..gp.n_arenas]
                .iter()
                .max()
                .copied()
                .unwrap_or(0) as u64
                * 4
        });
        (out, stats, offsets, largest)
    }

    #[test]
    fn arena_plans_give_the_same_bits_as_own_buffers() {
        let Some(gpu) = test_gpu() else { return };
        let (_, _, read) = graph();
        let keep = read[2..].to_vec();
        let own = CompileOptions {
            reuse: false,
            guard: true,
            keep: keep.clone(),
            ..Default::default()
        };
        let (want, st_own, off, _) = run(&gpu, own);
        assert_eq!(off, [false; 3]);
        assert_eq!(st_own.arenas, st_own.buffers - 2); // + the weights and the dummy
        let (cpu, _, _, _) = run(
            &Backend::Cpu,
            CompileOptions {
                keep: keep.clone(),
                ..Default::default()
            },
        );
        for (g, c) in want.iter().zip(&cpu) {
            let d = crate::tensor::diff(&g.data, &c.data);
            assert!(
                d.max_abs <= 1e-5 * d.max_abs_ref.max(1.0) && d.non_finite == 0,
                "{d}"
            );
        }
        // The default cap; arenas capped at 10 KiB; capped at the largest tensor (the 7680-byte
        // `p`), with guard words after each arena.
        let mut seen_offsets = [true, false, false];
        for (cap, guard) in [(None, false), (Some(10240), false), (Some(7680), true)] {
            let opts = CompileOptions {
                keep: keep.clone(),
                max_arena_bytes: cap,
                guard,
                ..Default::default()
            };
            let (got, st, off, largest) = run(&gpu, opts);
            assert!(off[0], "no value at a nonzero offset");
            seen_offsets[1] |= off[1];
            seen_offsets[2] |= off[2];
            assert!(st.activation_bytes >= st.live_peak_bytes);
            assert!(st.activation_bytes < st_own.activation_bytes, "{st:?}");
            if let Some(c) = cap {
                assert!(largest <= c, "arena of {largest} B over the cap {c}");
                assert!(
                    st.arenas as u64 >= st.activation_bytes.div_ceil(c),
                    "{st:?}"
                );
            }
            for ((g, w), name) in got.iter().zip(&want).zip(["e", "y", "b", "t1", "t3"]) {
                let differ = g
                    .data
                    .iter()
                    .zip(&w.data)
                    .filter(|(a, b)| a.to_bits() != b.to_bits())
                    .count();
                assert_eq!(differ, 0, "{name} with cap {cap:?}: values differ");
            }
        }
        // set_input, set_input_buffer and read were exercised at nonzero offsets.
        assert_eq!(seen_offsets, [true; 3]);
    }

    #[test]
    fn oversized_values_are_refused_with_their_name_size_and_the_limit() {
        let Some(gpu) = test_gpu() else { return };
        let Backend::Gpu(dev) = &gpu else { return };
        let max = dev.limits.max_storage_buffer_binding_size;
        let mut g = Graph::new();
        let big = (max / 4 + 1) as usize;
        let x = g.input("x", &[1, big]);
        let y = g.op1("big_tanh", Unary(Act::Tanh), &[x]).unwrap();
        g.mark_output(y);
        let e = Program::compile(&gpu, Arc::new(g), CompileOptions::default())
            .err()
            .expect("a tensor over the binding limit must be refused");
        let m = e.to_string();
        assert!(
            m.contains("'x'") && m.contains("max storage binding size"),
            "{m}"
        );
        assert!(m.contains(&crate::gpu::fmt_bytes(max)), "{m}");
        // An arena cap below a tensor's size names the tensor too.
        let (g, _, _) = graph();
        let e = Program::compile(
            &gpu,
            g,
            CompileOptions {
                max_arena_bytes: Some(1024),
                ..Default::default()
            },
        )
        .err()
        .expect("a tensor over the arena cap must be refused");
        assert!(
            e.to_string()
                .contains("does not fit in an activation buffer of at most 1.0 KiB"),
            "{e}"
        );
    }
}
