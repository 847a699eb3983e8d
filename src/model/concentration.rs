//! ConcentrationNet (spec T2, prefix `event_modality_feat.concentration_net`): a U-Net over
//! the 10 event stacks that scores every stack per pixel; the output is the softmax-weighted
//! sum of the stacks, `E = sum_c softmax(last_conv(..))_c * x_c` -> `[B, 1, H, W]`.
//!
//! `ConvBlock(a -> b)` = Conv2d(3x3, pad 1, no bias) -> eval BatchNorm2d -> LeakyReLU(0.1); the
//! BatchNorm is folded into the convolution ([`fold_bn`]), so each block is one fused
//! `Conv2d { bias, act: LeakyReLU(0.1) }`. Down blocks: 2x2 average pool, then three blocks;
//! up blocks: nearest x2, a block, concat `[x, skip]` (x first), two blocks.

use crate::bail;
use crate::error::Result;
use crate::graph::{Graph, TensorId};
use crate::ops::{
    fold_bn, norm::EPS, Act, AvgPool2, Concat, Conv2d, SoftmaxWeightedSum, Upsample2Nearest,
};
use crate::tensor::shape_str;
use crate::weights::Weights;

/// The weight prefix of the network's ConcentrationNet.
pub const PREFIX: &str = "event_modality_feat.concentration_net";

/// `ConvBlock` at `{prefix}.block.{0,1}`: conv 3x3 p1 with the BatchNorm folded in, LeakyReLU.
fn conv_block(g: &mut Graph, w: &Weights, prefix: &str, x: TensorId) -> Result<TensorId> {
    let key = |s: &str| format!("{prefix}.block.{s}");
    let (wf, bf) = fold_bn(
        w.get(&key("0.weight"))?,
        None,
        w.get(&key("1.weight"))?,
        w.get(&key("1.bias"))?,
        w.get(&key("1.running_mean"))?,
        w.get(&key("1.running_var"))?,
        EPS,
        0,
    )
    .map_err(|e| e.context(prefix))?;
    let wt = g.constant(&key("0.weight+bn"), wf);
    let bt = g.constant(&key("0.bias+bn"), bf);
    let op = Conv2d::new(1, 1).with_bias().act(Act::LeakyRelu(0.1));
    g.op1(prefix, op, &[x, wt, bt])
}

fn down_block(g: &mut Graph, w: &Weights, prefix: &str, x: TensorId) -> Result<TensorId> {
    let mut x = g.op1(&format!("{prefix}.pool"), AvgPool2, &[x])?;
    for k in 1..=3 {
        x = conv_block(g, w, &format!("{prefix}.conv{k}"), x)?;
    }
    Ok(x)
}

fn up_block(
    g: &mut Graph,
    w: &Weights,
    prefix: &str,
    x: TensorId,
    skip: TensorId,
) -> Result<TensorId> {
    let x = g.op1(&format!("{prefix}.up"), Upsample2Nearest, &[x])?;
    let x = conv_block(g, w, &format!("{prefix}.conv1"), x)?;
    let x = g.op1(&format!("{prefix}.cat"), Concat { axis: 1 }, &[x, skip])?;
    let x = conv_block(g, w, &format!("{prefix}.conv2"), x)?;
    conv_block(g, w, &format!("{prefix}.conv3"), x)
}

/// Add the ConcentrationNet with weights under `prefix` (normally [`PREFIX`]) to `g`, applied
/// to `ev10 [B, 10, H, W]` (the event stack with channel k = stack level k; H and W multiples
/// of 8). Returns the concentrated stack `[B, 1, H, W]`.
pub fn concentration_net(
    g: &mut Graph,
    w: &Weights,
    prefix: &str,
    ev10: TensorId,
) -> Result<TensorId> {
    let s = g.shape(ev10).to_vec();
    let w1 = w.get(&format!("{prefix}.conv1.block.0.weight"))?;
    let Some(&cin) = w1.shape.get(1) else {
        bail!(
            "{prefix}.conv1.block.0.weight must be [32,Cin,3,3], got {}",
            shape_str(&w1.shape)
        );
    };
    if s.len() != 4 || s[1] != cin || s[2] % 8 != 0 || s[3] % 8 != 0 || s[2] == 0 || s[3] == 0 {
        bail!(
            "{prefix}: input '{}' must be [B,{cin},H,W] with H and W non-zero multiples of 8 (three 2x2 poolings, then x2 upsampling and concatenation), got {}",
            g.name(ev10),
            shape_str(&s)
        );
    }
    let x = conv_block(g, w, &format!("{prefix}.conv1"), ev10)?;
    let s1 = conv_block(g, w, &format!("{prefix}.conv2"), x)?;
    let s2 = down_block(g, w, &format!("{prefix}.down1"), s1)?;
    let s3 = down_block(g, w, &format!("{prefix}.down2"), s2)?;
    let bottom = down_block(g, w, &format!("{prefix}.down3"), s3)?;
    let x = up_block(g, w, &format!("{prefix}.up1"), bottom, s3)?;
    let x = up_block(g, w, &format!("{prefix}.up2"), x, s2)?;
    let x = up_block(g, w, &format!("{prefix}.up3"), x, s1)?;
    let lw = g.constant(
        &format!("{prefix}.last_conv.weight"),
        w.get(&format!("{prefix}.last_conv.weight"))?.clone(),
    );
    let lb = g.constant(
        &format!("{prefix}.last_conv.bias"),
        w.get(&format!("{prefix}.last_conv.bias"))?.clone(),
    );
    let logits = g.op1(
        &format!("{prefix}.last_conv"),
        Conv2d::new(1, 1).with_bias(),
        &[x, lw, lb],
    )?;
    g.op1(prefix, SoftmaxWeightedSum, &[logits, ev10])
}
