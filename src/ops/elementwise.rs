//! Elementwise ops.

use super::Act;
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{gpu::Encoder, GpuIo, Op};
use crate::Tensor;
use rayon::prelude::*;

/// `y = act(x)`, any shape.
#[derive(Clone, Debug)]
pub struct Unary(pub Act);

impl Op for Unary {
    fn kind(&self) -> &'static str {
        "unary"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 1 {
            return Err(format!("expected 1 input, got {}", inputs.len()));
        }
        Ok(vec![inputs[0].to_vec()])
    }
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let a = self.0;
        outputs[0]
            .data
            .par_iter_mut()
            .zip(&inputs[0].data)
            .for_each(|(y, &x)| *y = a.apply(x));
    }
    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let n = io.inputs[0].numel();
        let p = Params::new()
            .u(n)
            .u(self.0.code() as usize)
            .f(self.0.alpha());
        enc.dispatch(
            &Kernel::new("elementwise.wgsl", "unary"),
            p.words(),
            &[io.inputs[0].buf, io.outputs[0].buf],
            grid(n.div_ceil(256) as u64)?,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{check_op, Case};

    #[test]
    fn activations_match_cpu() {
        // Inputs up to +-30 cover Mish's softplus threshold and tanh/sigmoid saturation.
        for act in [
            Act::None,
            Act::Relu,
            Act::LeakyRelu(0.1),
            Act::Mish,
            Act::Tanh,
            Act::Sigmoid,
        ] {
            check_op(Case::new(Unary(act)).input(&[3, 7, 11, 13], 30.0), 2e-6);
            check_op(Case::new(Unary(act)).input(&[1001], 0.5), 2e-6);
        }
    }
}
