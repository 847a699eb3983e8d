//! `Cast`: a value converted between f32 and f16 storage. GPU f16 programs only: the
//! compiler ([`crate::graph::precision::lower_f16`]) inserts one where an f16 value feeds an
//! op that has no f16 kernel (and back where that op's f32 output feeds an f16 op). The
//! kernel is elementwise.wgsl's `unary` with no activation and the two storage types.

use super::Act;
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{DType, Encoder, GpuIo, Op};
use crate::Tensor;

/// Convert to `to` (shape unchanged).
#[derive(Clone, Debug)]
pub struct Cast {
    pub to: DType,
}

/// `x` rounded to the nearest f16 (ties to even, overflow to infinity), as f32.
pub fn round_f16(x: f32) -> f32 {
    half::f16::from_f32(x).to_f32()
}

impl Op for Cast {
    fn kind(&self) -> &'static str {
        "cast"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 1 {
            return Err(format!("expected 1 input, got {}", inputs.len()));
        }
        Ok(vec![inputs[0].to_vec()])
    }
    /// The reference: the values as the target type holds them (f32 tensors carry them).
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let y = &mut outputs[0].data;
        match self.to {
            DType::F32 => y.copy_from_slice(&inputs[0].data),
            DType::F16 => y
                .iter_mut()
                .zip(&inputs[0].data)
                .for_each(|(y, &x)| *y = round_f16(x)),
        }
    }
    fn cpu_writes_all(&self) -> bool {
        true
    }
    /// Reads its input as stored and writes `to`.
    fn gpu_dtypes(&self, have: &[DType], _: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        Some((have.to_vec(), vec![self.to]))
    }
    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let (x, y) = (&io.inputs[0], &io.outputs[0]);
        let n = x.numel();
        let p = Params::new()
            .u(n)
            .u(Act::None.code() as usize)
            .f(0.0)
            .u(0)
            .f(0.0)
            .f(0.0);
        enc.dispatch(
            &Kernel::new("elementwise.wgsl", "unary")
                .dtype("XT", x.dtype)
                .dtype("YT", y.dtype),
            p.words(),
            &[x.buf, y.buf],
            grid(n.div_ceil(256) as u64)?,
        )
    }
}
