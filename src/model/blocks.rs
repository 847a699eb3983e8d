//! The builder every block of the network uses: a graph plus the weights, with one method per
//! layer kind so that block code reads like the official module tree (spec §1.2).
//! Weight tensors become graph constants (uploaded once per program); eval-mode batch norms
//! are folded into the preceding convolution here, at build time.

use crate::error::Result;
use crate::graph::{Graph, TensorId};
use crate::ops::{
    fold_bn, norm::EPS, Act, AvgPool2, BinOp, Binary, Concat, Conv2d, Conv3d, ConvTranspose3d,
    InstanceNorm, Slice, Unary, Upsample2Nearest,
};
use crate::weights::Weights;
use crate::Tensor;

pub struct Net<'a> {
    pub g: Graph,
    pub w: &'a Weights,
}

impl<'a> Net<'a> {
    pub fn new(w: &'a Weights) -> Net<'a> {
        Net { g: Graph::new(), w }
    }

    fn weight(&self, key: &str) -> Result<Tensor> {
        Ok(self.w.get(key)?.clone())
    }

    pub fn constant(&mut self, name: &str, t: Tensor) -> TensorId {
        self.g.constant(name, t)
    }

    /// Conv2d with weight `{p}.weight` (and `{p}.bias` if `bias`), stride `s`, padding
    /// `(ph, pw)`, activation `act` and an optional residual added before it.
    #[allow(clippy::too_many_arguments)]
    pub fn conv(
        &mut self,
        p: &str,
        x: TensorId,
        s: usize,
        pad: (usize, usize),
        bias: bool,
        act: Act,
        residual: Option<TensorId>,
    ) -> Result<TensorId> {
        let wt = self.weight(&format!("{p}.weight"))?;
        let b = if bias {
            Some(self.weight(&format!("{p}.bias"))?)
        } else {
            None
        };
        self.conv_with(p, x, wt, b, s, pad, act, residual)
    }

    /// Conv2d from given weight tensors (folded / stacked / scaled weights).
    #[allow(clippy::too_many_arguments)]
    pub fn conv_with(
        &mut self,
        name: &str,
        x: TensorId,
        wt: Tensor,
        b: Option<Tensor>,
        s: usize,
        pad: (usize, usize),
        act: Act,
        residual: Option<TensorId>,
    ) -> Result<TensorId> {
        let mut op = Conv2d::new(s, 0).pad2(pad.0, pad.1).act(act);
        let wid = self.g.constant(&format!("{name}.weight"), wt);
        let mut ins = vec![x, wid];
        if let Some(b) = b {
            op = op.with_bias();
            ins.push(self.g.constant(&format!("{name}.bias"), b));
        }
        if let Some(r) = residual {
            op = op.with_residual();
            ins.push(r);
        }
        self.g.op1(name, op, &ins)
    }

    /// Eval BatchNorm `{bn}` folded into the weights `w` (bias `b`); `cout_axis` 0 for convs,
    /// 1 for transposed convs.
    pub fn fold(
        &self,
        bn: &str,
        w: &Tensor,
        b: Option<&Tensor>,
        cout_axis: usize,
    ) -> Result<(Tensor, Tensor)> {
        fold_bn(
            w,
            b,
            self.w.get(&format!("{bn}.weight"))?,
            self.w.get(&format!("{bn}.bias"))?,
            self.w.get(&format!("{bn}.running_mean"))?,
            self.w.get(&format!("{bn}.running_var"))?,
            EPS,
            cout_axis,
        )
        .map_err(|e| e.context(bn))
    }

    /// Conv2d `{conv}` (no bias) followed by eval BatchNorm `{bn}`, folded; 3x3 padding 1.
    pub fn conv_bn(&mut self, conv: &str, bn: &str, x: TensorId, act: Act) -> Result<TensorId> {
        let (wf, bf) = self.fold(bn, self.w.get(&format!("{conv}.weight"))?, None, 0)?;
        self.conv_with(conv, x, wf, Some(bf), 1, (1, 1), act, None)
    }

    /// Conv3d `{p}.0` + BatchNorm3d `{p}.1` folded (`convbn_3d`), stride `s`, padding `pad`.
    pub fn convbn3d(
        &mut self,
        p: &str,
        x: TensorId,
        s: usize,
        pad: usize,
        act: Act,
        residual: Option<TensorId>,
    ) -> Result<TensorId> {
        let (wf, bf) = self.fold(
            &format!("{p}.1"),
            self.w.get(&format!("{p}.0.weight"))?,
            None,
            0,
        )?;
        self.conv3d_with(p, x, wf, Some(bf), s, pad, act, residual)
    }

    #[allow(clippy::too_many_arguments)]
    pub fn conv3d_with(
        &mut self,
        name: &str,
        x: TensorId,
        wt: Tensor,
        b: Option<Tensor>,
        s: usize,
        pad: usize,
        act: Act,
        residual: Option<TensorId>,
    ) -> Result<TensorId> {
        let mut op = Conv3d::new(s, pad).act(act);
        let wid = self.g.constant(&format!("{name}.weight"), wt);
        let mut ins = vec![x, wid];
        if let Some(b) = b {
            op = op.with_bias();
            ins.push(self.g.constant(&format!("{name}.bias"), b));
        }
        if let Some(r) = residual {
            op = op.with_residual();
            ins.push(r);
        }
        self.g.op1(name, op, &ins)
    }

    /// ConvTranspose3d `{p}.0` (k3 s2 p1 op1) + BatchNorm3d `{p}.1` folded, with residual and
    /// activation fused (`relu(conv5(c4) + redir2(c2))`).
    pub fn convt_bn3d(
        &mut self,
        p: &str,
        x: TensorId,
        act: Act,
        residual: Option<TensorId>,
    ) -> Result<TensorId> {
        let (wf, bf) = self.fold(
            &format!("{p}.1"),
            self.w.get(&format!("{p}.0.weight"))?,
            None,
            1,
        )?;
        let mut op = ConvTranspose3d::new().with_bias().act(act);
        let wid = self.g.constant(&format!("{p}.weight"), wf);
        let bid = self.g.constant(&format!("{p}.bias"), bf);
        let mut ins = vec![x, wid, bid];
        if let Some(r) = residual {
            op = op.with_residual();
            ins.push(r);
        }
        self.g.op1(p, op, &ins)
    }

    /// InstanceNorm2d (affine=False), `act(IN(x) + residual)`.
    pub fn inorm(
        &mut self,
        name: &str,
        x: TensorId,
        act: Act,
        residual: Option<TensorId>,
    ) -> Result<TensorId> {
        match residual {
            Some(r) => self
                .g
                .op1(name, InstanceNorm::new(act).with_residual(), &[x, r]),
            None => self.g.op1(name, InstanceNorm::new(act), &[x]),
        }
    }

    pub fn cat(&mut self, name: &str, xs: &[TensorId]) -> Result<TensorId> {
        self.g.op1(name, Concat { axis: 1 }, xs)
    }

    /// Channels `[start, start + len)`.
    pub fn slice(&mut self, name: &str, x: TensorId, start: usize, len: usize) -> Result<TensorId> {
        self.g.op1(
            name,
            Slice {
                axis: 1,
                start,
                len,
            },
            &[x],
        )
    }

    pub fn act(&mut self, name: &str, x: TensorId, a: Act) -> Result<TensorId> {
        self.g.op1(name, Unary(a), &[x])
    }

    pub fn add(&mut self, name: &str, a: TensorId, b: TensorId, act: Act) -> Result<TensorId> {
        self.g.op1(name, Binary::new(BinOp::Add).act(act), &[a, b])
    }

    pub fn pool2(&mut self, name: &str, x: TensorId) -> Result<TensorId> {
        self.g.op1(name, AvgPool2, &[x])
    }

    pub fn up2(&mut self, name: &str, x: TensorId) -> Result<TensorId> {
        self.g.op1(name, Upsample2Nearest, &[x])
    }

    /// Channel count of a tensor (dim 1).
    pub fn channels(&self, x: TensorId) -> usize {
        self.g.shape(x)[1]
    }

    /// Name a tensor with a reference (dump) name.
    pub fn name(&mut self, x: TensorId, name: &str) {
        self.g.set_name(x, name);
    }
}
