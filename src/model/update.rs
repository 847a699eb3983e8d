//! The update block `BasicUpdateBlock(hidden 128, cor_planes P)` (spec T6, §3.7): motion
//! encoder, SepConvGRU ((1,5) then (5,1) gates), flow head and mask head.
//!
//! The weights are made graph constants once per stage and shared by its 6 iterations.
//! Fusions (same arithmetic as the official code, fewer passes over memory):
//! - convz and convr of each GRU pass are one convolution with their weights stacked (z first)
//!   and a sigmoid epilogue; `GruRh` builds `cat[r*h, x]`, `GruUpdate` computes
//!   `(1-z)*h + z*q` and, after the first pass, writes `cat[h', x]` for the second one;
//! - the mask head's `0.25 *` is folded into `mask.2` (a power of two: exact);
//! - biases and activations are conv epilogues.

use super::blocks::Net;
use crate::error::Result;
use crate::graph::TensorId;
use crate::ops::{Act, BinOp, Binary, Conv2d, GruRh, GruUpdate};
use crate::Tensor;

/// A convolution whose weights are already graph constants.
#[derive(Clone)]
struct Prepared {
    name: String,
    op: Conv2d,
    w: TensorId,
    b: TensorId,
}

impl Prepared {
    fn new(
        n: &mut Net,
        name: &str,
        w: Tensor,
        b: Tensor,
        pad: (usize, usize),
        act: Act,
    ) -> Prepared {
        let wid = n.constant(&format!("{name}.weight"), w);
        let bid = n.constant(&format!("{name}.bias"), b);
        Prepared {
            name: name.to_string(),
            op: Conv2d::new(1, 0).pad2(pad.0, pad.1).with_bias().act(act),
            w: wid,
            b: bid,
        }
    }
    fn from_key(n: &mut Net, key: &str, pad: (usize, usize), act: Act) -> Result<Prepared> {
        let w = n.w.get(&format!("{key}.weight"))?.clone();
        let b = n.w.get(&format!("{key}.bias"))?.clone();
        Ok(Prepared::new(n, key, w, b, pad, act))
    }
    fn apply(&self, n: &mut Net, it: &str, x: TensorId) -> Result<TensorId> {
        n.g.op1(
            &format!("{}{it}", self.name),
            self.op.clone(),
            &[x, self.w, self.b],
        )
    }
}

/// Concatenate tensors along dim 0 (stacking two convolutions' output channels).
fn stack(a: &Tensor, b: &Tensor) -> Tensor {
    let mut shape = a.shape.clone();
    shape[0] += b.shape[0];
    let mut data = a.data.clone();
    data.extend_from_slice(&b.data);
    Tensor { shape, data }
}

pub struct UpdateBlock {
    convc1: Prepared,
    convc2: Prepared,
    convf1: Prepared,
    convf2: Prepared,
    conv: Prepared,
    zr: [Prepared; 2],
    q: [Prepared; 2],
    fh1: Prepared,
    fh2: Prepared,
    mask0: Prepared,
    mask2: Prepared,
}

/// What one iteration produces.
pub struct Step {
    pub motion: TensorId,
    pub net: TensorId,
    pub delta: TensorId,
    pub disp: TensorId,
    pub mask: Option<TensorId>,
}

impl UpdateBlock {
    /// Prepare the weights under `p` (e.g. `stereo_matching_net.update_block_stair1`).
    pub fn new(n: &mut Net, p: &str) -> Result<UpdateBlock> {
        let e = format!("{p}.encoder");
        let convc1 = Prepared::from_key(n, &format!("{e}.convc1"), (0, 0), Act::Relu)?;
        let convc2 = Prepared::from_key(n, &format!("{e}.convc2"), (1, 1), Act::Relu)?;
        let convf1 = Prepared::from_key(n, &format!("{e}.convf1"), (3, 3), Act::Relu)?;
        let convf2 = Prepared::from_key(n, &format!("{e}.convf2"), (1, 1), Act::Relu)?;
        let conv = Prepared::from_key(n, &format!("{e}.conv"), (1, 1), Act::Relu)?;
        let mut zr = Vec::new();
        let mut q = Vec::new();
        for (k, pad) in [(1, (0, 2)), (2, (2, 0))] {
            let g = format!("{p}.gru");
            let get = |s: &str| n.w.get(&format!("{g}.{s}{k}.weight")).cloned();
            let getb = |s: &str| n.w.get(&format!("{g}.{s}{k}.bias")).cloned();
            let w = stack(&get("convz")?, &get("convr")?);
            let b = stack(&getb("convz")?, &getb("convr")?);
            zr.push(Prepared::new(
                n,
                &format!("{g}.convzr{k}"),
                w,
                b,
                pad,
                Act::Sigmoid,
            ));
            q.push(Prepared::from_key(
                n,
                &format!("{g}.convq{k}"),
                pad,
                Act::Tanh,
            )?);
        }
        let fh1 = Prepared::from_key(n, &format!("{p}.flow_head.conv1"), (1, 1), Act::Relu)?;
        let fh2 = Prepared::from_key(n, &format!("{p}.flow_head.conv2"), (1, 1), Act::None)?;
        let mask0 = Prepared::from_key(n, &format!("{p}.mask.0"), (1, 1), Act::Relu)?;
        let scale = |t: &Tensor| Tensor {
            shape: t.shape.clone(),
            data: t.data.iter().map(|v| 0.25 * v).collect(),
        };
        let m2w = scale(n.w.get(&format!("{p}.mask.2.weight"))?);
        let m2b = scale(n.w.get(&format!("{p}.mask.2.bias"))?);
        let mask2 = Prepared::new(n, &format!("{p}.mask.2x0.25"), m2w, m2b, (0, 0), Act::None);
        let [zr0, zr1]: [Prepared; 2] = zr.try_into().ok().expect("two GRU passes");
        let [q0, q1]: [Prepared; 2] = q.try_into().ok().expect("two GRU passes");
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

    /// One iteration: `(net, inp, corr, disp) -> (net', delta, disp + delta, mask?)`.
    /// `it` suffixes node names (e.g. `.s8.3`).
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
        let cor = self.convc1.apply(n, it, corr)?;
        let cor = self.convc2.apply(n, it, cor)?;
        let flo = self.convf1.apply(n, it, disp)?;
        let flo = self.convf2.apply(n, it, flo)?;
        let cf = n.cat(&format!("motion.cat{it}"), &[cor, flo])?;
        let m = self.conv.apply(n, it, cf)?;
        let motion = n.cat(&format!("motion{it}"), &[m, disp])?;
        let x = n.cat(&format!("gru.x{it}"), &[inp, motion])?;
        let mut hx = n.cat(&format!("gru.hx{it}"), &[net, x])?;
        let mut h = hx;
        for pass in 0..2 {
            let zr = self.zr[pass].apply(n, it, hx)?;
            let rhx = n.g.op1(&format!("gru.rh{pass}{it}"), GruRh, &[zr, hx])?;
            let q = self.q[pass].apply(n, it, rhx)?;
            if pass == 0 {
                hx = n.g.op1(
                    &format!("gru.update0{it}"),
                    GruUpdate::carry_x(),
                    &[zr, hx, q],
                )?;
            } else {
                h =
                    n.g.op1(&format!("gru.update1{it}"), GruUpdate::new(), &[zr, hx, q])?;
            }
        }
        let f = self.fh1.apply(n, it, h)?;
        let delta = self.fh2.apply(n, it, f)?;
        let disp_out = n.g.op1(
            &format!("disp{it}"),
            Binary::new(BinOp::Add),
            &[disp, delta],
        )?;
        let mask = if with_mask {
            let m = self.mask0.apply(n, it, h)?;
            Some(self.mask2.apply(n, it, m)?)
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
