//! Benchmark cases for the 2-D memory-bound ops at the network's 480x640 shapes (for
//! `bicmp bench`, see `crate::bench`): each is a one-node graph on random inputs. What to look
//! at is GB/s (bytes of inputs + outputs per run over the median time) against the device's
//! memory bandwidth.

use crate::bench::BenchCase;
use crate::graph::{Graph, Op};
use crate::ops::*;

/// One node of `op` over inputs of the given shapes (uniform in [-1, 1), variances positive).
fn case<O: Op + Clone + 'static>(name: &str, op: O, shapes: &[&[usize]]) -> BenchCase {
    let shapes: Vec<Vec<usize>> = shapes.iter().map(|s| s.to_vec()).collect();
    BenchCase::new(name, move || {
        let mut rng = Rng::new(1);
        let mut g = Graph::new();
        let mut inputs = Vec::new();
        for (k, s) in shapes.iter().enumerate() {
            let id = g.input(&format!("in{k}"), s);
            let mut t = rng.tensor(s, 1.0);
            t.data.iter_mut().for_each(|v| *v = v.abs() + 0.5);
            inputs.push((id, t));
        }
        let ids: Vec<_> = inputs.iter().map(|(i, _)| *i).collect();
        let y = g.op1("op", op.clone(), &ids)?;
        g.mark_output(y);
        Ok((g, inputs))
    })
}

pub fn bench_cases() -> Vec<BenchCase> {
    let lrelu = InstanceNorm::new(Act::LeakyRelu(0.1));
    let res = InstanceNorm::new(Act::None).with_residual();
    let res_relu = InstanceNorm::new(Act::Relu).with_residual();
    vec![
        case(
            "instance_norm+lrelu 32ch @480x640",
            lrelu,
            &[&[1, 32, 480, 640]],
        ),
        case(
            "instance_norm+res 64ch @240x320",
            res,
            &[&[1, 64, 240, 320], &[1, 64, 240, 320]],
        ),
        case(
            "instance_norm+res+relu 128ch @120x160",
            res_relu,
            &[&[1, 128, 120, 160], &[1, 128, 120, 160]],
        ),
        case(
            "batch_norm 32ch @480x640",
            BatchNorm { act: Act::None },
            &[&[1, 32, 480, 640], &[32], &[32], &[32], &[32]],
        ),
        case(
            "concat 32+32 @480x640",
            Concat { axis: 1 },
            &[&[1, 32, 480, 640], &[1, 32, 480, 640]],
        ),
        case(
            "slice 128 of 256 @120x160",
            Slice {
                axis: 1,
                start: 128,
                len: 128,
            },
            &[&[1, 256, 120, 160]],
        ),
        case("avgpool2 32ch @480x640", AvgPool2, &[&[1, 32, 480, 640]]),
        case(
            "upsample2_nearest 64ch @240x320",
            Upsample2Nearest,
            &[&[1, 64, 240, 320]],
        ),
        case(
            "bilinear_ac 240x320->120x160",
            BilinearAC {
                out_h: 120,
                out_w: 160,
                scale: 0.5,
            },
            &[&[1, 1, 240, 320]],
        ),
        case(
            "binary add 128ch @120x160",
            Binary::new(BinOp::Add),
            &[&[1, 128, 120, 160], &[1, 128, 120, 160]],
        ),
        case(
            "softmax_weighted_sum 10ch @480x640",
            SoftmaxWeightedSum,
            &[&[1, 10, 480, 640], &[1, 10, 480, 640]],
        ),
    ]
}

#[cfg(test)]
mod tests {
    /// Every case builds (shapes valid). Timing is `bicmp bench`'s job, not a test's.
    #[test]
    fn cases_build() {
        for c in super::bench_cases() {
            (c.build)().unwrap_or_else(|e| panic!("{}: {e}", c.name));
        }
    }
}
