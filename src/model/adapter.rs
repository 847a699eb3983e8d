//! The two U-Nets of the frozen sub-networks (spec T1, T2):
//! - the CDEA adapters `reconstration_net` (InstanceNorm): voxel grid -> 5-channel pseudo frame
//!   in imgCMPStereo, frame -> 5-channel pseudo voxel in evCMPStereo (no output activation);
//! - the event concentration net (eval BatchNorm, folded into the convolutions): 10 stacks ->
//!   per-pixel softmax weights -> the weighted sum of the stacks, `[B,1,H,W]`.
//!
//! `ConvBlock(a->b)` = Conv2d 3x3 p1 (no bias) -> norm -> LeakyReLU(0.1). Down blocks: 2x2
//! average pool, then three blocks. Up blocks: nearest x2, a block, `cat[x, skip]` (x first),
//! two blocks. Then `last_conv` (3x3, bias).

use super::blocks::Net;
use crate::error::Result;
use crate::graph::TensorId;
use crate::ops::{Act, SoftmaxWeightedSum};

#[derive(Clone, Copy, PartialEq, Eq)]
enum Norm {
    Instance,
    Batch,
}

fn conv_block(n: &mut Net, p: &str, x: TensorId, norm: Norm) -> Result<TensorId> {
    let conv = format!("{p}.block.0");
    let nrm = format!("{p}.block.1");
    match norm {
        Norm::Instance => {
            let c = n.conv(&conv, x, 1, (1, 1), false, Act::None, None)?;
            n.inorm(&nrm, c, Act::LeakyRelu(0.1), None)
        }
        Norm::Batch => n.conv_bn(&conv, &nrm, x, Act::LeakyRelu(0.1)),
    }
}

fn down(n: &mut Net, p: &str, x: TensorId, norm: Norm) -> Result<TensorId> {
    let mut x = n.pool2(&format!("{p}.pool"), x)?;
    for k in 1..=3 {
        x = conv_block(n, &format!("{p}.conv{k}"), x, norm)?;
    }
    Ok(x)
}

fn up(n: &mut Net, p: &str, x: TensorId, skip: TensorId, norm: Norm) -> Result<TensorId> {
    let x = n.up2(&format!("{p}.up"), x)?;
    let x = conv_block(n, &format!("{p}.conv1"), x, norm)?;
    let x = n.cat(&format!("{p}.cat"), &[x, skip])?;
    let x = conv_block(n, &format!("{p}.conv2"), x, norm)?;
    conv_block(n, &format!("{p}.conv3"), x, norm)
}

/// The U-Net body and `last_conv` (its raw output).
fn unet(n: &mut Net, p: &str, x: TensorId, norm: Norm) -> Result<TensorId> {
    let x = conv_block(n, &format!("{p}.conv1"), x, norm)?;
    let s1 = conv_block(n, &format!("{p}.conv2"), x, norm)?;
    let s2 = down(n, &format!("{p}.down1"), s1, norm)?;
    let s3 = down(n, &format!("{p}.down2"), s2, norm)?;
    let bottom = down(n, &format!("{p}.down3"), s3, norm)?;
    let x = up(n, &format!("{p}.up1"), bottom, s3, norm)?;
    let x = up(n, &format!("{p}.up2"), x, s2, norm)?;
    let x = up(n, &format!("{p}.up3"), x, s1, norm)?;
    n.conv(
        &format!("{p}.last_conv"),
        x,
        1,
        (1, 1),
        true,
        Act::None,
        None,
    )
}

/// CDEA adapter `ReConstrationNet` at `prefix`: `[B,cin,H,W] -> [B,5,H,W]`.
pub fn reconstruction(n: &mut Net, prefix: &str, x: TensorId) -> Result<TensorId> {
    unet(n, prefix, x, Norm::Instance)
}

/// `ConcentrationNet` at `prefix`: `ev10 [B,10,H,W] -> [B,1,H,W]`.
pub fn concentration(n: &mut Net, prefix: &str, ev10: TensorId) -> Result<TensorId> {
    let logits = unet(n, prefix, ev10, Norm::Batch)?;
    n.g.op1(prefix, SoftmaxWeightedSum, &[logits, ev10])
}
