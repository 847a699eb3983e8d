//! The graph: named tensors with static shapes and the ops between them.
//!
//! Model code builds a [`Graph`] once per input size; it is then compiled for a backend
//! ([`Program`]): the CPU executor runs each op's plain reference implementation, the GPU
//! executor turns the nodes into a flat list of dispatches with buffers from a lifetime-based
//! memory plan ([`plan`]), pipelines cached by kernel (not by shape) and parameters in a uniform
//! buffer. A forward pass does no CPU readback.

pub mod cpu;
mod debug;
pub mod gpu;
pub mod plan;
pub mod precision;
mod program;
pub mod record;

pub use crate::backend::Backend;
pub use program::{CompileOptions, Program, ProgramStats};
pub use record::Encoder;

/// What an op derived from its constant inputs when a CPU program was compiled
/// ([`Op::cpu_prepare`]), handed back to it on every run ([`Op::cpu_prepared`]).
pub type Prepared = Arc<dyn std::any::Any + Send + Sync>;

use crate::bail;
use crate::error::Result;
use crate::tensor::{shape_str, Tensor};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TensorId(pub u32);

impl TensorId {
    pub fn idx(self) -> usize {
        self.0 as usize
    }
}

#[derive(Clone, Debug)]
pub enum TensorKind {
    /// Set before every run.
    Input,
    /// A constant (weights), uploaded once per program.
    Constant(Arc<Tensor>),
    /// Produced by a node.
    Value,
}

/// The element type a tensor is stored in. Graphs are built in f32 (the CPU backend computes
/// in f32 only); a GPU program compiled with `--precision f16` stores the values and
/// constants of the ops that have f16 kernels as f16 ([`precision::lower_f16`]), and every
/// kernel accumulates in f32 whatever it loads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum DType {
    #[default]
    F32,
    F16,
}

impl DType {
    /// Bytes of one element.
    pub fn size(self) -> u64 {
        match self {
            DType::F32 => 4,
            DType::F16 => 2,
        }
    }
    /// Bytes of `numel` elements, rounded up to whole 32-bit words (buffers, copies and the
    /// guard words work in words).
    pub fn bytes(self, numel: usize) -> u64 {
        (numel as u64 * self.size()).div_ceil(4) * 4
    }
    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
        }
    }
    /// The value of a shader type define (`alias XT = f32;` lines, see
    /// [`crate::gpu::Kernel::dtype`]): the type's bits.
    pub fn define(self) -> i64 {
        match self {
            DType::F32 => 32,
            DType::F16 => 16,
        }
    }
}

/// For [`Op::gpu_dtypes`]: every input and output in f16.
pub fn all_f16(n_inputs: usize, n_outputs: usize) -> Option<(Vec<DType>, Vec<DType>)> {
    Some((vec![DType::F16; n_inputs], vec![DType::F16; n_outputs]))
}

/// For [`Op::gpu_dtypes`] of ops that keep their inputs' precision (elementwise, layout and
/// resampling ops): f16 when every input is stored as f16, else f32 (so a value kept in f32
/// on purpose, e.g. the disparity, stays f32 through them).
pub fn follow_f16(have: &[DType], n_outputs: usize) -> Option<(Vec<DType>, Vec<DType>)> {
    if !have.is_empty() && have.iter().all(|&t| t == DType::F16) {
        all_f16(have.len(), n_outputs)
    } else {
        None
    }
}

#[derive(Clone, Debug)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Vec<usize>,
    pub kind: TensorKind,
    /// Index of the producing node for values.
    pub producer: Option<usize>,
    /// The storage type (f32 in every graph the model builds; see [`DType`]).
    pub dtype: DType,
}

impl TensorInfo {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    /// Bytes of storage in its dtype (whole 32-bit words).
    pub fn bytes(&self) -> u64 {
        self.dtype.bytes(self.numel())
    }
}

/// Buffer handle inside a compiled GPU program (tensor, constant, scratch or dummy).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BufRef(pub(crate) usize);

/// A tensor as a GPU op sees it: its buffer and shape. The buffer is a binding of the
/// tensor's range of an arena (see [`gpu`]), rounded up to 16 bytes: kernels must take sizes
/// from their parameters, never from `arrayLength`.
#[derive(Clone, Debug)]
pub struct GpuTensor {
    pub buf: BufRef,
    /// The graph shape (for a re-laid-out constant, the shape before re-layout).
    pub shape: Vec<usize>,
    /// A constant in the layout the op asked for through [`Op::gpu_constant_layout`].
    pub relaid: bool,
    /// The element type of the buffer (f16 only for ops whose [`Op::gpu_dtypes`] asks for it).
    pub dtype: DType,
}

impl GpuTensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// What an op's GPU encoder gets: its inputs, outputs and scratch buffers.
pub struct GpuIo {
    pub inputs: Vec<GpuTensor>,
    pub outputs: Vec<GpuTensor>,
    pub scratch: Vec<BufRef>,
    /// Per input: whether it already lies in its place inside output 0, written there by its
    /// producer (a concatenation's input placed in place by the memory plan, see
    /// [`Op::gpu_concat_axis`]); such an input needs no copy. False for every other op.
    pub in_place: Vec<bool>,
}

/// One operation kind. Implementations live in `src/ops/`, one file each, holding the shape
/// rule, the CPU reference and the GPU dispatch.
pub trait Op: Send + Sync + std::fmt::Debug {
    /// Short kind name used in messages and benchmarks, e.g. "conv2d".
    fn kind(&self) -> &'static str;
    /// Output shapes from input shapes, or a message saying what does not fit.
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String>;
    /// CPU reference. `outputs` are allocated with the inferred shapes and zero-filled (unless
    /// [`Op::cpu_writes_all`]).
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]);
    /// Whether [`Op::cpu`] writes every value of every output, whatever they held: then the
    /// CPU executor may hand it reused buffers with stale contents instead of zeros. Default
    /// `false` (an op that accumulates into its outputs, or leaves some values untouched).
    fn cpu_writes_all(&self) -> bool {
        false
    }
    /// CPU only: whether the executor may run this node in place, writing its one output over
    /// input 0 where that input is a value read for the last time by this node and has the
    /// output's shape ([`Op::cpu_in_place`] then runs instead of [`Op::cpu`]). Default
    /// `false`.
    fn cpu_in_place_ok(&self) -> bool {
        false
    }
    /// CPU only: the run in place of a node whose [`Op::cpu_in_place_ok`] is true: `io` holds
    /// input 0 on entry and must hold output 0 (the same values [`Op::cpu`] gives, bit for
    /// bit) on return; `rest` are inputs 1... The default runs [`Op::cpu`] on a copy.
    fn cpu_in_place(&self, rest: &[&Tensor], io: &mut Tensor) {
        let x = io.clone();
        let mut ins = vec![&x];
        ins.extend_from_slice(rest);
        let mut out = vec![Tensor::zeros(&x.shape)];
        self.cpu(&ins, &mut out);
        *io = out.remove(0);
    }
    /// GPU memory plan: `Some(axis)` when output 0 is the inputs laid end to end along `axis`
    /// (a concatenation). The plan may then place an input inside the output, so that its
    /// producer writes it in place ([`plan::lifetimes_in_place`]); the op's [`Op::gpu`] copies
    /// only the inputs whose [`GpuIo::in_place`] is false. Default `None`.
    fn gpu_concat_axis(&self) -> Option<usize> {
        None
    }
    /// Record the GPU dispatches of this op.
    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()>;
    /// Scratch buffers (in f32 elements) the GPU path needs while this node runs.
    fn scratch(&self, _inputs: &[&[usize]]) -> Vec<usize> {
        Vec::new()
    }
    /// GPU only: a different memory layout for constant input `input` (e.g. packed
    /// weights), as `(layout key, values)`. Computed once when the program is compiled; nodes
    /// asking for the same key of the same constant share one upload. `None`: as stored.
    fn gpu_constant_layout(
        &self,
        _input: usize,
        _t: &Tensor,
        _gpu: &crate::gpu::Gpu,
    ) -> Option<(String, Vec<f32>)> {
        None
    }
    /// CPU only: data derived once, when the program is compiled, from the inputs that are
    /// graph constants (`constants[i]` is `Some` for those; `shapes` are every input's), e.g.
    /// transformed convolution weights. `None` (the default): the node runs [`Op::cpu`].
    /// Called only for nodes with a constant input, once per distinct (op, constants, input
    /// shapes): nodes that repeat one (the GRU iterations) share the value. Skipped when
    /// `CompileOptions::cpu_prepare` is false.
    fn cpu_prepare(
        &self,
        _constants: &[Option<&Tensor>],
        _shapes: &[&[usize]],
    ) -> Option<Prepared> {
        None
    }
    /// CPU only: the run of a node whose [`Op::cpu_prepare`] returned `prepared`; the same
    /// contract as [`Op::cpu`] (which it defaults to), the constants still among `inputs`.
    fn cpu_prepared(&self, inputs: &[&Tensor], _prepared: &Prepared, outputs: &mut [Tensor]) {
        self.cpu(inputs, outputs)
    }
    /// CPU only: whether [`Op::cpu_prepared`] reads the values of input `input` (a Winograd
    /// convolution reads its transformed weights instead of input 1). Default `true`.
    fn cpu_prepared_reads(&self, _input: usize) -> bool {
        true
    }
    /// CPU only: bytes held by a value this op's [`Op::cpu_prepare`] returned (memory
    /// accounting: `ProgramStats::prepared_bytes`). Default 0.
    fn cpu_prepared_bytes(&self, _prepared: &Prepared) -> u64 {
        0
    }
    /// GPU programs in f16 (`--precision f16`): the storage types this op's kernels read
    /// and write, as `(inputs, outputs)`, given the types its inputs are stored in (`have`;
    /// graph constants count as f16: they can be uploaded in either), each kernel
    /// accumulating in f32. `None` (the default): f32 only; the compiler converts f16
    /// inputs to f32 and the outputs back where f16 readers want them
    /// ([`precision::lower_f16`]). An op kept in f32 on purpose says why in its docs.
    fn gpu_dtypes(&self, _have: &[DType], _n_outputs: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        None
    }
    /// Fusion accounting (`bench model --plan-only`): how many dispatches and f32 bytes of
    /// activations more than this op's own pass (its node traffic, each input and output
    /// once) the work it fuses would take as the official code runs it, each elementwise
    /// operation a pass of its own (an activation after a convolution or a norm, a residual
    /// add, the GRU's gate arithmetic). Default `(0, 0)`: nothing fused.
    fn unfused_passes(&self, _inputs: &[&[usize]], _outputs: &[&[usize]]) -> (usize, u64) {
        (0, 0)
    }
    /// Multiply-accumulate count (for benchmarks and the cost report).
    fn macs(&self, _inputs: &[&[usize]], _outputs: &[&[usize]]) -> u64 {
        0
    }
}

#[derive(Debug)]
pub struct Node {
    pub name: String,
    /// The part of the network it belongs to (per-stage timings and plans); "" when untagged.
    pub stage: &'static str,
    /// Shared, so that a lowered copy of the graph ([`precision::lower_f16`]) reuses the ops.
    pub op: Arc<dyn Op>,
    pub inputs: Vec<TensorId>,
    pub outputs: Vec<TensorId>,
}

#[derive(Debug, Default)]
pub struct Graph {
    pub tensors: Vec<TensorInfo>,
    pub nodes: Vec<Node>,
    /// Tensors the caller reads after a run; they are never reused by the memory plan.
    pub outputs: Vec<TensorId>,
    /// The stage tag of the nodes added next ([`Graph::set_stage`]).
    stage: &'static str,
    /// Already an f16 lowering ([`precision::lower_f16`]): compiled as it is.
    lowered: bool,
}

impl Graph {
    pub fn new() -> Graph {
        Graph::default()
    }

    fn push(
        &mut self,
        name: &str,
        shape: &[usize],
        kind: TensorKind,
        producer: Option<usize>,
    ) -> TensorId {
        let id = TensorId(self.tensors.len() as u32);
        self.tensors.push(TensorInfo {
            name: name.to_string(),
            shape: shape.to_vec(),
            kind,
            producer,
            dtype: DType::F32,
        });
        id
    }

    /// A tensor set before each run.
    pub fn input(&mut self, name: &str, shape: &[usize]) -> TensorId {
        self.push(name, shape, TensorKind::Input, None)
    }

    /// A constant (weights): a tensor, or one shared with its owner (an `Arc`, e.g. from
    /// [`crate::weights::Weights::shared`]: the graph then holds no copy of its values).
    pub fn constant(&mut self, name: &str, t: impl Into<Arc<Tensor>>) -> TensorId {
        let t = t.into();
        let shape = t.shape.clone();
        self.push(name, &shape, TensorKind::Constant(t), None)
    }

    /// Add a node; its outputs are named `name` (one output) or `name.i`.
    /// Shape mismatches give an error naming the node, the op, its inputs and their shapes.
    pub fn op(
        &mut self,
        name: &str,
        op: impl Op + 'static,
        inputs: &[TensorId],
    ) -> Result<Vec<TensorId>> {
        self.op_boxed(name, Box::new(op), inputs)
    }

    pub fn op_boxed(
        &mut self,
        name: &str,
        op: Box<dyn Op>,
        inputs: &[TensorId],
    ) -> Result<Vec<TensorId>> {
        for &i in inputs {
            if i.idx() >= self.tensors.len() {
                bail!(
                    "node '{name}' ({}): input id {} does not exist",
                    op.kind(),
                    i.0
                );
            }
        }
        let shapes: Vec<&[usize]> = inputs
            .iter()
            .map(|&i| self.tensors[i.idx()].shape.as_slice())
            .collect();
        let outs = match op.infer(&shapes) {
            Ok(o) => o,
            Err(msg) => {
                let desc: Vec<String> = inputs
                    .iter()
                    .map(|&i| {
                        format!(
                            "'{}' {}",
                            self.tensors[i.idx()].name,
                            shape_str(&self.tensors[i.idx()].shape)
                        )
                    })
                    .collect();
                bail!(
                    "node '{name}' ({}): {msg} (inputs: {})",
                    op.kind(),
                    desc.join(", ")
                );
            }
        };
        let node_idx = self.nodes.len();
        let n = outs.len();
        let ids: Vec<TensorId> = outs
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let tname = if n == 1 {
                    name.to_string()
                } else {
                    format!("{name}.{k}")
                };
                self.push(&tname, s, TensorKind::Value, Some(node_idx))
            })
            .collect();
        self.nodes.push(Node {
            name: name.to_string(),
            stage: self.stage,
            op: Arc::from(op),
            inputs: inputs.to_vec(),
            outputs: ids.clone(),
        });
        Ok(ids)
    }

    /// Add a node with exactly one output.
    pub fn op1(
        &mut self,
        name: &str,
        op: impl Op + 'static,
        inputs: &[TensorId],
    ) -> Result<TensorId> {
        let kind = op.kind();
        let v = self.op(name, op, inputs)?;
        if v.len() != 1 {
            bail!(
                "node '{name}' ({kind}): expected one output, got {}",
                v.len()
            );
        }
        Ok(v[0])
    }

    /// Tag the nodes added from now on with `stage` (e.g. "context encoder").
    pub fn set_stage(&mut self, stage: &'static str) {
        self.stage = stage;
    }

    /// Give a tensor a (reference) name, e.g. `stage.img_branch.recon`.
    pub fn set_name(&mut self, id: TensorId, name: &str) {
        self.tensors[id.idx()].name = name.to_string();
    }

    pub fn mark_output(&mut self, id: TensorId) {
        if !self.outputs.contains(&id) {
            self.outputs.push(id);
        }
    }

    pub fn shape(&self, id: TensorId) -> &[usize] {
        &self.tensors[id.idx()].shape
    }

    pub fn name(&self, id: TensorId) -> &str {
        &self.tensors[id.idx()].name
    }

    pub fn find(&self, name: &str) -> Option<TensorId> {
        self.tensors
            .iter()
            .position(|t| t.name == name)
            .map(|i| TensorId(i as u32))
    }

    /// Check that `id` is an input of the graph and `shape` its shape.
    pub fn check_input(&self, id: TensorId, shape: &[usize]) -> Result<()> {
        let info = &self.tensors[id.idx()];
        if !matches!(info.kind, TensorKind::Input) {
            bail!("'{}' is not an input of the graph", info.name);
        }
        if shape != info.shape {
            bail!(
                "input '{}' has shape {}, the graph expects {}",
                info.name,
                shape_str(shape),
                shape_str(&info.shape)
            );
        }
        Ok(())
    }

    pub fn input_ids(&self) -> Vec<TensorId> {
        (0..self.tensors.len())
            .filter(|&i| matches!(self.tensors[i].kind, TensorKind::Input))
            .map(|i| TensorId(i as u32))
            .collect()
    }

    /// Total multiply-accumulates of all nodes.
    pub fn macs(&self) -> u64 {
        self.nodes.iter().map(|n| self.node_macs(n)).sum()
    }

    pub fn node_macs(&self, n: &Node) -> u64 {
        let ins: Vec<&[usize]> = n.inputs.iter().map(|&i| self.shape(i)).collect();
        let outs: Vec<&[usize]> = n.outputs.iter().map(|&i| self.shape(i)).collect();
        n.op.macs(&ins, &outs)
    }

    /// Fusion accounting: the dispatches and activation bytes the nodes' fused work would add
    /// as passes of its own ([`Op::unfused_passes`], summed; bytes in each node's output
    /// dtype).
    pub fn unfused_passes(&self) -> (usize, u64) {
        self.nodes.iter().fold((0, 0), |(d, b), n| {
            let ins: Vec<&[usize]> = n.inputs.iter().map(|&i| self.shape(i)).collect();
            let outs: Vec<&[usize]> = n.outputs.iter().map(|&i| self.shape(i)).collect();
            let (nd, nb) = n.op.unfused_passes(&ins, &outs);
            // Counted in f32; an f16 lowering's values are half the bytes.
            let size = n
                .outputs
                .first()
                .map_or(4, |&o| self.tensors[o.idx()].dtype.size());
            (d + nd, b + nb * size / 4)
        })
    }

    /// Bytes of all constants.
    pub fn constant_bytes(&self) -> u64 {
        self.tensors
            .iter()
            .filter(|t| matches!(t.kind, TensorKind::Constant(_)))
            .map(|t| t.bytes())
            .sum()
    }
}
