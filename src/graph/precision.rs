//! The f16 program (`--precision f16`): which values and constants are stored as f16, and
//! the conversions between the ops that have f16 kernels and those that do not.
//!
//! [`lower_f16`] copies a graph (sharing its ops and constants) with every tensor's
//! [`DType`] set: an op whose [`Op::gpu_dtypes`](super::Op::gpu_dtypes) asks for f16 gets
//! its inputs in f16 and writes f16 outputs; every other op reads and writes f32. Where a
//! value is read in a type it is not stored in, a [`Cast`] node is inserted before its first
//! such reader (one per value and type, shared by the later readers). A constant read in both
//! types is uploaded in both. Graph inputs stay f32 (callers write f32, device tensors are
//! f32); outputs keep their producer's type and are converted when read back. Tensor ids of
//! the original graph keep their meaning; the new ones (casts, constant copies) follow them.

use super::{DType, Graph, Node, TensorId, TensorKind};
use crate::error::Result;
use crate::ops::Cast;
use crate::{bail, err};
use std::collections::HashMap;
use std::sync::Arc;

/// A graph lowered to f16 and, for each of its nodes, the node of the original graph it
/// belongs to (a cast: the node that reads it).
pub struct Lowered {
    pub graph: Graph,
    pub origin: Vec<usize>,
}

impl Lowered {
    /// What runs in which precision: the op kinds with f16 outputs and those kept in f32
    /// (node counts), and the casts.
    pub fn summary(&self) -> String {
        use std::collections::BTreeMap;
        let (mut f16, mut f32) = (BTreeMap::new(), BTreeMap::new());
        let mut casts = 0;
        for n in &self.graph.nodes {
            let kind = n.op.kind();
            if kind == "cast" {
                casts += 1;
                continue;
            }
            let half = n
                .outputs
                .iter()
                .any(|o| self.graph.tensors[o.idx()].dtype == DType::F16);
            *(if half { &mut f16 } else { &mut f32 })
                .entry(kind)
                .or_insert(0usize) += 1;
        }
        let list = |m: &BTreeMap<&str, usize>| {
            m.iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        format!(
            "{} nodes in f16 ({}); {} in f32 ({}); {casts} casts",
            f16.values().sum::<usize>(),
            list(&f16),
            f32.values().sum::<usize>(),
            list(&f32)
        )
    }

    /// The casts inserted, as (value name, type it was converted to).
    pub fn casts(&self) -> Vec<(String, DType)> {
        self.graph
            .nodes
            .iter()
            .filter(|n| n.op.kind() == "cast")
            .map(|n| {
                let t = &self.graph.tensors[n.outputs[0].idx()];
                (self.graph.tensors[n.inputs[0].idx()].name.clone(), t.dtype)
            })
            .collect()
    }
}

/// The graph a GPU program compiled with `opts` on `gpu` runs: the f16 lowering of `g` when
/// `opts` asks for f16 (and `g` is not one already), else `None` (`g` itself).
pub fn lowered_for(
    gpu: &crate::gpu::Gpu,
    g: &Graph,
    opts: &super::CompileOptions,
) -> Result<Option<Lowered>> {
    if g.lowered || gpu.kernels(&opts.kernels)?.precision != crate::gpu::Precision::F16 {
        return Ok(None);
    }
    lower_f16(g).map(Some)
}

/// The types op `n` reads and writes in an f16 program, given the types of the values so
/// far (`stored`).
fn node_types(g: &Graph, n: &Node, stored: &[DType]) -> Result<(Vec<DType>, Vec<DType>)> {
    let (ni_, no) = (n.inputs.len(), n.outputs.len());
    let have: Vec<DType> = n
        .inputs
        .iter()
        .map(|&i| match g.tensors[i.idx()].kind {
            TensorKind::Constant(_) => DType::F16,
            _ => stored[i.idx()],
        })
        .collect();
    match n.op.gpu_dtypes(&have, no) {
        None => Ok((vec![DType::F32; ni_], vec![DType::F32; no])),
        Some((i, o)) if i.len() == ni_ && o.len() == no => Ok((i, o)),
        Some((i, o)) => bail!(
            "internal: node '{}' ({}) gives {} input and {} output types for {ni_} inputs and {no} outputs",
            n.name,
            n.op.kind(),
            i.len(),
            o.len()
        ),
    }
}

/// See the module docs.
pub fn lower_f16(g: &Graph) -> Result<Lowered> {
    let mut tensors = g.tensors.clone();
    let mut stored: Vec<DType> = tensors.iter().map(|t| t.dtype).collect();
    let mut types = Vec::with_capacity(g.nodes.len());
    for n in &g.nodes {
        let (ins, outs) = node_types(g, n, &stored)?;
        for (&o, &t) in n.outputs.iter().zip(&outs) {
            tensors[o.idx()].dtype = t;
            stored[o.idx()] = t;
        }
        types.push((ins, outs));
    }
    // Constants: stored in the type their first reader wants; a reader that wants the other
    // type gets a copy (same data, one more upload).
    let mut typed = vec![false; tensors.len()];
    for (n, (ins, _)) in g.nodes.iter().zip(&types) {
        for (&i, &t) in n.inputs.iter().zip(ins) {
            if matches!(g.tensors[i.idx()].kind, TensorKind::Constant(_)) && !typed[i.idx()] {
                tensors[i.idx()].dtype = t;
                typed[i.idx()] = true;
            }
        }
    }
    let mut out = Graph {
        tensors,
        nodes: Vec::with_capacity(g.nodes.len()),
        outputs: g.outputs.clone(),
        stage: "",
        lowered: true,
    };
    let mut origin = Vec::with_capacity(g.nodes.len());
    // (tensor, type) -> the tensor holding it in that type.
    let mut converted: HashMap<(TensorId, DType), TensorId> = HashMap::new();
    for (ni, (n, (ins, outs))) in g.nodes.iter().zip(&types).enumerate() {
        let mut inputs = Vec::with_capacity(n.inputs.len());
        for (&i, &want) in n.inputs.iter().zip(ins) {
            let have = out.tensors[i.idx()].dtype;
            if have == want {
                inputs.push(i);
                continue;
            }
            if let Some(&c) = converted.get(&(i, want)) {
                inputs.push(c);
                continue;
            }
            let info = &out.tensors[i.idx()];
            let name = format!("{}@{}", info.name, want.name());
            let c = TensorId(out.tensors.len() as u32);
            let mut ti = info.clone();
            ti.name = name.clone();
            ti.dtype = want;
            if let TensorKind::Constant(_) = ti.kind {
                // A copy of the constant, uploaded in the other type.
                out.tensors.push(ti);
            } else {
                ti.kind = TensorKind::Value;
                ti.producer = Some(out.nodes.len());
                out.tensors.push(ti);
                out.nodes.push(Node {
                    name,
                    stage: n.stage,
                    op: Arc::new(Cast { to: want }),
                    inputs: vec![i],
                    outputs: vec![c],
                });
                origin.push(ni);
            }
            converted.insert((i, want), c);
            inputs.push(c);
        }
        for &o in &n.outputs {
            out.tensors[o.idx()].producer = Some(out.nodes.len());
        }
        debug_assert!(n
            .outputs
            .iter()
            .zip(outs)
            .all(|(o, t)| out.tensors[o.idx()].dtype == *t));
        out.nodes.push(Node {
            name: n.name.clone(),
            stage: n.stage,
            op: n.op.clone(),
            inputs,
            outputs: n.outputs.clone(),
        });
        origin.push(ni);
    }
    if out.nodes.len() != origin.len() {
        return Err(err!("internal: lowering lost track of its nodes"));
    }
    Ok(Lowered { graph: out, origin })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Act, ChannelSoftmax, Conv2d, Rng, Unary};

    /// An op with f16 kernels (the convolution), ops without (the softmax) and an op that
    /// follows its input's type (tanh): casts appear exactly at the type changes, shared by
    /// readers of the same value, and the ids of the original tensors keep their names and
    /// shapes.
    #[test]
    fn casts_are_inserted_where_types_change() {
        let mut rng = Rng::new(1);
        let mut g = Graph::new();
        let x = g.input("x", &[1, 2, 5, 6]);
        let w = g.constant("w", rng.tensor(&[3, 2, 3, 3], 0.5));
        let a = g.op1("a", Conv2d::new(1, 1), &[x, w]).unwrap();
        let b = g.op1("b", ChannelSoftmax, &[a]).unwrap();
        let c = g.op1("c", ChannelSoftmax, &[a]).unwrap();
        let d = g.op1("d", Conv2d::new(1, 1), &[x, w]).unwrap();
        let e = g.op1("e", Unary(Act::Tanh), &[d]).unwrap();
        let f = g.op1("f", Unary(Act::Tanh), &[b]).unwrap();
        for o in [c, e, f] {
            g.mark_output(o);
        }
        let l = lower_f16(&g).unwrap();
        let lg = &l.graph;
        for id in [x, w, a, b, c, d, e, f] {
            assert_eq!(lg.name(id), g.name(id));
            assert_eq!(lg.shape(id), g.shape(id));
        }
        let t = |id: TensorId| lg.tensors[id.idx()].dtype;
        assert_eq!(
            [t(x), t(w), t(a), t(b), t(c), t(d), t(e), t(f)],
            [
                DType::F32, // graph inputs stay f32
                DType::F16,
                DType::F16,
                DType::F32,
                DType::F32,
                DType::F16,
                DType::F16, // follows d
                DType::F32, // follows b
            ]
        );
        // x -> f16 once (shared by both convolutions), a -> f32 once (for b and c).
        assert_eq!(
            l.casts(),
            vec![("x".to_string(), DType::F16), ("a".to_string(), DType::F32)]
        );
        assert_eq!(lg.nodes.len(), g.nodes.len() + 2);
        assert_eq!(l.origin, vec![0, 0, 1, 1, 2, 3, 4, 5]);
        // Every value's producer is the node that writes it.
        for (k, n) in lg.nodes.iter().enumerate() {
            for o in &n.outputs {
                assert_eq!(lg.tensors[o.idx()].producer, Some(k));
            }
        }
    }
}
