//! `Concat { axis }` of any number of inputs and `Slice { axis, start, len }` (e.g. the channel
//! split `torch.split(fmap, [128, 128], 1)`). Both are exact copies.
//!
//! A tensor of shape `[d0, .., d_axis, .., d_last]` is viewed as `[outer, d_axis * inner]`
//! (`outer` = product of the dims before `axis`, `inner` = product of those after it): every
//! input of a concat (and the output of a slice) is then a block of whole rows. The GPU path
//! issues one strided row copy per input (`shaders/concat.wgsl`), each reading and writing
//! every value once, except for the inputs the memory plan placed inside the output (a
//! concatenation along an axis with only 1s before it, [`crate::graph::plan::lifetimes_in_place`]):
//! their producers wrote them in place ([`crate::graph::GpuIo::in_place`]).

use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{Encoder, GpuIo, Op};
use crate::tensor::shape_str;
use crate::Tensor;
use rayon::prelude::*;

/// Concatenate the inputs along `axis` (input order = order in the output).
#[derive(Clone, Debug)]
pub struct Concat {
    pub axis: usize,
}

/// `y = x[.., start..start+len, ..]` along `axis`.
#[derive(Clone, Debug)]
pub struct Slice {
    pub axis: usize,
    pub start: usize,
    pub len: usize,
}

/// (outer, inner) of `shape` around `axis`.
fn outer_inner(shape: &[usize], axis: usize) -> (usize, usize) {
    (
        shape[..axis].iter().product(),
        shape[axis + 1..].iter().product(),
    )
}

/// Encode one strided row copy (see `shaders/concat.wgsl`).
#[allow(clippy::too_many_arguments)]
fn copy_rows(
    enc: &mut Encoder<'_>,
    src: &crate::graph::GpuTensor,
    dst: &crate::graph::GpuTensor,
    outer: usize,
    row: usize,
    src_row: usize,
    src_off: usize,
    dst_row: usize,
    dst_off: usize,
) -> Result<()> {
    let total = outer * row;
    let p = Params::new()
        .u(total)
        .u(row)
        .u(src_row)
        .u(src_off)
        .u(dst_row)
        .u(dst_off);
    enc.dispatch(
        &Kernel::new("concat.wgsl", "copy_rows")
            .dtype("XT", src.dtype)
            .dtype("YT", dst.dtype),
        p.words(),
        &[src.buf, dst.buf],
        grid(total.div_ceil(256) as u64)?,
    )
}

impl Op for Concat {
    fn kind(&self) -> &'static str {
        "concat"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        let Some(first) = inputs.first() else {
            return Err("expected at least 1 input, got 0".into());
        };
        if self.axis >= first.len() {
            return Err(format!(
                "axis {} is out of range for rank-{} inputs",
                self.axis,
                first.len()
            ));
        }
        let mut out = first.to_vec();
        out[self.axis] = 0;
        for (k, s) in inputs.iter().enumerate() {
            let same_other_dims = s.len() == first.len()
                && s.iter()
                    .zip(first.iter())
                    .enumerate()
                    .all(|(d, (a, b))| d == self.axis || a == b);
            if !same_other_dims {
                return Err(format!(
                    "input {k} {} does not match input 0 {} outside axis {}",
                    shape_str(s),
                    shape_str(first),
                    self.axis
                ));
            }
            out[self.axis] += s[self.axis];
        }
        Ok(vec![out])
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let y = &mut outputs[0];
        let (outer, inner) = outer_inner(&y.shape, self.axis);
        let dst_row = y.shape[self.axis] * inner;
        if outer == 0 || dst_row == 0 {
            return;
        }
        // Row o of the output is the concatenation of row o of every input.
        y.data
            .par_chunks_mut(dst_row)
            .enumerate()
            .for_each(|(o, out)| {
                let mut off = 0;
                for x in inputs {
                    let row = x.shape[self.axis] * inner;
                    out[off..off + row].copy_from_slice(&x.data[o * row..(o + 1) * row]);
                    off += row;
                }
            });
    }

    /// Every output row is the concatenation (a slice) of input rows.
    fn cpu_writes_all(&self) -> bool {
        true
    }

    /// f16 programs: in the precision of its inputs (f16 only if all are).
    fn gpu_dtypes(
        &self,
        have: &[crate::graph::DType],
        n_out: usize,
    ) -> Option<(Vec<crate::graph::DType>, Vec<crate::graph::DType>)> {
        crate::graph::follow_f16(have, n_out)
    }

    fn gpu_concat_axis(&self) -> Option<usize> {
        Some(self.axis)
    }

    /// One row copy per input, except the inputs their producers already wrote in place.
    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let y = &io.outputs[0];
        let (outer, inner) = outer_inner(&y.shape, self.axis);
        let dst_row = y.shape[self.axis] * inner;
        let mut off = 0;
        for (k, x) in io.inputs.iter().enumerate() {
            let row = x.shape[self.axis] * inner;
            if !io.in_place.get(k).copied().unwrap_or(false) {
                copy_rows(enc, x, y, outer, row, row, 0, dst_row, off)?;
            }
            off += row;
        }
        Ok(())
    }
}

impl Op for Slice {
    fn kind(&self) -> &'static str {
        "slice"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 1 {
            return Err(format!("expected 1 input, got {}", inputs.len()));
        }
        let x = inputs[0];
        if self.axis >= x.len() {
            return Err(format!(
                "axis {} is out of range for a rank-{} input",
                self.axis,
                x.len()
            ));
        }
        if self.len == 0 {
            return Err("slice length must be at least 1".into());
        }
        let end = self.start.checked_add(self.len);
        if end.is_none_or(|e| e > x[self.axis]) {
            return Err(format!(
                "slice {}..{}+{} exceeds size {} of axis {}",
                self.start, self.start, self.len, x[self.axis], self.axis
            ));
        }
        let mut out = x.to_vec();
        out[self.axis] = self.len;
        Ok(vec![out])
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let x = inputs[0];
        let (_, inner) = outer_inner(&x.shape, self.axis);
        let src_row = x.shape[self.axis] * inner;
        let row = self.len * inner;
        if row == 0 {
            return;
        }
        let off = self.start * inner;
        outputs[0]
            .data
            .par_chunks_mut(row)
            .enumerate()
            .for_each(|(o, out)| {
                out.copy_from_slice(&x.data[o * src_row + off..o * src_row + off + row])
            });
    }

    /// Every output row is the concatenation (a slice) of input rows.
    fn cpu_writes_all(&self) -> bool {
        true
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
        let x = &io.inputs[0];
        let (outer, inner) = outer_inner(&x.shape, self.axis);
        let src_row = x.shape[self.axis] * inner;
        let row = self.len * inner;
        copy_rows(
            enc,
            x,
            &io.outputs[0],
            outer,
            row,
            src_row,
            self.start * inner,
            row,
            0,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{check_op, Case};

    /// Naive multi-index definitions, independent of the row view above.
    fn naive_concat(xs: &[&Tensor], axis: usize) -> Tensor {
        let mut shape = xs[0].shape.clone();
        shape[axis] = xs.iter().map(|x| x.shape[axis]).sum();
        let mut y = Tensor::zeros(&shape);
        for (i, v) in y.data.iter_mut().enumerate() {
            let idx = unravel(i, &shape);
            let (mut k, mut a) = (0, idx[axis]);
            while a >= xs[k].shape[axis] {
                a -= xs[k].shape[axis];
                k += 1;
            }
            let mut src = idx.clone();
            src[axis] = a;
            *v = xs[k].data[ravel(&src, &xs[k].shape)];
        }
        y
    }

    fn unravel(mut i: usize, shape: &[usize]) -> Vec<usize> {
        let mut idx = vec![0; shape.len()];
        for d in (0..shape.len()).rev() {
            idx[d] = i % shape[d];
            i /= shape[d];
        }
        idx
    }

    fn ravel(idx: &[usize], shape: &[usize]) -> usize {
        idx.iter().zip(shape).fold(0, |acc, (&i, &s)| acc * s + i)
    }

    #[test]
    fn cpu_matches_naive_index_definition() {
        let mut rng = crate::ops::Rng::new(11);
        for (shapes, axis) in [
            (
                vec![vec![2, 3, 5, 7], vec![2, 4, 5, 7], vec![2, 1, 5, 7]],
                1,
            ),
            (vec![vec![1, 3, 2, 5, 7], vec![1, 6, 2, 5, 7]], 1),
            (vec![vec![2, 3, 5], vec![2, 3, 2]], 2),
            (vec![vec![3, 4], vec![5, 4]], 0),
        ] {
            let xs: Vec<Tensor> = shapes.iter().map(|s| rng.tensor(s, 1.0)).collect();
            let refs: Vec<&Tensor> = xs.iter().collect();
            let op = Concat { axis };
            let shape_refs: Vec<&[usize]> = shapes.iter().map(|s| s.as_slice()).collect();
            let out_shape = op.infer(&shape_refs).unwrap().remove(0);
            let mut out = vec![Tensor::zeros(&out_shape)];
            op.cpu(&refs, &mut out);
            let want = naive_concat(&refs, axis);
            assert_eq!(out[0], want);
            // Slicing every part back out gives the inputs exactly.
            let mut start = 0;
            for x in &xs {
                let s = Slice {
                    axis,
                    start,
                    len: x.shape[axis],
                };
                let mut part = vec![Tensor::zeros(&x.shape)];
                s.cpu(&[&out[0]], &mut part);
                assert_eq!(&part[0], x);
                start += x.shape[axis];
            }
        }
    }

    // Exact copies: tolerance 0.
    #[test]
    fn concat_gpu_matches_cpu() {
        for n in [1, 2] {
            check_op(
                Case::new(Concat { axis: 1 })
                    .input(&[n, 3, 7, 11], 1.0)
                    .input(&[n, 5, 7, 11], 1.0),
                0.0,
            );
            check_op(
                Case::new(Concat { axis: 1 })
                    .input(&[n, 1, 9, 13], 1.0)
                    .input(&[n, 127, 9, 13], 1.0)
                    .input(&[n, 2, 9, 13], 1.0),
                0.0,
            );
            // NCDHW, as for the fused cost volumes.
            check_op(
                Case::new(Concat { axis: 1 })
                    .input(&[n, 3, 5, 7, 9], 1.0)
                    .input(&[n, 4, 5, 7, 9], 1.0),
                0.0,
            );
        }
        check_op(
            Case::new(Concat { axis: 3 })
                .input(&[2, 3, 5, 7], 1.0)
                .input(&[2, 3, 5, 4], 1.0),
            0.0,
        );
        check_op(Case::new(Concat { axis: 0 }).input(&[3, 17], 1.0), 0.0);
    }

    #[test]
    fn slice_gpu_matches_cpu() {
        for n in [1, 2] {
            for (start, len) in [(0, 3), (3, 5), (1, 6), (7, 1)] {
                check_op(
                    Case::new(Slice {
                        axis: 1,
                        start,
                        len,
                    })
                    .input(&[n, 8, 9, 13], 1.0),
                    0.0,
                );
            }
            check_op(
                Case::new(Slice {
                    axis: 1,
                    start: 2,
                    len: 3,
                })
                .input(&[n, 7, 3, 5, 9], 1.0),
                0.0,
            );
        }
        check_op(
            Case::new(Slice {
                axis: 2,
                start: 4,
                len: 7,
            })
            .input(&[2, 3, 13, 5], 1.0),
            0.0,
        );
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let c = Concat { axis: 1 };
        assert!(c.infer(&[]).unwrap_err().contains("at least 1"));
        let e = c.infer(&[&[1, 2, 3, 4], &[1, 2, 3, 5]]).unwrap_err();
        assert!(e.contains("input 1") && e.contains("[1,2,3,5]"), "{e}");
        let e = c.infer(&[&[1, 2, 3, 4], &[1, 2, 3]]).unwrap_err();
        assert!(e.contains("does not match"), "{e}");
        assert!(Concat { axis: 4 }
            .infer(&[&[1, 2, 3, 4]])
            .unwrap_err()
            .contains("out of range"));
        let s = Slice {
            axis: 1,
            start: 3,
            len: 2,
        };
        assert!(s.infer(&[&[1, 4, 2]]).unwrap_err().contains("exceeds"));
        assert_eq!(s.infer(&[&[1, 5, 2]]).unwrap(), vec![vec![1, 2, 2]]);
        let huge = Slice {
            axis: 0,
            start: usize::MAX,
            len: 2,
        };
        assert!(huge.infer(&[&[3]]).unwrap_err().contains("exceeds"));
        let empty = Slice {
            axis: 0,
            start: 0,
            len: 0,
        };
        assert!(empty.infer(&[&[3]]).unwrap_err().contains("at least 1"));
    }
}
