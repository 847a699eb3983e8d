//! The builder every block of the network uses, so that block code reads like the official
//! module tree (spec §1.2):
//! - weights are found under scoped paths ([`Path::pp`], in the spirit of candle's
//!   `VarBuilder::pp`): `p.pp("conv1")` is the submodule `conv1` of `p`;
//! - convolutions take a named configuration ([`Conv`]: stride, bias, a folded BatchNorm, the
//!   activation, a residual); padding is always `k/2` per axis, what every layer of the
//!   network uses, and the weight's rank picks Conv2d or Conv3d;
//! - nodes carry the network stage they belong to ([`Net::stage`]), for per-stage timings;
//! - [`Net::tap`] marks a tensor for `--dump` under its reference name without changing the
//!   graph.
//!
//! Weight tensors become graph constants (uploaded once per program); eval-mode batch norms
//! are folded into the preceding convolution here, at build time.

use crate::error::Result;
use crate::graph::{Graph, Op, TensorId};
use crate::ops::{
    fold_bn, norm::EPS, Act, AvgPool2, BinOp, Binary, Concat, Conv2d, Conv3d, ConvTranspose3d,
    InstanceNorm, Slice, Unary, Upsample2Nearest,
};
use crate::weights::Weights;
use crate::{bail, Tensor};
use std::fmt::Display;
use std::sync::Arc;

/// A module path in the state dict, e.g. `stereo_matching_net.f_net_V.layer1.0`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Path(String);

impl Path {
    pub fn root(p: &str) -> Path {
        Path(p.to_string())
    }
    /// The submodule `sub` (`sub` may itself be dotted, e.g. `conv1.0`).
    pub fn pp(&self, sub: impl std::fmt::Display) -> Path {
        Path(format!("{}.{sub}", self.0))
    }
    /// The state-dict key of the tensor `leaf` of this module, e.g. `...conv1.weight`.
    pub fn key(&self, leaf: &str) -> String {
        format!("{}.{leaf}", self.0)
    }
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for Path {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// How the model declares a convolution layer. Padding is `k/2` on every axis.
#[derive(Clone, Debug)]
pub struct Conv {
    pub stride: usize,
    /// Read `{path}.bias`.
    pub bias: bool,
    /// An eval BatchNorm at this path, folded into the weight and bias.
    pub bn: Option<Path>,
    pub act: Act,
    /// Added before the activation.
    pub residual: Option<TensorId>,
}

impl Default for Conv {
    fn default() -> Conv {
        Conv::new()
    }
}

impl Conv {
    /// Stride 1, no bias, no BatchNorm, no activation, no residual.
    pub fn new() -> Conv {
        Conv {
            stride: 1,
            bias: false,
            bn: None,
            act: Act::None,
            residual: None,
        }
    }
    pub fn stride(mut self, s: usize) -> Conv {
        self.stride = s;
        self
    }
    pub fn bias(mut self) -> Conv {
        self.bias = true;
        self
    }
    pub fn bn(mut self, p: Path) -> Conv {
        self.bn = Some(p);
        self
    }
    pub fn act(mut self, a: Act) -> Conv {
        self.act = a;
        self
    }
    pub fn residual(mut self, r: TensorId) -> Conv {
        self.residual = Some(r);
        self
    }
}

/// A convolution whose weights are graph constants already: applied any number of times
/// (the update blocks' 6 iterations share one upload).
#[derive(Clone, Debug)]
pub struct Layer {
    name: String,
    op: LayerOp,
    w: TensorId,
    b: Option<TensorId>,
}

#[derive(Clone, Debug)]
enum LayerOp {
    Conv2d(Conv2d),
    Conv3d(Conv3d),
    Transposed(ConvTranspose3d),
}

impl LayerOp {
    /// The op, with a residual input when `residual`.
    fn op(&self, residual: bool) -> Box<dyn Op> {
        match self {
            LayerOp::Conv2d(c) => Box::new(Conv2d {
                residual,
                ..c.clone()
            }),
            LayerOp::Conv3d(c) => Box::new(Conv3d {
                residual,
                ..c.clone()
            }),
            LayerOp::Transposed(c) => Box::new(ConvTranspose3d {
                residual,
                ..c.clone()
            }),
        }
    }
}

impl Layer {
    /// Allow Winograd F(4x4,3x3) for this layer on the CPU backend where it fits
    /// ([`Conv2d::f4x4`]; other layers are unchanged).
    pub fn allow_f4x4(mut self) -> Layer {
        if let LayerOp::Conv2d(c) = &mut self.op {
            c.f4x4 = true;
        }
        self
    }

    /// The layer on `x`, named `{name}{suffix}`, with an optional residual.
    pub fn apply(
        &self,
        n: &mut Net,
        x: TensorId,
        suffix: &str,
        residual: Option<TensorId>,
    ) -> Result<TensorId> {
        let mut ins = vec![x, self.w];
        ins.extend(self.b);
        ins.extend(residual);
        let name = format!("{}{suffix}", self.name);
        let out = n.g.op_boxed(&name, self.op.op(residual.is_some()), &ins)?;
        Ok(out[0])
    }
}

/// The network under construction: the graph, the weights, and the taps.
pub struct Net<'a> {
    pub g: Graph,
    w: &'a Weights,
    taps: Vec<(TensorId, String)>,
}

impl<'a> Net<'a> {
    pub fn new(w: &'a Weights) -> Net<'a> {
        Net {
            g: Graph::new(),
            w,
            taps: Vec::new(),
        }
    }

    /// The tensor `leaf` of module `p` (e.g. `weight`), shared with the weights (not a copy:
    /// a constant made of it holds the loaded values).
    pub fn weight(&self, p: &Path, leaf: &str) -> Result<Arc<Tensor>> {
        self.w.shared(&p.key(leaf))
    }

    /// Tag the nodes added from now on with the network stage `s` (per-stage timings).
    pub fn stage(&mut self, s: &'static str) {
        self.g.set_stage(s);
    }

    /// Observe `x` under the reference name `name` (the stage names of the official code's
    /// per-stage dump, listed in the reference tensors' manifest, `../shared/reference/
    /// manifest.json` outside this repository; for `--dump`). Never changes the graph; the first name of a tensor also becomes its
    /// graph name, which shows in profiles and errors.
    pub fn tap(&mut self, x: TensorId, name: impl Into<String>) {
        let name = name.into();
        if !self.taps.iter().any(|(id, _)| *id == x) {
            self.g.set_name(x, &name);
        }
        self.taps.push((x, name));
    }

    /// Every tap so far, in order.
    pub fn taps(&self) -> &[(TensorId, String)] {
        &self.taps
    }

    pub fn constant(&mut self, name: &str, t: impl Into<Arc<Tensor>>) -> TensorId {
        self.g.constant(name, t)
    }

    /// Make a convolution layer named `name` from given weights (`[Cout, Cin, k..]`, rank 4
    /// or 5, or a transposed `[Cin, Cout, 3, 3, 3]`), folding `c.bn` in; `c.residual` is
    /// ignored (pass it to [`Layer::apply`]).
    pub fn layer(
        &mut self,
        name: &str,
        w: impl Into<Arc<Tensor>>,
        b: Option<Arc<Tensor>>,
        c: &Conv,
        transposed: bool,
    ) -> Result<Layer> {
        let w = w.into();
        // A folded BatchNorm makes new weights; otherwise they stay shared.
        let (w, b) = match &c.bn {
            Some(bn) => {
                let (w, b) = self.fold(bn, &w, b.as_deref(), transposed as usize)?;
                (Arc::new(w), Some(Arc::new(b)))
            }
            None => (w, b),
        };
        let (k, bias, act) = (&w.shape[2..], b.is_some(), c.act);
        let op = match (transposed, w.shape.len()) {
            (true, 5) if c.stride == 2 && k == [3, 3, 3] => {
                LayerOp::Transposed(ConvTranspose3d {
                    bias,
                    residual: false,
                    act,
                })
            }
            (false, 4) => LayerOp::Conv2d(Conv2d {
                stride: (c.stride, c.stride),
                pad: (k[0] / 2, k[1] / 2),
                bias,
                residual: false,
                act,
                f4x4: false,
            }),
            (false, 5) if k[0] == k[1] && k[1] == k[2] => LayerOp::Conv3d(Conv3d {
                stride: c.stride,
                pad: k[0] / 2,
                bias,
                residual: false,
                act,
            }),
            _ => bail!(
                "{name}: weight {} is not a convolution weight of this network (transposed: k3 s2 only)",
                crate::tensor::shape_str(&w.shape)
            ),
        };
        let wid = self.g.constant(&format!("{name}.weight"), w);
        let bid = b.map(|b| self.g.constant(&format!("{name}.bias"), b));
        Ok(Layer {
            name: name.to_string(),
            op,
            w: wid,
            b: bid,
        })
    }

    /// The convolution `p` (weights `{p}.weight`, and `{p}.bias` with `c.bias`) on `x`: a
    /// Conv2d for a rank-4 weight, a Conv3d for rank 5.
    pub fn conv(&mut self, p: &Path, x: TensorId, c: Conv) -> Result<TensorId> {
        self.conv_at(p, x, c, false)
    }

    /// The ConvTranspose3d `p` (k3 s2 p1 output_padding 1; `c.stride` must be 2) on `x`.
    pub fn convt(&mut self, p: &Path, x: TensorId, c: Conv) -> Result<TensorId> {
        self.conv_at(p, x, c.stride(2), true)
    }

    fn conv_at(&mut self, p: &Path, x: TensorId, c: Conv, transposed: bool) -> Result<TensorId> {
        let w = self.weight(p, "weight")?;
        let b = if c.bias {
            Some(self.weight(p, "bias")?)
        } else {
            None
        };
        let layer = self.layer(p.as_str(), w, b, &c, transposed)?;
        layer.apply(self, x, "", c.residual)
    }

    /// Eval BatchNorm `bn` folded into the weights `w` (bias `b`); `cout_axis` 0 for convs,
    /// 1 for transposed convs.
    fn fold(
        &self,
        bn: &Path,
        w: &Tensor,
        b: Option<&Tensor>,
        cout_axis: usize,
    ) -> Result<(Tensor, Tensor)> {
        let get = |leaf: &str| self.w.get(&bn.key(leaf));
        fold_bn(
            w,
            b,
            get("weight")?,
            get("bias")?,
            get("running_mean")?,
            get("running_var")?,
            EPS,
            cout_axis,
        )
        .map_err(|e| e.context(bn.as_str()))
    }

    /// InstanceNorm2d `p` (affine=False): `act(IN(x) + residual)`.
    pub fn inorm(
        &mut self,
        p: &Path,
        x: TensorId,
        act: Act,
        residual: Option<TensorId>,
    ) -> Result<TensorId> {
        match residual {
            Some(r) => self
                .g
                .op1(p.as_str(), InstanceNorm::new(act).with_residual(), &[x, r]),
            None => self.g.op1(p.as_str(), InstanceNorm::new(act), &[x]),
        }
    }

    /// Concatenation along channels. (Node names: a [`Path`] or any text.)
    pub fn cat(&mut self, name: impl Display, xs: &[TensorId]) -> Result<TensorId> {
        self.g.op1(&name.to_string(), Concat { axis: 1 }, xs)
    }

    /// Channels `[start, start + len)`.
    pub fn slice(
        &mut self,
        name: impl Display,
        x: TensorId,
        start: usize,
        len: usize,
    ) -> Result<TensorId> {
        self.g.op1(
            &name.to_string(),
            Slice {
                axis: 1,
                start,
                len,
            },
            &[x],
        )
    }

    pub fn act(&mut self, name: impl Display, x: TensorId, a: Act) -> Result<TensorId> {
        self.g.op1(&name.to_string(), Unary(a), &[x])
    }

    /// `act(a + b)`.
    pub fn add(
        &mut self,
        name: impl Display,
        a: TensorId,
        b: TensorId,
        act: Act,
    ) -> Result<TensorId> {
        self.g
            .op1(&name.to_string(), Binary::new(BinOp::Add).act(act), &[a, b])
    }

    /// 2x2 average pooling.
    pub fn pool2(&mut self, name: impl Display, x: TensorId) -> Result<TensorId> {
        self.g.op1(&name.to_string(), AvgPool2, &[x])
    }

    /// Nearest x2 upsampling.
    pub fn up2(&mut self, name: impl Display, x: TensorId) -> Result<TensorId> {
        self.g.op1(&name.to_string(), Upsample2Nearest, &[x])
    }

    /// Channel count of a tensor (dim 1).
    pub fn channels(&self, x: TensorId) -> usize {
        self.g.shape(x)[1]
    }
}
