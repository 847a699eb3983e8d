//! The update block `BasicUpdateBlock(hidden 128, cor_planes P)` (spec T6, §3.7): motion
//! encoder, SepConvGRU ((1,5) then (5,1) gates), flow head and mask head.
//!
//! The weights are made graph constants once per stage ([`Layer`]s) and shared by its 6
//! iterations. Fusions (same arithmetic as the official code, fewer passes over memory):
//! - convz and convr of each GRU pass are one convolution with their weights stacked (z first)
//!   and a sigmoid epilogue; `GruRh` builds `cat[r*h, x]`, `GruUpdate` computes
//!   `(1-z)*h + z*q` and, after the first pass, writes `cat[h', x]` for the second one;
//! - the mask head's `0.25 *` is folded into `mask.2` (a power of two: exact);
//! - biases and activations are conv epilogues.

use super::blocks::{Conv, Layer, Net, Path};
use crate::error::Result;
use crate::graph::TensorId;
use crate::ops::{Act, BinOp, Binary, GruRh, GruUpdate};
use crate::Tensor;

/// Concatenate tensors along dim 0 (stacking two convolutions' output channels).
fn stack(a: &Tensor, b: &Tensor) -> Tensor {
    let mut shape = a.shape.clone();
    shape[0] += b.shape[0];
    let mut data = a.data.clone();
    data.extend_from_slice(&b.data);
    Tensor { shape, data }
}

pub struct UpdateBlock {
    convc1: Layer,
    convc2: Layer,
    convf1: Layer,
    convf2: Layer,
    conv: Layer,
    zr: [Layer; 2],
    q: [Layer; 2],
    fh1: Layer,
    fh2: Layer,
    mask0: Layer,
    mask2: Layer,
}

/// What one iteration produces.
pub struct Step {
    pub motion: TensorId,
    pub net: TensorId,
    pub delta: TensorId,
    pub disp: TensorId,
    pub mask: Option<TensorId>,
}

/// The convolution `p` with its bias and activation `act`, as a reusable layer. Every
/// convolution of an update block allows Winograd F(4x4,3x3) on the CPU backend, taken by its
/// 3x3 layers of 32+ channels (motion encoder, flow head, mask): their drift measured within
/// the golden bounds with margin (`src/ops/conv/winograd.rs`, [`crate::ops::Conv2d::f4x4`]).
fn layer(n: &mut Net, p: &Path, act: Act) -> Result<Layer> {
    let w = n.weight(p, "weight")?;
    let b = n.weight(p, "bias")?;
    Ok(
        n.layer(p.as_str(), w, Some(b), &Conv::new().act(act), false)?
            .allow_f4x4(),
    )
}

impl UpdateBlock {
    /// Prepare the weights of the block at `p` (e.g. `stereo_matching_net.update_block_stair1`).
    pub fn new(n: &mut Net, p: &Path) -> Result<UpdateBlock> {
        let e = p.pp("encoder");
        let convc1 = layer(n, &e.pp("convc1"), Act::Relu)?;
        let convc2 = layer(n, &e.pp("convc2"), Act::Relu)?;
        let convf1 = layer(n, &e.pp("convf1"), Act::Relu)?;
        let convf2 = layer(n, &e.pp("convf2"), Act::Relu)?;
        let conv = layer(n, &e.pp("conv"), Act::Relu)?;
        let g = p.pp("gru");
        let mut zr = Vec::new();
        let mut q = Vec::new();
        for k in 1..=2 {
            let (z, r) = (g.pp(format!("convz{k}")), g.pp(format!("convr{k}")));
            let w = stack(&*n.weight(&z, "weight")?, &*n.weight(&r, "weight")?);
            let b = stack(&*n.weight(&z, "bias")?, &*n.weight(&r, "bias")?);
            let sigmoid = Conv::new().act(Act::Sigmoid);
            let name = g.key(&format!("convzr{k}"));
            let zrk = n.layer(&name, w, Some(b.into()), &sigmoid, false)?;
            zr.push(zrk.allow_f4x4());
            q.push(layer(n, &g.pp(format!("convq{k}")), Act::Tanh)?);
        }
        let fh1 = layer(n, &p.pp("flow_head.conv1"), Act::Relu)?;
        let fh2 = layer(n, &p.pp("flow_head.conv2"), Act::None)?;
        let mask0 = layer(n, &p.pp("mask.0"), Act::Relu)?;
        let m2 = p.pp("mask.2");
        let scale = |t: &Tensor| Tensor {
            shape: t.shape.clone(),
            data: t.data.iter().map(|v| 0.25 * v).collect(),
        };
        let (w, b) = (
            scale(&*n.weight(&m2, "weight")?),
            scale(&*n.weight(&m2, "bias")?),
        );
        let mask2 = n
            .layer(
                &p.key("mask.2x0.25"),
                w,
                Some(b.into()),
                &Conv::new(),
                false,
            )?
            .allow_f4x4();
        let [zr0, zr1]: [Layer; 2] = zr.try_into().ok().expect("two GRU passes");
        let [q0, q1]: [Layer; 2] = q.try_into().ok().expect("two GRU passes");
        Ok(UpdateBlock {
            convc1,
            convc2,
            convf1,
            convf2,
            conv,
            zr: [zr0, zr1],
            q: [q0, q1],
            fh1,
            fh2,
            mask0,
            mask2,
        })
    }

    /// The SepConvGRU: `hx = cat[h, x]` (x = `cat[inp, motion]`) in, the new hidden state out.
    /// `it` suffixes node names (e.g. `.s8.3`).
    pub fn gru(&self, n: &mut Net, it: &str, hx: TensorId) -> Result<TensorId> {
        let mut hx = hx;
        for pass in 0..2 {
            let zr = self.zr[pass].apply(n, hx, it, None)?;
            let rhx = n.g.op1(&format!("gru.rh{pass}{it}"), GruRh, &[zr, hx])?;
            let q = self.q[pass].apply(n, rhx, it, None)?;
            // The first pass writes cat[h', x] for the second one.
            let update = GruUpdate { carry_x: pass == 0 };
            hx =
                n.g.op1(&format!("gru.update{pass}{it}"), update, &[zr, hx, q])?;
        }
        Ok(hx)
    }

    /// One iteration: `(net, inp, corr, disp) -> (net', delta, disp + delta, mask?)`.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &self,
        n: &mut Net,
        it: &str,
        net: TensorId,
        inp: TensorId,
        corr: TensorId,
        disp: TensorId,
        with_mask: bool,
    ) -> Result<Step> {
        let cor = self.convc1.apply(n, corr, it, None)?;
        let cor = self.convc2.apply(n, cor, it, None)?;
        let flo = self.convf1.apply(n, disp, it, None)?;
        let flo = self.convf2.apply(n, flo, it, None)?;
        let cf = n.cat(format!("motion.cat{it}"), &[cor, flo])?;
        let m = self.conv.apply(n, cf, it, None)?;
        let motion = n.cat(format!("motion{it}"), &[m, disp])?;
        let x = n.cat(format!("gru.x{it}"), &[inp, motion])?;
        let hx = n.cat(format!("gru.hx{it}"), &[net, x])?;
        let h = self.gru(n, it, hx)?;
        let f = self.fh1.apply(n, h, it, None)?;
        let delta = self.fh2.apply(n, f, it, None)?;
        let disp_out = n.g.op1(
            &format!("disp{it}"),
            Binary::new(BinOp::Add),
            &[disp, delta],
        )?;
        let mask = if with_mask {
            let m = self.mask0.apply(n, h, it, None)?;
            Some(self.mask2.apply(n, m, it, None)?)
        } else {
            None
        };
        Ok(Step {
            motion,
            net: h,
            delta,
            disp: disp_out,
            mask,
        })
    }
}
