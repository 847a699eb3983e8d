//! Axis permutation (like `torch.permute` + `contiguous`), with an optional reshape of the
//! result (a free relabelling of the same row-major data). The network uses it once, for the
//! event stack's `'b c h w t s -> b (c s t) h w'`.

use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{Encoder, GpuIo, Op};
use crate::tensor::shape_str;
use crate::Tensor;

const MAX_RANK: usize = 6;

#[derive(Clone, Debug)]
pub struct Permute {
    /// Output axis k is input axis `perm[k]`.
    pub perm: Vec<usize>,
    /// Shape to give the permuted result (same element count), if any.
    pub reshape: Option<Vec<usize>>,
}

impl Permute {
    pub fn new(perm: &[usize]) -> Permute {
        Permute {
            perm: perm.to_vec(),
            reshape: None,
        }
    }
    pub fn reshape(mut self, shape: &[usize]) -> Permute {
        self.reshape = Some(shape.to_vec());
        self
    }
    /// Permuted dims and, per output axis, the input stride.
    fn plan(&self, x: &[usize]) -> (Vec<usize>, Vec<usize>) {
        let mut strides = vec![1usize; x.len()];
        for a in (0..x.len().saturating_sub(1)).rev() {
            strides[a] = strides[a + 1] * x[a + 1];
        }
        (
            self.perm.iter().map(|&p| x[p]).collect(),
            self.perm.iter().map(|&p| strides[p]).collect(),
        )
    }
}

impl Op for Permute {
    fn kind(&self) -> &'static str {
        "permute"
    }
    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 1 {
            return Err(format!("expected 1 input, got {}", inputs.len()));
        }
        let x = inputs[0];
        if x.len() != self.perm.len() || x.len() > MAX_RANK {
            return Err(format!(
                "permutation {:?} does not fit an input of rank {} (at most {MAX_RANK})",
                self.perm,
                x.len()
            ));
        }
        let mut seen = vec![false; x.len()];
        for &p in &self.perm {
            if p >= x.len() || seen[p] {
                return Err(format!(
                    "{:?} is not a permutation of 0..{}",
                    self.perm,
                    x.len()
                ));
            }
            seen[p] = true;
        }
        let (dims, _) = self.plan(x);
        match &self.reshape {
            Some(r) if r.iter().product::<usize>() != dims.iter().product::<usize>() => {
                Err(format!(
                    "cannot view the permuted {} as {}",
                    shape_str(&dims),
                    shape_str(r)
                ))
            }
            Some(r) => Ok(vec![r.clone()]),
            None => Ok(vec![dims]),
        }
    }
    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let (dims, strides) = self.plan(&inputs[0].shape);
        let x = &inputs[0].data;
        for (o, y) in outputs[0].data.iter_mut().enumerate() {
            let (mut rem, mut src) = (o, 0);
            for a in (0..dims.len()).rev() {
                src += (rem % dims[a]) * strides[a];
                rem /= dims[a];
            }
            *y = x[src];
        }
    }
    /// f16 programs: in the precision of its inputs (f16 only if all are).
    fn gpu_dtypes(
        &self,
        have: &[crate::graph::DType],
        n_out: usize,
    ) -> Option<(Vec<crate::graph::DType>, Vec<crate::graph::DType>)> {
        crate::graph::follow_f16(have, n_out)
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let (dims, strides) = self.plan(&io.inputs[0].shape);
        let n = io.outputs[0].numel();
        let mut p = Params::new().u(n).u(dims.len());
        for k in 0..MAX_RANK {
            p = p.u(dims.get(k).copied().unwrap_or(1));
        }
        for k in 0..MAX_RANK {
            p = p.u(strides.get(k).copied().unwrap_or(0));
        }
        enc.dispatch(
            &Kernel::new("permute.wgsl", "main")
                .dtype("XT", io.inputs[0].dtype)
                .dtype("YT", io.outputs[0].dtype),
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
    fn event_stack_rearrange_matches_definition() {
        // [1,1,H,W,1,10] -> [1,10,H,W] with channel k = stack k, checked element by element.
        let (h, w) = (5, 7);
        let x = Tensor {
            shape: vec![1, 1, h, w, 1, 10],
            data: (0..h * w * 10).map(|v| v as f32).collect(),
        };
        let op = Permute::new(&[0, 1, 5, 4, 2, 3]).reshape(&[1, 10, h, w]);
        let mut out = vec![Tensor::zeros(&[1, 10, h, w])];
        op.cpu(&[&x], &mut out);
        for k in 0..10 {
            for i in 0..h * w {
                assert_eq!(out[0].data[k * h * w + i], x.data[i * 10 + k]);
            }
        }
    }

    #[test]
    fn gpu_matches_cpu_exactly() {
        check_op(
            Case::new(Permute::new(&[0, 1, 5, 4, 2, 3]).reshape(&[1, 10, 9, 13]))
                .input(&[1, 1, 9, 13, 1, 10], 1.0),
            0.0,
        );
        check_op(
            Case::new(Permute::new(&[2, 0, 1])).input(&[3, 5, 7], 1.0),
            0.0,
        );
        check_op(Case::new(Permute::new(&[1, 0])).input(&[257, 3], 1.0), 0.0);
    }

    #[test]
    fn bad_permutations_are_rejected() {
        assert!(Permute::new(&[0, 0]).infer(&[&[2, 3]]).is_err());
        assert!(Permute::new(&[0, 1, 2]).infer(&[&[2, 3]]).is_err());
        assert!(Permute::new(&[1, 0])
            .reshape(&[7])
            .infer(&[&[2, 3]])
            .is_err());
    }
}
