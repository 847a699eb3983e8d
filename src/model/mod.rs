//! Bi-CMPStereo (`EventFrameStereoNetwork`, spec §2), built as a graph from named weights.
//!
//! ```text
//! frame (BGR, [-1,1]) ─┬─ imgCMPStereo: f_net_F(frame)        ─┐ image4, image8
//!                      │                f_net_E(adapter(voxel)) ┘ event4, event8   (shared f_net_D)
//! event voxel (5 bins)─┘
//! event stacks (10) ───── evCMPStereo:  f_net_F(adapter(frame)) ─┐ image4_, image8_
//!                                       f_net_E(concentration)   ┘ event4_, event8_
//! frame ───────────────── context encoder -> fmap_V (1/4), fmap_V8 (1/8)
//! 1/8 stage: gwc(image8, event8), gwc(image8_, event8_), 2 levels each, 6 GRU iterations,
//!            convex x4 to 1/2, 0.5 x bilinear to 1/4
//! 1/4 stage: gwc volumes -> stems -> dres0/dres1 -> 2 hourglasses -> classif (8 ch, 3 levels),
//!            6 GRU iterations, convex x4 -> full-resolution disparity
//! ```
//!
//! The mask head runs only where its output is used (the last iteration of each stage) unless
//! all 12 predictions (or a dump) are requested; the dead 1/16 context branch is not built.

pub mod adapter;
pub mod blocks;
pub mod encoder;
pub mod update;
pub mod volume;

use crate::error::Result;
use crate::graph::{Backend, CompileOptions, Graph, Program, TensorId};
use crate::ops::{Act, BilinearAC, ConvexUp, DispPyramid, Lookup, Permute};
use crate::weights::Weights;
use crate::{bail, Tensor};
use blocks::Net;
use std::collections::BTreeMap;
use std::sync::Arc;

/// Iterations per stage (hard-coded in the official code).
pub const ITERS: usize = 6;

#[derive(Clone, Debug, Default)]
pub struct ModelOptions {
    /// Compute and return all 12 predictions (needs the mask head every iteration).
    pub predictions: bool,
    /// Name and return the reference stage tensors (`../shared/reference/manifest.json`).
    pub dump: bool,
}

/// Reference-named tensors collected while building. One tensor may carry several reference
/// names (iteration k's `disp_out` is iteration k+1's `disp_in`).
#[derive(Default)]
pub struct Dump {
    pub on: bool,
    pub entries: Vec<(TensorId, String)>,
    named: Vec<TensorId>,
}

impl Dump {
    /// Give `id` a reference name (the first one also becomes its graph name, which shows in
    /// profiles and errors) and record it when dumping.
    pub fn name(&mut self, n: &mut Net, id: TensorId, name: &str) {
        if !self.named.contains(&id) {
            n.name(id, name);
            self.named.push(id);
        }
        if self.on {
            self.entries.push((id, name.to_string()));
        }
    }
}

/// The network for one input size.
pub struct Model {
    pub graph: Arc<Graph>,
    pub height: usize,
    pub width: usize,
    pub image: TensorId,
    pub event_stack: TensorId,
    pub event_voxel: TensorId,
    pub disparity: TensorId,
    /// The 12 per-iteration predictions at full resolution (when requested).
    pub predictions: Vec<TensorId>,
    /// Reference-named stage tensors (when dumping).
    pub dump: Vec<(TensorId, String)>,
}

/// Check that the network can run at `h x w`: multiples of 16 (the decoders concatenate the
/// x2-upsampled 1/16 map with the 1/8 map; the hourglass needs H/4 and W/4 divisible by 4),
/// at least 32 (InstanceNorm needs more than one value at 1/16).
pub fn check_size(h: usize, w: usize) -> Result<()> {
    if h % 16 != 0 || w % 16 != 0 {
        bail!("input size {h}x{w}: height and width must be multiples of 16 (bicmp infer pads other sizes)");
    }
    if h < 32 || w < 32 {
        bail!(
            "input size {h}x{w} is too small for the network: height and width must be at least 32"
        );
    }
    Ok(())
}

impl Model {
    pub fn build(weights: &Weights, h: usize, w: usize, opts: &ModelOptions) -> Result<Model> {
        check_size(h, w)?;
        let mut n = Net::new(weights);
        let mut dump = Dump {
            on: opts.dump,
            ..Default::default()
        };
        let image = n.g.input("input.image", &[1, 3, h, w]);
        let event_stack = n.g.input("input.event_stack", &[1, 1, h, w, 1, 10]);
        let event_voxel = n.g.input("input.event_voxel", &[1, 5, h, w]);
        // 'b c h w t s -> b (c s t) h w': channel k = stack level k.
        let rearrange = Permute::new(&[0, 1, 5, 4, 2, 3]).reshape(&[1, 10, h, w]);
        let ev10 =
            n.g.op1("event_stack.rearrange", rearrange, &[event_stack])?;

        // Context encoder first: its full-resolution residual stage (three 64-channel maps live
        // at once) is the network's memory peak; run later, the 1/4 and 1/8 features of both
        // branches would be live on top of it (480x640: live peak 272 -> 246 MiB).
        let s = "stereo_matching_net";
        let (fmap4, fmap8) = encoder::context_encoder(&mut n, &format!("{s}.f_net_V"), image)?;
        dump.name(&mut n, fmap4, "stage.fnet_V.fmap4");
        dump.name(&mut n, fmap8, "stage.fnet_V.fmap8");

        // imgCMPStereo: frame + adapted voxel.
        let p = "image_modality_feat";
        let rv = adapter::reconstruction(&mut n, &format!("{p}.reconstration_net"), event_voxel)?;
        dump.name(&mut n, rv, "stage.img_branch.recon");
        let ff =
            encoder::feature_encoder(&mut n, &format!("{p}.stereo_matching_net.f_net_F"), image)?;
        let fe = encoder::feature_encoder(&mut n, &format!("{p}.stereo_matching_net.f_net_E"), rv)?;
        for (k, &t) in ff.iter().enumerate().skip(1) {
            dump.name(&mut n, t, &format!("stage.img_branch.enc_image.{k}"));
        }
        for (k, &t) in fe.iter().enumerate().skip(2) {
            dump.name(&mut n, t, &format!("stage.img_branch.enc_event.{k}"));
        }
        let dec = format!("{p}.stereo_matching_net.f_net_D");
        let (image4, image8) = encoder::feature_decoder(&mut n, &dec, ff[2], ff[3], ff[4])?;
        let (event4, event8) = encoder::feature_decoder(&mut n, &dec, fe[2], fe[3], fe[4])?;
        for (t, name) in [
            (image4, "image4"),
            (image8, "image8"),
            (event4, "event4"),
            (event8, "event8"),
        ] {
            dump.name(&mut n, t, &format!("stage.img_branch.{name}"));
        }

        // evCMPStereo: concentrated events + adapted frame.
        let p = "event_modality_feat";
        let conc = adapter::concentration(&mut n, &format!("{p}.concentration_net"), ev10)?;
        dump.name(&mut n, conc, "stage.ev_branch.concentration");
        let ri = adapter::reconstruction(&mut n, &format!("{p}.reconstration_net"), image)?;
        dump.name(&mut n, ri, "stage.ev_branch.recon");
        let ff = encoder::feature_encoder(&mut n, &format!("{p}.stereo_matching_net.f_net_F"), ri)?;
        let fe =
            encoder::feature_encoder(&mut n, &format!("{p}.stereo_matching_net.f_net_E"), conc)?;
        for (k, &t) in ff.iter().enumerate().skip(2) {
            dump.name(&mut n, t, &format!("stage.ev_branch.enc_image.{k}"));
        }
        for (k, &t) in fe.iter().enumerate().skip(2) {
            dump.name(&mut n, t, &format!("stage.ev_branch.enc_event.{k}"));
        }
        let dec = format!("{p}.stereo_matching_net.f_net_D");
        let (image4_, image8_) = encoder::feature_decoder(&mut n, &dec, ff[2], ff[3], ff[4])?;
        let (event4_, event8_) = encoder::feature_decoder(&mut n, &dec, fe[2], fe[3], fe[4])?;
        for (t, name) in [
            (image4_, "image4"),
            (image8_, "image8"),
            (event4_, "event4"),
            (event8_, "event8"),
        ] {
            dump.name(&mut n, t, &format!("stage.ev_branch.{name}"));
        }

        // Fusion head.
        let every_mask = opts.predictions || opts.dump;
        let mut predictions = Vec::new();

        // ---- stage 1: 1/8, D = 16 ----
        let (h8, w8) = (h / 8, w / 8);
        let v0 = volume::gwc(&mut n, "vol8.gwc.0", image8, event8, 16)?;
        let v1 = volume::gwc(&mut n, "vol8.gwc.1", image8_, event8_, 16)?;
        dump.name(&mut n, v0, "vol8.gwc.0");
        dump.name(&mut n, v1, "vol8.gwc.1");
        let p0 = n.g.op("geo8.pyr0", DispPyramid::new(2), &[v0])?;
        let p1 = n.g.op("geo8.pyr1", DispPyramid::new(2), &[v1])?;
        dump.name(&mut n, p0[1], "geo8.pyr0.l1");
        let net8 = n.slice("net8.slice", fmap8, 0, 128)?;
        let mut net8 = n.act("net8", net8, Act::Tanh)?;
        let inp8 = n.slice("inp8.slice", fmap8, 128, 128)?;
        let inp8 = n.act("inp8", inp8, Act::Relu)?;
        let mut disp8 = n.constant("disp8.init", Tensor::zeros(&[1, 1, h8, w8]));
        let ub1 = update::UpdateBlock::new(&mut n, &format!("{s}.update_block_stair1"))?;
        let lookup8 = Lookup::new(4, &[1.0, 1.0, 0.5, 0.5]);
        let mut up_last = None;
        for it in 0..ITERS {
            let tag = format!(".s8.{it}");
            let corr = n.g.op1(
                &format!("geo8{tag}"),
                lookup8.clone(),
                &[disp8, p0[0], p1[0], p0[1], p1[1]],
            )?;
            if it == 0 {
                dump.name(&mut n, corr, "geo8.iter0");
            }
            dump.name(&mut n, disp8, &format!("iter.s8.{it}.disp_in"));
            let last = it == ITERS - 1;
            let st = ub1.step(&mut n, &tag, net8, inp8, corr, disp8, last || every_mask)?;
            net8 = st.net;
            disp8 = st.disp;
            dump.name(&mut n, st.delta, &format!("iter.s8.{it}.delta"));
            dump.name(&mut n, st.disp, &format!("iter.s8.{it}.disp_out"));
            if it == 0 {
                dump.name(&mut n, st.motion, "iter.s8.0.motion");
                dump.name(&mut n, st.net, "iter.s8.0.net_out");
            }
            if last {
                dump.name(&mut n, st.net, &format!("iter.s8.{it}.net_out"));
            }
            if let Some(mask) = st.mask {
                if it == 0 {
                    dump.name(&mut n, mask, "iter.s8.0.mask");
                }
                let up =
                    n.g.op1(&format!("convex{tag}"), ConvexUp::new(4), &[disp8, mask])?;
                dump.name(&mut n, up, &format!("iter.s8.{it}.up4"));
                if opts.predictions {
                    let pred = n.g.op1(
                        &format!("iter.pred.{it:02}"),
                        BilinearAC {
                            out_h: h,
                            out_w: w,
                            scale: 2.0,
                        },
                        &[up],
                    )?;
                    predictions.push(pred);
                }
                if last {
                    up_last = Some(up);
                }
            }
        }
        let Some(up_last) = up_last else {
            bail!("internal: stage 1 produced no upsampled disparity")
        };

        // ---- stage 2: 1/4, D = 32 ----
        let (h4, w4) = (h / 4, w / 4);
        let g0 = volume::gwc(&mut n, "vol4.gwc.0", image4, event4, 32)?;
        let g1 = volume::gwc(&mut n, "vol4.gwc.1", image4_, event4_, 32)?;
        dump.name(&mut n, g0, "vol4.gwc.0");
        dump.name(&mut n, g1, "vol4.gwc.1");
        let geo = volume::aggregate(&mut n, g0, g1, &mut dump)?;
        let pyr = n.g.op("geo4.pyr", DispPyramid::new(3), &[geo])?;
        let net4 = n.slice("net4.slice", fmap4, 0, 128)?;
        let mut net4 = n.act("net4", net4, Act::Tanh)?;
        let inp4 = n.slice("inp4.slice", fmap4, 128, 128)?;
        let inp4 = n.act("inp4", inp4, Act::Relu)?;
        let mut disp4 = n.g.op1(
            "disp4.init",
            BilinearAC {
                out_h: h4,
                out_w: w4,
                scale: 0.5,
            },
            &[up_last],
        )?;
        let ub2 = update::UpdateBlock::new(&mut n, &format!("{s}.update_block_stair2"))?;
        let lookup4 = Lookup::new(4, &[1.0, 0.5, 0.25]);
        let mut disparity = None;
        for it in 0..ITERS {
            let tag = format!(".s4.{it}");
            dump.name(&mut n, disp4, &format!("iter.s4.{it}.disp_in"));
            let corr = n.g.op1(
                &format!("geo4{tag}"),
                lookup4.clone(),
                &[disp4, pyr[0], pyr[1], pyr[2]],
            )?;
            if it == 0 {
                dump.name(&mut n, corr, "geo4.iter0");
            }
            let last = it == ITERS - 1;
            let st = ub2.step(&mut n, &tag, net4, inp4, corr, disp4, last || every_mask)?;
            net4 = st.net;
            disp4 = st.disp;
            dump.name(&mut n, st.delta, &format!("iter.s4.{it}.delta"));
            dump.name(&mut n, st.disp, &format!("iter.s4.{it}.disp_out"));
            if it == 0 {
                dump.name(&mut n, st.motion, "iter.s4.0.motion");
                dump.name(&mut n, st.net, "iter.s4.0.net_out");
            }
            if let Some(mask) = st.mask {
                let up =
                    n.g.op1(&format!("convex{tag}"), ConvexUp::new(4), &[disp4, mask])?;
                dump.name(&mut n, up, &format!("iter.s4.{it}.up4"));
                if opts.predictions {
                    predictions.push(up);
                }
                if last {
                    disparity = Some(up);
                }
            }
        }
        let Some(disparity) = disparity else {
            bail!("internal: stage 2 produced no disparity")
        };
        dump.name(&mut n, disparity, "output.disparity");
        for (k, &p) in predictions.clone().iter().enumerate() {
            dump.name(&mut n, p, &format!("iter.pred.{k:02}"));
        }
        n.g.mark_output(disparity);
        for &p in &predictions {
            n.g.mark_output(p);
        }
        Ok(Model {
            graph: Arc::new(n.g),
            height: h,
            width: w,
            image,
            event_stack,
            event_voxel,
            disparity,
            predictions,
            dump: dump.entries,
        })
    }
}

/// Network inputs, in the official layouts.
pub struct Inputs {
    /// `[1,3,H,W]`, BGR, `2*u/255 - 1`.
    pub image: Tensor,
    /// `[1,1,H,W,1,10]`, values -1/0/+1 (mixed-density stacks).
    pub event_stack: Tensor,
    /// `[1,5,H,W]`, normalised voxel grid.
    pub event_voxel: Tensor,
}

#[derive(Default)]
pub struct Outputs {
    pub disparity: Tensor,
    pub predictions: Vec<Tensor>,
    /// Reference name -> tensor (when the model was built with `dump`).
    pub dump: BTreeMap<String, Tensor>,
}

/// A model compiled for a backend: weights uploaded and pipelines built once, then any number
/// of runs.
pub struct Runner {
    pub model: Model,
    pub program: Program,
}

impl Runner {
    pub fn new(backend: &Backend, model: Model) -> Result<Runner> {
        let program = Program::compile(backend, model.graph.clone(), CompileOptions::default())?;
        Ok(Runner { model, program })
    }

    /// Upload the three inputs (what [`Self::run`] does first).
    pub fn set_inputs(&mut self, inputs: &Inputs) -> Result<()> {
        let m = &self.model;
        self.program.set_input(m.image, &inputs.image)?;
        self.program.set_input(m.event_stack, &inputs.event_stack)?;
        self.program.set_input(m.event_voxel, &inputs.event_voxel)
    }

    pub fn run(&mut self, inputs: &Inputs) -> Result<Outputs> {
        self.set_inputs(inputs)?;
        let m = &self.model;
        let mut dump = BTreeMap::new();
        if m.dump.is_empty() {
            self.program.run()?;
        } else {
            let g = m.graph.clone();
            let entries = &m.dump;
            let want: Vec<TensorId> = entries
                .iter()
                .map(|(id, _)| *id)
                .filter(|&id| g.tensors[id.idx()].producer.is_some())
                .collect();
            self.program.run_observed(&want, &mut |id, t| {
                for (eid, name) in entries {
                    if *eid == id {
                        dump.insert(name.clone(), t.clone());
                    }
                }
            })?;
            for (id, name) in entries {
                if let crate::graph::TensorKind::Constant(c) = &g.tensors[id.idx()].kind {
                    dump.insert(name.clone(), c.as_ref().clone());
                }
            }
            dump.insert("input.image".into(), inputs.image.clone());
            dump.insert("input.event_stack".into(), inputs.event_stack.clone());
            dump.insert("input.event_voxel".into(), inputs.event_voxel.clone());
        }
        let disparity = self.program.read(m.disparity)?;
        let predictions = m
            .predictions
            .iter()
            .map(|&p| self.program.read(p))
            .collect::<Result<Vec<_>>>()?;
        Ok(Outputs {
            disparity,
            predictions,
            dump,
        })
    }
}

/// The block of the network a node belongs to (for per-stage timings), from its name.
pub fn stage_of(node: &str) -> &'static str {
    const TABLE: &[(&str, &str)] = &[
        (
            "image_modality_feat.reconstration_net",
            "imgCMP adapter (voxel -> frame)",
        ),
        (
            "image_modality_feat.stereo_matching_net.f_net_F",
            "imgCMP encoder (frame)",
        ),
        (
            "image_modality_feat.stereo_matching_net.f_net_E",
            "imgCMP encoder (adapted voxel)",
        ),
        (
            "image_modality_feat.stereo_matching_net.f_net_D",
            "imgCMP decoder x2",
        ),
        (
            "event_modality_feat.concentration_net",
            "evCMP concentration net",
        ),
        (
            "event_modality_feat.reconstration_net",
            "evCMP adapter (frame -> events)",
        ),
        (
            "event_modality_feat.stereo_matching_net.f_net_F",
            "evCMP encoder (adapted frame)",
        ),
        (
            "event_modality_feat.stereo_matching_net.f_net_E",
            "evCMP encoder (concentration)",
        ),
        (
            "event_modality_feat.stereo_matching_net.f_net_D",
            "evCMP decoder x2",
        ),
        ("stereo_matching_net.f_net_V", "context encoder"),
        ("stereo_matching_net.dres", "3-D aggregation"),
        ("stereo_matching_net.classif", "3-D aggregation"),
        ("stereo_matching_net.fused", "3-D aggregation"),
        ("vol8.", "cost volumes + pyramids"),
        ("vol4.", "cost volumes + pyramids"),
        ("geo8.pyr", "cost volumes + pyramids"),
        ("geo4.pyr", "cost volumes + pyramids"),
    ];
    if node.contains(".s8.") || node.starts_with("net8") || node.starts_with("inp8") {
        return "GRU stage 1/8 (6 iterations)";
    }
    if node.contains(".s4.")
        || node.starts_with("net4")
        || node.starts_with("inp4")
        || node.starts_with("disp4")
    {
        return "GRU stage 1/4 (6 iterations)";
    }
    TABLE
        .iter()
        .find(|(p, _)| node.starts_with(p))
        .map(|(_, s)| *s)
        .unwrap_or("other")
}
