//! GPU executor. `GpuProgram::compile` turns a graph into a flat schedule of dispatches
//! (pipeline, prepared bind group, workgroup counts) over buffers from the memory plan; a run
//! encodes them all into one compute pass and one submission, with no readback in between.
//! Debug runs submit node by node so any intermediate can be read back.

use super::plan::{self, Interval};
use super::{BufRef, GpuIo, GpuTensor, Graph, TensorId, TensorKind};
use crate::error::Result;
use crate::gpu::{fmt_bytes, Gpu, Kernel};
use crate::tensor::shape_str;
use crate::{bail, err};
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
    pipeline: wgpu::ComputePipeline,
    label: &'static str,
    params: Vec<u32>,
    bindings: Vec<BufRef>,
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
        let pipeline = self
            .gpu
            .pipeline(k)
            .map_err(|e| e.context(format!("node '{}'", self.node_name)))?;
        self.steps.push(PendingStep {
            node: self.node,
            pipeline,
            label: k.entry,
            params: params.to_vec(),
            bindings: bindings.to_vec(),
            workgroups,
        });
        Ok(())
    }
}

/// Memory and schedule statistics of a compiled program.
#[derive(Clone, Debug, Default)]
pub struct GpuStats {
    pub activation_bytes: u64,
    pub live_peak_bytes: u64,
    pub constant_bytes: u64,
    pub buffers: usize,
    pub dispatches: usize,
    pub pipelines: usize,
}

pub struct GpuProgram {
    gpu: Arc<Gpu>,
    buffers: Vec<wgpu::Buffer>,
    /// Data words of each buffer (guard words, if any, follow).
    buffer_words: Vec<usize>,
    tensor_buf: Vec<Option<BufRef>>,
    tensor_numel: Vec<usize>,
    tensor_names: Vec<String>,
    node_names: Vec<String>,
    steps: Vec<Step>,
    guard: bool,
    /// Buffers [0, n_slots) are memory-plan slots; constants and the dummy follow.
    n_slots: usize,
    pub stats: GpuStats,
}

impl GpuProgram {
    /// Compile `g`. With `reuse == false` every value gets its own buffer; with `guard`, every
    /// buffer is followed by guard words (checked by [`GpuProgram::check_guards`]). Tensors in
    /// `keep` stay readable after a run, like the graph outputs.
    pub fn compile(
        gpu: Arc<Gpu>,
        g: &Graph,
        reuse: bool,
        guard: bool,
        keep: &[TensorId],
    ) -> Result<GpuProgram> {
        let max_bind = gpu.limits.max_storage_buffer_binding_size;
        // 1. Lifetimes: step 0 = inputs written, node i runs at step i + 1.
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
            if t.bytes() > max_bind {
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
                if bytes > max_bind {
                    bail!(
                        "node '{}': scratch buffer {k} of {} is over the max storage binding size",
                        n.name,
                        fmt_bytes(bytes)
                    );
                }
                scratch_of[ni].push(iv.len());
                iv.push(Interval {
                    bytes,
                    first: ni + 1,
                    last: ni + 1,
                });
                owner.push(Owner::Scratch);
            }
        }
        let mp = plan::plan(&iv, reuse);
        // 2. Buffers: slots, then constants, then the dummy.
        let mut buffers = Vec::new();
        let mut buffer_words = Vec::new();
        let extra = if guard { GUARD_WORDS as u64 * 4 } else { 0 };
        for (s, &b) in mp.slot_bytes.iter().enumerate() {
            buffers.push(gpu.storage_buffer(&format!("slot{s}"), b + extra)?);
            buffer_words.push((b / 4) as usize);
        }
        let mut tensor_buf: Vec<Option<BufRef>> = vec![None; g.tensors.len()];
        for (k, o) in owner.iter().enumerate() {
            if let Owner::Tensor(ti) = o {
                tensor_buf[*ti] = Some(BufRef(mp.slot_of[k]));
            }
        }
        // Constants: uploaded once, in the layout each consumer asks for (raw unless the op
        // re-lays it out, e.g. packed conv weights); a layout shared by several nodes (the
        // update blocks' 6 iterations) is uploaded once.
        let mut constant_bytes = 0;
        let mut uploaded: std::collections::HashMap<(usize, String), BufRef> =
            std::collections::HashMap::new();
        let mut input_buf: Vec<Vec<(BufRef, bool)>> = Vec::with_capacity(g.nodes.len());
        for n in &g.nodes {
            let mut bufs = Vec::with_capacity(n.inputs.len());
            for (k, &i) in n.inputs.iter().enumerate() {
                let t = &g.tensors[i.idx()];
                let TensorKind::Constant(c) = &t.kind else {
                    bufs.push((tensor_buf[i.idx()].unwrap(), false));
                    continue;
                };
                let (key, data) = match n.op.gpu_constant_layout(k, c, &gpu) {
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
                let b = BufRef(buffers.len());
                buffers.push(gpu.upload(&t.name, values)?);
                buffer_words.push(values.len());
                constant_bytes += bytes;
                uploaded.insert((i.idx(), key), b);
                if data.is_none() {
                    tensor_buf[i.idx()] = Some(b);
                }
                bufs.push((b, data.is_some()));
            }
            input_buf.push(bufs);
        }
        let dummy = BufRef(buffers.len());
        buffers.push(gpu.storage_buffer("dummy", 16)?);
        buffer_words.push(4);
        // 3. Record every node's dispatches.
        let mut pending: Vec<PendingStep> = Vec::new();
        for (ni, n) in g.nodes.iter().enumerate() {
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
                outputs: n
                    .outputs
                    .iter()
                    .map(|&o| GpuTensor {
                        buf: tensor_buf[o.idx()].unwrap(),
                        shape: g.shape(o).to_vec(),
                        relaid: false,
                    })
                    .collect(),
                scratch: scratch_of[ni]
                    .iter()
                    .map(|&k| BufRef(mp.slot_of[k]))
                    .collect(),
            };
            let mut enc = Encoder {
                gpu: &gpu,
                node: ni,
                node_name: &n.name,
                dummy,
                steps: &mut pending,
            };
            n.op.gpu(&mut enc, &io).map_err(|e| {
                if e.0.contains(&n.name) {
                    e
                } else {
                    e.context(format!("node '{}' ({})", n.name, n.op.kind()))
                }
            })?;
        }
        // 4. One uniform buffer for all parameters, then the bind groups.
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
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &uniform,
                    offset: k as u64 * UNIFORM_SLOT,
                    size: std::num::NonZeroU64::new(UNIFORM_SLOT),
                }),
            }];
            for (i, b) in p.bindings.iter().enumerate() {
                entries.push(wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource: buffers[b.0].as_entire_binding(),
                });
            }
            let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(p.label),
                layout: &p.pipeline.get_bind_group_layout(0),
                entries: &entries,
            });
            steps.push(Step {
                node: p.node,
                pipeline: p.pipeline,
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
            live_peak_bytes: plan::live_peak(&iv),
            constant_bytes,
            buffers: buffers.len(),
            dispatches: steps.len(),
            pipelines: gpu.pipeline_count(),
        };
        Ok(GpuProgram {
            gpu,
            buffers,
            buffer_words,
            tensor_buf,
            tensor_numel: g.tensors.iter().map(|t| t.numel()).collect(),
            tensor_names: g.tensors.iter().map(|t| t.name.clone()).collect(),
            node_names: g.nodes.iter().map(|n| n.name.clone()).collect(),
            steps,
            guard,
            n_slots: mp.slot_bytes.len(),
            stats,
        })
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    fn buf_of(&self, id: TensorId) -> Result<&wgpu::Buffer> {
        let b = self
            .tensor_buf
            .get(id.idx())
            .copied()
            .flatten()
            .ok_or_else(|| err!("tensor id {} has no buffer", id.0))?;
        Ok(&self.buffers[b.0])
    }

    /// Upload an input tensor (call before every run).
    pub fn set_input(&self, id: TensorId, data: &[f32]) -> Result<()> {
        let n = self.tensor_numel[id.idx()];
        if data.len() != n {
            bail!(
                "input '{}' needs {n} values, got {}",
                self.tensor_names[id.idx()],
                data.len()
            );
        }
        self.gpu
            .queue
            .write_buffer(self.buf_of(id)?, 0, bytemuck::cast_slice(data));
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
        let mut enc = self.gpu.device.create_command_encoder(&Default::default());
        if bytes > 0 {
            enc.copy_buffer_to_buffer(src, 0, self.buf_of(id)?, 0, bytes);
        }
        self.gpu.queue.submit([enc.finish()]);
        Ok(())
    }

    /// Read a tensor back (only meaningful for outputs/kept tensors after `run`, or for the
    /// outputs of the node just run in `run_nodes`).
    pub fn read(&self, id: TensorId) -> Result<Vec<f32>> {
        self.gpu
            .read_f32(self.buf_of(id)?, 0, self.tensor_numel[id.idx()])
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
        for (b, (buf, &w)) in self.buffers.iter().zip(&self.buffer_words).enumerate() {
            if self.is_constant_or_dummy(b) {
                continue;
            }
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

    fn is_constant_or_dummy(&self, b: usize) -> bool {
        b >= self.n_slots
    }

    /// Verify that no kernel wrote past the end of any buffer (guard mode only).
    pub fn check_guards(&self) -> Result<()> {
        if !self.guard {
            return Ok(());
        }
        for (b, (buf, &w)) in self.buffers.iter().zip(&self.buffer_words).enumerate() {
            if self.is_constant_or_dummy(b) {
                continue;
            }
            let g = self.gpu.read_u32(buf, w, GUARD_WORDS)?;
            if let Some(k) = g.iter().position(|&v| v != GUARD_PATTERN) {
                let names: Vec<&str> = self
                    .tensor_buf
                    .iter()
                    .enumerate()
                    .filter(|(_, tb)| **tb == Some(BufRef(b)))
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

enum Owner {
    Tensor(usize),
    Scratch,
}
