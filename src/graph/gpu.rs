//! GPU executor: the compiled program. `GpuProgram::compile` turns a graph into a flat schedule of dispatches
//! (pipeline, prepared bind group, workgroup counts) over buffers from the memory plan; a run
//! encodes them all into one compute pass and one submission, with no readback in between.
//! Recording the dispatches is [`super::record`]; debug runs (node by node, profiling, guard
//! words) are [`super::debug`].
//!
//! Memory: every activation value (graph inputs, node outputs, scratch buffers) is a range
//! `(arena, offset, size)` of one of a few large "arena" buffers, placed by the memory plan
//! ([`plan`]) so that values live at the same time never overlap; kernels see their range as a
//! binding starting at 0 (sizes come from their parameters, never from `arrayLength`). Inputs
//! and outputs live in the arenas like every other value: `set_input`, `set_input_buffer` and
//! `read` use their offsets. An input's range is reused once its last reader has run, so inputs
//! must be set before every run. A concatenation input may lie inside the concatenation's
//! output (its producer writes it in place, [`plan::lifetimes_in_place`]): its view is a range
//! of the output's. Constants keep one buffer each. With `reuse == false` (the op
//! tests) every value gets its own buffer, followed by guard words when `guard` is set.

use super::debug::guard_bytes;
use super::plan::{
    self, binding_bytes, owner_name, Interval, Lifetimes, MemoryPlan, Placement, PlanLimits,
};
use super::record::{conflicts, record};
use super::{BufRef, CompileOptions, Graph, TensorId};
use crate::error::Result;
use crate::gpu::{fmt_bytes, Gpu};
use crate::{bail, err};
use std::num::NonZeroU64;
use std::sync::Arc;

pub use super::debug::{GUARD_PATTERN, GUARD_WORDS, SENTINEL};
pub use super::plan::{lifetimes, Owner, PlanReport};
pub use super::record::{plan_report, Encoder, MAX_PARAM_WORDS};

const UNIFORM_SLOT: u64 = 256;

pub(super) struct Step {
    pub(super) node: usize,
    pub(super) pipeline: wgpu::ComputePipeline,
    pub(super) bind_group: wgpu::BindGroup,
    pub(super) workgroups: [u32; 3],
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
    /// Bytes of activations the nodes read and write per run (see [`PlanReport::traffic_bytes`]).
    pub traffic_bytes: u64,
    /// Values placed inside another (concatenation inputs their producers write in place).
    pub in_place_values: usize,
    pub pipelines: usize,
    /// Distinct convolution shapes dispatched, and how many of them a tuned configuration
    /// (`CompileOptions::tuning`) served.
    pub conv_shapes: usize,
    pub conv_shapes_tuned: usize,
}

/// A value's range of a buffer. `size == None`: the whole buffer (constants, the dummy).
#[derive(Clone, Copy, Debug)]
pub(super) struct View {
    pub(super) buffer: usize,
    pub(super) offset: u64,
    pub(super) size: Option<NonZeroU64>,
}

pub struct GpuProgram {
    pub(super) gpu: Arc<Gpu>,
    pub(super) buffers: Vec<wgpu::Buffer>,
    /// Data words of each buffer (guard words, if any, follow).
    pub(super) buffer_words: Vec<usize>,
    /// What each `BufRef` designates.
    pub(super) views: Vec<View>,
    pub(super) tensor_buf: Vec<Option<BufRef>>,
    pub(super) tensor_numel: Vec<usize>,
    pub(super) tensor_dtype: Vec<super::DType>,
    pub(super) tensor_names: Vec<String>,
    pub(super) node_names: Vec<String>,
    pub(super) steps: Vec<Step>,
    pub(super) guard: bool,
    /// Buffers [0, n_arenas) hold the activations; constants and the dummy follow.
    pub(super) n_arenas: usize,
    pub stats: GpuStats,
}

/// The memory plan of `lt` within the adapter's limits (see the module docs). The values that
/// lie inside another ([`Lifetimes::within`]) are placed at their offset in it; `conflicts`
/// are pairs of planned values (roots).
pub(super) fn memory_plan(
    limits: &wgpu::Limits,
    g: &Graph,
    lt: &Lifetimes,
    conflicts: &[(usize, usize)],
    opts: &CompileOptions,
) -> Result<(MemoryPlan, PlanLimits)> {
    // The values planned on their own, renumbered 0.. for the planner.
    let roots: Vec<usize> = (0..lt.intervals.len())
        .filter(|&v| lt.within[v].is_none())
        .collect();
    let mut index = vec![usize::MAX; lt.intervals.len()];
    for (c, &v) in roots.iter().enumerate() {
        index[v] = c;
    }
    let padded: Vec<Interval> = roots
        .iter()
        .map(|&v| Interval {
            bytes: binding_bytes(lt.intervals[v].bytes),
            ..lt.intervals[v]
        })
        .collect();
    let conflicts: Vec<(usize, usize)> = conflicts
        .iter()
        .map(|&(a, b)| (index[a], index[b]))
        .collect();
    if conflicts
        .iter()
        .any(|&(a, b)| a == usize::MAX || b == usize::MAX)
    {
        bail!("internal: a conflict names a value that lies inside another");
    }
    let align = (limits.min_storage_buffer_offset_alignment as u64).max(16);
    let expand = |mp: MemoryPlan| MemoryPlan {
        place: (0..lt.intervals.len())
            .map(|v| {
                let (r, off) = lt.root(v);
                let p = mp.place[index[r]];
                Placement {
                    arena: p.arena,
                    offset: p.offset + off,
                }
            })
            .collect(),
        arena_bytes: mp.arena_bytes,
    };
    if !opts.reuse {
        return Ok((
            expand(plan::separate(&padded)),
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
    let mp = plan::plan(&padded, &conflicts, pl).map_err(|plan::TooLarge(i)| {
        err!(
            "{} of {} does not fit in an activation buffer of at most {} (max buffer size {})",
            owner_name(g, lt.owner[roots[i]]),
            fmt_bytes(padded[i].bytes),
            fmt_bytes(cap),
            fmt_bytes(limits.max_buffer_size)
        )
    })?;
    plan::verify(&padded, &conflicts, &mp, pl)
        .map_err(|e| err!("internal: bad memory plan: {e}"))?;
    Ok((expand(mp), pl))
}

/// Whether a compile with `opts` on an adapter with `limits` places concatenation inputs in
/// place, and at which alignment ([`plan::lifetimes_in_place`]).
pub(super) fn in_place_align(limits: &wgpu::Limits, opts: &CompileOptions) -> Option<u64> {
    (opts.reuse && opts.concat_in_place)
        .then(|| (limits.min_storage_buffer_offset_alignment as u64).max(16))
}

impl GpuProgram {
    /// Compile `g` with `opts` (see [`CompileOptions`] and the module docs). Tensors in
    /// `opts.keep` stay readable after a run, like the graph outputs.
    pub fn compile(gpu: Arc<Gpu>, g: &Graph, opts: &CompileOptions) -> Result<GpuProgram> {
        // 1. Lifetimes, dispatches (with value indices as buffer handles), the memory plan.
        let lt = super::record::lifetimes_for(&gpu, g, opts)?;
        let nv = lt.intervals.len();
        let rec = record(&gpu, g, &lt, opts, true)?;
        let convs = super::record::distinct_convs(&rec.convs);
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
            live_peak_bytes: plan::live_peak(&lt.planned_intervals()),
            constant_bytes: rec.constant_bytes,
            arenas: n_arenas,
            buffers: buffers.len(),
            dispatches: steps.len(),
            traffic_bytes: rec.traffic,
            in_place_values: lt.in_place_count(),
            pipelines: gpu.pipeline_count(),
            conv_shapes: convs.len(),
            conv_shapes_tuned: convs.iter().filter(|c| c.1).count(),
        };
        Ok(GpuProgram {
            gpu,
            buffers,
            buffer_words,
            views,
            tensor_buf: rec.tensor_buf,
            tensor_numel: g.tensors.iter().map(|t| t.numel()).collect(),
            tensor_dtype: g.tensors.iter().map(|t| t.dtype).collect(),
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
        self.check_f32_input(id)?;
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
        self.check_f32_input(id)?;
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

    /// Graph inputs are stored in f32 in every program ([`super::precision`]).
    fn check_f32_input(&self, id: TensorId) -> Result<()> {
        if self.tensor_dtype[id.idx()] != super::DType::F32 {
            bail!(
                "internal: input '{}' is stored as {}",
                self.tensor_names[id.idx()],
                self.tensor_dtype[id.idx()].name()
            );
        }
        Ok(())
    }

    /// The storage type of a tensor in this program.
    pub fn dtype(&self, id: TensorId) -> super::DType {
        self.tensor_dtype[id.idx()]
    }

    /// Read a tensor back as f32 (f16 values convert exactly); only meaningful for
    /// outputs/kept tensors after `run`, or for the outputs of the node just run in
    /// `run_nodes`.
    pub fn read(&self, id: TensorId) -> Result<Vec<f32>> {
        let (buf, offset) = self.view_of(id)?;
        let n = self.tensor_numel[id.idx()];
        match self.tensor_dtype[id.idx()] {
            super::DType::F32 => self.gpu.read_f32(buf, (offset / 4) as usize, n),
            super::DType::F16 => self.gpu.read_f16(buf, (offset / 2) as usize, n),
        }
    }

    pub(super) fn encode(&self, enc: &mut wgpu::CommandEncoder, steps: &[Step]) {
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

    pub fn node_names(&self) -> &[String] {
        &self.node_names
    }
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

    /// A copy through elementwise.wgsl's `unary` that writes `words` uniform words (its
    /// Params struct has 6) and binds (input, output) or, with `swap`, (output, input).
    #[derive(Debug)]
    struct Launch {
        words: usize,
        swap: bool,
    }

    impl crate::graph::Op for Launch {
        fn kind(&self) -> &'static str {
            "launch"
        }
        fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
            Ok(vec![inputs[0].to_vec()])
        }
        fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
            outputs[0].data.copy_from_slice(&inputs[0].data);
        }
        fn gpu(
            &self,
            enc: &mut crate::graph::Encoder<'_>,
            io: &crate::graph::GpuIo,
        ) -> crate::Result<()> {
            let mut words = vec![0u32; self.words];
            words[0] = io.inputs[0].numel() as u32;
            let (x, y) = (io.inputs[0].buf, io.outputs[0].buf);
            let bind = if self.swap { [y, x] } else { [x, y] };
            enc.dispatch(
                &crate::gpu::Kernel::new("elementwise.wgsl", "unary"),
                &words,
                &bind,
                [1, 1, 1],
            )
        }
    }

    /// A node whose launch does not match its shader's reflection is a compile error naming
    /// the node, the shader and the entry point: too few or too many uniform words, or an
    /// input bound to a read-write binding. The matching launch compiles and runs.
    #[test]
    fn launches_that_do_not_match_the_shader_fail_to_compile() {
        let Some(b) = test_gpu() else { return };
        let compile = |words, swap| {
            let mut g = Graph::new();
            let x = g.input("x", &[1, 3, 5, 7]);
            let y = g
                .op1("copy", super::tests::Launch { words, swap }, &[x])
                .unwrap();
            g.mark_output(y);
            Program::compile(&b, Arc::new(g), CompileOptions::default()).map(|p| (p, x, y))
        };
        for words in [5, 7] {
            let e = compile(words, false).err().unwrap().0;
            assert_eq!(
                e,
                format!("node 'copy': shaders/elementwise.wgsl entry unary: the launch writes {words} uniform words, its Params struct has 6")
            );
        }
        let e = compile(6, true).err().unwrap().0;
        assert_eq!(
            e,
            "node 'copy': shaders/elementwise.wgsl entry unary binds an input of the node read-write at binding 2"
        );
        let (mut p, x, y) = compile(6, false).unwrap();
        let t = Rng::new(3).tensor(&[1, 3, 5, 7], 1.0);
        p.set_input(x, &t).unwrap();
        p.run().unwrap();
        assert_eq!(p.read(y).unwrap().data, t.data);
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
