//! CPU executor: runs every node's reference implementation in order, freeing each value after
//! its last reader (the same lifetimes as the GPU memory plan).

use super::{Graph, Prepared, TensorId, TensorKind};
use crate::bail;
use crate::error::Result;
use crate::tensor::Tensor;
use std::collections::HashMap;

/// Last node index that reads each tensor (usize::MAX for graph outputs / kept tensors).
pub fn last_uses(g: &Graph, keep: &[TensorId]) -> Vec<usize> {
    let mut last = vec![0usize; g.tensors.len()];
    for (i, n) in g.nodes.iter().enumerate() {
        for &t in &n.inputs {
            last[t.idx()] = last[t.idx()].max(i);
        }
        for &t in &n.outputs {
            last[t.idx()] = last[t.idx()].max(i);
        }
    }
    for &t in g.outputs.iter().chain(keep) {
        last[t.idx()] = usize::MAX;
    }
    last
}

pub struct CpuRun {
    pub values: HashMap<TensorId, Tensor>,
    /// Largest sum of live activation bytes seen during the run.
    pub peak_bytes: u64,
    /// Wall-clock seconds of every node.
    pub node_seconds: Vec<f64>,
}

/// Run the graph on the CPU. `observe(node_index, outputs)` is called after every node (debug
/// dumps); tensors in `keep` and the graph outputs are returned. `prepared[node]`: what the
/// node's op prepared at compile time ([`super::Op::cpu_prepare`]; empty: nothing).
pub fn run(
    g: &Graph,
    inputs: &HashMap<TensorId, Tensor>,
    prepared: &[Option<Prepared>],
    keep: &[TensorId],
    mut observe: Option<&mut dyn FnMut(usize, &[(TensorId, &Tensor)])>,
) -> Result<CpuRun> {
    let last = last_uses(g, keep);
    let mut vals: HashMap<TensorId, Tensor> = HashMap::new();
    let mut live = 0u64;
    let mut peak = 0u64;
    for id in g.input_ids() {
        let info = &g.tensors[id.idx()];
        let Some(t) = inputs.get(&id) else {
            bail!("input '{}' was not set", info.name)
        };
        g.check_input(id, &t.shape)?;
        live += info.bytes();
        vals.insert(id, t.clone());
    }
    let mut node_seconds = Vec::with_capacity(g.nodes.len());
    for (ni, node) in g.nodes.iter().enumerate() {
        let t0 = std::time::Instant::now();
        let mut outs: Vec<Tensor> = node
            .outputs
            .iter()
            .map(|&o| Tensor::zeros(g.shape(o)))
            .collect();
        {
            let ins: Vec<&Tensor> = node
                .inputs
                .iter()
                .map(|&i| match &g.tensors[i.idx()].kind {
                    TensorKind::Constant(c) => c.as_ref(),
                    _ => vals
                        .get(&i)
                        .expect("graph order: value read before it was produced"),
                })
                .collect();
            match prepared.get(ni).and_then(Option::as_ref) {
                Some(p) => node.op.cpu_prepared(&ins, p, &mut outs),
                None => node.op.cpu(&ins, &mut outs),
            }
        }
        node_seconds.push(t0.elapsed().as_secs_f64());
        for (&o, t) in node.outputs.iter().zip(outs) {
            live += g.tensors[o.idx()].bytes();
            vals.insert(o, t);
        }
        peak = peak.max(live);
        if let Some(f) = observe.as_mut() {
            let v: Vec<(TensorId, &Tensor)> =
                node.outputs.iter().map(|&o| (o, &vals[&o])).collect();
            f(ni, &v);
        }
        for &t in node.inputs.iter().chain(&node.outputs) {
            if last[t.idx()] == ni && !matches!(g.tensors[t.idx()].kind, TensorKind::Constant(_)) {
                if vals.remove(&t).is_some() {
                    live -= g.tensors[t.idx()].bytes();
                }
            }
        }
    }
    Ok(CpuRun {
        values: vals,
        peak_bytes: peak,
        node_seconds,
    })
}
