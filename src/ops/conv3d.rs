//! 3-D convolution (cross-correlation, zero padding, groups 1, dilation 1, the same stride and
//! padding on D, H and W) with a fused epilogue: `y = act(conv(x, w) + bias + residual)`
//! (spec §3.1, T7).
//!
//! Inputs: `x [N,Cin,D,H,W]`, `w [Cout,Cin,kd,kh,kw]`, then `bias [Cout]` if `bias`, then
//! `residual [N,Cout,Do,Ho,Wo]` if `residual`. Output `[N,Cout,Do,Ho,Wo]` with
//! `Do = floor((D + 2p - kd)/s) + 1` (likewise H, W).
//!
//! The network uses 3x3x3 with stride 1 or 2 and padding 1 (`convbn_3d`), and 1x1x1 (`redir*`,
//! `final1x1`); BatchNorm3d (eval) is folded into `w` and `bias` at model load.
//!
//! CPU: im2col over cache-sized bands of output rows (od, oy), bands in parallel, a serial
//! `gemm` per band (1x1x1 stride 1 reads x directly), so the 2 GB im2col of a whole 1/4-scale
//! volume is never built. GPU, K ordered tap-outer / channel-inner so the on-the-fly gather
//! needs no divisions:
//! - `shaders/conv3d_sg.wgsl` where the adapter has subgroups of >= 8 lanes (lavapipe, all
//!   desktop GPUs): a direct convolution, 32 channels x 1 voxel per invocation (16 x 2, 8 x 4
//!   for narrow layers), weights packed per run into a scratch buffer by
//!   `shaders/conv3d_pack.wgsl` and shared across a subgroup with `subgroupBroadcast`;
//! - else `shaders/conv3d.wgsl`: an implicit GEMM with conv2d.wgsl's register-blocked
//!   workgroup-memory tiling (vec4 tiles).
//!
//! Both accumulate in the same order (bit-identical results). `BICMP_PORTABLE_KERNELS=1`
//! forces the portable kernels.

use super::conv2d::epilogue;
use super::{want_rank, Act};
use crate::bench::BenchCase;
use crate::error::Result;
use crate::gpu::{grid, Kernel, Params};
use crate::graph::{gpu::Encoder, BufRef, GpuIo, Graph, Op};
use crate::tensor::shape_str;
use crate::Tensor;
use rayon::prelude::*;

#[derive(Clone, Debug)]
pub struct Conv3d {
    pub stride: usize,
    pub pad: usize,
    pub bias: bool,
    pub residual: bool,
    pub act: Act,
}

impl Conv3d {
    /// Stride `s`, padding `p` on all three axes, no bias, no residual, no activation.
    pub fn new(s: usize, p: usize) -> Conv3d {
        Conv3d {
            stride: s,
            pad: p,
            bias: false,
            residual: false,
            act: Act::None,
        }
    }
    pub fn with_bias(mut self) -> Conv3d {
        self.bias = true;
        self
    }
    pub fn with_residual(mut self) -> Conv3d {
        self.residual = true;
        self
    }
    pub fn act(mut self, a: Act) -> Conv3d {
        self.act = a;
        self
    }
}

/// Geometry of one 3-D convolution, shared by the CPU and GPU paths (and the attention's
/// qkv projection).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geo3 {
    pub n: usize,
    pub cin: usize,
    pub d: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub kd: usize,
    pub kh: usize,
    pub kw: usize,
    pub od: usize,
    pub oh: usize,
    pub ow: usize,
    pub s: usize,
    pub p: usize,
}

impl Geo3 {
    pub fn new(x: &[usize], w: &[usize], s: usize, p: usize) -> std::result::Result<Geo3, String> {
        want_rank("input", x, 5)?;
        want_rank("weight", w, 5)?;
        let (n, cin, d, h, wd) = (x[0], x[1], x[2], x[3], x[4]);
        let (cout, wcin, kd, kh, kw) = (w[0], w[1], w[2], w[3], w[4]);
        if wcin != cin {
            return Err(format!(
                "weight expects {wcin} input channels, input has {cin}"
            ));
        }
        if s == 0 {
            return Err("stride must be at least 1".into());
        }
        if kd == 0 || kh == 0 || kw == 0 || cout == 0 {
            return Err(format!("empty weight {}", shape_str(w)));
        }
        if d + 2 * p < kd || h + 2 * p < kh || wd + 2 * p < kw {
            return Err(format!(
                "a {kd}x{kh}x{kw} kernel does not fit a {d}x{h}x{wd} input with padding {p}"
            ));
        }
        let o = |n: usize, k: usize| (n + 2 * p - k) / s + 1;
        Ok(Geo3 {
            n,
            cin,
            d,
            h,
            w: wd,
            cout,
            kd,
            kh,
            kw,
            od: o(d, kd),
            oh: o(h, kh),
            ow: o(wd, kw),
            s,
            p,
        })
    }
    pub fn taps(&self) -> usize {
        self.kd * self.kh * self.kw
    }
    pub fn in_vox(&self) -> usize {
        self.d * self.h * self.w
    }
    pub fn out_vox(&self) -> usize {
        self.od * self.oh * self.ow
    }
    pub fn out_shape(&self) -> Vec<usize> {
        vec![self.n, self.cout, self.od, self.oh, self.ow]
    }
}

/// Check the optional bias and residual inputs starting at `inputs[k]`.
pub(crate) fn check_bias_res(
    inputs: &[&[usize]],
    mut k: usize,
    bias: bool,
    residual: bool,
    cout: usize,
    out: &[usize],
) -> std::result::Result<(), String> {
    if bias {
        if inputs[k] != [cout] {
            return Err(format!(
                "bias must be [{cout}], got {}",
                shape_str(inputs[k])
            ));
        }
        k += 1;
    }
    if residual && inputs[k] != out {
        return Err(format!(
            "residual must be {}, got {}",
            shape_str(out),
            shape_str(inputs[k])
        ));
    }
    Ok(())
}

pub(crate) fn input_count_msg(want: usize, bias: bool, residual: bool, got: usize) -> String {
    format!(
        "expected {want} inputs (x, weight{}{}), got {got}",
        if bias { ", bias" } else { "" },
        if residual { ", residual" } else { "" },
    )
}

impl Op for Conv3d {
    fn kind(&self) -> &'static str {
        "conv3d"
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        let want = 2 + self.bias as usize + self.residual as usize;
        if inputs.len() != want {
            return Err(input_count_msg(
                want,
                self.bias,
                self.residual,
                inputs.len(),
            ));
        }
        let g = Geo3::new(inputs[0], inputs[1], self.stride, self.pad)?;
        let out = g.out_shape();
        check_bias_res(inputs, 2, self.bias, self.residual, g.cout, &out)?;
        Ok(vec![out])
    }

    fn macs(&self, inputs: &[&[usize]], outputs: &[&[usize]]) -> u64 {
        let w = inputs[1];
        (outputs[0].iter().product::<usize>() * w[1] * w[2] * w[3] * w[4]) as u64
    }

    /// The weights packed for the subgroup kernel.
    fn scratch(&self, inputs: &[&[usize]]) -> Vec<usize> {
        match Geo3::new(inputs[0], inputs[1], self.stride, self.pad) {
            Ok(g) => vec![scratch_values(&g)],
            Err(_) => Vec::new(),
        }
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let g = Geo3::new(&inputs[0].shape, &inputs[1].shape, self.stride, self.pad)
            .expect("shapes checked at graph build");
        let bias = self.bias.then(|| inputs[2].data.as_slice());
        let res = self
            .residual
            .then(|| inputs[2 + self.bias as usize].data.as_slice());
        conv3d_cpu(&g, &inputs[0].data, &inputs[1].data, &mut outputs[0].data);
        epilogue(
            &mut outputs[0].data,
            g.n,
            g.cout,
            g.out_vox(),
            bias,
            res,
            self.act,
        );
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let g = Geo3::new(
            &io.inputs[0].shape,
            &io.inputs[1].shape,
            self.stride,
            self.pad,
        )
        .map_err(crate::Error)?;
        let bias = self.bias.then(|| io.inputs[2].buf);
        let res = self.residual.then(|| io.inputs[2 + self.bias as usize].buf);
        dispatch_conv3d(
            enc,
            &g,
            self.act,
            io.inputs[0].buf,
            io.inputs[1].buf,
            bias,
            res,
            io.outputs[0].buf,
            io.scratch[0],
        )
    }
}

/// Tile of the portable kernel (conv3d.wgsl `main`): (threads along Cout, threads along
/// voxels, rows per thread, columns per thread, B-tile columns each thread loads). RM and RN
/// are multiples of 4 (vec4 tiles). Narrow layers get narrow tiles so that the 8- and
/// 16-channel convs of `dres1_att_` / `classif` don't waste most of a tile.
pub(crate) fn tile_config(cout: usize) -> (usize, usize, usize, usize, usize) {
    if cout <= 8 {
        (1, 64, 8, 4, 4)
    } else if cout <= 16 {
        (2, 64, 8, 4, 2)
    } else if cout <= 32 {
        (4, 64, 8, 4, 1)
    } else if cout <= 64 {
        (8, 32, 8, 4, 1)
    } else {
        (16, 16, 8, 8, 1)
    }
}

/// (output channels, output voxels) per invocation of the subgroup kernels
/// (conv3d_sg.wgsl, convt3d_sg.wgsl): 32 accumulators, 64 invocations per workgroup.
pub(crate) fn sg_tile(cout: usize) -> (usize, usize) {
    match cout {
        0..=8 => (8, 4),
        9..=16 => (16, 2),
        _ => (32, 1),
    }
}

/// Output channels per invocation of the subgroup kernels.
pub(crate) fn sg_rows(cout: usize) -> usize {
    sg_tile(cout).0
}
pub(crate) const SG_NT: usize = 64;

pub use crate::gpu::with_portable_kernels;

/// Whether to use the subgroup kernels ([`crate::gpu::Gpu::subgroup_kernels`]).
pub(crate) fn use_subgroups(enc: &Encoder<'_>) -> bool {
    enc.gpu().subgroup_kernels()
}

/// Padded Cout of the packed weights for the subgroup kernel (a multiple of its tile rows).
pub(crate) fn packed_cout(cout: usize) -> usize {
    cout.div_ceil(sg_rows(cout)) * sg_rows(cout)
}

/// Scratch values the conv3d dispatch needs for geometry `g` (the packed weights).
pub(crate) fn scratch_values(g: &Geo3) -> usize {
    g.cin * g.taps() * packed_cout(g.cout)
}

/// Record the conv3d kernel(s) for geometry `g` (used by [`Conv3d`] and the attention's qkv).
/// `wp` is a scratch buffer of [`scratch_values`] values for the packed weights.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dispatch_conv3d(
    enc: &mut Encoder<'_>,
    g: &Geo3,
    act: Act,
    x: BufRef,
    w: BufRef,
    bias: Option<BufRef>,
    res: Option<BufRef>,
    y: BufRef,
    wp: BufRef,
) -> Result<()> {
    let n_pix = g.out_vox();
    let sg = use_subgroups(enc);
    let coutp = packed_cout(g.cout);
    let (kernel, tiles_n, tiles) = if sg {
        let (bm, rn) = sg_tile(g.cout);
        let tiles_n = n_pix.div_ceil(SG_NT * rn);
        let k = Kernel::new("conv3d_sg.wgsl", "main")
            .define("BQ", bm as i64 / 4)
            .define("RN", rn as i64)
            .define("NT", SG_NT as i64);
        (k, tiles_n, g.cout.div_ceil(bm) * tiles_n)
    } else {
        const BK: usize = 8;
        let (tm, tn, rm, rn, cpt) = tile_config(g.cout);
        let (nt, bm, bn) = (tm * tn, tm * rm, tn * rn);
        // The shader's load pattern assumes these (see LW/KSTEP/RPC in conv3d.wgsl).
        debug_assert!(bn % cpt == 0 && nt % (bn / cpt) == 0 && BK % (nt / (bn / cpt)) == 0);
        debug_assert!(rm % 4 == 0 && rn % 4 == 0);
        let tiles_n = n_pix.div_ceil(bn);
        let k = Kernel::new("conv3d.wgsl", "main")
            .define("TM", tm as i64)
            .define("TN", tn as i64)
            .define("RQ", rm as i64 / 4)
            .define("CQ", rn as i64 / 4)
            .define("CPT", cpt as i64);
        (k, tiles_n, g.cout.div_ceil(bm) * tiles_n)
    };
    let p = Params::new()
        .u(g.cin)
        .u(g.d)
        .u(g.h)
        .u(g.w)
        .u(g.cout)
        .u(g.od)
        .u(g.oh)
        .u(g.ow)
        .u(g.kd)
        .u(g.kh)
        .u(g.kw)
        .u(g.s)
        .u(g.p)
        .u(n_pix)
        .u(g.taps())
        .u(tiles_n)
        .u(tiles)
        .u(act.code() as usize)
        .f(act.alpha())
        .u(bias.is_some() as usize)
        .u(res.is_some() as usize)
        .u(coutp);
    let dummy = enc.dummy();
    if sg {
        let n = scratch_values(g);
        let pp = Params::new().u(g.cin).u(g.cout).u(g.taps()).u(coutp).u(n);
        enc.dispatch(
            &Kernel::new("conv3d_pack.wgsl", "pack_conv"),
            pp.words(),
            &[w, wp],
            grid(n.div_ceil(256) as u64)?,
        )?;
    }
    let mut wg = grid(tiles as u64)?;
    wg[2] = g.n as u32;
    enc.dispatch(
        &kernel,
        p.words(),
        &[
            x,
            if sg { wp } else { w },
            bias.unwrap_or(dummy),
            res.unwrap_or(dummy),
            y,
        ],
        wg,
    )
}

/// Target f32 values of one im2col band (1 MiB: the band and its gemm stay in a core's L2).
/// Overridable with `BICMP_CONV3D_BAND` (values) for tuning.
pub(crate) const BAND_VALUES: usize = 1 << 18;
/// Bands handed to rayon at once (their outputs are buffered, then copied into place).
pub(crate) const BANDS_PER_WAVE: usize = 32;

/// y[b, co, :] = sum over taps and channels (no epilogue), for every image.
///
/// The output rows (od, oy) are cut into bands of a few rows; bands run in parallel, each
/// gathering its own im2col matrix [Cin*taps, rows*Wo] and multiplying it by the weight with a
/// single-threaded gemm, so the column matrix never leaves the core's cache (with one big
/// im2col the small-Cout layers are memory bound). 1x1x1 stride-1 convs multiply bands of x
/// directly.
pub(crate) fn conv3d_cpu(g: &Geo3, x: &[f32], w: &[f32], y: &mut [f32]) {
    let target = std::env::var("BICMP_CONV3D_BAND")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(BAND_VALUES);
    conv3d_cpu_banded(g, x, w, y, target)
}

/// [`conv3d_cpu`] with bands of about `target` im2col values (at least one output row).
fn conv3d_cpu_banded(g: &Geo3, x: &[f32], w: &[f32], y: &mut [f32], target: usize) {
    let k = g.cin * g.taps();
    let p = g.out_vox();
    let vin = g.cin * g.in_vox();
    // A 1x1x1 stride-1 conv reads its column matrix straight from x (row stride D*H*W).
    let direct = g.taps() == 1 && g.s == 1 && g.p == 0;
    let rows_total = g.od * g.oh;
    let rows = (target / (k * g.ow).max(1)).clamp(1, rows_total);
    let bands: Vec<(usize, usize)> = (0..rows_total)
        .step_by(rows)
        .map(|r0| (r0, (r0 + rows).min(rows_total)))
        .collect();
    for b in 0..g.n {
        let xb = &x[b * vin..(b + 1) * vin];
        let yb = &mut y[b * g.cout * p..(b + 1) * g.cout * p];
        for wave in bands.chunks(BANDS_PER_WAVE) {
            let outs: Vec<Vec<f32>> = wave
                .par_iter()
                .map_init(Vec::new, |col, &(r0, r1)| {
                    let cols = (r1 - r0) * g.ow;
                    let mut out = vec![0f32; g.cout * cols];
                    if direct {
                        let c0 = r0 * g.ow;
                        gemm_serial(&mut out, g.cout, cols, k, w, &xb[c0..], p);
                    } else {
                        col.resize(k * cols, 0.0);
                        im2col(g, xb, r0, r1, col);
                        gemm_serial(&mut out, g.cout, cols, k, w, col, cols);
                    }
                    out
                })
                .collect();
            yb.par_chunks_mut(p).enumerate().for_each(|(co, yo)| {
                for (&(r0, r1), out) in wave.iter().zip(&outs) {
                    let cols = (r1 - r0) * g.ow;
                    yo[r0 * g.ow..][..cols].copy_from_slice(&out[co * cols..][..cols]);
                }
            });
        }
    }
}

/// c[m, n] = a[m, k] * b[k, n] on the calling thread; row-major, `b` with row stride `b_rs`.
pub(crate) fn gemm_serial(
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    b_rs: usize,
) {
    assert!(a.len() >= m * k && b.len() >= (k.max(1) - 1) * b_rs + n && c.len() >= m * n);
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    // SAFETY: the bounds above cover every element gemm touches with these strides.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            b_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Column matrix [Cin*taps, (r1-r0)*Wo] for the output rows r0..r1 of the flattened (od, oy)
/// index; row kk = (ci, a, b, c) matches the weight layout [Cout, Cin, kd, kh, kw].
fn im2col(g: &Geo3, xb: &[f32], r0: usize, r1: usize, col: &mut [f32]) {
    let cols = (r1 - r0) * g.ow;
    let (s, p) = (g.s, g.p as isize);
    let taps = g.taps();
    for (kk, row) in col.chunks_exact_mut(cols).enumerate() {
        let ci = kk / taps;
        let t = kk % taps;
        let (a, bb, c) = (t / (g.kh * g.kw), (t / g.kw) % g.kh, t % g.kw);
        let vol = &xb[ci * g.in_vox()..(ci + 1) * g.in_vox()];
        for r in r0..r1 {
            let (oz, oy) = (r / g.oh, r % g.oh);
            let iz = (oz * s) as isize + a as isize - p;
            let iy = (oy * s) as isize + bb as isize - p;
            let out = &mut row[(r - r0) * g.ow..(r - r0 + 1) * g.ow];
            if iz < 0 || iz >= g.d as isize || iy < 0 || iy >= g.h as isize {
                out.fill(0.0);
                continue;
            }
            let line = (iz as usize * g.h + iy as usize) * g.w;
            let src = &vol[line..line + g.w];
            // ix = ox*s + c - p lies in [0, W) for ox in [lo, hi); zeros outside.
            let sh = c as isize - p;
            let lo = ((-sh).max(0) as usize).div_ceil(s).min(g.ow);
            let hi = if (g.w as isize) - sh <= 0 {
                0
            } else {
                (((g.w as isize - sh) as usize).div_ceil(s)).min(g.ow)
            }
            .max(lo);
            out[..lo].fill(0.0);
            out[hi..].fill(0.0);
            let start = (lo * s) as isize + sh;
            if s == 1 {
                out[lo..hi].copy_from_slice(&src[start as usize..start as usize + (hi - lo)]);
            } else {
                for (j, o) in out[lo..hi].iter_mut().enumerate() {
                    *o = src[start as usize + j * s];
                }
            }
        }
    }
}

/// A benchmark case (for `bicmp bench vol3d`): a one-node graph of `op` at a network shape,
/// input 0 a graph input and the other inputs constants, values uniform in +-`scales[i]`.
pub(crate) fn one_node_case<O: Op + Clone + 'static>(
    name: &str,
    op: O,
    shapes: Vec<Vec<usize>>,
    scales: Vec<f32>,
) -> BenchCase {
    BenchCase::new(name, move || {
        let mut rng = crate::ops::Rng::new(1);
        let mut g = Graph::new();
        let x = g.input("x", &shapes[0]);
        let mut ids = vec![x];
        for (k, (s, &a)) in shapes.iter().zip(&scales).enumerate().skip(1) {
            ids.push(g.constant(&format!("in{k}"), rng.tensor(s, a)));
        }
        let y = g.op1("op", op.clone(), &ids)?;
        g.mark_output(y);
        Ok((g, vec![(x, rng.tensor(&shapes[0], scales[0]))]))
    })
}

/// Benchmark cases: the 3-D convolutions of the 1/4-scale aggregation at 480x640.
pub fn bench_cases() -> Vec<BenchCase> {
    let case = |name: &str, x: [usize; 5], w: [usize; 5], op: Conv3d| {
        let g = Geo3::new(&x, &w, op.stride, op.pad).expect("bench shapes are valid");
        let mut shapes = vec![x.to_vec(), w.to_vec()];
        let mut scales = vec![1.0, 0.1];
        if op.bias {
            shapes.push(vec![w[0]]);
            scales.push(0.1);
        }
        if op.residual {
            shapes.push(g.out_shape());
            scales.push(1.0);
        }
        one_node_case(name, op, shapes, scales)
    };
    let relu = |c: Conv3d| c.with_bias().act(Act::Relu);
    vec![
        case(
            "conv3d 32->32 3x3x3 s1 @32x120x160 (dres0)",
            [1, 32, 32, 120, 160],
            [32, 32, 3, 3, 3],
            relu(Conv3d::new(1, 1)),
        ),
        case(
            "conv3d 32->64 3x3x3 s2 @32x120x160 (hg conv1)",
            [1, 32, 32, 120, 160],
            [64, 32, 3, 3, 3],
            relu(Conv3d::new(2, 1)),
        ),
        case(
            "conv3d 64->64 3x3x3 s1 @16x60x80 (hg conv2)",
            [1, 64, 16, 60, 80],
            [64, 64, 3, 3, 3],
            relu(Conv3d::new(1, 1)),
        ),
        case(
            "conv3d 64->128 3x3x3 s2 @16x60x80 (hg conv3)",
            [1, 64, 16, 60, 80],
            [128, 64, 3, 3, 3],
            relu(Conv3d::new(2, 1)),
        ),
        case(
            "conv3d 128->128 3x3x3 s1 @8x30x40 (hg conv4)",
            [1, 128, 8, 30, 40],
            [128, 128, 3, 3, 3],
            relu(Conv3d::new(1, 1)),
        ),
        case(
            "conv3d 8->16 3x3x3 s1 @32x120x160 (dres1_att.0)",
            [1, 8, 32, 120, 160],
            [16, 8, 3, 3, 3],
            relu(Conv3d::new(1, 1)),
        ),
        case(
            "conv3d 32->16 3x3x3 s1 @32x120x160 (classif.0)",
            [1, 32, 32, 120, 160],
            [16, 32, 3, 3, 3],
            relu(Conv3d::new(1, 1)),
        ),
        case(
            "conv3d 16->8 3x3x3 s1 @32x120x160 (classif.2)",
            [1, 16, 32, 120, 160],
            [8, 16, 3, 3, 3],
            Conv3d::new(1, 1),
        ),
        case(
            "conv3d 32->32 1x1x1 @32x120x160 (redir1)",
            [1, 32, 32, 120, 160],
            [32, 32, 1, 1, 1],
            Conv3d::new(1, 0).with_bias(),
        ),
    ]
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::ops::harness::{check_op, Case};

    /// Plain 9-loop convolution in f64: the oracle for the CPU path itself.
    pub(crate) fn naive(x: &Tensor, w: &Tensor, s: usize, p: usize) -> Vec<f64> {
        let [n, cin, d, h, wd] = x.shape[..] else {
            panic!()
        };
        let [cout, _, kd, kh, kw] = w.shape[..] else {
            panic!()
        };
        let o = |n: usize, k: usize| (n + 2 * p - k) / s + 1;
        let (od, oh, ow) = (o(d, kd), o(h, kh), o(wd, kw));
        let mut y = vec![0f64; n * cout * od * oh * ow];
        let inside = |i: isize, n: usize| i >= 0 && (i as usize) < n;
        for b in 0..n {
            for co in 0..cout {
                for z in 0..od {
                    for yy in 0..oh {
                        for xx in 0..ow {
                            let mut acc = 0f64;
                            for c in 0..cin {
                                for a in 0..kd {
                                    for u in 0..kh {
                                        for v in 0..kw {
                                            let iz = (z * s + a) as isize - p as isize;
                                            let iy = (yy * s + u) as isize - p as isize;
                                            let ix = (xx * s + v) as isize - p as isize;
                                            if inside(iz, d) && inside(iy, h) && inside(ix, wd) {
                                                let xi = (((b * cin + c) * d + iz as usize) * h
                                                    + iy as usize)
                                                    * wd
                                                    + ix as usize;
                                                let wi =
                                                    (((co * cin + c) * kd + a) * kh + u) * kw + v;
                                                acc += x.data[xi] as f64 * w.data[wi] as f64;
                                            }
                                        }
                                    }
                                }
                            }
                            y[(((b * cout + co) * od + z) * oh + yy) * ow + xx] = acc;
                        }
                    }
                }
            }
        }
        y
    }

    pub(crate) fn max_err(got: &[f32], want: &[f64]) -> (f64, f64) {
        let max_ref = want.iter().fold(0f64, |m, v| m.max(v.abs()));
        let err = got
            .iter()
            .zip(want)
            .fold(0f64, |m, (a, b)| m.max((*a as f64 - b).abs()));
        (err, max_ref)
    }

    #[test]
    fn cpu_path_matches_naive_f64() {
        let mut rng = crate::ops::Rng::new(11);
        for &(n, cin, cout, d, h, w, k, s, p) in &[
            (1, 3, 5, 5, 7, 9, 3, 1, 1),
            (2, 4, 6, 7, 9, 6, 3, 2, 1),
            (1, 5, 3, 6, 5, 8, 3, 2, 1),
            (2, 6, 7, 4, 5, 3, 1, 1, 0),
            (1, 6, 7, 5, 5, 5, 1, 2, 0),
            (1, 2, 3, 4, 6, 5, 2, 1, 0),
        ] {
            let x = rng.tensor(&[n, cin, d, h, w], 1.0);
            let wt = rng.tensor(&[cout, cin, k, k, k], 1.0);
            let op = Conv3d::new(s, p);
            let shape = op.infer(&[&x.shape, &wt.shape]).unwrap().remove(0);
            let mut out = vec![Tensor::zeros(&shape)];
            op.cpu(&[&x, &wt], &mut out);
            let want = naive(&x, &wt, s, p);
            let (err, max_ref) = max_err(&out[0].data, &want);
            // f32 sums of <= 162 products of O(1) terms: ~1e-6 of max|ref|.
            assert!(
                err <= 1e-5 * max_ref.max(1.0),
                "k{k} s{s} p{p}: err {err:e} vs max {max_ref}"
            );
        }
    }

    /// The banding: bands of one output row (a budget smaller than a row), several waves of
    /// bands (45 rows > BANDS_PER_WAVE), uneven last bands and one band for everything all give
    /// the naive result.
    #[test]
    fn cpu_bands_cover_all_rows() {
        let mut rng = crate::ops::Rng::new(3);
        let x = rng.tensor(&[2, 2, 5, 9, 5], 1.0);
        let wt = rng.tensor(&[3, 2, 3, 3, 3], 1.0);
        let want = naive(&x, &wt, 1, 1);
        let g = Geo3::new(&x.shape, &wt.shape, 1, 1).unwrap();
        for target in [1, 54 * 2, 54 * 7, 1 << 30] {
            let mut y = vec![0f32; 2 * 3 * g.out_vox()];
            conv3d_cpu_banded(&g, &x.data, &wt.data, &mut y, target);
            let (err, max_ref) = max_err(&y, &want);
            assert!(
                err <= 1e-5 * max_ref.max(1.0),
                "band target {target}: {err:e}"
            );
        }
    }

    fn case(x: &[usize], w: &[usize], op: Conv3d) -> Case {
        let mut c = Case::new(op.clone()).input(x, 1.0).input(w, 0.2);
        if op.bias {
            c = c.input(&[w[0]], 0.5);
        }
        if op.residual {
            let g = Geo3::new(x, w, op.stride, op.pad).unwrap();
            c = c.input(&g.out_shape(), 1.0);
        }
        c
    }

    // Bound: f32 accumulations over K <= 3456 terms in different orders (tap-outer on the
    // GPU, channel-outer in the CPU im2col) land near 1e-6 of max|ref|; 1e-5 leaves room.
    const TOL: f64 = 1e-5;

    #[test]
    fn gpu_matches_cpu_shapes_strides_and_tiles() {
        for (x, w, op) in [
            // Every tile config: Cout 1, 7 (<=8), 13 (<=16), 20 (<=32), 33 (<=64), 65, 130.
            (vec![1, 5, 5, 7, 9], vec![1, 5, 3, 3, 3], Conv3d::new(1, 1)),
            (vec![1, 3, 7, 9, 11], vec![7, 3, 3, 3, 3], Conv3d::new(1, 1)),
            (vec![2, 9, 5, 6, 7], vec![13, 9, 3, 3, 3], Conv3d::new(2, 1)),
            (
                vec![1, 10, 6, 9, 13],
                vec![20, 10, 3, 3, 3],
                Conv3d::new(1, 1),
            ),
            (
                vec![2, 17, 7, 5, 11],
                vec![33, 17, 3, 3, 3],
                Conv3d::new(2, 1).with_bias(),
            ),
            (
                vec![1, 12, 5, 8, 7],
                vec![65, 12, 3, 3, 3],
                Conv3d::new(1, 1),
            ),
            (
                vec![1, 20, 4, 7, 9],
                vec![130, 20, 3, 3, 3],
                Conv3d::new(2, 1),
            ),
            // 1x1x1 (redir, final1x1, qkv), also strided and unpadded.
            (
                vec![2, 19, 3, 5, 7],
                vec![37, 19, 1, 1, 1],
                Conv3d::new(1, 0).with_bias(),
            ),
            (vec![1, 8, 5, 5, 6], vec![9, 8, 1, 1, 1], Conv3d::new(2, 0)),
            // A non-cubic kernel and a kernel as large as the padded input.
            (vec![1, 4, 5, 6, 7], vec![6, 4, 1, 3, 2], Conv3d::new(1, 0)),
            (vec![1, 3, 1, 1, 1], vec![5, 3, 3, 3, 3], Conv3d::new(1, 1)),
        ] {
            check_op(case(&x, &w, op), TOL);
        }
    }

    /// The portable kernel (conv3d.wgsl) on the same cases where the adapter would pick the
    /// subgroup kernel (lavapipe does).
    #[test]
    fn gpu_portable_kernel_matches_cpu() {
        for (x, w, op) in [
            (vec![1, 3, 7, 9, 11], vec![7, 3, 3, 3, 3], Conv3d::new(1, 1)),
            (vec![2, 9, 5, 6, 7], vec![13, 9, 3, 3, 3], Conv3d::new(2, 1)),
            (
                vec![1, 10, 6, 9, 13],
                vec![20, 10, 3, 3, 3],
                Conv3d::new(1, 1).with_bias().with_residual().act(Act::Relu),
            ),
            (
                vec![1, 17, 7, 5, 11],
                vec![33, 17, 3, 3, 3],
                Conv3d::new(2, 1),
            ),
            (
                vec![1, 20, 4, 7, 9],
                vec![130, 20, 3, 3, 3],
                Conv3d::new(1, 1),
            ),
            (
                vec![2, 19, 3, 5, 7],
                vec![37, 19, 1, 1, 1],
                Conv3d::new(1, 0),
            ),
        ] {
            with_portable_kernels(|| check_op(case(&x, &w, op), TOL));
        }
    }

    #[test]
    fn gpu_matches_cpu_fused_epilogues() {
        for act in [Act::None, Act::Relu, Act::LeakyRelu(0.1), Act::Mish] {
            let op = Conv3d::new(1, 1).with_bias().with_residual().act(act);
            check_op(case(&[1, 9, 5, 6, 7], &[17, 9, 3, 3, 3], op), TOL);
        }
        // dres1: conv(cost0) + cost0 without activation; redir with relu after the add.
        let op = Conv3d::new(1, 1).with_residual();
        check_op(case(&[2, 16, 4, 5, 6], &[16, 16, 3, 3, 3], op), TOL);
        let op = Conv3d::new(2, 1).with_residual().act(Act::Relu);
        check_op(case(&[1, 16, 7, 9, 11], &[70, 16, 3, 3, 3], op), TOL);
    }

    #[test]
    fn shape_errors_name_the_problem() {
        let op = Conv3d::new(1, 1);
        assert!(op
            .infer(&[&[1, 3, 4, 8, 8], &[4, 5, 3, 3, 3]])
            .unwrap_err()
            .contains("input channels"));
        assert!(op
            .infer(&[&[1, 3, 8, 8], &[4, 3, 3, 3, 3]])
            .unwrap_err()
            .contains("5 dimensions"));
        assert!(op
            .clone()
            .with_bias()
            .infer(&[&[1, 3, 4, 8, 8], &[4, 3, 3, 3, 3]])
            .unwrap_err()
            .contains("expected 3 inputs"));
        assert!(op
            .clone()
            .with_residual()
            .infer(&[&[1, 3, 4, 8, 8], &[4, 3, 3, 3, 3], &[1, 4, 4, 8, 7]])
            .unwrap_err()
            .contains("residual must be [1,4,4,8,8]"));
        assert!(Conv3d::new(1, 0)
            .infer(&[&[1, 3, 2, 8, 8], &[4, 3, 3, 3, 3]])
            .unwrap_err()
            .contains("does not fit"));
        let mut g = crate::graph::Graph::new();
        let x = g.input("x", &[1, 32, 8, 20, 36]);
        let w = g.constant("w", Tensor::zeros(&[64, 16, 3, 3, 3]));
        let e = g.op1("dres2.conv1", op, &[x, w]).unwrap_err().0;
        assert!(
            e.contains("dres2.conv1") && e.contains("conv3d") && e.contains("[64,16,3,3,3]"),
            "{e}"
        );
    }

    #[test]
    fn output_size_rule() {
        // floor((n + 2p - k)/s) + 1: the hourglass halvings of odd and even sizes.
        let op = Conv3d::new(2, 1);
        let o = op
            .infer(&[&[1, 1, 32, 15, 20], &[1, 1, 3, 3, 3]])
            .unwrap()
            .remove(0);
        assert_eq!(o, vec![1, 1, 16, 8, 10]);
        assert_eq!(
            Conv3d::new(1, 0)
                .infer(&[&[2, 4, 3, 5, 7], &[6, 4, 1, 1, 1]])
                .unwrap()[0],
            vec![2, 6, 3, 5, 7]
        );
    }
}
