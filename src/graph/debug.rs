//! Debug runs of a compiled program: node by node (every intermediate can be read back),
//! per-node timing, and the guard words / sentinel fill of the op tests (WGSL does not trap
//! out-of-bounds writes, so every buffer is followed by a known pattern that is checked).

use super::gpu::GpuProgram;
use crate::bail;
use crate::error::Result;

/// Guard words appended after every buffer in guard mode, and their pattern.
pub const GUARD_WORDS: usize = 64;
pub const GUARD_PATTERN: u32 = 0x7fc0_beef;
/// Pattern written into every buffer before a guarded run (a NaN: unwritten outputs show up).
pub const SENTINEL: u32 = 0x7fc0_dead;

pub(super) fn guard_bytes(guard: bool) -> u64 {
    if guard {
        GUARD_WORDS as u64 * 4
    } else {
        0
    }
}

impl GpuProgram {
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
            // An f16 value of odd length alone in its buffer: the unused half of its last
            // word is part of the guard (it must still hold the sentinel's half).
            let alone: Vec<usize> = self
                .tensor_buf
                .iter()
                .enumerate()
                .filter(|(_, tb)| tb.is_some_and(|r| self.views[r.0].buffer == b))
                .map(|(i, _)| i)
                .collect();
            if let [t] = alone[..] {
                let n = self.tensor_numel[t];
                if self.tensor_dtype[t] == super::DType::F16 && n % 2 == 1 && w > 0 {
                    let last = self.gpu.read_u32(buf, w - 1, 1)?[0];
                    if last >> 16 != SENTINEL >> 16 {
                        bail!(
                            "out-of-bounds write: the f16 value {} of {n} elements was written past its end (buffer {b})",
                            self.tensor_names[t]
                        );
                    }
                }
            }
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
