//! SepConvGRU gate math (spec §3.7) as fused elementwise ops around the convolutions.
//!
//! One GRU pass is `hx = cat[h, x]; z = σ(convz(hx)); r = σ(convr(hx));
//! q = tanh(convq(cat[r·h, x])); h' = (1−z)·h + z·q`. The model runs it as
//!
//! 1. `zr = Conv2d(hx)` with convz and convr stacked into one Cout = 2·Ch weight (z first)
//!    and a sigmoid epilogue;
//! 2. [`GruRh`]: `rhx = cat[r·h, x]` from `(zr, hx)` in one pass;
//! 3. `q = Conv2d(rhx)` with a tanh epilogue;
//! 4. [`GruUpdate`]: `h' = (1−z)·h + z·q` from `(zr, hx, q)`; with `carry_x` it writes
//!    `cat[h', x]` directly, the input of the next pass (the SepConvGRU's second pass has the
//!    same `x`), so no separate concatenation runs between the two passes.
//!
//! `hx` may also be given as separate `h` and `x` tensors (`GruRh` with 3 inputs; `GruUpdate`
//! with `hx = h` and no `carry_x`). Channel counts come from the shapes:
//! `Ch = zr.C / 2 = q.C`, `Cx = hx.C − Ch`.
//!
//! Rounding follows PyTorch: `r·h`; `((1−z)·h) + (z·q)`, each operation rounded to f32.
//!
//! GPU: `shaders/gru.wgsl`, one invocation per output element (per vec4 of them when the
//! plane size is a multiple of 4, as at every network size); workgroups along the pixels of one
//! (n, channel) plane, so there is no per-element index division.

use super::want_rank;
use crate::bail;
use crate::error::Result;
use crate::gpu::{Kernel, Params};
use crate::graph::{DType, Encoder, GpuIo, Op};
use crate::tensor::shape_str;
use crate::Tensor;
use rayon::prelude::*;

const WG: usize = 256;

/// Checks `zr [N, 2Ch, H, W]` and returns (N, Ch, H, W).
fn zr_geo(zr: &[usize]) -> std::result::Result<[usize; 4], String> {
    want_rank("zr", zr, 4)?;
    if zr[1] == 0 || zr[1] % 2 != 0 {
        return Err(format!(
            "zr {} must stack z and r: an even, non-zero channel count",
            shape_str(zr)
        ));
    }
    Ok([zr[0], zr[1] / 2, zr[2], zr[3]])
}

/// `what` must be [N, C, H, W] with the batch and size of zr; returns C.
fn same_nhw(what: &str, s: &[usize], g: &[usize; 4]) -> std::result::Result<usize, String> {
    want_rank(what, s, 4)?;
    if s[0] != g[0] || s[2] != g[2] || s[3] != g[3] {
        return Err(format!(
            "{what} {} must match zr's batch and size [{},_,{},{}]",
            shape_str(s),
            g[0],
            g[2],
            g[3]
        ));
    }
    Ok(s[1])
}

/// Kernel and workgroups for one invocation per element of [n, c, p] (x along p, y = c, z = n),
/// with the vec4 entry point when the planes are whole vec4s; returns the per-plane count.
fn plane_grid(
    enc: &Encoder<'_>,
    entry: &'static str,
    entry4: &'static str,
    n: usize,
    c: usize,
    p: usize,
) -> Result<(Kernel, usize, [u32; 3])> {
    let (entry, p) = if p % 4 == 0 {
        (entry4, p / 4)
    } else {
        (entry, p)
    };
    let maxd = enc.limits().max_compute_workgroups_per_dimension as usize;
    let x = p.div_ceil(WG);
    if x > maxd || c > maxd || n > maxd {
        bail!(
            "node '{}': {n} x {c} planes of {p} elements exceed the dispatch limit",
            enc.node_name()
        );
    }
    Ok((
        Kernel::new("gru.wgsl", entry),
        p,
        [x as u32, c as u32, n as u32],
    ))
}

/// `cat[r·h, x]` from `zr = cat[z, r]` and `hx = cat[h, x]` (2 inputs) or `h`, `x` (3 inputs).
#[derive(Clone, Debug, Default)]
pub struct GruRh;

impl Op for GruRh {
    fn kind(&self) -> &'static str {
        "gru_rh"
    }

    /// Unfused: `r·h` (reads 2 Ch, writes Ch) and `cat[r·h, x]` (reads and writes Ch + Cx),
    /// 5 Ch + 2 Cx values in 2 passes, against this op's zr, hx and output: 4 Ch + 2 Cx
    /// (per pixel; as two inputs or hx, the same).
    fn unfused_passes(&self, inputs: &[&[usize]], _outputs: &[&[usize]]) -> (usize, u64) {
        let Some(zr) = inputs.first() else {
            return (0, 0);
        };
        let ch_px = zr.iter().product::<usize>() / 2;
        (1, ch_px as u64 * 4)
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 2 && inputs.len() != 3 {
            return Err(format!(
                "expected inputs (zr, hx) or (zr, h, x), got {}",
                inputs.len()
            ));
        }
        let g = zr_geo(inputs[0])?;
        let ch = g[1];
        let c_out = if inputs.len() == 2 {
            let c = same_nhw("hx", inputs[1], &g)?;
            if c <= ch {
                return Err(format!(
                    "hx {} must hold h ({ch} channels, half of zr) and x after it",
                    shape_str(inputs[1])
                ));
            }
            c
        } else {
            let chh = same_nhw("h", inputs[1], &g)?;
            if chh != ch {
                return Err(format!(
                    "h {} must have {ch} channels (half of zr)",
                    shape_str(inputs[1])
                ));
            }
            ch + same_nhw("x", inputs[2], &g)?
        };
        Ok(vec![vec![g[0], c_out, g[2], g[3]]])
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let [_, ch, h, w] = zr_geo(&inputs[0].shape).expect("shapes checked at graph build");
        let p = h * w;
        let c_out = outputs[0].shape[1];
        let zr = &inputs[0].data;
        // (buffer, channels, first channel) of h and of x.
        let (hb, hc, xb, xc, xoff) = if inputs.len() == 2 {
            (&inputs[1].data, c_out, &inputs[1].data, c_out, ch)
        } else {
            (&inputs[1].data, ch, &inputs[2].data, c_out - ch, 0)
        };
        outputs[0]
            .data
            .par_chunks_mut(p)
            .enumerate()
            .for_each(|(row, out)| {
                let (n, c) = (row / c_out, row % c_out);
                if c < ch {
                    let r = &zr[(n * 2 * ch + ch + c) * p..][..p];
                    let hh = &hb[(n * hc + c) * p..][..p];
                    for ((o, &rv), &hv) in out.iter_mut().zip(r).zip(hh) {
                        *o = rv * hv;
                    }
                } else {
                    out.copy_from_slice(&xb[(n * xc + xoff + c - ch) * p..][..p]);
                }
            });
    }

    /// f16 programs: the gates `zr` in f16 (a conv's sigmoid) and the output in f16 (the
    /// next conv's input, which would round it anyway); h and x as stored (the hidden state
    /// stays f32). The product is f32, rounded once on store.
    fn gpu_dtypes(&self, have: &[DType], n_out: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        let mut ins = have.to_vec();
        ins[0] = DType::F16;
        Some((ins, vec![DType::F16; n_out]))
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let [n, ch, h, w] = zr_geo(&io.inputs[0].shape).map_err(crate::Error)?;
        let p = h * w;
        let c_out = io.outputs[0].shape[1];
        let (hbuf, hc, xbuf, xc, xoff) = if io.inputs.len() == 2 {
            (io.inputs[1].buf, c_out, io.inputs[1].buf, c_out, ch)
        } else {
            (io.inputs[1].buf, ch, io.inputs[2].buf, c_out - ch, 0)
        };
        let xt = io.inputs[io.inputs.len() - 1].dtype;
        let (k, p, wg) = plane_grid(enc, "gru_rh", "gru_rh4", n, c_out, p)?;
        let k = k
            .dtype("AT", io.inputs[0].dtype)
            .dtype("BT", io.inputs[1].dtype)
            .dtype("CT", xt)
            .dtype("OT", io.outputs[0].dtype);
        let prm = Params::new().u(p).u(ch).u(c_out).u(hc).u(xc).u(xoff);
        enc.dispatch(
            &k,
            prm.words(),
            &[io.inputs[0].buf, hbuf, xbuf, io.outputs[0].buf],
            wg,
        )
    }
}

/// `h' = (1−z)·h + z·q` from `zr = cat[z, r]`, `hx` (= `cat[h, x]`, or just `h`) and `q`.
/// With `carry_x` the output is `cat[h', x]` (hx's shape), else `h'` (q's shape).
#[derive(Clone, Debug, Default)]
pub struct GruUpdate {
    pub carry_x: bool,
}

impl GruUpdate {
    /// Output `h'` only.
    pub fn new() -> GruUpdate {
        GruUpdate { carry_x: false }
    }
    /// Output `cat[h', x]`.
    pub fn carry_x() -> GruUpdate {
        GruUpdate { carry_x: true }
    }
}

impl Op for GruUpdate {
    fn kind(&self) -> &'static str {
        "gru_update"
    }

    /// Unfused: `1 − z` (2 Ch), `(1 − z)·h`, `z·q`, their sum (3 Ch each): 11 Ch values in 4
    /// passes, and with `carry_x` the next pass's `cat[h', x]` (2 Chx, Chx = hx's channels);
    /// this op moves zr (2 Ch), hx (Chx), q (Ch) and its output (Ch, or Chx with `carry_x`).
    /// Per pixel: 3 passes and 7 Ch − Chx values more, or 4 passes and 8 Ch more.
    fn unfused_passes(&self, inputs: &[&[usize]], _outputs: &[&[usize]]) -> (usize, u64) {
        let (Some(zr), Some(hx)) = (inputs.first(), inputs.get(1)) else {
            return (0, 0);
        };
        let (Some(&c2), Some(&chx)) = (zr.get(1), hx.get(1)) else {
            return (0, 0);
        };
        let ch = (c2 / 2) as u64;
        let px = (zr.iter().product::<usize>() / c2.max(1)) as u64;
        if self.carry_x {
            (4, 8 * ch * px * 4)
        } else {
            (3, (7 * ch).saturating_sub(chx as u64) * px * 4)
        }
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        if inputs.len() != 3 {
            return Err(format!(
                "expected 3 inputs (zr, hx, q), got {}",
                inputs.len()
            ));
        }
        let g = zr_geo(inputs[0])?;
        let ch = g[1];
        let chx = same_nhw("hx", inputs[1], &g)?;
        let cq = same_nhw("q", inputs[2], &g)?;
        if cq != ch {
            return Err(format!(
                "q {} must have {ch} channels (half of zr)",
                shape_str(inputs[2])
            ));
        }
        if chx < ch || (self.carry_x && chx == ch) {
            return Err(format!(
                "hx {} must hold h ({ch} channels){}",
                shape_str(inputs[1]),
                if self.carry_x {
                    " and x after it (carry_x)"
                } else {
                    ""
                }
            ));
        }
        let c_out = if self.carry_x { chx } else { ch };
        Ok(vec![vec![g[0], c_out, g[2], g[3]]])
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let [_, ch, h, w] = zr_geo(&inputs[0].shape).expect("shapes checked at graph build");
        let p = h * w;
        let chx = inputs[1].shape[1];
        let c_out = outputs[0].shape[1];
        let (zr, hx, q) = (&inputs[0].data, &inputs[1].data, &inputs[2].data);
        outputs[0]
            .data
            .par_chunks_mut(p)
            .enumerate()
            .for_each(|(row, out)| {
                let (n, c) = (row / c_out, row % c_out);
                let hh = &hx[(n * chx + c) * p..][..p];
                if c < ch {
                    let z = &zr[(n * 2 * ch + c) * p..][..p];
                    let qq = &q[(n * ch + c) * p..][..p];
                    for (k, o) in out.iter_mut().enumerate() {
                        *o = (1.0 - z[k]) * hh[k] + z[k] * qq[k];
                    }
                } else {
                    out.copy_from_slice(hh);
                }
            });
    }

    /// f16 programs: the gates `zr` and the candidate `q` in f16 (conv outputs), the hidden
    /// state `hx` and the new state h' kept in f32 (it carries 6 iterations of updates: an
    /// f16 state would add one rounding of 2^-11 per iteration to every value the disparity
    /// head reads); the update is computed in f32.
    fn gpu_dtypes(&self, have: &[DType], n_out: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        Some((
            vec![DType::F16, have[1], DType::F16],
            vec![DType::F32; n_out],
        ))
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let [n, ch, h, w] = zr_geo(&io.inputs[0].shape).map_err(crate::Error)?;
        let p = h * w;
        let chx = io.inputs[1].shape[1];
        let c_out = io.outputs[0].shape[1];
        let (k, p, wg) = plane_grid(enc, "gru_update", "gru_update4", n, c_out, p)?;
        let k = k
            .dtype("AT", io.inputs[0].dtype)
            .dtype("BT", io.inputs[1].dtype)
            .dtype("CT", io.inputs[2].dtype)
            .dtype("OT", io.outputs[0].dtype);
        let prm = Params::new().u(p).u(ch).u(c_out).u(chx);
        enc.dispatch(
            &k,
            prm.words(),
            &[
                io.inputs[0].buf,
                io.inputs[1].buf,
                io.inputs[2].buf,
                io.outputs[0].buf,
            ],
            wg,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::harness::{check_op, Case};
    use crate::ops::Rng;

    /// The fusion accounting against the passes counted by hand: Ch = 2, Cx = 3, 4x5 pixels.
    #[test]
    fn unfused_accounting_counts_the_official_passes() {
        use crate::ops::norm::InstanceNorm;
        use crate::ops::Act;
        let (zr, hx, q) = ([1usize, 4, 4, 5], [1usize, 5, 4, 5], [1usize, 2, 4, 5]);
        let px = 20u64;
        // Official: r·h (3 Ch) and cat (2 Chx); fused: zr, hx, output.
        let (unf, fused) = ((3 * 2 + 2 * 5) * px, (4 + 5 + 5) * px);
        assert_eq!(
            GruRh.unfused_passes(&[&zr, &hx], &[&hx]),
            (1, (unf - fused) * 4)
        );
        // Official: 1 − z, two products, a sum (11 Ch), then cat[h', x] (2 Chx); fused: zr,
        // hx, q and the output (Chx with carry_x, Ch without).
        let (unf, fused) = ((11 * 2 + 2 * 5) * px, (4 + 5 + 2 + 5) * px);
        assert_eq!(
            GruUpdate::carry_x().unfused_passes(&[&zr, &hx, &q], &[&hx]),
            (4, (unf - fused) * 4)
        );
        let (unf, fused) = (11 * 2 * px, (4 + 5 + 2 + 2) * px);
        assert_eq!(
            GruUpdate::new().unfused_passes(&[&zr, &hx, &q], &[&q]),
            (3, (unf - fused) * 4)
        );
        // A norm with a residual and an activation: the add reads 2 and writes 1 where the
        // fused op reads the residual (2 more), the activation reads and writes (2 more).
        let x = [1usize, 3, 4, 5];
        let n = InstanceNorm::new(Act::Relu).with_residual();
        assert_eq!(n.unfused_passes(&[&x, &x], &[&x]), (2, 4 * 60 * 4));
        let n = InstanceNorm::new(Act::None);
        assert_eq!(n.unfused_passes(&[&x], &[&x]), (0, 0));
    }

    fn sigmoid_input(r: &mut Rng) -> f32 {
        r.uniform()
    }

    /// The PyTorch formulation in f64 with explicit concatenations.
    fn naive(zr: &Tensor, h: &Tensor, x: &Tensor, q: &Tensor) -> (Vec<f64>, Vec<f64>) {
        let (n, ch, hh, ww) = (h.shape[0], h.shape[1], h.shape[2], h.shape[3]);
        let cx = x.shape[1];
        let p = hh * ww;
        let mut rhx = vec![0f64; n * (ch + cx) * p];
        let mut hn = vec![0f64; n * ch * p];
        for b in 0..n {
            for c in 0..ch {
                for k in 0..p {
                    let z = zr.data[(b * 2 * ch + c) * p + k] as f64;
                    let r = zr.data[(b * 2 * ch + ch + c) * p + k] as f64;
                    let hv = h.data[(b * ch + c) * p + k] as f64;
                    let qv = q.data[(b * ch + c) * p + k] as f64;
                    rhx[(b * (ch + cx) + c) * p + k] = r * hv;
                    hn[(b * ch + c) * p + k] = (1.0 - z) * hv + z * qv;
                }
            }
            for c in 0..cx {
                for k in 0..p {
                    rhx[(b * (ch + cx) + ch + c) * p + k] = x.data[(b * cx + c) * p + k] as f64;
                }
            }
        }
        (rhx, hn)
    }

    fn cat(a: &Tensor, b: &Tensor) -> Tensor {
        let (n, ca, cb) = (a.shape[0], a.shape[1], b.shape[1]);
        let p = a.shape[2] * a.shape[3];
        let mut d = Vec::with_capacity(n * (ca + cb) * p);
        for i in 0..n {
            d.extend_from_slice(&a.data[i * ca * p..(i + 1) * ca * p]);
            d.extend_from_slice(&b.data[i * cb * p..(i + 1) * cb * p]);
        }
        Tensor {
            shape: vec![n, ca + cb, a.shape[2], a.shape[3]],
            data: d,
        }
    }

    #[test]
    fn cpu_path_matches_naive_f64() {
        let mut rng = Rng::new(21);
        let (n, ch, cx, h, w) = (2, 5, 7, 3, 4);
        let mut zr = rng.tensor(&[n, 2 * ch, h, w], 1.0);
        zr.data.iter_mut().for_each(|v| *v = v.abs());
        let hh = rng.tensor(&[n, ch, h, w], 1.0);
        let x = rng.tensor(&[n, cx, h, w], 3.0);
        let q = rng.tensor(&[n, ch, h, w], 1.0);
        let hx = cat(&hh, &x);
        let (want_rhx, want_h) = naive(&zr, &hh, &x, &q);
        let want_hx: Vec<f64> = {
            let hn = Tensor {
                shape: hh.shape.clone(),
                data: want_h.iter().map(|&v| v as f32).collect(),
            };
            cat(&hn, &x).data.iter().map(|&v| v as f64).collect()
        };
        let close = |got: &Tensor, want: &[f64], what: &str| {
            assert_eq!(got.data.len(), want.len(), "{what}");
            for (i, (&a, &b)) in got.data.iter().zip(want).enumerate() {
                // At most three f32 roundings of O(1) values.
                assert!((a as f64 - b).abs() <= 1e-6, "{what} at {i}: {a} vs {b}");
            }
        };
        close(
            &crate::ops::harness::run_cpu(&GruRh, &[&zr, &hx]),
            &want_rhx,
            "rh (zr, hx)",
        );
        close(
            &crate::ops::harness::run_cpu(&GruRh, &[&zr, &hh, &x]),
            &want_rhx,
            "rh (zr, h, x)",
        );
        close(
            &crate::ops::harness::run_cpu(&GruUpdate::new(), &[&zr, &hh, &q]),
            &want_h,
            "update (zr, h, q)",
        );
        close(
            &crate::ops::harness::run_cpu(&GruUpdate::new(), &[&zr, &hx, &q]),
            &want_h,
            "update (zr, hx, q)",
        );
        close(
            &crate::ops::harness::run_cpu(&GruUpdate::carry_x(), &[&zr, &hx, &q]),
            &want_hx,
            "update carry_x",
        );
    }

    // Exact elementwise ops except a possible fused multiply-add in the update: 1e-7 of max.
    const TOL: f64 = 1e-7;

    #[test]
    fn gpu_matches_cpu() {
        // Plane sizes 91 and 279 (scalar entries), 300 and 4*17 (vec4 entries).
        for &(n, ch, cx, h, w) in &[
            (1, 128, 256, 7, 13),
            (2, 5, 3, 9, 31),
            (1, 3, 1, 1, 300),
            (2, 7, 5, 4, 17),
        ] {
            check_op(
                Case::new(GruRh)
                    .input_fn(&[n, 2 * ch, h, w], sigmoid_input)
                    .input(&[n, ch + cx, h, w], 1.0),
                0.0,
            );
            check_op(
                Case::new(GruRh)
                    .input_fn(&[n, 2 * ch, h, w], sigmoid_input)
                    .input(&[n, ch, h, w], 1.0)
                    .input(&[n, cx, h, w], 1.0),
                0.0,
            );
            for (op, chx) in [
                (GruUpdate::new(), ch),
                (GruUpdate::new(), ch + cx),
                (GruUpdate::carry_x(), ch + cx),
            ] {
                check_op(
                    Case::new(op)
                        .input_fn(&[n, 2 * ch, h, w], sigmoid_input)
                        .input(&[n, chx, h, w], 1.0)
                        .input(&[n, ch, h, w], 1.0),
                    TOL,
                );
            }
        }
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let e = GruRh
            .infer(&[&[1, 255, 4, 4], &[1, 384, 4, 4]])
            .unwrap_err();
        assert!(e.contains("even"), "{e}");
        let e = GruRh
            .infer(&[&[1, 256, 4, 4], &[1, 128, 4, 4]])
            .unwrap_err();
        assert!(e.contains("x after it"), "{e}");
        let e = GruRh
            .infer(&[&[1, 256, 4, 4], &[1, 384, 4, 5]])
            .unwrap_err();
        assert!(e.contains("batch and size"), "{e}");
        let e = GruUpdate::carry_x()
            .infer(&[&[1, 256, 4, 4], &[1, 128, 4, 4], &[1, 128, 4, 4]])
            .unwrap_err();
        assert!(e.contains("carry_x"), "{e}");
        let e = GruUpdate::new()
            .infer(&[&[1, 256, 4, 4], &[1, 384, 4, 4], &[1, 127, 4, 4]])
            .unwrap_err();
        assert!(e.contains("q [1,127,4,4]"), "{e}");
    }
}
