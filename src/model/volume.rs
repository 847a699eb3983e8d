//! Cost volumes and the 1/4-scale 3-D aggregation (spec §3.5, T7).
//! `convbn_3d` blocks have their BatchNorm3d folded in; the hourglass bottleneck's windowed
//! attention output *replaces* conv4 (no residual), and `classif`'s 8-channel output is used
//! raw as the 1/4 geometry volume (no softmax).

use super::blocks::Net;
use super::Dump;
use crate::error::Result;
use crate::graph::TensorId;
use crate::ops::{Act, Gwc, WindowAttention3d};

/// Group-wise correlation volume `[B,8,D,H,W]`, reference = image-side features.
pub fn gwc(
    n: &mut Net,
    name: &str,
    reference: TensorId,
    target: TensorId,
    max_disp: usize,
) -> Result<TensorId> {
    n.g.op1(name, Gwc::new(8, max_disp), &[reference, target])
}

/// `hourglass(32)` at `p` (dres2 / dres3).
fn hourglass(n: &mut Net, p: &str, x: TensorId, dump: &mut Dump, tag: &str) -> Result<TensorId> {
    let c1 = n.convbn3d(&format!("{p}.conv1.0"), x, 2, 1, Act::Relu, None)?;
    let c2 = n.convbn3d(&format!("{p}.conv2.0"), c1, 1, 1, Act::Relu, None)?;
    let c3 = n.convbn3d(&format!("{p}.conv3.0"), c2, 2, 1, Act::Relu, None)?;
    let c4 = n.convbn3d(&format!("{p}.conv4.0"), c3, 1, 1, Act::Relu, None)?;
    dump.name(n, c4, &format!("vol4.{tag}.conv4"));
    let a = format!("{p}.attention_block");
    let qkv_w = n.constant(
        &format!("{a}.qkv_3d.weight"),
        n.w.get(&format!("{a}.qkv_3d.weight"))?.clone(),
    );
    let qkv_b = n.constant(
        &format!("{a}.qkv_3d.bias"),
        n.w.get(&format!("{a}.qkv_3d.bias"))?.clone(),
    );
    let att = n.g.op1(
        &format!("{a}.attention"),
        WindowAttention3d::new(16, 4),
        &[c4, qkv_w, qkv_b],
    )?;
    let fw = n.w.get(&format!("{a}.final1x1.weight"))?.clone();
    let fb = n.w.get(&format!("{a}.final1x1.bias"))?.clone();
    let c4 = n.conv3d_with(
        &format!("{a}.final1x1"),
        att,
        fw,
        Some(fb),
        1,
        0,
        Act::None,
        None,
    )?;
    let r2 = n.convbn3d(&format!("{p}.redir2"), c2, 1, 0, Act::None, None)?;
    let r1 = n.convbn3d(&format!("{p}.redir1"), x, 1, 0, Act::None, None)?;
    let c5 = if dump.on {
        // The reference stores conv5 before the add: build it unfused. The fused form
        // act(acc + bias + res) rounds identically to (acc + bias) then + res.
        let c5 = n.convt_bn3d(&format!("{p}.conv5"), c4, Act::None, None)?;
        dump.name(n, c5, &format!("vol4.{tag}.conv5"));
        n.add(&format!("{p}.conv5.add"), c5, r2, Act::Relu)?
    } else {
        n.convt_bn3d(&format!("{p}.conv5"), c4, Act::Relu, Some(r2))?
    };
    dump.name(n, c3, &format!("vol4.{tag}.conv3"));
    dump.name(n, c4, &format!("vol4.{tag}.attention_block"));
    n.convt_bn3d(&format!("{p}.conv6"), c5, Act::Relu, Some(r1))
}

/// The 1/4 geometry volume: per-volume stems, dres0/dres1, two hourglasses, classif.
/// `gwc0`, `gwc1`: `[B,8,32,H/4,W/4]`; returns `[B,8,32,H/4,W/4]`.
pub fn aggregate(n: &mut Net, gwc0: TensorId, gwc1: TensorId, dump: &mut Dump) -> Result<TensorId> {
    let s = "stereo_matching_net";
    let mut stems = Vec::new();
    for (k, v) in [gwc0, gwc1].into_iter().enumerate() {
        let p = format!("{s}.dres1_att_.{k}");
        let a = n.convbn3d(&format!("{p}.0"), v, 1, 1, Act::Relu, None)?;
        let b = n.convbn3d(&format!("{p}.2"), a, 1, 1, Act::None, None)?;
        dump.name(n, b, &format!("vol4.dres1_att.{k}"));
        stems.push(b);
    }
    let fused = n.cat(&format!("{s}.fused"), &stems)?;
    let c = n.convbn3d(&format!("{s}.dres0.0"), fused, 1, 1, Act::Relu, None)?;
    let cost0 = n.convbn3d(&format!("{s}.dres0.2"), c, 1, 1, Act::Relu, None)?;
    let c = n.convbn3d(&format!("{s}.dres1.0"), cost0, 1, 1, Act::Relu, None)?;
    let cost0 = n.convbn3d(&format!("{s}.dres1.2"), c, 1, 1, Act::None, Some(cost0))?;
    dump.name(n, cost0, "vol4.cost0");
    let out1 = hourglass(n, &format!("{s}.dres2"), cost0, dump, "hg1")?;
    dump.name(n, out1, "vol4.hourglass1");
    let out2 = hourglass(n, &format!("{s}.dres3"), out1, dump, "hg2")?;
    dump.name(n, out2, "vol4.hourglass2");
    let c = n.convbn3d(&format!("{s}.classif.0"), out2, 1, 1, Act::Relu, None)?;
    let cw = n.w.get(&format!("{s}.classif.2.weight"))?.clone();
    let g = n.conv3d_with(
        &format!("{s}.classif.2"),
        c,
        cw,
        None,
        1,
        1,
        Act::None,
        None,
    )?;
    dump.name(n, g, "vol4.att_weights");
    Ok(g)
}
