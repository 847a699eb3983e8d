//! The f16 kernels (`--precision f16`) against the f32 CPU reference, through the harness's
//! f16 check ([`check_op_f16`]): every graph input cast to f16 before the op, constants
//! rounded to f16, NaN sentinels and guard words after every buffer, odd sizes. The bound
//! is [`harness::F16_TOL`](super::harness::F16_TOL) (one rounding of the output to f16 on
//! top of the f32 kernels' drift); every case prints its measured error relative to it. The
//! ops without f16 kernels (kept in f32 on purpose) are checked through the casts the
//! compiler puts around them. Run time on lavapipe: ~15 s (most of it pipeline compiles).

use super::harness::{check_op_f16, Case, F16_TOL};
use super::*;
use crate::gpu::KernelFamily;
use crate::tensor::Diff;

/// The largest error of `diffs` relative to max|ref|, printed with the case's label.
fn note(what: &str, diffs: &[Diff]) {
    let worst = diffs
        .iter()
        .map(|d| d.max_abs / d.max_abs_ref.max(1e-30))
        .fold(0.0, f64::max);
    eprintln!("f16 {what}: max|err| / max|ref| = {worst:.2e} (bound {F16_TOL:.2e})");
}

fn conv2d_case(x: &[usize], w: &[usize], op: Conv2d) -> Case {
    let mut c = Case::new(op.clone()).input(x, 1.0).constant(w, 0.3);
    if op.bias {
        c = c.input(&[w[0]], 0.5);
    }
    if op.residual {
        let plain = Conv2d {
            bias: false,
            residual: false,
            ..op.clone()
        };
        let shape = crate::graph::Op::infer(&plain, &[x, w]).unwrap().remove(0);
        c = c.input(&shape, 1.0);
    }
    c
}

/// Both kernel families (portable: scalar and vec4 weight loads; subgroup where the
/// adapter has it), strides, 1-D and 7x7 kernels, channel counts that are not tile
/// multiples, the fused epilogue.
#[test]
fn conv2d_f16_matches_cpu() {
    for family in [KernelFamily::Portable, KernelFamily::Auto] {
        for (x, w, op) in [
            (vec![1, 5, 13, 17], vec![7, 5, 3, 3], Conv2d::new(1, 1)),
            (
                vec![1, 3, 19, 23],
                vec![37, 3, 7, 7],
                Conv2d::new(1, 3).with_bias(),
            ),
            (vec![2, 7, 11, 13], vec![130, 7, 1, 1], Conv2d::new(2, 0)),
            (
                vec![1, 9, 10, 15],
                vec![17, 9, 3, 3],
                Conv2d::new(1, 1)
                    .with_bias()
                    .with_residual()
                    .act(Act::LeakyRelu(0.1)),
            ),
            (
                vec![1, 16, 17, 19],
                vec![70, 16, 3, 3],
                Conv2d::new(2, 1).with_residual().act(Act::Mish),
            ),
        ] {
            let label = format!("conv2d {x:?} {w:?} {}", family.name());
            note(&label, &check_op_f16(conv2d_case(&x, &w, op), family));
        }
    }
}

#[test]
fn conv3d_and_transposed_f16_match_cpu() {
    for family in [KernelFamily::Portable, KernelFamily::Auto] {
        for (x, w, op) in [
            (vec![1, 5, 4, 7, 9], vec![7, 5, 3, 3, 3], Conv3d::new(1, 1)),
            (
                vec![1, 9, 5, 6, 7],
                vec![17, 9, 3, 3, 3],
                Conv3d::new(2, 1).with_bias().act(Act::Relu),
            ),
        ] {
            let mut c = Case::new(op.clone()).input(&x, 1.0).constant(&w, 0.2);
            if op.bias {
                c = c.input(&[w[0]], 0.5);
            }
            note(&format!("conv3d {x:?} {w:?}"), &check_op_f16(c, family));
        }
        for (x, cout) in [(vec![1, 16, 2, 3, 5], 8), (vec![1, 5, 3, 4, 3], 3)] {
            let op = ConvTranspose3d::new().with_bias().with_residual();
            let c = Case::new(op)
                .input(&x, 1.0)
                .constant(&[x[1], cout, 3, 3, 3], 0.2)
                .input(&[cout], 0.5)
                .input(&[x[0], cout, 2 * x[2], 2 * x[3], 2 * x[4]], 1.0);
            note(
                &format!("convt3d {x:?} -> {cout}"),
                &check_op_f16(c, family),
            );
        }
    }
}

/// Instance norm (statistics in f32: several pieces per plane, a mean far from zero) with
/// and without residual; batch norm (parameters f32).
#[test]
fn norms_f16_match_cpu() {
    let fam = KernelFamily::Auto;
    for (shape, res, act) in [
        ([1, 3, 7, 9], false, Act::None),
        ([2, 5, 13, 11], true, Act::Relu),
        ([1, 2, 97, 169], false, Act::LeakyRelu(0.1)),
    ] {
        let mut c = Case::new(InstanceNorm { act, residual: res }).input(&shape, 2.0);
        if res {
            c = c.input(&shape, 1.0);
        }
        note(&format!("instance norm {shape:?}"), &check_op_f16(c, fam));
    }
    let c =
        Case::new(InstanceNorm::new(Act::None)).input_fn(&[2, 3, 33, 31], |r| 10.0 + r.sym(1.0));
    note("instance norm, mean 10", &check_op_f16(c, fam));
    let c = Case::new(BatchNorm {
        act: Act::LeakyRelu(0.1),
    })
    .input(&[2, 5, 7, 9], 2.0)
    .input_fn(&[5], |r| 1.0 + 0.1 * r.sym(1.0))
    .input(&[5], 0.1)
    .input(&[5], 0.1)
    .input_fn(&[5], |r| 1.0 + 0.5 * r.uniform());
    note("batch norm", &check_op_f16(c, fam));
}

/// Elementwise, layout and resampling ops (which keep their inputs' precision), and an op
/// kept in f32 (the channel softmax) behind the casts the compiler inserts.
#[test]
fn elementwise_layout_resize_f16_match_cpu() {
    let fam = KernelFamily::Auto;
    let cases: Vec<(&str, Case)> = vec![
        (
            "unary mish",
            Case::new(Unary(Act::Mish)).input(&[3, 7, 11, 13], 6.0),
        ),
        (
            "binary sub relu",
            Case::new(Binary {
                op: BinOp::Sub,
                act: Act::Relu,
            })
            .input(&[1, 3, 9, 13], 2.0)
            .input(&[1, 3, 9, 13], 2.0),
        ),
        (
            "affine",
            Case::new(Affine {
                scale: -1.5,
                shift: 0.25,
            })
            .input(&[1001], 3.0),
        ),
        (
            "concat axis 1",
            Case::new(Concat { axis: 1 })
                .input(&[2, 3, 5, 7], 1.0)
                .input(&[2, 1, 5, 7], 1.0)
                .input(&[2, 4, 5, 7], 1.0),
        ),
        (
            "slice",
            Case::new(Slice {
                axis: 1,
                start: 2,
                len: 3,
            })
            .input(&[2, 7, 5, 3], 1.0),
        ),
        (
            "permute",
            Case::new(Permute::new(&[0, 2, 3, 1])).input(&[2, 3, 5, 7], 1.0),
        ),
        ("avgpool2", Case::new(AvgPool2).input(&[2, 3, 9, 11], 1.0)),
        (
            "nearest x2",
            Case::new(Upsample2Nearest).input(&[1, 3, 5, 7], 1.0),
        ),
        (
            "bilinear",
            Case::new(BilinearAC {
                out_h: 13,
                out_w: 29,
                scale: 2.0,
            })
            .input(&[2, 3, 7, 9], 1.0),
        ),
        (
            "channel softmax (f32, cast)",
            Case::new(ChannelSoftmax).input(&[2, 9, 5, 7], 4.0),
        ),
    ];
    for (what, c) in cases {
        note(what, &check_op_f16(c, fam));
    }
}

/// The GRU gates (f16 gates, the state as stored): scalar planes (91) and vec4 planes
/// (4 x 17), h and x in one tensor and apart.
#[test]
fn gru_gates_f16_match_cpu() {
    let fam = KernelFamily::Auto;
    let gate = |r: &mut Rng| 1.0 / (1.0 + (-r.sym(4.0)).exp());
    for (n, ch, cx, h, w) in [(2, 5, 3, 7, 13), (1, 7, 5, 4, 17)] {
        let c = Case::new(GruRh)
            .input_fn(&[n, 2 * ch, h, w], gate)
            .input(&[n, ch + cx, h, w], 1.0);
        note("gru_rh", &check_op_f16(c, fam));
        let c = Case::new(GruRh)
            .input_fn(&[n, 2 * ch, h, w], gate)
            .input(&[n, ch, h, w], 1.0)
            .input(&[n, cx, h, w], 1.0);
        note("gru_rh h, x", &check_op_f16(c, fam));
        let c = Case::new(GruUpdate::carry_x())
            .input_fn(&[n, 2 * ch, h, w], gate)
            .input(&[n, ch + cx, h, w], 1.0)
            .input(&[n, ch, h, w], 1.0);
        note("gru_update", &check_op_f16(c, fam));
    }
}
