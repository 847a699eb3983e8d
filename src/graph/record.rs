//! Recording a graph's dispatches: every node's `Op::gpu` is handed an [`Encoder`] that
//! records (kernel, parameters, bindings, workgroups) with value indices of the memory plan
//! ([`plan::Lifetimes`]) as buffer handles. The compiled program ([`super::gpu`]) turns the
//! record into bind groups; the plan report records without creating pipelines.

use super::gpu::memory_plan;
use super::plan::{self, owner_name, Lifetimes, Owner, PlanReport};
use super::{BufRef, CompileOptions, GpuIo, GpuTensor, Graph, TensorKind};
use crate::error::Result;
use crate::gpu::{fmt_bytes, Gpu, Kernel, Kernels};
use crate::tensor::shape_str;
use crate::{bail, err};
use std::sync::Arc;

/// Words of uniform parameters each dispatch may use (one 256-byte slot).
pub const MAX_PARAM_WORDS: usize = 64;

pub(super) struct PendingStep {
    pub(super) node: usize,
    /// `None` when only planning ([`plan_report`]).
    pub(super) pipeline: Option<wgpu::ComputePipeline>,
    pub(super) label: &'static str,
    pub(super) params: Vec<u32>,
    pub(super) bindings: Vec<BufRef>,
    /// What the kernel binds (naga reflection).
    pub(super) access: Arc<crate::gpu::EntryLayout>,
    pub(super) workgroups: [u32; 3],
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
    kernels: Kernels,
    /// The policy as given (the families a tuning cache may pick from depend on it).
    policy: crate::gpu::KernelPolicy,
    tuning: Option<&'a crate::tune::TuneTable>,
    /// The convolution shapes recorded so far and whether a tuned configuration served each.
    convs: &'a mut Vec<(String, bool)>,
    /// The node's inputs (values and constants): bound read-only or not at all.
    read_only: Vec<BufRef>,
}

impl<'a> Encoder<'a> {
    pub fn gpu(&self) -> &Gpu {
        self.gpu
    }
    pub fn limits(&self) -> &wgpu::Limits {
        &self.gpu.limits
    }
    /// The program's kernel policy resolved on this adapter ([`CompileOptions::kernels`]).
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }
    /// The policy the program was compiled under ([`CompileOptions::kernels`]).
    pub fn policy(&self) -> crate::gpu::KernelPolicy {
        self.policy
    }
    /// The tuning cache the program is compiled with ([`CompileOptions::tuning`]).
    pub fn tuning(&self) -> Option<&crate::tune::TuneTable> {
        self.tuning
    }
    /// Record that a convolution of shape `key` was dispatched, with a tuned configuration
    /// or the default (see [`super::gpu::GpuStats::conv_shapes`]).
    pub fn note_conv(&mut self, key: String, tuned: bool) {
        self.convs.push((key, tuned));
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
        if bindings.len() as u32 > self.gpu.limits.max_storage_buffers_per_shader_stage {
            bail!(
                "node '{}': {} storage bindings, over the adapter limit",
                self.node_name,
                bindings.len()
            );
        }
        let ctx = |e: crate::Error| e.context(format!("node '{}'", self.node_name));
        let numbers: Vec<u32> = (1..=bindings.len() as u32).collect();
        let (pipeline, access) = self
            .gpu
            .launch(k, params, &numbers, workgroups, self.pipelines)
            .map_err(ctx)?;
        // The node's inputs (and the constants) are bound read-only: a kernel that could
        // write one would corrupt a value another node reads.
        for (i, b) in bindings.iter().enumerate() {
            if !self.read_only.contains(b) {
                continue;
            }
            let n = i as u32 + 1;
            if let Ok(j) = access.storage.binary_search_by_key(&n, |&(b, _)| b) {
                if !access.storage[j].1 {
                    bail!(
                        "node '{}': shaders/{} entry {} binds an input of the node read-write at binding {n}",
                        self.node_name,
                        k.shader,
                        k.entry
                    );
                }
            }
        }
        if workgroups.contains(&0) {
            return Ok(());
        }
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

/// The dispatches of a graph, recorded with `BufRef(k)` = value `k` of its [`Lifetimes`],
/// then the constants, then the dummy.
pub(super) struct Recorded {
    pub(super) pending: Vec<PendingStep>,
    /// Uploaded constants (empty when only planning) and their words.
    pub(super) constants: Vec<(wgpu::Buffer, usize)>,
    pub(super) constant_bytes: u64,
    pub(super) tensor_buf: Vec<Option<BufRef>>,
    /// Every convolution dispatched: its shape key and whether a tuned configuration served it.
    pub(super) convs: Vec<(String, bool)>,
    /// Activation traffic: bytes of values the nodes with dispatches read and write, each
    /// distinct value input counted once per node and each output once (a model of the
    /// memory traffic fusion saves, not a measurement of the caches).
    pub(super) traffic: u64,
}

/// Record every node's dispatches. With `build`, constants are uploaded and pipelines created;
/// without, only the bindings and their access modes are recorded (for planning).
pub(super) fn record(
    gpu: &Arc<Gpu>,
    g: &Graph,
    lt: &Lifetimes,
    opts: &CompileOptions,
    build: bool,
) -> Result<Recorded> {
    let kernels = gpu.kernels(&opts.kernels)?;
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
            let bytes = t.dtype.bytes(values.len());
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
                constants.push((
                    gpu.upload_as(&t.name, values, t.dtype)?,
                    (bytes / 4) as usize,
                ));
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
    let mut traffic = 0u64;
    let mut convs = Vec::new();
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
                    dtype: g.tensors[o.idx()].dtype,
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
                    dtype: g.tensors[i.idx()].dtype,
                })
                .collect(),
            outputs,
            scratch: lt.scratch_of[ni].iter().map(|&k| BufRef(k)).collect(),
            in_place: n
                .inputs
                .iter()
                .map(|&i| {
                    lt.parent[i.idx()]
                        .is_some_and(|(p, _)| Some(p) == n.outputs.first().map(|o| o.idx()))
                })
                .collect(),
        };
        // Inputs that are not also outputs or scratch (an op may alias neither).
        let read_only: Vec<BufRef> = io
            .inputs
            .iter()
            .map(|t| t.buf)
            .filter(|b| !io.outputs.iter().any(|o| o.buf == *b) && !io.scratch.contains(b))
            .collect();
        let before = pending.len();
        let mut enc = Encoder {
            read_only,
            gpu,
            node: ni,
            node_name: &n.name,
            dummy,
            steps: &mut pending,
            pipelines: build,
            kernels,
            policy: opts.kernels,
            tuning: opts.tuning.as_deref(),
            convs: &mut convs,
        };
        n.op.gpu(&mut enc, &io).map_err(|e| {
            if e.0.contains(&n.name) {
                e
            } else {
                e.context(format!("node '{}' ({})", n.name, n.op.kind()))
            }
        })?;
        if pending.len() > before {
            traffic += node_traffic(g, n, &io.in_place);
        }
    }
    Ok(Recorded {
        pending,
        constants,
        constant_bytes,
        tensor_buf,
        convs,
        traffic,
    })
}

/// Bytes of activations node `n` moves (see [`Recorded::traffic`]): each distinct value input
/// read once and each output written once; a concatenation moves only the inputs it copies
/// (read and written), not those placed in place (`in_place`).
fn node_traffic(g: &Graph, n: &super::Node, in_place: &[bool]) -> u64 {
    let bytes = |t: &super::TensorId| g.tensors[t.idx()].bytes();
    let value = |t: &&super::TensorId| !matches!(g.tensors[t.idx()].kind, TensorKind::Constant(_));
    if n.op.gpu_concat_axis().is_some() {
        return n
            .inputs
            .iter()
            .zip(in_place)
            .filter(|(_, &p)| !p)
            .map(|(t, _)| 2 * bytes(t))
            .sum();
    }
    let mut seen: Vec<super::TensorId> = Vec::new();
    let mut sum = 0;
    for t in n.inputs.iter().filter(value) {
        if !seen.contains(t) {
            seen.push(*t);
            sum += bytes(t);
        }
    }
    sum + n.outputs.iter().map(bytes).sum::<u64>()
}

/// The distinct convolution shapes of `g` (keys of [`crate::ops::conv::ConvShape`]) as a
/// program compiled with `opts` on `gpu` would dispatch them, each with whether a tuned
/// configuration would serve it; nothing is built.
pub fn conv_shapes(
    gpu: &Arc<Gpu>,
    g: &Graph,
    opts: &CompileOptions,
) -> Result<Vec<(String, bool)>> {
    let lowered = lowered(gpu, g, opts)?;
    let g = lowered.as_ref().unwrap_or(g);
    // Where values live does not change a convolution's shape: no in-place choice needed.
    let lt = plan::lifetimes(g, &opts.keep, gpu.limits.max_storage_buffer_binding_size)?;
    let rec = record(gpu, g, &lt, opts, false)?;
    Ok(distinct_convs(&rec.convs))
}

/// The values of `g` and their lifetimes as a program compiled with `opts` on `gpu` plans them:
/// concatenation inputs in place where that does not make the memory plan larger
/// ([`plan::lifetimes_in_place`]). The cost of a choice is the plan of its values under the
/// read-only/read-write pairs of a recording without any in place (what a choice changes is
/// which values share memory, and it removes the copies of the inputs it places, whose pairs
/// become a value with itself).
pub(super) fn lifetimes_for(gpu: &Arc<Gpu>, g: &Graph, opts: &CompileOptions) -> Result<Lifetimes> {
    let max_bind = gpu.limits.max_storage_buffer_binding_size;
    let Some(align) = super::gpu::in_place_align(&gpu.limits, opts) else {
        return plan::lifetimes(g, &opts.keep, max_bind);
    };
    let base = plan::lifetimes(g, &opts.keep, max_bind)?;
    let rec = record(gpu, g, &base, opts, false)?;
    let pairs = access_pairs(&base, &rec.pending);
    plan::lifetimes_in_place(g, &opts.keep, max_bind, Some(align), &mut |lt| {
        let mut mapped: Vec<(usize, usize)> = Vec::with_capacity(pairs.len());
        for &(node, _, a, b) in &pairs {
            let (ra, rb) = (lt.root(a).0, lt.root(b).0);
            if ra != rb {
                mapped.push((ra.min(rb), ra.max(rb)));
                continue;
            }
            // The same memory read-only and read-write: only a concatenation's copy of an
            // input now in place, a dispatch that no longer exists. Anything else refuses
            // the choice (the compile would fail on it).
            let out = g.nodes[node].outputs.first().map(|o| o.idx());
            let placed_by_node = [a, b].iter().any(|&v| match lt.owner[v] {
                Owner::Tensor(t) => lt.parent[t].is_some_and(|(p, _)| Some(p) == out),
                Owner::Scratch { .. } => false,
            });
            if !(placed_by_node && g.nodes[node].op.gpu_concat_axis().is_some()) {
                return Ok(u64::MAX);
            }
        }
        mapped.sort_unstable();
        mapped.dedup();
        // A plan that fails refuses the choice too (the compile reports the plan without it).
        Ok(memory_plan(&gpu.limits, g, lt, &mapped, opts).map_or(u64::MAX, |p| p.0.total_bytes()))
    })
}

/// The f16 lowering of `g` when `opts` asks for f16 on `gpu` (as [`super::Program`]
/// compiles it), else `None`.
fn lowered(gpu: &Arc<Gpu>, g: &Graph, opts: &CompileOptions) -> Result<Option<Graph>> {
    Ok(super::precision::lowered_for(gpu, g, opts)?.map(|l| l.graph))
}

/// The distinct shapes of `convs`, in first-dispatch order.
pub(super) fn distinct_convs(convs: &[(String, bool)]) -> Vec<(String, bool)> {
    let mut out: Vec<(String, bool)> = Vec::new();
    for c in convs {
        if !out.iter().any(|o| o.0 == c.0) {
            out.push(c.clone());
        }
    }
    out
}

/// Every (node, kernel entry, read-only value, read-write value) that one of `pending`'s
/// dispatches binds (values as recorded, not mapped to their roots), without repeats.
fn access_pairs(
    lt: &Lifetimes,
    pending: &[PendingStep],
) -> Vec<(usize, &'static str, usize, usize)> {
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
            if let Ok(j) = p.access.storage.binary_search_by_key(&binding, |&(b, _)| b) {
                if p.access.storage[j].1 {
                    ro.push(b.0);
                } else {
                    rw.push(b.0);
                }
            }
        }
        for &r in &ro {
            for &w in &rw {
                out.push((p.node, p.label, r, w));
            }
        }
    }
    out.sort_unstable();
    out.dedup();
    out
}

/// Pairs of values that one dispatch binds with different access (one read-only, one
/// read-write): WebGPU forbids that for one buffer, so they must be in different arenas. A
/// value inside another counts as its root (it shares the root's memory and arena).
pub(super) fn conflicts(
    g: &Graph,
    lt: &Lifetimes,
    pending: &[PendingStep],
) -> Result<Vec<(usize, usize)>> {
    let mut out = Vec::new();
    for (node, label, r, w) in access_pairs(lt, pending) {
        let (r, w) = (lt.root(r).0, lt.root(w).0);
        if r == w {
            bail!(
                "node '{}': kernel {label} binds {} both read-only and read-write",
                g.nodes[node].name,
                owner_name(g, lt.owner[r])
            );
        }
        out.push((r.min(w), r.max(w)));
    }
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// The memory plan of `g` on `gpu` without creating any buffer or pipeline.
pub fn plan_report(gpu: &Arc<Gpu>, g: &Graph, opts: &CompileOptions) -> Result<PlanReport> {
    let lowered = lowered(gpu, g, opts)?;
    let g = lowered.as_ref().unwrap_or(g);
    let lt = lifetimes_for(gpu, g, opts)?;
    let rec = record(gpu, g, &lt, opts, false)?;
    let conflicts = conflicts(g, &lt, &rec.pending)?;
    let (mp, limits) = memory_plan(&gpu.limits, g, &lt, &conflicts, opts)?;
    let (free, _) = memory_plan(&gpu.limits, g, &lt, &[], opts)?;
    Ok(PlanReport {
        values: lt
            .owner
            .iter()
            .zip(lt.planned_intervals())
            .map(|(o, v)| (owner_name(g, *o), v))
            .collect(),
        dispatches: rec.pending.len(),
        traffic_bytes: rec.traffic,
        in_place_values: lt.in_place_count(),
        constant_bytes: rec.constant_bytes,
        plan_bytes: mp.total_bytes(),
        live_peak_bytes: plan::live_peak(&lt.planned_intervals()),
        arenas: mp.arena_bytes.clone(),
        limits,
        conflicts: conflicts.len(),
        plan_without_conflicts_bytes: free.total_bytes(),
    })
}
