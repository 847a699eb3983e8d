//! CPU executor: runs every node's reference implementation in order, freeing each value after
//! its last reader (the same lifetimes as the GPU memory plan).
//!
//! Freed buffers go to a pool by length and are handed to later outputs of the same length
//! (a forward pass repeats few shapes), so that large outputs do not each come fresh from the
//! operating system: a fresh allocation above glibc's mmap threshold (32 MiB; the full-size
//! 2-D and 1/4-scale 3-D activations are 39-79 MiB) is page-faulted in on first touch and
//! unmapped when freed, which costs more than a pass over the values. The pool only keeps
//! buffers of at least 32 MiB (smaller ones malloc reuses anyway) and only what fits under the
//! run's live peak so far (live + pooled <= peak, trimmed when new outputs grow the live set),
//! so the memory held never exceeds the live peak the run reports. A pooled buffer is zero-filled before reuse unless
//! the op writes every output value ([`super::Op::cpu_writes_all`]). A buffer whose length no
//! later node's output has is freed, not pooled (the 39-79 MiB buffers of the encoders and
//! the 3-D stage are otherwise held through the GRU iterations, where nothing takes them).
//!
//! Smaller values live on malloc's heap, which keeps freed memory for reuse (no page faults)
//! but does not give it back: at 480x640 the heap held 117 MiB of freed values when the 3-D
//! stage's live set peaked. Before a node whose live set, with the pool and an estimate of
//! the heap's freed bytes (the resident set, read from `/proc/self/status`, less what the run
//! holds and the resident base it started with), would exceed the run's planned live peak
//! by more than a margin, the heap is trimmed (`malloc_trim`, glibc only; elsewhere nothing
//! is trimmed). That is about 50 times in a 480x640 run of 654 nodes, where the resident
//! peak is made, instead of after every node, which cost 15-25 % of the forward pass in page
//! faults on the 2-vCPU machine. A run whose planned live peak is under 64 MiB never trims
//! (a trim is process-wide; small graphs gain nothing from it).
//!
//! A node whose op can run in place ([`super::Op::cpu_in_place_ok`]: instance norm) and whose
//! input 0 is a value it reads for the last time, of the output's shape, writes its output
//! over that input's buffer ([`super::Op::cpu_in_place`]): one buffer for the two.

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
    /// Most bytes the buffer pool held at once.
    pub pool_peak_bytes: u64,
    /// [`Prep::PerRun`]: the most bytes of prepared values held at once.
    pub prepared_peak_bytes: u64,
    /// How many times the heap was trimmed (module docs).
    pub heap_trims: usize,
    /// Wall-clock seconds of every node.
    pub node_seconds: Vec<f64>,
}

/// The per-node callback of [`run`].
pub type Observe<'a> = Option<&'a mut dyn FnMut(usize, &[(TensorId, &Tensor)])>;

/// Run the graph on the CPU. `observe(node_index, outputs)` is called after every node (debug
/// dumps); tensors in `keep` and the graph outputs are returned. `prepared`: what the nodes
/// run with, prepared at compile time or in this run ([`Prep`]).
pub fn run(
    g: &Graph,
    inputs: &HashMap<TensorId, Tensor>,
    prepared: &Prep,
    keep: &[TensorId],
    observe: Observe<'_>,
) -> Result<CpuRun> {
    run_pooled(g, inputs, prepared, keep, observe, POOL_MIN_BYTES)
}

/// What the CPU executor runs the nodes with ([`super::Op::cpu_prepare`]).
#[derive(Clone, Default)]
pub enum Prep {
    /// Every node runs [`super::Op::cpu`].
    #[default]
    Off,
    /// Prepared once, at compile time, and kept: per node (shared by the nodes of a group).
    Kept(Vec<Option<Prepared>>),
    /// Prepared in every run, when the first node of its group runs, and dropped after the
    /// group's last node (like a value): the memory of the prepared data is held only while
    /// it is used, at the cost of preparing it each run.
    PerRun(Groups),
}

/// Nodes that share one prepared value: the same op on the same constants and input shapes
/// (the GRU iterations).
#[derive(Clone, Default)]
pub struct Groups {
    /// Per node: its group (nodes with a constant input), else `None`.
    pub of: Vec<Option<usize>>,
    /// Per group: the index of its last node.
    pub last: Vec<usize>,
}

impl Groups {
    /// The groups of `g`'s nodes with a constant input.
    pub fn of(g: &Graph) -> Groups {
        let mut keys: HashMap<String, usize> = HashMap::new();
        let mut groups = Groups::default();
        for (ni, n) in g.nodes.iter().enumerate() {
            let consts: Vec<Option<u32>> = n
                .inputs
                .iter()
                .map(|&i| matches!(g.tensors[i.idx()].kind, TensorKind::Constant(_)).then_some(i.0))
                .collect();
            if consts.iter().all(Option::is_none) {
                groups.of.push(None);
                continue;
            }
            let shapes: Vec<&[usize]> = n.inputs.iter().map(|&i| g.shape(i)).collect();
            let key = format!("{:?} {consts:?} {shapes:?}", n.op);
            let next = groups.last.len();
            let k = *keys.entry(key).or_insert(next);
            if k == next {
                groups.last.push(ni);
            }
            groups.last[k] = ni;
            groups.of.push(Some(k));
        }
        groups
    }

    /// What the first node of each group prepares, for every node (compile-time preparing).
    pub fn prepare_all(&self, g: &Graph) -> Vec<Option<Prepared>> {
        let mut made: Vec<Option<Option<Prepared>>> = vec![None; self.last.len()];
        g.nodes
            .iter()
            .zip(&self.of)
            .map(|(n, grp)| {
                let k = (*grp)?;
                made[k].get_or_insert_with(|| prepare(g, n)).clone()
            })
            .collect()
    }
}

/// The node's [`super::Op::cpu_prepare`] on its constant inputs.
fn prepare(g: &Graph, n: &super::Node) -> Option<Prepared> {
    let consts: Vec<Option<&Tensor>> = n
        .inputs
        .iter()
        .map(|&i| match &g.tensors[i.idx()].kind {
            TensorKind::Constant(c) => Some(c.as_ref()),
            _ => None,
        })
        .collect();
    let shapes: Vec<&[usize]> = n.inputs.iter().map(|&i| g.shape(i)).collect();
    n.op.cpu_prepare(&consts, &shapes)
}

/// [`run`] with a pool keeping buffers of at least `pool_min` bytes.
fn run_pooled(
    g: &Graph,
    inputs: &HashMap<TensorId, Tensor>,
    prepared: &Prep,
    keep: &[TensorId],
    mut observe: Observe<'_>,
    pool_min: u64,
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
        // Read where the caller holds it (no copy); counted as live until its last reader,
        // as the GPU memory plan counts it.
        live += info.bytes();
    }
    let mut node_seconds = Vec::with_capacity(g.nodes.len());
    // Prep::PerRun: each group's prepared value while it is in use, and its bytes.
    let groups = match prepared {
        Prep::PerRun(groups) => groups.last.len(),
        _ => 0,
    };
    let mut made: Vec<Option<Option<Prepared>>> = vec![None; groups];
    let (mut prepared_live, mut prepared_peak) = (0u64, 0u64);
    let mut pool = Pool {
        min_bytes: pool_min,
        last_take: last_takes(g),
        ..Pool::default()
    };
    let high = planned_peak(g, keep)?;
    let mut heap = Heap::new(high);
    for (ni, node) in g.nodes.iter().enumerate() {
        let t0 = std::time::Instant::now();
        // In place (Op::cpu_in_place_ok): the output takes over input 0's buffer, which this
        // node reads for the last time (a value, not a graph input, constant or kept tensor).
        let x0 = node.inputs.first().copied();
        let in_place = node.op.cpu_in_place_ok()
            && node.outputs.len() == 1
            && x0.is_some_and(|x| {
                matches!(g.tensors[x.idx()].kind, TensorKind::Value)
                    && last[x.idx()] == ni
                    && !node.inputs[1..].contains(&x)
                    && g.shape(x) == g.shape(node.outputs[0])
                    && vals.contains_key(&x)
            })
            && !matches!(prepared, Prep::Kept(p) if p.get(ni).is_some_and(Option::is_some))
            && !matches!(prepared, Prep::PerRun(gr) if gr.of[ni].is_some());
        let outs = if in_place {
            let x = x0.expect("checked");
            let mut t = vals.remove(&x).expect("checked");
            live -= g.tensors[x.idx()].bytes();
            let rest: Vec<&Tensor> = node.inputs[1..]
                .iter()
                .map(|&i| value_of(g, inputs, &vals, i))
                .collect();
            node.op.cpu_in_place(&rest, &mut t);
            vec![t]
        } else {
            let writes_all = node.op.cpu_writes_all();
            // The new outputs count as live: keep live + pooled within the peak so far. Pooled
            // buffers are taken first and the pool trimmed before fresh ones are allocated,
            // so a fresh output never coexists with a buffer the pool no longer has room for.
            let out_bytes: u64 = node
                .outputs
                .iter()
                .map(|&o| g.tensors[o.idx()].bytes())
                .sum();
            let pooled: Vec<Option<Tensor>> = node
                .outputs
                .iter()
                .map(|&o| pool.take_pooled(g.shape(o), writes_all))
                .collect();
            pool.trim(peak.saturating_sub(live + out_bytes));
            // Resident now: the live values, the pool and the pooled buffers just taken.
            let taken: u64 = pooled
                .iter()
                .flatten()
                .map(|t| t.data.len() as u64 * 4)
                .sum();
            heap.before_node(
                live + pool.bytes + taken,
                live + pool.bytes + out_bytes,
                high,
            );
            let mut outs: Vec<Tensor> = pooled
                .into_iter()
                .zip(&node.outputs)
                .map(|(t, &o)| t.unwrap_or_else(|| Tensor::zeros(g.shape(o))))
                .collect();
            {
                let ins: Vec<&Tensor> = node
                    .inputs
                    .iter()
                    .map(|&i| value_of(g, inputs, &vals, i))
                    .collect();
                let p = match prepared {
                    Prep::Off => None,
                    Prep::Kept(p) => p.get(ni).cloned().flatten(),
                    Prep::PerRun(groups) => groups.of[ni].and_then(|k| {
                        let p = made[k].get_or_insert_with(|| {
                            let p = prepare(g, node);
                            let b = p.as_ref().map_or(0, |p| node.op.cpu_prepared_bytes(p));
                            prepared_live += b;
                            prepared_peak = prepared_peak.max(prepared_live);
                            p
                        });
                        p.clone()
                    }),
                };
                match &p {
                    Some(p) => node.op.cpu_prepared(&ins, p, &mut outs),
                    None => node.op.cpu(&ins, &mut outs),
                }
                if let Prep::PerRun(groups) = prepared {
                    if let Some(k) = groups.of[ni].filter(|&k| groups.last[k] == ni) {
                        if let Some(Some(p)) = made[k].take() {
                            prepared_live -= node.op.cpu_prepared_bytes(&p);
                        }
                    }
                }
            }
            outs
        };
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
        let mut done = Vec::new(); // an input read twice by this node ends once
        for &t in node.inputs.iter().chain(&node.outputs) {
            if last[t.idx()] != ni || done.contains(&t) {
                continue;
            }
            done.push(t);
            match g.tensors[t.idx()].kind {
                TensorKind::Constant(_) => {}
                TensorKind::Input => live -= g.tensors[t.idx()].bytes(),
                TensorKind::Value => {
                    if let Some(v) = vals.remove(&t) {
                        live -= g.tensors[t.idx()].bytes();
                        pool.put(v.data, peak.saturating_sub(live), ni);
                    }
                }
            }
        }
    }
    Ok(CpuRun {
        values: vals,
        peak_bytes: peak,
        pool_peak_bytes: pool.peak,
        prepared_peak_bytes: prepared_peak,
        heap_trims: heap.trims,
        node_seconds,
    })
}

/// The live bytes the run will peak at, before it runs: the memory plan's lifetimes (the same
/// as this executor's: inputs live until their last reader, a node's outputs from it until
/// theirs, `keep` to the end; no binding limit on the CPU).
fn planned_peak(g: &Graph, keep: &[TensorId]) -> Result<u64> {
    let lt = super::plan::lifetimes(g, keep, u64::MAX)?;
    Ok(super::plan::live_peak(&lt.planned_intervals()))
}

/// The last node with an output of each length (values).
fn last_takes(g: &Graph) -> HashMap<usize, usize> {
    let mut last = HashMap::new();
    for (ni, node) in g.nodes.iter().enumerate() {
        for &o in &node.outputs {
            last.insert(crate::tensor::numel(g.shape(o)), ni);
        }
    }
    last
}

/// Resident bytes beyond what the run accounts for (malloc's freed heap memory) that make a
/// trim worth its page faults, where the live set nears its peak (see the module docs).
const TRIM_MIN_BYTES: u64 = 8 << 20;

/// How far past the planned live peak the resident set may go before a trim. Measured at
/// 480x640 on the 2-vCPU AVX2 machine (`bench model --backend cpu`, peak RSS, trims per run):
/// margin 32 MiB with a 16 MiB minimum 512-514 MiB, 24-27 trims; 16 / 8 MiB 504 MiB, 43-54;
/// 8 / 8 MiB 502 MiB, 85. A trim costs the page faults of the memory it gives back when the
/// heap is used again (about 2-4 % of the forward pass at 16 / 8 MiB, within the machine's
/// noise in those runs).
const TRIM_MARGIN_BYTES: u64 = 16 << 20;

/// Runs whose planned live peak is below this never trim: what a trim gives back there is
/// small, and a trim is process-wide (tests and other programs running side by side in the
/// process would fault their heap memory in again).
const TRIM_MIN_PEAK_BYTES: u64 = 64 << 20;

/// malloc's freed heap memory, measured (module docs), and the trims made.
#[derive(Default)]
struct Heap {
    /// Whether this run trims at all (glibc, [`TRIM_MIN_PEAK_BYTES`]).
    enabled: bool,
    /// The resident set at the first node (after a trim), less the bytes the run held then;
    /// `None` before it, or where the resident set cannot be read.
    base: Option<u64>,
    started: bool,
    /// The excess over `base` that the last trim left (memory malloc could not give back).
    slack: u64,
    trims: usize,
}

impl Heap {
    /// For a run whose planned live peak is `high`.
    fn new(high: u64) -> Heap {
        Heap {
            enabled: cfg!(all(target_os = "linux", target_env = "gnu"))
                && high >= TRIM_MIN_PEAK_BYTES,
            ..Heap::default()
        }
    }

    /// Before a node allocates its outputs: `held` bytes of values and pooled buffers, `next`
    /// with its outputs, `high` the run's planned live peak. Trims the heap where
    /// [`Self::wants_trim`] says so. The first node's call trims what earlier runs left and
    /// takes the base.
    fn before_node(&mut self, held: u64, next: u64, high: u64) {
        if !self.enabled {
            return;
        }
        if !self.started {
            self.started = true;
            self.trim();
            self.base = resident_bytes().map(|r| r.saturating_sub(held));
            return;
        }
        let (Some(base), Some(rss)) = (self.base, resident_bytes()) else {
            return;
        };
        let excess = rss.saturating_sub(base + held);
        if self.wants_trim(excess, next, high) {
            self.trim();
            self.slack = resident_bytes().map_or(0, |r| r.saturating_sub(base + held));
        }
    }

    /// Whether `excess` resident bytes beyond what the run holds and its base call for a
    /// trim before a node that brings the live set and pool to `next`: at least
    /// [`TRIM_MIN_BYTES`] more than the last trim left, and enough to carry the node more than
    /// [`TRIM_MARGIN_BYTES`] past `high`.
    fn wants_trim(&self, excess: u64, next: u64, high: u64) -> bool {
        excess >= self.slack + TRIM_MIN_BYTES && next + excess > high + TRIM_MARGIN_BYTES
    }

    /// Give the heap's freed memory back to the operating system.
    fn trim(&mut self) {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        {
            // SAFETY: malloc_trim only releases memory malloc holds free; no pointer changes.
            unsafe {
                libc::malloc_trim(0);
            }
            self.trims += 1;
        }
    }
}

/// The process's resident set ([`crate::bench::process_rss`]).
fn resident_bytes() -> Option<u64> {
    crate::bench::process_rss().map(|(rss, _)| rss)
}

/// The tensor `i` a node reads: a constant, a graph input or a value produced earlier.
fn value_of<'a>(
    g: &'a Graph,
    inputs: &'a HashMap<TensorId, Tensor>,
    vals: &'a HashMap<TensorId, Tensor>,
    i: TensorId,
) -> &'a Tensor {
    match &g.tensors[i.idx()].kind {
        TensorKind::Constant(c) => c.as_ref(),
        TensorKind::Input => &inputs[&i],
        TensorKind::Value => vals
            .get(&i)
            .expect("graph order: value read before it was produced"),
    }
}

/// Smallest buffer the pool keeps: glibc's largest mmap threshold. Smaller ones go back to
/// malloc, whose heap reuses them without page faults; pooling those too held 160 MiB more
/// peak RSS at 480x640 (946 vs 787 MiB) for no measurable time.
const POOL_MIN_BYTES: u64 = 32 << 20;

/// Freed value buffers by length (see the module docs).
#[derive(Default)]
struct Pool {
    free: HashMap<usize, Vec<Vec<f32>>>,
    bytes: u64,
    /// Smallest buffer kept ([`POOL_MIN_BYTES`] in [`run`]).
    min_bytes: u64,
    /// Most bytes held at once.
    peak: u64,
    /// Length -> the last node with an output of it ([`last_takes`]); a length missing is
    /// never pooled.
    last_take: HashMap<usize, usize>,
}

impl Pool {
    /// A pooled buffer for an output of `shape` (zero-filled unless `writes_all`), if one of
    /// its length is held.
    fn take_pooled(&mut self, shape: &[usize], writes_all: bool) -> Option<Tensor> {
        let n = crate::tensor::numel(shape);
        let mut data = self.free.get_mut(&n).and_then(|v| v.pop())?;
        self.bytes -= n as u64 * 4;
        if !writes_all {
            data.fill(0.0);
        }
        Some(Tensor {
            shape: shape.to_vec(),
            data,
        })
    }

    /// [`Self::take_pooled`], else a fresh zeroed buffer.
    #[cfg(test)]
    fn take(&mut self, shape: &[usize], writes_all: bool) -> Tensor {
        self.take_pooled(shape, writes_all)
            .unwrap_or_else(|| Tensor::zeros(shape))
    }

    /// Free pooled buffers until the pool holds at most `room` bytes.
    fn trim(&mut self, room: u64) {
        while self.bytes > room {
            let Some((&n, list)) = self.free.iter_mut().find(|(_, l)| !l.is_empty()) else {
                break;
            };
            list.pop();
            self.bytes -= n as u64 * 4;
        }
    }

    /// Keep `data` if it is at least `min_bytes`, a node after `node` has an output of its
    /// length and the pool then holds at most `room` bytes; else free it. Returns whether it
    /// was kept.
    fn put(&mut self, data: Vec<f32>, room: u64, node: usize) -> bool {
        let b = data.len() as u64 * 4;
        let wanted = self.last_take.get(&data.len()).is_some_and(|&l| l > node);
        if b == 0 || b < self.min_bytes || self.bytes + b > room || !wanted {
            return false;
        }
        self.bytes += b;
        self.peak = self.peak.max(self.bytes);
        self.free.entry(data.len()).or_default().push(data);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::Op;
    use crate::ops::{
        Act, AvgPool2, Concat, Conv2d, Conv3d, ConvTranspose3d, InstanceNorm, Rng, Slice,
        Upsample2Nearest,
    };

    /// Every op that claims [`Op::cpu_writes_all`] gives the same bits on outputs that held
    /// NaN (a pooled buffer's stale values) as on zeroed ones, at odd sizes and on every path
    /// (shifted-tap and im2col 3-D, strided, 1x1 direct 2-D, residual norms, odd pools).
    #[test]
    fn ops_that_write_all_overwrite_stale_outputs() {
        let mut rng = Rng::new(17);
        let mut t = |s: &[usize]| rng.tensor(s, 1.0);
        let cases: Vec<(Box<dyn Op>, Vec<Tensor>)> = vec![
            (
                Box::new(Conv3d::new(1, 1).with_bias().act(Act::Relu)),
                vec![t(&[1, 16, 3, 5, 7]), t(&[17, 16, 3, 3, 3]), t(&[17])],
            ),
            (
                Box::new(Conv3d::new(1, 1)),
                vec![t(&[2, 3, 3, 5, 4]), t(&[5, 3, 3, 3, 3])],
            ),
            (
                Box::new(Conv3d::new(2, 1)),
                vec![t(&[1, 3, 5, 5, 7]), t(&[4, 3, 3, 3, 3])],
            ),
            (
                Box::new(Conv2d::new(1, 1).with_residual()),
                vec![t(&[1, 3, 7, 9]), t(&[5, 3, 3, 3]), t(&[1, 5, 7, 9])],
            ),
            (
                Box::new(Conv2d::new(2, 1)),
                vec![t(&[2, 3, 9, 7]), t(&[4, 3, 3, 3])],
            ),
            (
                Box::new(Conv2d::new(1, 0)),
                vec![t(&[1, 6, 5, 3]), t(&[7, 6, 1, 1])],
            ),
            (
                Box::new(InstanceNorm::new(Act::Mish).with_residual()),
                vec![t(&[1, 3, 5, 7]), t(&[1, 3, 5, 7])],
            ),
            (
                Box::new(InstanceNorm::new(Act::LeakyRelu(0.1))),
                vec![t(&[2, 2, 3, 3])],
            ),
            (
                Box::new(Concat { axis: 1 }),
                vec![t(&[2, 3, 4, 5]), t(&[2, 1, 4, 5]), t(&[2, 2, 4, 5])],
            ),
            (
                Box::new(Concat { axis: 3 }),
                vec![t(&[1, 2, 3, 1]), t(&[1, 2, 3, 4])],
            ),
            (
                Box::new(Slice {
                    axis: 1,
                    start: 1,
                    len: 2,
                }),
                vec![t(&[2, 4, 3, 5])],
            ),
            (Box::new(AvgPool2), vec![t(&[1, 3, 7, 9])]),
            (Box::new(Upsample2Nearest), vec![t(&[2, 3, 3, 5])]),
        ];
        for (op, ins) in &cases {
            assert!(op.cpu_writes_all(), "{}", op.kind());
            let ins: Vec<&Tensor> = ins.iter().collect();
            let shapes: Vec<&[usize]> = ins.iter().map(|t| t.shape.as_slice()).collect();
            let out = op.infer(&shapes).unwrap().remove(0);
            let mut zeroed = vec![Tensor::zeros(&out)];
            let mut stale = vec![Tensor::full(&out, f32::NAN)];
            op.cpu(&ins, &mut zeroed);
            op.cpu(&ins, &mut stale);
            let same = zeroed[0]
                .data
                .iter()
                .zip(&stale[0].data)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(
                same,
                "{} {shapes:?}: stale output values survive",
                op.kind()
            );
        }
        // The transposed convolution scatters into its output: it must get zeros.
        assert!(!ConvTranspose3d::new().cpu_writes_all());
    }

    /// Preparing per run gives the bits of preparing at compile time, holds a group's value
    /// from its first node to its last only (two nodes on one weight share one value), and
    /// holds less at once than the compiled program keeps.
    #[test]
    fn per_run_preparation_gives_the_same_bits_and_holds_each_value_while_used() {
        use crate::graph::{Backend, CompileOptions, Program};
        let mut rng = Rng::new(8);
        let mut g = Graph::new();
        let shape = [1, 64, 7, 9];
        let x = g.input("x", &shape);
        let w: Vec<TensorId> = (0..3)
            .map(|k| g.constant(&format!("w{k}"), rng.tensor(&[64, 64, 3, 3], 0.05)))
            .collect();
        // a (w0) -> b (w1) -> c (w0 again: a's group) -> d (w2)
        let a = g.op1("a", Conv2d::new(1, 1), &[x, w[0]]).unwrap();
        let b = g.op1("b", Conv2d::new(1, 1), &[a, w[1]]).unwrap();
        let c = g.op1("c", Conv2d::new(1, 1), &[b, w[0]]).unwrap();
        let d = g.op1("d", Conv2d::new(1, 1), &[c, w[2]]).unwrap();
        g.mark_output(d);
        let groups = Groups::of(&g);
        assert_eq!(groups.of, [Some(0), Some(1), Some(0), Some(2)]);
        assert_eq!(groups.last, [2, 1, 3]);
        let g = std::sync::Arc::new(g);
        let xv = rng.tensor(&shape, 1.0);
        let run = |per_run: bool| {
            let opts = CompileOptions {
                cpu_prepare_per_run: per_run,
                ..Default::default()
            };
            let mut p = Program::compile(&Backend::Cpu, g.clone(), opts).unwrap();
            p.set_input(x, &xv).unwrap();
            p.run().unwrap();
            p.run().unwrap(); // a second run prepares again
            (p.read(d).unwrap(), p.stats())
        };
        let (kept, ks) = run(false);
        let (per, ps) = run(true);
        assert!(kept
            .data
            .iter()
            .zip(&per.data)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        // Each 64x64 3x3 weight transformed for F(2x2,3x3): 16 values per (cout, cin).
        let one = 16 * 64 * 64 * 4;
        assert_eq!(ks.prepared_bytes, 3 * one, "kept: every distinct value");
        assert_eq!(
            ks.prepared_raw_bytes,
            3 * 64 * 64 * 9 * 4,
            "raw weights unread"
        );
        assert_eq!(
            ps.prepared_bytes,
            2 * one,
            "per run: w0 and w1 while b runs"
        );
        assert_eq!(
            ps.prepared_raw_bytes, 0,
            "per run: the raw weights are read"
        );
        // Without preparing, nothing is held and the direct path runs.
        let opts = CompileOptions {
            cpu_prepare: false,
            ..Default::default()
        };
        let p = Program::compile(&Backend::Cpu, g.clone(), opts).unwrap();
        assert_eq!(p.stats().prepared_bytes, 0);
    }

    /// The pool hands a freed buffer of the same length to a later output, zero-filled
    /// unless the op writes everything, and keeps nothing beyond its room.
    /// A norm whose input is read for the last time runs in place: the same bits as out of
    /// place (its input kept alive by a later reader, or observed), and the run's live peak
    /// holds one buffer for the two; a norm whose input is read again does not.
    #[test]
    fn norms_run_in_place_where_the_input_ends() {
        let mut rng = Rng::new(12);
        let shape = [1, 6, 9, 11];
        let bytes = 6 * 9 * 11 * 4;
        let wv = rng.tensor(&[6, 6, 3, 3], 0.2);
        let xv = rng.tensor(&shape, 1.0);
        // x -> a = conv(x) -> b = norm(a) + x; `read_again`: c = b + a reads a after the norm
        let run_graph = |read_again: bool| {
            let mut g = Graph::new();
            let x = g.input("x", &shape);
            let w = g.constant("w", wv.clone());
            let a = g.op1("a", Conv2d::new(1, 1), &[x, w]).unwrap();
            let n = InstanceNorm::new(Act::Mish).with_residual();
            let b = g.op1("b", n, &[a, x]).unwrap();
            g.mark_output(b);
            if read_again {
                let add = crate::ops::Binary::new(crate::ops::BinOp::Add);
                let c = g.op1("c", add, &[b, a]).unwrap();
                g.mark_output(c);
            }
            let r = run(&g, &HashMap::from([(x, xv.clone())]), &Prep::Off, &[], None).unwrap();
            (r.values[&b].data.clone(), r.peak_bytes)
        };
        let (in_place, peak) = run_graph(false);
        let (kept, peak_kept) = run_graph(true);
        assert_eq!(in_place, kept);
        // live: x and a, then b over a's buffer (x read last by b: freed after)
        assert_eq!(peak, 2 * bytes);
        // live: x, a and b, then c
        assert!(peak_kept >= 3 * bytes, "{peak_kept}");
    }

    #[test]
    fn pool_reuses_by_length_within_its_room() {
        let n = 1000;
        let room = 3 * 4000;
        // Every length is taken again up to node 10; a length not taken after node 3 (7) is
        // never kept after it.
        let mut p = Pool {
            min_bytes: 4000,
            last_take: HashMap::from([(6, 10), (n, 10), (2 * n + 1, 10), (n + 7, 3)]),
            ..Pool::default()
        };
        assert!(!p.put(vec![5.0; 6], room, 0)); // below the pool's minimum: freed
        assert_eq!(p.bytes, 0);
        assert!(!p.put(vec![5.0; n + 7], room, 3)); // no later output of its length: freed
        assert!(!p.put(vec![5.0; 5 * n], room, 0)); // no output of its length at all
        assert_eq!(p.bytes, 0);
        assert!(p.put(vec![5.0; n], room, 0));
        assert!(!p.put(vec![6.0; 2 * n + 1], room, 0)); // over the room with the first: freed
        assert_eq!(p.bytes, 4000);
        assert!(p.take_pooled(&[n + 1], true).is_none());
        let z = p.take(&[n / 8, 8], false);
        assert_eq!(z.shape, [n / 8, 8]);
        assert!(z.data.len() == n && z.data.iter().all(|&v| v == 0.0));
        assert_eq!(p.bytes, 0);
        p.put(z.data, room, 1);
        let s = p.take(&[8, n / 8], true);
        assert_eq!(s.data.len(), n);
        let fresh = p.take(&[n], true);
        assert!(fresh.data.iter().all(|&v| v == 0.0));
        p.put(s.data, room, 2);
        p.put(fresh.data, room, 2);
        assert_eq!(p.bytes, 8000);
        p.trim(4500);
        assert_eq!(p.bytes, 4000);
        p.trim(0);
        assert_eq!(p.bytes, 0);
    }

    /// The trim decision: only a run with a large planned peak trims, only an excess of
    /// TRIM_MIN_BYTES beyond the last trim's slack, and only where it would carry the node
    /// past the planned peak by more than the margin.
    #[test]
    fn heap_trims_only_where_the_excess_passes_the_peak() {
        const MIB: u64 = 1 << 20;
        assert!(!Heap::new(TRIM_MIN_PEAK_BYTES - 1).enabled);
        let mut h = Heap::new(TRIM_MIN_PEAK_BYTES);
        assert_eq!(
            h.enabled,
            cfg!(all(target_os = "linux", target_env = "gnu"))
        );
        let high = 300 * MIB;
        // Far below the peak: never, however large the excess.
        assert!(!h.wants_trim(100 * MIB, 100 * MIB, high));
        // At the peak: an excess within the margin stays, one past it is trimmed.
        assert!(!h.wants_trim(TRIM_MARGIN_BYTES, high, high));
        assert!(h.wants_trim(TRIM_MARGIN_BYTES + TRIM_MIN_BYTES, high, high));
        // An excess below TRIM_MIN_BYTES is never worth a trim.
        assert!(!h.wants_trim(TRIM_MIN_BYTES - 1, high + TRIM_MARGIN_BYTES, high));
        // What the last trim could not give back does not count.
        h.slack = 40 * MIB;
        assert!(!h.wants_trim(
            40 * MIB + TRIM_MIN_BYTES - 1,
            high + TRIM_MARGIN_BYTES,
            high
        ));
        assert!(h.wants_trim(40 * MIB + TRIM_MIN_BYTES, high + TRIM_MARGIN_BYTES, high));
        // A disabled run reads nothing and trims nothing.
        let mut off = Heap::new(MIB);
        off.before_node(0, 10 * high, high);
        off.before_node(0, 10 * high, high);
        assert!(!off.started && off.trims == 0);
    }

    /// A chain whose values are freed and their buffers reused (same shapes, including an
    /// accumulating op after a writes-all one) gives the values of running each op alone on
    /// fresh zeroed outputs, and the reported live peak is unchanged by the pool.
    #[test]
    fn reused_buffers_give_the_same_values() {
        let mut rng = Rng::new(4);
        let mut g = Graph::new();
        let x = g.input("x", &[1, 2, 4, 6, 6]);
        let w = g.constant("w", rng.tensor(&[2, 2, 3, 3, 3], 0.3));
        let wt = g.constant("wt", rng.tensor(&[2, 2, 3, 3, 3], 0.3));
        let a = g.op1("a", Conv3d::new(2, 1), &[x, w]).unwrap();
        let b = g.op1("b", ConvTranspose3d::new(), &[a, wt]).unwrap();
        let c = g.op1("c", Conv3d::new(2, 1), &[b, w]).unwrap();
        let d = g.op1("d", ConvTranspose3d::new(), &[c, wt]).unwrap();
        let e = g.op1("e", ConvTranspose3d::new(), &[a, wt]).unwrap();
        let f = g
            .op1(
                "f",
                crate::ops::Binary::new(crate::ops::BinOp::Add),
                &[d, e],
            )
            .unwrap();
        g.mark_output(f);
        let xv = rng.tensor(&[1, 2, 4, 6, 6], 1.0);
        let run_with = |pool_min| {
            run_pooled(
                &g,
                &HashMap::from([(x, xv.clone())]),
                &Prep::Off,
                &[],
                None,
                pool_min,
            )
            .unwrap()
        };
        // Every buffer may be pooled.
        let r = run_with(1);
        let wv = match &g.tensors[w.idx()].kind {
            TensorKind::Constant(c) => c.clone(),
            _ => unreachable!(),
        };
        let wtv = match &g.tensors[wt.idx()].kind {
            TensorKind::Constant(c) => c.clone(),
            _ => unreachable!(),
        };
        use crate::ops::harness::run_cpu;
        let av = run_cpu(&Conv3d::new(2, 1), &[&xv, &wv]);
        let bv = run_cpu(&ConvTranspose3d::new(), &[&av, &wtv]);
        let cv = run_cpu(&Conv3d::new(2, 1), &[&bv, &wv]);
        let dv = run_cpu(&ConvTranspose3d::new(), &[&cv, &wtv]);
        let ev = run_cpu(&ConvTranspose3d::new(), &[&av, &wtv]);
        let fv = run_cpu(
            &crate::ops::Binary::new(crate::ops::BinOp::Add),
            &[&dv, &ev],
        );
        assert_eq!(r.values[&f].data, fv.data);
        // The live peak: the same without the pool, and as planned before the run.
        let unpooled = run_with(u64::MAX);
        assert_eq!(unpooled.values[&f].data, fv.data);
        assert_eq!(r.peak_bytes, unpooled.peak_bytes);
        assert_eq!(planned_peak(&g, &[]).unwrap(), r.peak_bytes);
        // A run this small never trims (TRIM_MIN_PEAK_BYTES).
        assert_eq!(r.heap_trims, 0);
    }
}
