//! Lifetime-based memory plan: every value (tensor or scratch buffer) lives from the step that
//! writes it to the last step that reads it; values whose lifetimes do not overlap share a
//! buffer ("slot"). Greedy in production order: take the smallest free slot that fits, else grow
//! the largest free slot, else open a new one. A node's outputs never share a slot with its
//! inputs, because an input stays live through the node that reads it.

/// One value to place: `bytes`, and the first and last step (inclusive) it is live.
#[derive(Clone, Copy, Debug)]
pub struct Interval {
    pub bytes: u64,
    pub first: usize,
    pub last: usize,
}

#[derive(Clone, Debug, Default)]
pub struct MemoryPlan {
    /// Slot index of each interval.
    pub slot_of: Vec<usize>,
    /// Size of each slot in bytes.
    pub slot_bytes: Vec<u64>,
}

impl MemoryPlan {
    /// Total bytes of all slots: the activation memory the plan needs.
    pub fn total_bytes(&self) -> u64 {
        self.slot_bytes.iter().sum()
    }
}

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

/// Plan `iv`; with `reuse == false` every value gets its own slot.
pub fn plan(iv: &[Interval], reuse: bool) -> MemoryPlan {
    let mut order: Vec<usize> = (0..iv.len()).collect();
    order.sort_by_key(|&i| (iv[i].first, std::cmp::Reverse(iv[i].bytes)));
    let mut slot_of = vec![usize::MAX; iv.len()];
    let mut slot_bytes: Vec<u64> = Vec::new();
    // For each slot: the last step at which its current occupant is live.
    let mut busy_until: Vec<usize> = Vec::new();
    for &i in &order {
        let v = iv[i];
        if !reuse {
            slot_of[i] = slot_bytes.len();
            slot_bytes.push(v.bytes);
            busy_until.push(v.last);
            continue;
        }
        let free: Vec<usize> = (0..slot_bytes.len())
            .filter(|&s| busy_until[s] < v.first)
            .collect();
        let best_fit = free
            .iter()
            .copied()
            .filter(|&s| slot_bytes[s] >= v.bytes)
            .min_by_key(|&s| slot_bytes[s]);
        let s = match best_fit {
            Some(s) => s,
            None => match free.iter().copied().max_by_key(|&s| slot_bytes[s]) {
                Some(s) => {
                    slot_bytes[s] = v.bytes;
                    s
                }
                None => {
                    slot_bytes.push(v.bytes);
                    busy_until.push(0);
                    slot_bytes.len() - 1
                }
            },
        };
        slot_of[i] = s;
        busy_until[s] = v.last;
    }
    MemoryPlan {
        slot_of,
        slot_bytes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn overlaps(a: &Interval, b: &Interval) -> bool {
        a.first <= b.last && b.first <= a.last
    }

    #[test]
    fn chain_reuses_two_slots() {
        // x0 -> x1 -> x2 -> x3, each read only by the next step.
        let iv: Vec<Interval> = (0..4)
            .map(|k| Interval {
                bytes: 100,
                first: k,
                last: k + 1,
            })
            .collect();
        let p = plan(&iv, true);
        assert_eq!(p.slot_bytes.len(), 2);
        assert_eq!(p.total_bytes(), 200);
        assert_eq!(live_peak(&iv), 200);
    }

    #[test]
    fn never_overlapping_values_in_one_slot() {
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as usize
        };
        for _ in 0..50 {
            let iv: Vec<Interval> = (0..60)
                .map(|_| {
                    let first = rnd() % 40;
                    Interval {
                        bytes: 1 + (rnd() % 1000) as u64,
                        first,
                        last: first + rnd() % 10,
                    }
                })
                .collect();
            let p = plan(&iv, true);
            for a in 0..iv.len() {
                assert!(p.slot_bytes[p.slot_of[a]] >= iv[a].bytes);
                for b in a + 1..iv.len() {
                    if p.slot_of[a] == p.slot_of[b] {
                        assert!(
                            !overlaps(&iv[a], &iv[b]),
                            "{:?} and {:?} share a slot",
                            iv[a],
                            iv[b]
                        );
                    }
                }
            }
            assert!(p.total_bytes() >= live_peak(&iv));
            let noreuse = plan(&iv, false);
            assert_eq!(noreuse.slot_bytes.len(), iv.len());
        }
    }
}
