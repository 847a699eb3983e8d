//! The convolution family: [`Conv2d`], [`Conv3d`] and [`ConvTranspose3d`], all with the fused
//! epilogue `y = act(conv(x, w) + bias + residual)`.
//!
//! What the three share lives here, once:
//! - the geometry ([`Geo`]: up to three spatial axes; a 2-D convolution is a 3-D one with
//!   D = 1, a transposed one is described by its input and 2x output);
//! - the input checks (weight, optional bias, optional residual) and the CPU epilogue;
//! - the CPU core: an im2col over bands of output rows, each band multiplied by the weight
//!   matrix with a single-threaded gemm straight into the output ([`band_gemm`]);
//! - the GPU side: the weights packed once when the program is compiled ([`pack_weights`],
//!   one layout for every kernel), the choice of kernel family and tile ([`config::choose`], the
//!   one place it is made, per adapter class and tuning cache), and one dispatch ([`dispatch`]) of `shaders/conv.wgsl` (portable,
//!   workgroup-memory tiled implicit GEMM) or `shaders/conv_sg.wgsl` (subgroup broadcasts),
//!   both including `shaders/conv_io.wgsl` (parameters, bindings, geometry, epilogue).
//!
//! Both kernel families accumulate every output in the same order (taps outer, input channels
//! inner), so they give the same bits.

pub mod config;
mod conv2d;
mod conv3d;
mod convt3d;
pub(crate) mod winograd;

pub use config::{ConvConfig, ConvShape};
pub use conv2d::Conv2d;
pub use conv3d::Conv3d;
pub use convt3d::ConvTranspose3d;

pub(crate) use conv3d::geo3;

use super::simd::{self, Isa};
use super::Act;
use crate::error::Result;
use crate::gpu::{grid, Gpu, Params};
use crate::graph::{BufRef, DType, Encoder, GpuIo, Op, Prepared};
use crate::tensor::shape_str;
use crate::{bail, Tensor};
use rayon::prelude::*;

// ---- configuration -------------------------------------------------------------------------

/// The fused epilogue of a convolution: `act(acc + bias + residual)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Epilogue {
    pub bias: bool,
    pub residual: bool,
    pub act: Act,
}

/// The builder methods every convolution op has (`with_bias`, `with_residual`, `act`) and its
/// [`Epilogue`].
macro_rules! epilogue_builders {
    ($t:ty) => {
        impl $t {
            /// Add `bias [Cout]` (the input after the weight).
            pub fn with_bias(mut self) -> $t {
                self.bias = true;
                self
            }
            /// Add a residual of the output's shape (the last input) before the activation.
            pub fn with_residual(mut self) -> $t {
                self.residual = true;
                self
            }
            /// The activation applied last.
            pub fn act(mut self, a: $crate::ops::Act) -> $t {
                self.act = a;
                self
            }
            pub fn epilogue(&self) -> $crate::ops::conv::Epilogue {
                $crate::ops::conv::Epilogue {
                    bias: self.bias,
                    residual: self.residual,
                    act: self.act,
                }
            }
        }
    };
}
pub(crate) use epilogue_builders;

impl Epilogue {
    /// Inputs the op takes: x, weight, then bias and residual when present.
    fn inputs(&self) -> usize {
        2 + self.bias as usize + self.residual as usize
    }

    /// Check the input count and the optional bias and residual shapes.
    fn check(&self, inputs: &[&[usize]]) -> std::result::Result<(), String> {
        if inputs.len() != self.inputs() {
            return Err(format!(
                "expected {} inputs (x, weight{}{}), got {}",
                self.inputs(),
                if self.bias { ", bias" } else { "" },
                if self.residual { ", residual" } else { "" },
                inputs.len()
            ));
        }
        Ok(())
    }

    fn check_bias_res(
        &self,
        inputs: &[&[usize]],
        cout: usize,
        out: &[usize],
    ) -> std::result::Result<(), String> {
        if self.bias && inputs[2] != [cout] {
            return Err(format!(
                "bias must be [{cout}], got {}",
                shape_str(inputs[2])
            ));
        }
        let r = 2 + self.bias as usize;
        if self.residual && inputs[r] != out {
            return Err(format!(
                "residual must be {}, got {}",
                shape_str(out),
                shape_str(inputs[r])
            ));
        }
        Ok(())
    }

    /// The CPU operands of `y = act(y + bias + residual)`, bias and residual taken from
    /// `inputs`.
    fn operands<'a>(&self, inputs: &[&'a Tensor]) -> Epi<'a> {
        Epi {
            bias: self.bias.then(|| inputs[2].data.as_slice()),
            res: self
                .residual
                .then(|| inputs[2 + self.bias as usize].data.as_slice()),
            act: self.act,
        }
    }
}

/// What a residual add and an activation over `out` f32 values would add as passes of their
/// own (fusion accounting): each one dispatch and `2 * out` values more than the fused op
/// moves (the add reads the output and the residual and writes, where the fused op reads the
/// residual; the activation reads and writes the output).
pub(crate) fn unfused_epilogue(residual: bool, act: Act, out: usize) -> (usize, u64) {
    let passes = residual as usize + (act != Act::None) as usize;
    (passes, passes as u64 * 2 * out as u64 * 4)
}

/// `y = act(y + bias[c] + res)` over `[N, c, plane]`: the CPU epilogue as a pass of its own
/// (the transposed convolution's, after its scatter).
pub(crate) fn epilogue(y: &mut [f32], c: usize, plane: usize, epi: Epi<'_>) {
    epilogue_isa(y, c, plane, epi, Isa::detected())
}

/// [`epilogue`] with its loop compiled for `isa` ([`simd::with`]: the same bits on every path).
fn epilogue_isa(y: &mut [f32], c: usize, plane: usize, epi: Epi<'_>, isa: Isa) {
    if epi.is_none() || plane == 0 {
        return;
    }
    y.par_chunks_mut(plane).enumerate().for_each(|(nc, row)| {
        simd::with(
            isa,
            #[inline(always)]
            || epi.row(row, nc % c, nc * plane),
        )
    });
}

/// The epilogue's operands, `y = act(y + bias[c] + res)`: the Winograd path applies it in its
/// inverse transform, the direct path ([`conv_cpu_epi`]) to each band of output columns
/// right after the band's GEMM, while the band is in the core's cache, with the same
/// operations as the separate pass ([`epilogue`]) and so the same bits.
#[derive(Clone, Copy)]
pub(crate) struct Epi<'a> {
    pub bias: Option<&'a [f32]>,
    /// Of the output's layout (`[Cout, plane]` per image: the caller slices it per image).
    pub res: Option<&'a [f32]>,
    pub act: Act,
}

impl<'a> Epi<'a> {
    /// No epilogue.
    pub const NONE: Epi<'static> = Epi {
        bias: None,
        res: None,
        act: Act::None,
    };

    /// Whether it changes nothing (then no pass runs at all: the output's bits stay, -0.0
    /// included).
    pub fn is_none(&self) -> bool {
        self.bias.is_none() && self.res.is_none() && self.act == Act::None
    }

    /// This epilogue with the residual of image `b` of `len` values per image.
    fn image(self, b: usize, len: usize) -> Epi<'a> {
        Epi {
            res: self.res.map(|r| &r[b * len..(b + 1) * len]),
            ..self
        }
    }

    /// `row = act(row + bias[co] + res[at..])`: the values of channel `co` from element `at`
    /// of the output (and of the residual).
    #[inline(always)]
    fn row(&self, row: &mut [f32], co: usize, at: usize) {
        let b = self.bias.map(|b| b[co]).unwrap_or(0.0);
        match self.res {
            Some(r) => {
                let r = &r[at..at + row.len()];
                for (v, r) in row.iter_mut().zip(r) {
                    *v = *v + b + r;
                }
            }
            None => row.iter_mut().for_each(|v| *v += b),
        }
        self.act.apply_slice(row);
    }
}

// ---- the ops -------------------------------------------------------------------------------

/// What tells the family's three ops apart; their `Op` implementation is this one.
pub(crate) trait ConvOp: Clone + std::fmt::Debug + Send + Sync + 'static {
    const KIND: &'static str;
    /// Rank of the input, the weight and the output (4: 2-D, 5: 3-D).
    const RANK: usize;
    /// How the weight is stored ([`WeightLayout::Transposed`]: the ConvTranspose3d).
    const LAYOUT: WeightLayout;
    fn epi(&self) -> Epilogue;
    /// Whether the CPU backend may take Winograd F(4x4,3x3) for this layer
    /// ([`Conv2d::f4x4`]).
    fn f4x4(&self) -> bool {
        false
    }
    /// The geometry of input `x` and weight `w`, or what does not fit.
    fn geo(&self, x: &[usize], w: &[usize]) -> std::result::Result<Geo, String>;
}

fn transposed<T: ConvOp>() -> bool {
    T::LAYOUT == WeightLayout::Transposed
}

impl<T: ConvOp> Op for T {
    fn kind(&self) -> &'static str {
        T::KIND
    }

    fn infer(&self, inputs: &[&[usize]]) -> std::result::Result<Vec<Vec<usize>>, String> {
        let epi = self.epi();
        epi.check(inputs)?;
        let g = self.geo(inputs[0], inputs[1])?;
        let mut out = vec![g.n, g.cout];
        out.extend_from_slice(&g.o[5 - T::RANK..]);
        epi.check_bias_res(inputs, g.cout, &out)?;
        Ok(vec![out])
    }

    fn unfused_passes(&self, _inputs: &[&[usize]], outputs: &[&[usize]]) -> (usize, u64) {
        let out = outputs.first().map_or(0, |o| o.iter().product());
        let e = self.epi();
        unfused_epilogue(e.residual, e.act, out)
    }

    /// Counted like PyTorch's hooks (spec §6): every output (a transposed convolution: every
    /// input) voxel times every tap.
    fn macs(&self, inputs: &[&[usize]], _outputs: &[&[usize]]) -> u64 {
        let Ok(g) = self.geo(inputs[0], inputs[1]) else {
            return 0;
        };
        let vox = if transposed::<T>() {
            g.in_vox()
        } else {
            g.out_vox()
        };
        (g.n * g.cin * g.cout * g.taps() * vox) as u64
    }

    fn cpu(&self, inputs: &[&Tensor], outputs: &mut [Tensor]) {
        let g = self
            .geo(&inputs[0].shape, &inputs[1].shape)
            .expect("shapes checked at graph build");
        let y = &mut outputs[0].data;
        let (x, w) = (&inputs[0].data, &inputs[1].data);
        let epi = self.epi().operands(inputs);
        if transposed::<T>() {
            // (the scatter writes each output from several bands: the epilogue runs after it)
            convt3d::convt3d_cpu(&g, x, w, y);
            epilogue(y, g.cout, g.out_vox(), epi);
        } else {
            conv_cpu_epi(&g, x, w, epi, y);
        }
    }

    /// The direct convolutions overwrite every output (gemm without reading the destination);
    /// the transposed one scatters into it.
    fn cpu_writes_all(&self) -> bool {
        !transposed::<T>()
    }

    /// 2-D stride-1 3x3, 1x5 and 5x1 convolutions with constant weights: the weights
    /// transformed for the Winograd path the policy picks ([`winograd::choose`]).
    /// 3-D stride-1 3x3x3 ones: the weights of their 2-D view over (H, W) with the depth taps
    /// as input channels ([`winograd::Planes::depth`], [`winograd::choose3`]).
    fn cpu_prepare(&self, constants: &[Option<&Tensor>], shapes: &[&[usize]]) -> Option<Prepared> {
        if transposed::<T>() || shapes.len() < 2 {
            return None;
        }
        let w = constants.get(1).copied().flatten()?;
        let g = self.geo(shapes[0], shapes[1]).ok()?;
        if T::RANK == 5 {
            let kind = winograd::choose3(&g)?;
            let (g2, _) = winograd::Planes::depth(&g)?;
            let w2 = winograd::depth_weights(&w.data, g.cout, g.cin, g.k);
            return Some(std::sync::Arc::new(winograd::transform_weights(
                kind, &w2, g2.cout, g2.cin,
            )));
        }
        let kind = winograd::choose(&g, self.f4x4())?;
        Some(std::sync::Arc::new(winograd::transform_weights(
            kind, &w.data, g.cout, g.cin,
        )))
    }

    fn cpu_prepared(&self, inputs: &[&Tensor], prepared: &Prepared, outputs: &mut [Tensor]) {
        let g = self
            .geo(&inputs[0].shape, &inputs[1].shape)
            .expect("shapes checked at graph build");
        let Some(ww) = prepared.downcast_ref::<winograd::WinoWeights>() else {
            return self.cpu(inputs, outputs);
        };
        let e = self.epi().operands(inputs);
        if T::RANK == 5 {
            winograd::conv3(&g, &inputs[0].data, ww, e, &mut outputs[0].data);
        } else {
            winograd::conv(&g, &inputs[0].data, ww, e, &mut outputs[0].data);
        }
    }

    /// The Winograd path reads the transformed weights, not the raw ones (input 1).
    fn cpu_prepared_reads(&self, input: usize) -> bool {
        input != 1
    }

    fn cpu_prepared_bytes(&self, prepared: &Prepared) -> u64 {
        prepared
            .downcast_ref::<winograd::WinoWeights>()
            .map_or(0, |ww| ww.u.len() as u64 * 4)
    }

    /// f16 programs: every input and the output in f16; the kernels accumulate in f32
    /// (measured drift: benches/README.md "f16 on lavapipe").
    fn gpu_dtypes(&self, have: &[DType], n_out: usize) -> Option<(Vec<DType>, Vec<DType>)> {
        crate::graph::all_f16(have.len(), n_out)
    }

    /// The weight packed for the GPU kernels ([`pack_weights`]).
    fn gpu_constant_layout(
        &self,
        input: usize,
        t: &Tensor,
        _gpu: &Gpu,
    ) -> Option<(String, Vec<f32>)> {
        (input == 1 && t.shape.len() == T::RANK)
            .then(|| pack_weights(t, T::LAYOUT))
            .flatten()
    }

    fn gpu(&self, enc: &mut Encoder<'_>, io: &GpuIo) -> Result<()> {
        let g = self
            .geo(&io.inputs[0].shape, &io.inputs[1].shape)
            .map_err(crate::Error)?;
        let epi = self.epi();
        let bufs = ConvBufs::of(io, &epi, T::KIND)?;
        dispatch(enc, &g, epi.act, transposed::<T>(), &bufs)
    }
}

// ---- geometry ------------------------------------------------------------------------------

/// Geometry of one convolution over up to three spatial axes `[D, H, W]` (a 2-D convolution
/// has D = 1), shared by the CPU and GPU paths of the family and the attention's projection.
/// For a transposed convolution `i` is its input and `o = 2 i` its output.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geo {
    pub n: usize,
    pub cin: usize,
    pub cout: usize,
    pub i: [usize; 3],
    pub k: [usize; 3],
    pub s: [usize; 3],
    pub p: [usize; 3],
    pub o: [usize; 3],
}

impl Geo {
    /// Cross-correlation with zero padding `p` and stride `s` per axis.
    pub fn new(
        n: usize,
        cin: usize,
        i: [usize; 3],
        cout: usize,
        k: [usize; 3],
        s: [usize; 3],
        p: [usize; 3],
    ) -> std::result::Result<Geo, String> {
        if s.contains(&0) {
            return Err("stride must be at least 1".into());
        }
        // A 2-D convolution is shown without its unit D axis.
        let flat = k[0] == 1 && i[0] == 1 && p[0] == 0;
        let show = |v: &[usize; 3], sep: &str| {
            let v: Vec<String> = v[flat as usize..].iter().map(|d| d.to_string()).collect();
            v.join(sep)
        };
        if k.contains(&0) || cout == 0 {
            return Err(format!(
                "empty weight: {cout} output channels, kernel {}",
                show(&k, "x")
            ));
        }
        if (0..3).any(|a| i[a] + 2 * p[a] < k[a]) {
            return Err(format!(
                "a {} kernel does not fit a {} input with padding {}",
                show(&k, "x"),
                show(&i, "x"),
                show(&p, ",")
            ));
        }
        let o = [0, 1, 2].map(|a| (i[a] + 2 * p[a] - k[a]) / s[a] + 1);
        Ok(Geo {
            n,
            cin,
            cout,
            i,
            k,
            s,
            p,
            o,
        })
    }
    pub fn taps(&self) -> usize {
        self.k.iter().product()
    }
    pub fn in_vox(&self) -> usize {
        self.i.iter().product()
    }
    pub fn out_vox(&self) -> usize {
        self.o.iter().product()
    }
    /// Whether the column matrix is the input itself (1x1x1, stride 1, no padding).
    fn direct(&self) -> bool {
        self.taps() == 1 && self.s == [1; 3] && self.p == [0; 3]
    }
}

/// The geometry of `x` convolved with `w` (`[Cout, Cin, k..]`), both of rank `rank` (4: a
/// 2-D convolution, seen as 3-D with D = 1; 5: 3-D), with strides `s` and padding `p` per
/// (D, H, W) axis.
pub(crate) fn conv_geo(
    x: &[usize],
    w: &[usize],
    rank: usize,
    s: [usize; 3],
    p: [usize; 3],
) -> std::result::Result<Geo, String> {
    super::want_rank("input", x, rank)?;
    super::want_rank("weight", w, rank)?;
    if w[1] != x[1] {
        return Err(format!(
            "weight expects {} input channels, input has {}",
            w[1], x[1]
        ));
    }
    let lift = |v: &[usize]| {
        let mut d = [1; 3];
        d[5 - rank..].copy_from_slice(&v[2..]);
        d
    };
    Geo::new(x[0], x[1], lift(x), w[0], lift(w), s, p)
}

// ---- CPU -----------------------------------------------------------------------------------

/// Target f32 values of one im2col band (1 MiB: the band and its gemm stay in a core's L2).
pub(crate) const BAND_VALUES: usize = 1 << 18;

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// The CPU core of the family, for one image: `y[co, r * row_len + j] = sum_k w[co, k] *
/// col[k, r * row_len + j]` over `rows` output rows of `row_len` columns (`y` is `[cout,
/// rows * row_len]`, `w` is `[cout, k]`). The rows are cut into bands of about `target`
/// column-matrix values (at least one row); bands run in parallel, each filling its column
/// matrix with `fill(r0, r1, col)` (`[k, (r1 - r0) * row_len]`) and multiplying it with a
/// single-threaded gemm straight into its columns of `y`, so the column matrix never leaves the
/// core's cache (with one big im2col the narrow layers are memory bound). `direct`: the column
/// matrix is this `[k, rows * row_len]` slice itself (1x1x1 stride-1 convolutions). `epi`
/// (its residual `[cout, rows * row_len]`) is applied to each band's columns right after its
/// gemm.
#[allow(clippy::too_many_arguments)]
pub(crate) fn band_gemm(
    y: &mut [f32],
    w: &[f32],
    cout: usize,
    k: usize,
    rows: usize,
    row_len: usize,
    target: usize,
    direct: Option<&[f32]>,
    epi: Epi<'_>,
    fill: impl Fn(usize, usize, &mut [f32]) + Sync,
) {
    let p = rows * row_len;
    if cout == 0 || p == 0 {
        return;
    }
    if k == 0 {
        y[..cout * p].fill(0.0); // an empty sum (the output may hold stale values)
        return epilogue(&mut y[..cout * p], cout, p, epi);
    }
    assert!(y.len() >= cout * p && w.len() >= cout * k);
    assert!(direct.is_none_or(|x| x.len() >= k * p));
    assert!(
        epi.bias.is_none_or(|b| b.len() >= cout) && epi.res.is_none_or(|r| r.len() >= cout * p)
    );
    let isa = Isa::detected();
    let band = (target / (k * row_len)).clamp(1, rows);
    let yp = SendPtr(y.as_mut_ptr());
    (0..rows.div_ceil(band))
        .into_par_iter()
        .for_each_init(Vec::new, |col: &mut Vec<f32>, bi| {
            let (r0, r1) = (bi * band, ((bi + 1) * band).min(rows));
            let cols = (r1 - r0) * row_len;
            let (b, b_rs) = match direct {
                Some(x) => (&x[r0 * row_len..], p),
                None => {
                    col.resize(k * cols, 0.0);
                    fill(r0, r1, col);
                    (&col[..], cols)
                }
            };
            let yp = yp;
            // SAFETY: bands write the disjoint column ranges [r0 * row_len, r1 * row_len) of
            // every row of `y`; the asserts above bound every element read and written.
            unsafe {
                gemm_raw(
                    yp.0.add(r0 * row_len),
                    p,
                    cout,
                    cols,
                    k,
                    w,
                    b,
                    b_rs,
                    gemm::Parallelism::None,
                )
            };
            if !epi.is_none() {
                simd::with(
                    isa,
                    #[inline(always)]
                    || {
                        for co in 0..cout {
                            let at = co * p + r0 * row_len;
                            // SAFETY: this band's columns of row co, written by its gemm
                            // above and by no other band.
                            let row = unsafe { std::slice::from_raw_parts_mut(yp.0.add(at), cols) };
                            epi.row(row, co, at);
                        }
                    },
                )
            }
        });
}

/// `dst[m, j] = sum_k a[m, k] * b[k, j]` for `m` rows of `n` columns; `dst` with row stride
/// `dst_rs`, `b` with row stride `b_rs`, `a` row-major `[m, k]`.
///
/// # Safety
/// `dst` must be valid for writes at `r * dst_rs + j` for every `r < m`, `j < n`, and
/// unaliased by `a`, `b`; `a` must hold `m * k` values and `b` `(k - 1) * b_rs + n`.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(
    dst: *mut f32,
    dst_rs: usize,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    b_rs: usize,
    par: gemm::Parallelism,
) {
    gemm_raw_acc(dst, dst_rs, m, n, k, a, b, b_rs, false, par)
}

/// [`gemm_raw`], adding to `dst` (`dst += a b`) when `acc`, overwriting it otherwise.
///
/// # Safety
/// As [`gemm_raw`]; with `acc`, `dst` must also be initialised (read).
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw_acc(
    dst: *mut f32,
    dst_rs: usize,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    b_rs: usize,
    acc: bool,
    par: gemm::Parallelism,
) {
    assert!(a.len() >= m * k && b.len() >= (k.max(1) - 1) * b_rs + n);
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_rs as isize,
        acc,
        a.as_ptr(),
        1,
        k as isize,
        b.as_ptr(),
        1,
        b_rs as isize,
        if acc { 1.0 } else { 0.0 },
        1.0,
        false,
        false,
        false,
        par,
    );
}

/// `dst[m, col0 + j] = sum_k a[m, k] * b[k, j]` for `j < n`, on every core; `dst` has row
/// stride `dst_rs`, `b` row stride `b_rs`, `a` is `[m, k]` row-major.
#[allow(clippy::too_many_arguments)]
pub fn gemm_into(
    dst: &mut [f32],
    dst_rs: usize,
    col0: usize,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    b_rs: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= (m - 1) * dst_rs + col0 + n);
    if k == 0 {
        for r in 0..m {
            dst[r * dst_rs + col0..][..n].fill(0.0);
        }
        return;
    }
    // SAFETY: the assert above bounds every element written; gemm_raw checks a and b.
    unsafe {
        gemm_raw(
            dst.as_mut_ptr().add(col0),
            dst_rs,
            m,
            n,
            k,
            a,
            b,
            b_rs,
            gemm::Parallelism::Rayon(0),
        )
    }
}

/// `conv(x, w)` without the epilogue, every image (`w` is `[Cout, Cin, kd, kh, kw]`).
#[cfg(test)]
pub(crate) fn conv_cpu(g: &Geo, x: &[f32], w: &[f32], y: &mut [f32]) {
    conv_cpu_epi(g, x, w, Epi::NONE, y)
}

/// `act(conv(x, w) + bias + residual)`, every image: the epilogue applied to each band while
/// it is in cache, bit for bit [`conv_cpu`] followed by [`epilogue`].
pub(crate) fn conv_cpu_epi(g: &Geo, x: &[f32], w: &[f32], epi: Epi<'_>, y: &mut [f32]) {
    conv_cpu_banded(g, x, w, epi, y, BAND_VALUES)
}

/// Whether [`conv_cpu`] takes the shifted-tap path ([`conv_shifted_taps`]): stride-1 3-D
/// convolutions with more than one tap along D (the aggregation's 3x3x3 layers) and
/// `Cin * Cout >= 256`. Measured on the network's layers (benches/README.md, "3-D
/// aggregation"): 10-25 % faster from 16->16 up to 128->128, slower for 8->16 and even for
/// 16->8, where a GEMM of K = Cin per tap is too shallow. The 2-D convolutions and the
/// strided and 1x1x1 ones keep the banded im2col.
fn shifted_taps(g: &Geo) -> bool {
    g.k[0] > 1 && g.s == [1; 3] && g.cin * g.cout >= SHIFTED_MIN_CIN_COUT
}

/// Smallest `Cin * Cout` of the shifted-tap path.
const SHIFTED_MIN_CIN_COUT: usize = 256;

/// [`conv_cpu`] with bands of about `target` column-matrix (or slab) values.
fn conv_cpu_banded(g: &Geo, x: &[f32], w: &[f32], epi: Epi<'_>, y: &mut [f32], target: usize) {
    if shifted_taps(g) {
        return conv_shifted_taps(g, x, w, epi, y, target);
    }
    let (k, vin, vout) = (g.cin * g.taps(), g.cin * g.in_vox(), g.out_vox());
    for b in 0..g.n {
        let xb = &x[b * vin..(b + 1) * vin];
        let yb = &mut y[b * g.cout * vout..(b + 1) * g.cout * vout];
        let direct = g.direct().then_some(xb);
        band_gemm(
            yb,
            w,
            g.cout,
            k,
            g.o[0] * g.o[1],
            g.o[2],
            target,
            direct,
            epi.image(b, g.cout * vout),
            |r0, r1, col| im2col(g, xb, r0, r1, col),
        );
    }
}

/// Stride-1 convolution as a shifted-tap implicit GEMM, without a column matrix: the output
/// is cut into bands of rows `y0..y1` of one output plane `z`; each band copies the input
/// rows it reads into a zero-padded slab `[Cin, kd, rows + kh - 1, Wp]` (`Wp = W + 2 pw`:
/// about 3x the band's input instead of im2col's `taps` x), then, for every tap `(a, b, c)`,
/// multiplies `w[:, :, a, b, c]` (`[Cout, Cin]`) with the slab shifted by the tap — a
/// strided view, no copy — adding into the band's `[Cout, rows * Wp]` accumulator, whose
/// first `Wo` columns of each row are the output. Padding contributes exact zeros (the slab's
/// zero border; taps whose input plane lies wholly in the padding are skipped), so only the
/// summation order differs from im2col: taps outer, input channels inner (as the GPU
/// kernels sum). Slab and accumulator together take about `target` values (L2).
///
/// (Measured against a channels-last slab that makes the `kw` taps along W one GEMM of
/// `K = kw * Cin`: that was slower at every layer of the network, the transposing copy
/// costing more than the fewer, deeper GEMMs save.)
fn conv_shifted_taps(g: &Geo, x: &[f32], w: &[f32], epi: Epi<'_>, y: &mut [f32], target: usize) {
    let (cin, cout, taps) = (g.cin, g.cout, g.taps());
    let [d, h, wi] = g.i;
    let [kd, kh, kw] = g.k;
    let [od, oh, ow] = g.o;
    let [pd, ph, pw] = g.p;
    let wp = wi + 2 * pw;
    let (vin, vout) = (g.in_vox(), g.out_vox());
    assert!(x.len() >= g.n * cin * vin && y.len() >= g.n * cout * vout);
    if cout == 0 || vout == 0 || cin == 0 {
        y[..g.n * cout * vout].fill(0.0);
        let y = &mut y[..g.n * cout * vout];
        return epilogue(y, cout, vout, epi);
    }
    assert!(epi.bias.is_none_or(|b| b.len() >= cout));
    assert!(epi.res.is_none_or(|r| r.len() >= g.n * cout * vout));
    let isa = Isa::detected();
    // The weight as one [Cout, Cin] matrix per tap.
    let mut wt = vec![0f32; taps * cout * cin];
    for co in 0..cout {
        for ci in 0..cin {
            for t in 0..taps {
                wt[(t * cout + co) * cin + ci] = w[(co * cin + ci) * taps + t];
            }
        }
    }
    let per_row = (cin * kd + cout) * wp;
    let fixed = cin * kd * (kh - 1) * wp;
    let rows = (target.saturating_sub(fixed) / per_row).clamp(1, oh);
    let bands = oh.div_ceil(rows);
    for b in 0..g.n {
        let xb = &x[b * cin * vin..(b + 1) * cin * vin];
        let yp = SendPtr(y[b * cout * vout..(b + 1) * cout * vout].as_mut_ptr());
        let epi = epi.image(b, cout * vout);
        (0..od * bands).into_par_iter().for_each_init(
            || (Vec::new(), Vec::new()),
            |(slab, acc): &mut (Vec<f32>, Vec<f32>), bi| {
                let (z, y0) = (bi / bands, (bi % bands) * rows);
                let nr = rows.min(oh - y0);
                let sr = nr + kh - 1;
                let cs = kd * sr * wp;
                slab.resize(cin * cs, 0.0);
                // Input plane of depth tap a, if it is not padding.
                let plane = |a: usize| (z + a).checked_sub(pd).filter(|&iz| iz < d);
                for a in 0..kd {
                    let iz = plane(a);
                    for ci in 0..cin {
                        let block = &mut slab[ci * cs + a * sr * wp..][..sr * wp];
                        let Some(iz) = iz else {
                            block.fill(0.0);
                            continue;
                        };
                        let vol = &xb[ci * vin + iz * h * wi..][..h * wi];
                        for (r, line) in block.chunks_exact_mut(wp).enumerate() {
                            let Some(iy) = (y0 + r).checked_sub(ph).filter(|&iy| iy < h) else {
                                line.fill(0.0);
                                continue;
                            };
                            line[..pw].fill(0.0);
                            line[pw + wi..].fill(0.0);
                            line[pw..pw + wi].copy_from_slice(&vol[iy * wi..][..wi]);
                        }
                    }
                }
                let n = (nr - 1) * wp + ow;
                acc.resize(cout * n, 0.0);
                let mut first = true;
                for t in 0..taps {
                    let (a, bb, c) = (t / (kh * kw), (t / kw) % kh, t % kw);
                    if plane(a).is_none() {
                        continue; // the whole input plane of this tap is padding
                    }
                    let off = (a * sr + bb) * wp + c;
                    // SAFETY: acc holds cout * n values (row stride n); the slab view starts
                    // at off and its last read, (cin - 1) * cs + off + n - 1, lies inside the
                    // slab because off + n <= kd * sr * wp = cs (checked by gemm_raw_acc).
                    unsafe {
                        gemm_raw_acc(
                            acc.as_mut_ptr(),
                            n,
                            cout,
                            n,
                            cin,
                            &wt[t * cout * cin..(t + 1) * cout * cin],
                            &slab[off..],
                            cs,
                            !first,
                            gemm::Parallelism::None,
                        )
                    };
                    first = false;
                }
                if first {
                    acc.fill(0.0);
                }
                let yp = yp;
                simd::with(
                    isa,
                    #[inline(always)]
                    || {
                        for co in 0..cout {
                            for r in 0..nr {
                                let at = co * vout + (z * oh + y0 + r) * ow;
                                let src = &mut acc[co * n + r * wp..][..ow];
                                if !epi.is_none() {
                                    epi.row(src, co, at);
                                }
                                // SAFETY: bands write the disjoint rows (z, y0 + r) of every
                                // output channel of this image; each row is ow values inside y.
                                unsafe {
                                    std::ptr::copy_nonoverlapping(src.as_ptr(), yp.0.add(at), ow)
                                };
                            }
                        }
                    },
                )
            },
        );
    }
}

/// Column matrix `[Cin * taps, (r1 - r0) * Wo]` for the output rows `r0..r1` of the flattened
/// (od, oh) index; row kk = (ci, a, b, c) matches the weight layout `[Cout, Cin, kd, kh, kw]`.
fn im2col(g: &Geo, xb: &[f32], r0: usize, r1: usize, col: &mut [f32]) {
    let [d, h, w] = g.i;
    let [_, kh, kw] = g.k;
    let [_, oh, ow] = g.o;
    let [sd, sh, sw] = g.s;
    let [pd, ph, pw] = g.p.map(|v| v as isize);
    let cols = (r1 - r0) * ow;
    let (taps, vin) = (g.taps(), g.in_vox());
    for (kk, row) in col.chunks_exact_mut(cols).enumerate() {
        let (ci, t) = (kk / taps, kk % taps);
        let (a, bb, c) = (t / (kh * kw), (t / kw) % kh, t % kw);
        let vol = &xb[ci * vin..(ci + 1) * vin];
        // ix = ox * sw + c - pw lies in [0, W) for ox in [lo, hi); zeros outside.
        let shift = c as isize - pw;
        let lo = ((-shift).max(0) as usize).div_ceil(sw).min(ow);
        let hi = if (w as isize) - shift <= 0 {
            0
        } else {
            ((w as isize - shift) as usize).div_ceil(sw).min(ow)
        }
        .max(lo);
        for r in r0..r1 {
            let (oz, oy) = (r / oh, r % oh);
            let iz = (oz * sd) as isize + a as isize - pd;
            let iy = (oy * sh) as isize + bb as isize - ph;
            let out = &mut row[(r - r0) * ow..(r - r0 + 1) * ow];
            if iz < 0 || iz >= d as isize || iy < 0 || iy >= h as isize {
                out.fill(0.0);
                continue;
            }
            let line = (iz as usize * h + iy as usize) * w;
            let src = &vol[line..line + w];
            out[..lo].fill(0.0);
            out[hi..].fill(0.0);
            let start = ((lo * sw) as isize + shift) as usize;
            if sw == 1 {
                out[lo..hi].copy_from_slice(&src[start..start + (hi - lo)]);
            } else {
                for (j, o) in out[lo..hi].iter_mut().enumerate() {
                    *o = src[start + j * sw];
                }
            }
        }
    }
}

// ---- GPU -----------------------------------------------------------------------------------

/// (output channels, output positions) per invocation of the subgroup kernel: 32
/// accumulators.
fn sg_tile(cout: usize) -> (usize, usize) {
    match cout {
        0..=8 => (8, 4),
        9..=16 => (16, 2),
        _ => (32, 1),
    }
}

/// Cout of the packed weights: a multiple of the subgroup kernel's channel block (zeros
/// after Cout), so that every lane loads whole vec4s. One layout for both families.
pub(crate) fn packed_cout(cout: usize) -> usize {
    let bm = sg_tile(cout).0;
    cout.div_ceil(bm) * bm
}

/// How a weight tensor is laid out as the op stores it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum WeightLayout {
    /// `[Cout, Cin, taps...]` (Conv2d, Conv3d, Linear).
    Conv,
    /// `[Cin, Cout, 3, 3, 3]` (ConvTranspose3d).
    Transposed,
}

/// The weights as every GPU kernel of the family reads them, computed once when the program
/// is compiled (`Op::gpu_constant_layout`): `Wp[(tap * Cin + ci) * Coutp + co]`, Cout padded
/// with zeros to [`packed_cout`]. Returns the layout key and the values; `None` when `t` is
/// not a weight of that layout (the op then refuses to run on the GPU).
pub(crate) fn pack_weights(t: &Tensor, layout: WeightLayout) -> Option<(String, Vec<f32>)> {
    if t.shape.len() < 2 {
        return None;
    }
    let taps: usize = t.shape[2..].iter().product();
    let (cout, cin) = match layout {
        WeightLayout::Conv => (t.shape[0], t.shape[1]),
        WeightLayout::Transposed => (t.shape[1], t.shape[0]),
    };
    let coutp = packed_cout(cout);
    let mut p = vec![0f32; taps * cin * coutp];
    for co in 0..cout {
        for ci in 0..cin {
            let src = match layout {
                WeightLayout::Conv => (co * cin + ci) * taps,
                WeightLayout::Transposed => (ci * cout + co) * taps,
            };
            for tap in 0..taps {
                p[(tap * cin + ci) * coutp + co] = t.data[src + tap];
            }
        }
    }
    Some((format!("conv/{coutp}"), p))
}

/// The buffers of one convolution dispatch.
pub(crate) struct ConvBufs {
    pub x: BufRef,
    /// The weights packed by [`pack_weights`].
    pub w: BufRef,
    pub bias: Option<BufRef>,
    pub res: Option<BufRef>,
    pub y: BufRef,
    /// Storage types of (x, w, bias, res, y): conv_io.wgsl's XT, WT, BT, RT, YT.
    pub types: [DType; 5],
}

impl ConvBufs {
    /// The buffers of an op whose inputs are (x, weight, bias?, residual?) and output y.
    fn of(io: &GpuIo, epi: &Epilogue, kind: &str) -> Result<ConvBufs> {
        if !io.inputs[1].relaid {
            bail!(
                "{kind}: the weight must be a graph constant on the GPU backend (it is packed when the program is compiled)"
            );
        }
        Ok(ConvBufs {
            x: io.inputs[0].buf,
            w: io.inputs[1].buf,
            bias: epi.bias.then(|| io.inputs[2].buf),
            res: epi.residual.then(|| io.inputs[2 + epi.bias as usize].buf),
            y: io.outputs[0].buf,
            types: [
                io.inputs[0].dtype,
                io.inputs[1].dtype,
                if epi.bias {
                    io.inputs[2].dtype
                } else {
                    DType::F32
                },
                if epi.residual {
                    io.inputs[2 + epi.bias as usize].dtype
                } else {
                    DType::F32
                },
                io.outputs[0].dtype,
            ],
        })
    }
}

/// Record the convolution `g` (transposed: the k3 s2 p1 op1 ConvTranspose3d on input `g.i`)
/// with the epilogue `act(acc + bias + res)`. The kernels take the parameters of
/// `shaders/conv_io.wgsl`'s `Params`, in its order.
pub(crate) fn dispatch(
    enc: &mut Encoder<'_>,
    g: &Geo,
    act: Act,
    transposed: bool,
    b: &ConvBufs,
) -> Result<()> {
    let shape = ConvShape::of(g, transposed);
    let tile = config::choose(enc, &shape);
    // Positions of one (image, parity) plane: output voxels, or input positions per parity.
    let n_pix = if transposed { g.in_vox() } else { g.out_vox() };
    let (bm, bn) = tile.block();
    let tiles_n = n_pix.div_ceil(bn);
    let tiles = g.cout.div_ceil(bm) * tiles_n;
    let p = Params::new()
        .u(g.cin)
        .u(g.i[0])
        .u(g.i[1])
        .u(g.i[2])
        .u(g.cout)
        .u(g.o[0])
        .u(g.o[1])
        .u(g.o[2])
        .u(g.k[0])
        .u(g.k[1])
        .u(g.k[2])
        .u(g.taps())
        .u(g.s[0])
        .u(g.s[1])
        .u(g.s[2])
        .u(packed_cout(g.cout))
        .u(g.p[0])
        .u(g.p[1])
        .u(g.p[2])
        .u(n_pix)
        .u(tiles_n)
        .u(tiles)
        .u(act.code() as usize)
        .f(act.alpha())
        .u(b.bias.is_some() as usize)
        .u(b.res.is_some() as usize);
    let dummy = enc.dummy();
    let mut wg = grid(tiles as u64)?;
    wg[2] = (g.n * if transposed { 8 } else { 1 }) as u32;
    let [xt, wt, bt, rt, yt] = b.types;
    enc.dispatch(
        &tile
            .kernel(transposed)
            .dtype("XT", xt)
            .dtype("WT", wt)
            .dtype("BT", bt)
            .dtype("RT", rt)
            .dtype("YT", yt),
        p.words(),
        &[
            b.x,
            b.w,
            b.bias.unwrap_or(dummy),
            b.res.unwrap_or(dummy),
            b.y,
        ],
        wg,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPU epilogue `act(y + bias + residual)` against f64 at an odd plane (101 values: the
    /// vector loops and their tails), every activation, on every code path: within one f32
    /// rounding of each step, and the same bits on every path.
    #[test]
    fn epilogue_matches_f64_on_every_path() {
        let mut rng = crate::ops::Rng::new(12);
        let (n, c, plane) = (2, 3, 101);
        let y0 = rng.tensor(&[n * c * plane], 2.0).data;
        let bias = rng.tensor(&[c], 1.0).data;
        let res = rng.tensor(&[n * c * plane], 1.0).data;
        for act in [
            Act::None,
            Act::Relu,
            Act::LeakyRelu(0.1),
            Act::Mish,
            Act::Tanh,
            Act::Sigmoid,
        ] {
            for (b, r) in [
                (None, None),
                (Some(&bias[..]), None),
                (Some(&bias[..]), Some(&res[..])),
            ] {
                let mut first: Option<Vec<f32>> = None;
                for isa in Isa::available() {
                    let mut y = y0.clone();
                    epilogue_isa(
                        &mut y,
                        c,
                        plane,
                        Epi {
                            bias: b,
                            res: r,
                            act,
                        },
                        isa,
                    );
                    for (i, v) in y.iter().enumerate() {
                        let mut t = y0[i] as f64 + b.map_or(0.0, |b| b[(i / plane) % c] as f64);
                        t += r.map_or(0.0, |r| r[i] as f64);
                        let want = act.apply(t as f32) as f64;
                        assert!(
                            (*v as f64 - want).abs() <= 1e-6 * (1.0 + want.abs()),
                            "{act:?} {isa:?} [{i}]: {v} vs {want}"
                        );
                    }
                    match &first {
                        None => first = Some(y),
                        Some(f) => assert!(
                            f.iter().zip(&y).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{act:?} {isa:?}: other bits"
                        ),
                    }
                }
            }
        }
    }

    /// The epilogue fused into the direct path's bands (`conv_cpu_epi`) gives the bits of the
    /// convolution followed by the separate pass, on the im2col bands (strided 2-D 3x3, a 1x1
    /// whose column matrix is the input, a strided 3-D one) and the shifted-tap path (3-D
    /// stride 1), two images, odd sizes, bands of one row to one band, with every mix of bias,
    /// residual and activation.
    #[test]
    fn fused_direct_epilogue_is_the_separate_pass() {
        let mut rng = crate::ops::Rng::new(31);
        // (x shape, w shape, rank, stride, padding)
        let cases: &[(&[usize], &[usize], usize, usize, usize)] = &[
            (&[2, 5, 13, 11], &[7, 5, 3, 3], 4, 2, 1),
            (&[2, 6, 9, 7], &[5, 6, 1, 1], 4, 1, 0),
            (&[2, 3, 5, 9, 7], &[4, 3, 3, 3, 3], 5, 2, 1),
            (&[2, 16, 4, 7, 9], &[17, 16, 3, 3, 3], 5, 1, 1),
        ];
        for &(xs, ws, rank, st, pd) in cases {
            let x = rng.tensor(xs, 1.0);
            let w = rng.tensor(ws, 0.5);
            let g = conv_geo(xs, ws, rank, [st; 3], [pd; 3]).unwrap();
            let out = g.n * g.cout * g.out_vox();
            let bias = rng.tensor(&[g.cout], 1.0).data;
            let res = rng.tensor(&[out], 1.0).data;
            assert_eq!(shifted_taps(&g), rank == 5 && st == 1, "{xs:?}: the path");
            for act in [Act::None, Act::LeakyRelu(0.1), Act::Sigmoid] {
                for (b, r) in [
                    (None, None),
                    (Some(&bias[..]), None),
                    (None, Some(&res[..])),
                    (Some(&bias[..]), Some(&res[..])),
                ] {
                    let epi = Epi {
                        bias: b,
                        res: r,
                        act,
                    };
                    for target in [1, 500, 1 << 30] {
                        let mut want = vec![0f32; out];
                        conv_cpu_banded(&g, &x.data, &w.data, Epi::NONE, &mut want, target);
                        epilogue(&mut want, g.cout, g.out_vox(), epi);
                        let mut got = vec![f32::NAN; out];
                        conv_cpu_banded(&g, &x.data, &w.data, epi, &mut got, target);
                        assert!(
                            got.iter()
                                .zip(&want)
                                .all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{xs:?} {act:?} bias {} res {} target {target}: other bits",
                            b.is_some(),
                            r.is_some()
                        );
                    }
                }
            }
        }
    }

    /// The packed layout: every weight lands at `(tap * Cin + ci) * Coutp + co`, the padding
    /// channels are zero, and the transposed layout reads `[Cin, Cout, taps]`.
    #[test]
    fn packing_puts_every_weight_in_place() {
        let mut rng = crate::ops::Rng::new(4);
        let (cout, cin, taps) = (10, 3, 4);
        let w = rng.tensor(&[cout, cin, 2, 2], 1.0);
        let (key, p) = pack_weights(&w, WeightLayout::Conv).unwrap();
        let coutp = packed_cout(cout);
        assert_eq!((coutp, key.as_str()), (16, "conv/16"));
        assert_eq!(p.len(), taps * cin * coutp);
        for tap in 0..taps {
            for ci in 0..cin {
                for co in 0..coutp {
                    let want = if co < cout {
                        w.data[(co * cin + ci) * taps + tap]
                    } else {
                        0.0
                    };
                    assert_eq!(p[(tap * cin + ci) * coutp + co], want);
                }
            }
        }
        let wt = rng.tensor(&[cin, cout, 3, 3, 3], 1.0);
        let (_, pt) = pack_weights(&wt, WeightLayout::Transposed).unwrap();
        assert_eq!(
            pt[(5 * cin + 2) * coutp + 7],
            wt.data[(2 * cout + 7) * 27 + 5]
        );
    }
}
