//! Lifetime-based memory plan: every value (tensor or scratch buffer) lives from the step that
//! writes it to the last step that reads it, and gets a place `(arena, byte offset)` such that
//! values whose lifetimes overlap never overlap in memory. A node's outputs never share memory
//! with its inputs, because an input stays live through the node that reads it.
//!
//! Placement is "greedy by size" (as in TFLite's and ratchet's arena planners): values are
//! placed largest first, each at the lowest aligned offset where it collides with no already
//! placed value of overlapping lifetime. Arenas are capped (the adapter's `max_buffer_size`);
//! a value that fits in no existing arena under the cap opens a new one.
//!
//! Conflicts: WebGPU forbids binding one buffer both read-only and read-write in a dispatch,
//! even at disjoint ranges, so a value a dispatch reads through a `var<storage, read>` and a
//! value the same dispatch writes must live in different arenas. The GPU executor derives these
//! pairs from the recorded dispatches; each value goes to the arena, among those holding none
//! of its conflicting values, that grows least (a new arena "grows" by the value's size).
//!
//! The values and their lifetimes ([`lifetimes`]) and the [`PlanReport`] are backend-neutral:
//! the CPU backend frees tensors on the same lifetimes, and `bench --plan-only` reports both.

use super::{Graph, TensorId, TensorKind};
use crate::bail;
use crate::gpu::fmt_bytes;
use crate::tensor::shape_str;

/// One value to place: `bytes`, and the first and last step (inclusive) it is live.
#[derive(Clone, Copy, Debug)]
pub struct Interval {
    pub bytes: u64,
    pub first: usize,
    pub last: usize,
}

impl Interval {
    /// Whether the two values are live at a common step.
    pub fn lifetimes_overlap(&self, o: &Interval) -> bool {
        self.first <= o.last && o.first <= self.last
    }
}

/// What the device allows.
#[derive(Clone, Copy, Debug)]
pub struct PlanLimits {
    /// Every offset is a multiple of this (`min_storage_buffer_offset_alignment`); at least 1.
    pub align: u64,
    /// Largest arena in bytes (`max_buffer_size`, or smaller).
    pub max_arena: u64,
}

/// Where a value lives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Placement {
    pub arena: usize,
    pub offset: u64,
}

#[derive(Clone, Debug, Default)]
pub struct MemoryPlan {
    /// Place of each interval.
    pub place: Vec<Placement>,
    /// Bytes of each arena (the end of its highest value).
    pub arena_bytes: Vec<u64>,
}

impl MemoryPlan {
    /// Total bytes of all arenas: the activation memory the plan needs.
    pub fn total_bytes(&self) -> u64 {
        self.arena_bytes.iter().sum()
    }
}

/// A value larger than [`PlanLimits::max_arena`] (index into the intervals).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TooLarge(pub usize);

/// Live bytes at every step (index = step).
pub fn live_bytes(iv: &[Interval]) -> Vec<u64> {
    let steps = iv
        .iter()
        .map(|i| i.last.max(i.first) + 1)
        .max()
        .unwrap_or(0);
    let mut delta = vec![0i128; steps + 1];
    for i in iv {
        delta[i.first] += i.bytes as i128;
        delta[i.last.max(i.first) + 1] -= i.bytes as i128;
    }
    let mut cur = 0i128;
    let mut out = Vec::with_capacity(steps);
    for d in &delta[..steps] {
        cur += d;
        out.push(cur as u64);
    }
    out
}

/// Largest sum of simultaneously live bytes: a lower bound for any plan.
pub fn live_peak(iv: &[Interval]) -> u64 {
    live_bytes(iv).into_iter().max().unwrap_or(0)
}

/// The first step at which the live bytes reach [`live_peak`].
pub fn peak_step(iv: &[Interval]) -> usize {
    let live = live_bytes(iv);
    let peak = live.iter().copied().max().unwrap_or(0);
    live.iter().position(|&b| b == peak).unwrap_or(0)
}

fn align_up(x: u64, a: u64) -> u64 {
    x.div_ceil(a) * a
}

/// Every value in its own arena at offset 0 (no reuse: op tests with guard words).
pub fn separate(iv: &[Interval]) -> MemoryPlan {
    MemoryPlan {
        place: (0..iv.len())
            .map(|arena| Placement { arena, offset: 0 })
            .collect(),
        arena_bytes: iv.iter().map(|v| v.bytes).collect(),
    }
}

/// Plan `iv` within `limits` (greedy by size, see the module docs). `conflicts` are pairs of
/// values (indices into `iv`) that must not share an arena.
///
/// When a value fits in no hole, appending it to an arena and opening a new arena cost the
/// same now; a new arena leaves more freedom to later values kept apart by conflicts (the
/// residual blocks' chains of full-resolution tensors: 1.07x the live peak instead of 1.41x
/// on the network), appending keeps fewer buffers. Both are tried; the smaller plan wins.
pub fn plan(
    iv: &[Interval],
    conflicts: &[(usize, usize)],
    limits: PlanLimits,
) -> Result<MemoryPlan, TooLarge> {
    if let Some(i) = iv.iter().position(|v| v.bytes > limits.max_arena) {
        return Err(TooLarge(i));
    }
    let a = greedy_by_size(iv, conflicts, limits, true);
    let b = greedy_by_size(iv, conflicts, limits, false);
    let key = |p: &MemoryPlan| (p.total_bytes(), p.arena_bytes.len());
    Ok(if key(&b) <= key(&a) { b } else { a })
}

fn greedy_by_size(
    iv: &[Interval],
    conflicts: &[(usize, usize)],
    limits: PlanLimits,
    open_on_tie: bool,
) -> MemoryPlan {
    let align = limits.align.max(1);
    let mut apart: Vec<Vec<usize>> = vec![Vec::new(); iv.len()];
    for &(a, b) in conflicts {
        if a != b && a < iv.len() && b < iv.len() {
            apart[a].push(b);
            apart[b].push(a);
        }
    }
    let mut order: Vec<usize> = (0..iv.len()).collect();
    order.sort_by_key(|&i| (std::cmp::Reverse(iv[i].bytes), iv[i].first, i));
    let mut place = vec![
        Placement {
            arena: usize::MAX,
            offset: 0
        };
        iv.len()
    ];
    let mut arena_bytes: Vec<u64> = Vec::new();
    // Values placed in each arena.
    let mut members: Vec<Vec<usize>> = Vec::new();
    let mut busy: Vec<(u64, u64)> = Vec::new();
    for &i in &order {
        let v = iv[i];
        // Best arena: the first where the value fits without growing it; else the one that
        // grows least within the cap; else a new one.
        let mut best: Option<(u64, usize, u64)> = None; // (growth, arena, offset)
        for (a, m) in members.iter().enumerate() {
            if apart[i].iter().any(|&j| place[j].arena == a) {
                continue;
            }
            busy.clear();
            busy.extend(
                m.iter()
                    .filter(|&&j| iv[j].lifetimes_overlap(&v) && iv[j].bytes > 0)
                    .map(|&j| (place[j].offset, place[j].offset + iv[j].bytes)),
            );
            busy.sort_unstable();
            let off = lowest_fit(&busy, v.bytes, align);
            if off + v.bytes > limits.max_arena {
                continue;
            }
            let growth = (off + v.bytes).saturating_sub(arena_bytes[a]);
            if best.is_none_or(|(g, _, _)| growth < g) {
                best = Some((growth, a, off));
            }
            if growth == 0 {
                break;
            }
        }
        let t = align_up(v.bytes, align);
        let (a, off) = match best {
            // A new arena costs the value's bytes; the alignment padding of appending is not
            // worth an extra buffer.
            Some((g, a, off)) if g < t || (g == t && !open_on_tie) => (a, off),
            _ => {
                members.push(Vec::new());
                arena_bytes.push(0);
                (members.len() - 1, 0)
            }
        };
        place[i] = Placement {
            arena: a,
            offset: off,
        };
        members[a].push(i);
        arena_bytes[a] = arena_bytes[a].max(off + v.bytes);
    }
    MemoryPlan { place, arena_bytes }
}

/// Check a plan independently of how it was made: every place is aligned and inside its
/// arena, every arena is within the cap, conflicting values are in different arenas, and values
/// live at the same step never share a byte.
pub fn verify(
    iv: &[Interval],
    conflicts: &[(usize, usize)],
    p: &MemoryPlan,
    l: PlanLimits,
) -> Result<(), String> {
    if p.place.len() != iv.len() {
        return Err(format!("{} places for {} values", p.place.len(), iv.len()));
    }
    for (k, (v, pl)) in iv.iter().zip(&p.place).enumerate() {
        let Some(&arena) = p.arena_bytes.get(pl.arena) else {
            return Err(format!(
                "value {k} in arena {} of {}",
                pl.arena,
                p.arena_bytes.len()
            ));
        };
        if pl.offset % l.align.max(1) != 0 || pl.offset + v.bytes > arena {
            return Err(format!(
                "value {k} of {} B at {pl:?}: unaligned or outside its arena of {arena} B",
                v.bytes
            ));
        }
    }
    if let Some(b) = p.arena_bytes.iter().find(|&&b| b > l.max_arena) {
        return Err(format!("arena of {b} B over the cap of {} B", l.max_arena));
    }
    for &(a, b) in conflicts {
        if p.place[a].arena == p.place[b].arena {
            return Err(format!(
                "conflicting values {a} and {b} share arena {}",
                p.place[a].arena
            ));
        }
    }
    let steps = iv
        .iter()
        .map(|v| v.last.max(v.first) + 1)
        .max()
        .unwrap_or(0);
    let mut starts: Vec<Vec<usize>> = vec![Vec::new(); steps];
    for (k, v) in iv.iter().enumerate() {
        if v.bytes > 0 {
            starts[v.first].push(k);
        }
    }
    let mut live: Vec<usize> = Vec::new();
    let mut ranges: Vec<(usize, u64, u64, usize)> = Vec::new();
    for (s, new) in starts.iter().enumerate() {
        live.retain(|&k| iv[k].last >= s);
        live.extend(new);
        ranges.clear();
        ranges.extend(live.iter().map(|&k| {
            let pl = p.place[k];
            (pl.arena, pl.offset, pl.offset + iv[k].bytes, k)
        }));
        ranges.sort_unstable();
        for w in ranges.windows(2) {
            if w[0].0 == w[1].0 && w[0].2 > w[1].1 {
                return Err(format!(
                    "step {s}: values {} and {} overlap in arena {}",
                    w[0].3, w[1].3, w[0].0
                ));
            }
        }
    }
    if p.total_bytes() < live_peak(iv) {
        return Err("plan smaller than the live peak".into());
    }
    Ok(())
}

/// The lowest `align`-ed offset where `bytes` fit between the `busy` ranges (sorted by start).
fn lowest_fit(busy: &[(u64, u64)], bytes: u64, align: u64) -> u64 {
    let mut cand = 0;
    for &(s, e) in busy {
        if cand + bytes <= s {
            break;
        }
        cand = cand.max(align_up(e, align));
    }
    cand
}

/// Bytes a value occupies in its arena and its binding size: its bytes rounded up to 16, at
/// least 16 (a binding is never empty, and `array<vec4<f32>>` views of a tensor whose length
/// is not a multiple of 4 keep their last vector in bounds).
pub fn binding_bytes(bytes: u64) -> u64 {
    bytes.max(16).div_ceil(16) * 16
}

/// The memory plan of a graph for a device, without creating any buffer or pipeline
/// (`bicmp bench model --plan-only`): the dispatches are recorded for their bindings only.
#[derive(Clone, Debug)]
pub struct PlanReport {
    /// Every value planned (tensors and scratch buffers): its name and lifetime (step 0 =
    /// inputs, node i = step i + 1).
    pub values: Vec<(String, Interval)>,
    /// Dispatches of one forward pass.
    pub dispatches: usize,
    /// Bytes of activations the nodes read and write in one forward pass (each distinct value
    /// input once per node, each output once; a concatenation only what it copies).
    pub traffic_bytes: u64,
    /// Values placed inside another (concatenation inputs written in place); their entries
    /// in `values` count 0 bytes.
    pub in_place_values: usize,
    /// Bytes of the constants as uploaded (in the layouts the ops ask for).
    pub constant_bytes: u64,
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
        live_bytes(&iv)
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

pub(crate) fn owner_name(g: &Graph, o: Owner) -> String {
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
    /// Per value: `Some((root, offset))` when it lies inside another value, at byte `offset`
    /// of value `root` (a concatenation's input written in place by its producer,
    /// [`lifetimes_in_place`]); the root is planned in its stead and lives from the first
    /// write of any value inside it to the last read of any. `None`: planned on its own.
    pub within: Vec<Option<(usize, u64)>>,
    /// Per graph tensor: `Some((tensor, offset))` when it lies at byte `offset` of that
    /// (concatenation output) tensor, one level up.
    pub parent: Vec<Option<(usize, u64)>>,
}

impl Lifetimes {
    /// The value planned in the stead of value `v` and `v`'s byte offset in it (`(v, 0)` for
    /// a value planned on its own).
    pub fn root(&self, v: usize) -> (usize, u64) {
        self.within[v].unwrap_or((v, 0))
    }

    /// The intervals with the values that lie inside another counted as 0 bytes (their bytes
    /// are their root's): what the live bytes and the plan are made of.
    pub fn planned_intervals(&self) -> Vec<Interval> {
        planned(&self.intervals, &self.within)
    }

    /// How many values lie inside another.
    pub fn in_place_count(&self) -> usize {
        self.within.iter().filter(|w| w.is_some()).count()
    }
}

/// The values of `g` and their lifetimes, every value planned on its own. A value over
/// `max_bind` bytes (the adapter's max storage binding size) is refused with a message naming
/// it, its size and the limit.
pub fn lifetimes(g: &Graph, keep: &[TensorId], max_bind: u64) -> crate::Result<Lifetimes> {
    lifetimes_in_place(g, keep, max_bind, None, &mut |_| Ok(0))
}

/// Which concatenation inputs lie inside their concatenation's output
/// (`parent[t] = Some((output, byte offset))`, see [`lifetimes_in_place`]).
fn concat_parents(g: &Graph, align: u64) -> Vec<Option<(usize, u64)>> {
    let mut parent: Vec<Option<(usize, u64)>> = vec![None; g.tensors.len()];
    for n in &g.nodes {
        let Some(axis) = n.op.gpu_concat_axis() else {
            continue;
        };
        let Some(&out) = n.outputs.first() else {
            continue;
        };
        let o = &g.tensors[out.idx()];
        if axis >= o.shape.len() || o.shape[..axis].iter().product::<usize>() != 1 {
            continue; // the inputs are interleaved rows of the output, not blocks
        }
        let inner: usize = o.shape[axis + 1..].iter().product();
        let mut before = 0usize;
        for (k, &i) in n.inputs.iter().enumerate() {
            let t = &g.tensors[i.idx()];
            let offset = (before * inner) as u64 * o.dtype.size();
            before += t.shape.get(axis).copied().unwrap_or(0);
            let fits = matches!(t.kind, TensorKind::Value)
                && t.dtype == o.dtype
                && i != out
                && parent[i.idx()].is_none()
                && !n.inputs[..k].contains(&i)
                && offset % align.max(1) == 0;
            if fits {
                parent[i.idx()] = Some((out.idx(), offset));
            }
        }
    }
    // A node may not read a value of the same memory as one it writes (WebGPU forbids one
    // buffer bound read-only and read-write in a dispatch, and the value read would be
    // overwritten in place): such an input leaves its concatenation (it is then copied).
    let root = |parent: &[Option<(usize, u64)>], mut t: usize| {
        while let Some((p, _)) = parent[t] {
            t = p;
        }
        t
    };
    loop {
        let mut changed = false;
        for n in &g.nodes {
            for &o in &n.outputs {
                let ro = root(&parent, o.idx());
                for &i in &n.inputs {
                    let placed_by_n = parent[i.idx()].is_some_and(|(p, _)| p == o.idx());
                    if placed_by_n || root(&parent, i.idx()) != ro {
                        continue;
                    }
                    if parent[i.idx()].is_some() {
                        parent[i.idx()] = None;
                        changed = true;
                    } else if parent[o.idx()].is_some() {
                        parent[o.idx()] = None;
                        changed = true;
                    }
                }
            }
        }
        if !changed {
            break;
        }
    }
    parent
}

/// [`lifetimes`], with concatenation inputs placed in place where `in_place_align` is given:
/// an input of a concatenation along an axis with only 1s before it (a block of the output)
/// that a node produces, of the output's dtype, used by no other concatenation, at a byte
/// offset that is a multiple of `in_place_align` (the adapter's storage offset alignment), is
/// a range of the output's memory: its producer writes it there, the concatenation copies
/// only the other inputs. Not where the node writing a range would read another range of the
/// same memory (then that input is copied). Nested concatenations nest. Each candidate is kept
/// only if `cost` of the values with it is no more than without (`u64::MAX` refuses it).
pub fn lifetimes_in_place(
    g: &Graph,
    keep: &[TensorId],
    max_bind: u64,
    in_place_align: Option<u64>,
    cost: &mut dyn FnMut(&Lifetimes) -> crate::Result<u64>,
) -> crate::Result<Lifetimes> {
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
    let mut value_of = vec![usize::MAX; g.tensors.len()];
    for (k, o) in owner.iter().enumerate() {
        if let Owner::Tensor(t) = o {
            value_of[*t] = k;
        }
    }
    let mut lt = Lifetimes {
        intervals: iv.clone(),
        owner,
        scratch_of,
        within: vec![None; iv.len()],
        parent: vec![None; g.tensors.len()],
    };
    if let Some(align) = in_place_align {
        // Greedy, in graph order, each concatenation's latest-written inputs first: an input
        // goes in place when that does not make the plan (`cost`) larger. An input written
        // long before the others (a skip connection) would hold the whole output's memory
        // from then on, and a larger value bound with others in one dispatch narrows the
        // arenas it may share: such an input is copied instead.
        let candidates = concat_parents(g, align);
        let mut best = cost(&lt)?;
        for n in g.nodes.iter().filter(|n| n.op.gpu_concat_axis().is_some()) {
            let Some(out) = n.outputs.first().map(|o| o.idx()) else {
                continue;
            };
            let mut kids: Vec<usize> = n
                .inputs
                .iter()
                .map(|i| i.idx())
                .filter(|&t| candidates[t].is_some_and(|(p, _)| p == out))
                .collect();
            kids.dedup();
            kids.sort_by_key(|&t| std::cmp::Reverse(iv[value_of[t]].first));
            for t in kids {
                let mut trial = Lifetimes {
                    intervals: Vec::new(),
                    owner: lt.owner.clone(),
                    scratch_of: lt.scratch_of.clone(),
                    within: Vec::new(),
                    parent: lt.parent.clone(),
                };
                trial.parent[t] = candidates[t];
                (trial.within, trial.intervals) = nest(g, &trial.parent, &value_of, &iv)?;
                let c = cost(&trial)?;
                if c != u64::MAX && c <= best {
                    (lt, best) = (trial, c);
                }
            }
        }
    }
    Ok(lt)
}

/// The intervals `iv` with values counted 0 bytes where `within` puts them inside another.
fn planned(iv: &[Interval], within: &[Option<(usize, u64)>]) -> Vec<Interval> {
    iv.iter()
        .zip(within)
        .map(|(v, w)| Interval {
            bytes: if w.is_some() { 0 } else { v.bytes },
            ..*v
        })
        .collect()
}

/// The values inside others under the tensor links `parent` (see [`Lifetimes::within`]) and
/// the intervals with every root's lifetime extended over those of the values inside it.
#[allow(clippy::type_complexity)]
fn nest(
    g: &Graph,
    parent: &[Option<(usize, u64)>],
    value_of: &[usize],
    iv: &[Interval],
) -> crate::Result<(Vec<Option<(usize, u64)>>, Vec<Interval>)> {
    let mut out = iv.to_vec();
    let mut within: Vec<Option<(usize, u64)>> = vec![None; iv.len()];
    for t in 0..g.tensors.len() {
        let (mut r, mut off) = (t, 0u64);
        while let Some((p, o)) = parent[r] {
            r = p;
            off += o;
        }
        if r == t {
            continue;
        }
        let (v, rv) = (value_of[t], value_of[r]);
        if v == usize::MAX || rv == usize::MAX {
            bail!(
                "internal: in-place tensor '{}' or '{}' is not a value",
                g.tensors[t].name,
                g.tensors[r].name
            );
        }
        within[v] = Some((rv, off));
        out[rv].first = out[rv].first.min(iv[v].first);
        out[rv].last = out[rv].last.max(iv[v].last);
    }
    Ok((within, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A graph with each rule of concat_parents at work; 4x8 planes (128 B per channel).
    fn concat_graph() -> (Graph, Vec<(&'static str, TensorId)>) {
        use crate::ops::concat::Concat;
        use crate::ops::elementwise::{BinOp, Binary, Unary};
        use crate::ops::Act;
        let mut g = Graph::new();
        let x = g.input("x", &[1, 3, 4, 8]);
        let y = g.input("y", &[1, 2, 4, 8]);
        let z = g.input("z", &[1, 1, 5, 7]);
        let cat = Concat { axis: 1 };
        // Exact ops only (the GPU gives the CPU's bits).
        let a = g.op1("a", Unary(Act::Relu), &[x]).unwrap();
        // b's producer reads a: a may not lie in the memory b is written to.
        let b = g.op1("b", Binary::new(BinOp::Add), &[a, a]).unwrap();
        let ab = g.op1("ab", cat.clone(), &[a, b]).unwrap();
        let c = g.op1("c", Binary::new(BinOp::Mul), &[y, y]).unwrap();
        // Nested: ab and c inside abc.
        let abc = g.op1("abc", cat.clone(), &[ab, c]).unwrap();
        // c is already inside abc, and an input twice is copied twice.
        let dup = g.op1("dup", cat.clone(), &[c, c]).unwrap();
        // u2 would start at byte 140: not aligned.
        let u1 = g.op1("u1", Unary(Act::Relu), &[z]).unwrap();
        let u2 = g.op1("u2", Binary::new(BinOp::Sub), &[z, u1]).unwrap();
        let uu = g.op1("uu", cat.clone(), &[u1, u2]).unwrap();
        // A graph input is never written in place; on a batch of 2 the inputs interleave.
        let xa = g.op1("xa", cat.clone(), &[x, a]).unwrap();
        let w = g.input("w", &[2, 1, 4, 8]);
        let w1 = g.op1("w1", Unary(Act::Relu), &[w]).unwrap();
        let ww = g.op1("ww", cat, &[w1, w]).unwrap();
        for t in [abc, dup, uu, xa, ww] {
            g.mark_output(t);
        }
        let named = vec![
            ("a", a),
            ("b", b),
            ("ab", ab),
            ("c", c),
            ("u1", u1),
            ("u2", u2),
            ("w1", w1),
            ("x", x),
        ];
        (g, named)
    }

    #[test]
    fn concat_inputs_in_place_give_the_cpu_bits_on_the_gpu() {
        use crate::graph::{Backend, CompileOptions, Program};
        use crate::tensor::Tensor;
        let Some(gpu) = crate::ops::harness::test_gpu() else {
            return;
        };
        let (g, named) = concat_graph();
        let g = std::sync::Arc::new(g);
        let keep: Vec<TensorId> = named.iter().map(|e| e.1).collect();
        let mut rng = crate::ops::Rng::new(crate::ops::harness::test_seed());
        let inputs: Vec<(TensorId, Tensor)> = g
            .input_ids()
            .into_iter()
            .map(|i| {
                let s = g.shape(i).to_vec();
                let n = s.iter().product();
                (
                    i,
                    Tensor::new(&s, (0..n).map(|_| rng.sym(2.0)).collect()).unwrap(),
                )
            })
            .collect();
        let run = |b: &Backend, in_place: bool| {
            let opts = CompileOptions {
                keep: keep.clone(),
                concat_in_place: in_place,
                ..Default::default()
            };
            let mut p = Program::compile(b, g.clone(), opts).unwrap();
            for (i, t) in &inputs {
                p.set_input(*i, t).unwrap();
            }
            p.run().unwrap();
            let read: Vec<Tensor> = g
                .outputs
                .iter()
                .chain(&keep)
                .map(|&t| p.read(t).unwrap())
                .collect();
            let st = p.gpu_program().map(|p| p.stats.clone());
            (read, st)
        };
        let (want, _) = run(&Backend::Cpu, false);
        let (copied, st0) = run(&gpu, false);
        let (placed, st1) = run(&gpu, true);
        let (st0, st1) = (st0.unwrap(), st1.unwrap());
        for (k, w) in want.iter().enumerate() {
            assert_eq!(copied[k].data, w.data, "copied, value {k}");
            assert_eq!(placed[k].data, w.data, "in place, value {k}");
        }
        assert_eq!(st0.in_place_values, 0);
        assert!(st1.in_place_values >= 1, "{st1:?}");
        // Each input placed is one copy fewer.
        assert_eq!(st0.dispatches - st1.dispatches, st1.in_place_values);
        assert!(st1.traffic_bytes < st0.traffic_bytes);
        assert!(
            st1.activation_bytes <= st0.activation_bytes,
            "{st1:?} {st0:?}"
        );
    }

    #[test]
    fn concat_inputs_in_place_follow_the_rules() {
        let (g, t) = concat_graph();
        let id = |n: &str| t.iter().find(|e| e.0 == n).unwrap().1.idx();
        let out = |n: &str| g.find(n).unwrap().idx();
        let p = concat_parents(&g, 32);
        assert_eq!(p[id("a")], None, "b's producer reads a");
        assert_eq!(p[id("b")], Some((out("ab"), 3 * 128)));
        assert_eq!(p[id("ab")], Some((out("abc"), 0)));
        assert_eq!(p[id("c")], Some((out("abc"), 6 * 128)));
        assert_eq!(p[id("u1")], Some((out("uu"), 0)));
        assert_eq!(p[id("u2")], None, "byte 140 is not 32-aligned");
        assert_eq!(p[id("w1")], None, "a batch of 2 interleaves the inputs");
        assert_eq!(p[id("x")], None, "a graph input");
        // With an alignment of 4 bytes u2 fits.
        assert_eq!(concat_parents(&g, 4)[id("u2")], Some((out("uu"), 140)));
        // Every value inside another lies within it, and the root lives over its lifetime.
        let lt = lifetimes_in_place(&g, &[], u64::MAX, Some(32), &mut |_| Ok(0)).unwrap();
        let mut inside = 0;
        for (v, w) in lt.within.iter().enumerate() {
            let Some((r, off)) = *w else { continue };
            inside += 1;
            let (c, root) = (lt.intervals[v], lt.intervals[r]);
            assert!(lt.within[r].is_none());
            assert!(off + c.bytes <= root.bytes);
            assert!(root.first <= c.first && c.last <= root.last);
        }
        assert_eq!(inside, 4, "b (in abc through ab), ab, c, u1");
        let (_, rb) = lt.within[lt
            .owner
            .iter()
            .position(|o| *o == Owner::Tensor(id("b")))
            .unwrap()]
        .unwrap();
        assert_eq!(rb, 3 * 128, "b at 384 B of ab, ab at 0 of abc");
        // A cost that any in place raises keeps every value on its own.
        let none = lifetimes_in_place(&g, &[], u64::MAX, Some(32), &mut |lt| {
            Ok(lt.in_place_count() as u64)
        })
        .unwrap();
        assert_eq!(none.in_place_count(), 0);
    }

    fn lim(align: u64) -> PlanLimits {
        PlanLimits {
            align,
            max_arena: u64::MAX,
        }
    }

    fn check(iv: &[Interval], conflicts: &[(usize, usize)], p: &MemoryPlan, l: PlanLimits) {
        if let Err(e) = verify(iv, conflicts, p, l) {
            panic!("{e}");
        }
        // Never worse than giving every value its own (aligned) buffer.
        let own: u64 = iv.iter().map(|v| align_up(v.bytes, l.align)).sum();
        assert!(p.total_bytes() <= own);
    }

    #[test]
    fn chain_needs_two_values() {
        // x0 -> x1 -> x2 -> x3, each read only by the next step.
        let iv: Vec<Interval> = (0..4)
            .map(|k| Interval {
                bytes: 100,
                first: k,
                last: k + 1,
            })
            .collect();
        let p = plan(&iv, &[], lim(4)).unwrap();
        check(&iv, &[], &p, lim(4));
        assert_eq!(p.arena_bytes.len(), 1);
        assert_eq!(p.total_bytes(), 200);
        assert_eq!(live_peak(&iv), 200);
        // With 256-byte alignment the second value would start at 256 in the same arena (356
        // bytes): two arenas of 100 are smaller.
        let p = plan(&iv, &[], lim(256)).unwrap();
        check(&iv, &[], &p, lim(256));
        assert_eq!(p.arena_bytes, vec![100, 100]);
    }

    #[test]
    fn small_values_fill_the_holes_of_big_ones() {
        // A big value dies at step 2; two small ones live during it but start after a big one
        // that is live at the same time: they go into the space the first big value frees.
        let iv = [
            Interval {
                bytes: 1000,
                first: 0,
                last: 2,
            },
            Interval {
                bytes: 1000,
                first: 2,
                last: 5,
            },
            Interval {
                bytes: 400,
                first: 3,
                last: 5,
            },
            Interval {
                bytes: 500,
                first: 4,
                last: 5,
            },
        ];
        let p = plan(&iv, &[], lim(4)).unwrap();
        check(&iv, &[], &p, lim(4));
        assert_eq!(p.total_bytes(), 2000);
        assert_eq!(live_peak(&iv), 2000);
    }

    #[test]
    fn conflicting_values_go_to_different_arenas() {
        // x -> y -> z, each node reading its input read-only and writing its output: x and y
        // conflict, y and z conflict; z can reuse x's memory in x's arena.
        let iv: Vec<Interval> = (0..3)
            .map(|k| Interval {
                bytes: 64,
                first: k,
                last: k + 1,
            })
            .collect();
        let conflicts = [(0, 1), (1, 2)];
        let p = plan(&iv, &conflicts, lim(4)).unwrap();
        check(&iv, &conflicts, &p, lim(4));
        assert_eq!(p.arena_bytes, vec![64, 64]);
        assert_eq!(p.place[0], p.place[2]);
    }

    #[test]
    fn arena_cap_opens_new_arenas_and_refuses_oversized_values() {
        let iv: Vec<Interval> = (0..5)
            .map(|_| Interval {
                bytes: 300,
                first: 0,
                last: 3,
            })
            .collect();
        let l = PlanLimits {
            align: 4,
            max_arena: 700,
        };
        let p = plan(&iv, &[], l).unwrap();
        check(&iv, &[], &p, l);
        // Two per arena, so three arenas (five arenas of 300 are as small but more buffers).
        assert_eq!(p.arena_bytes, vec![600, 600, 300]);
        let l = PlanLimits {
            align: 32,
            max_arena: 299,
        };
        assert_eq!(plan(&iv, &[], l).unwrap_err(), TooLarge(0));
    }

    #[test]
    fn random_lifetimes_never_share_memory() {
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as usize
        };
        let mut worst = 0.0f64;
        for round in 0..300 {
            let n = 1 + rnd() % 80;
            let iv: Vec<Interval> = (0..n)
                .map(|_| {
                    let first = rnd() % 40;
                    // Mostly multiples of 4 like tensors, some odd sizes and empty values.
                    let bytes = match rnd() % 10 {
                        0 => 0,
                        1 => 1 + (rnd() % 999) as u64,
                        _ => 4 * (1 + (rnd() % 5000) as u64),
                    };
                    Interval {
                        bytes,
                        first,
                        last: first + rnd() % 12,
                    }
                })
                .collect();
            let align = [1, 4, 32, 256][round % 4];
            let biggest = iv.iter().map(|v| v.bytes).max().unwrap_or(0);
            let max_arena = match round % 3 {
                0 => u64::MAX,
                1 => biggest.max(1),
                _ => biggest + (rnd() % 30000) as u64,
            };
            let l = PlanLimits { align, max_arena };
            let p = plan(&iv, &[], l).unwrap();
            check(&iv, &[], &p, l);
            if max_arena == u64::MAX && align <= 4 {
                worst = worst.max(p.total_bytes() as f64 / live_peak(&iv).max(1) as f64);
            }
            // Conflicts between some values of overlapping lifetime (as in one dispatch).
            let mut conflicts = Vec::new();
            for a in 0..iv.len() {
                for b in a + 1..iv.len() {
                    if iv[a].lifetimes_overlap(&iv[b]) && rnd() % 4 == 0 {
                        conflicts.push((a, b));
                    }
                }
            }
            let pc = plan(&iv, &conflicts, l).unwrap();
            check(&iv, &conflicts, &pc, l);
            let sep = separate(&iv);
            check(&iv, &conflicts, &sep, lim(1));
            assert_eq!(sep.arena_bytes.len(), iv.len());
        }
        // Greedy by size on random lifetimes lands well within 1.5x of the lower bound.
        eprintln!("worst plan / live peak {worst:.3}");
        assert!(worst < 1.5, "worst plan / live peak {worst:.3}");
    }
}
