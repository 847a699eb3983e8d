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
//! [`Model::build`] reads top to bottom like the network; the two refinement stages are one
//! [`refine`] called twice. The mask head runs only where its output is used (the last
//! iteration of each stage) unless all 12 predictions are requested; a dump observes the same
//! graph (taps, [`blocks::Net::tap`]); the dead 1/16 context branch is not built.

pub mod adapter;
pub mod blocks;
pub mod encoder;
pub mod update;
pub mod volume;

use crate::backend::Backend;
use crate::error::Result;
use crate::graph::{CompileOptions, Graph, Program, TensorId};
use crate::ops::{Act, BilinearAC, ConvexUp, DispPyramid, Lookup, Permute};
use crate::weights::Weights;
use crate::{bail, Tensor};
use blocks::{Net, Path};
use std::collections::BTreeMap;
use std::sync::Arc;

/// Iterations per stage (hard-coded in the official code).
pub const ITERS: usize = 6;

#[derive(Clone, Debug, Default)]
pub struct ModelOptions {
    /// Compute and return all 12 predictions (needs the mask head every iteration).
    pub predictions: bool,
    /// Return the stage tensors under the names of the official code's per-stage dump (the
    /// reference tensors' manifest, `../shared/reference/manifest.json` outside this
    /// repository), observed while running; the graph is the same either way.
    pub dump: bool,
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
    /// Reference-named stage tensors to observe (when dumping). One tensor may carry several
    /// reference names (iteration k's `disp_out` is iteration k+1's `disp_in`).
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

/// One CMP sub-network's features (spec T3-T5): `f_net_F` on the frame-like input and
/// `f_net_E` on the event-like one, both decoded by the shared `f_net_D`.
struct Features {
    image4: TensorId,
    image8: TensorId,
    event4: TensorId,
    event8: TensorId,
}

/// The stage tags of one branch: (frame encoder, event encoder, decoder).
type BranchStages = [&'static str; 3];

/// `stereo_matching_net` of a CMP branch at `p` on `(frame, events)`; `tap` is the branch's
/// reference name (`img_branch`, `ev_branch`).
fn cmp_features(
    n: &mut Net,
    p: &Path,
    frame: TensorId,
    events: TensorId,
    stages: BranchStages,
    tap: &str,
) -> Result<Features> {
    n.stage(stages[0]);
    let ff = encoder::feature_encoder(n, &p.pp("f_net_F"), frame)?;
    n.stage(stages[1]);
    let fe = encoder::feature_encoder(n, &p.pp("f_net_E"), events)?;
    for k in 1..ff.len() {
        n.tap(ff[k], format!("stage.{tap}.enc_image.{k}"));
        n.tap(fe[k], format!("stage.{tap}.enc_event.{k}"));
    }
    n.stage(stages[2]);
    let dec = p.pp("f_net_D");
    let (image4, image8) = encoder::feature_decoder(n, &dec, ff[2], ff[3], ff[4])?;
    let (event4, event8) = encoder::feature_decoder(n, &dec, fe[2], fe[3], fe[4])?;
    let f = Features {
        image4,
        image8,
        event4,
        event8,
    };
    for (t, name) in [
        (f.image4, "image4"),
        (f.image8, "image8"),
        (f.event4, "event4"),
        (f.event8, "event8"),
    ] {
        n.tap(t, format!("stage.{tap}.{name}"));
    }
    Ok(f)
}

/// One refinement stage's inputs (spec §3.7).
struct Stage {
    /// 8 or 4, as in the names `s8`, `geo8`, `iter.s8.k`.
    scale: usize,
    tag: &'static str,
    /// The update block (`update_block_stair1` / `2`).
    block: Path,
    /// Context features: hidden state `tanh(channels 0..128)`, input `relu(128..256)`.
    fmap: TensorId,
    lookup: Lookup,
    /// The lookup's geometry volumes (its inputs after the disparity).
    volumes: Vec<TensorId>,
    /// Where the disparity starts.
    start: Start,
    /// How an iteration's x4 disparity reaches full resolution for the predictions.
    to_full: Option<BilinearAC>,
}

/// A stage's initial disparity.
enum Start {
    /// Zeros (stage 1).
    Zero,
    /// The given x4 disparity at half its value and size (stage 2 from stage 1's 1/2 map).
    Half(TensorId),
}

/// What a stage gives: the last iteration's x4 disparity, and every iteration's at full
/// resolution when predictions are wanted.
struct Refined {
    up: TensorId,
    predictions: Vec<TensorId>,
}

/// [`ITERS`] iterations of lookup -> update block -> disparity step; an iteration's result is
/// upsampled x4 by the convex mask where it is used (the last iteration, or every one with
/// `predictions`).
fn refine(n: &mut Net, st: Stage, predictions: bool) -> Result<Refined> {
    n.stage(st.tag);
    let (sc, tag) = (st.scale, format!("s{}", st.scale));
    let net = n.slice(format!("net{sc}.slice"), st.fmap, 0, 128)?;
    let mut net = n.act(format!("net{sc}"), net, Act::Tanh)?;
    let inp = n.slice(format!("inp{sc}.slice"), st.fmap, 128, 128)?;
    let inp = n.act(format!("inp{sc}"), inp, Act::Relu)?;
    let [_, _, hs, ws] = n.g.shape(st.fmap)[..] else {
        bail!(
            "internal: context features of rank {}",
            n.g.shape(st.fmap).len()
        )
    };
    let mut disp = match st.start {
        Start::Zero => n.constant(&format!("disp{sc}.init"), Tensor::zeros(&[1, 1, hs, ws])),
        Start::Half(up) => {
            let half = BilinearAC {
                out_h: hs,
                out_w: ws,
                scale: 0.5,
            };
            n.g.op1(&format!("disp{sc}.init"), half, &[up])?
        }
    };
    let block = update::UpdateBlock::new(n, &st.block)?;
    let mut out = Refined {
        up: disp,
        predictions: Vec::new(),
    };
    for it in 0..ITERS {
        let suffix = format!(".{tag}.{it}");
        let name = |what: &str| format!("iter.{tag}.{it}.{what}");
        let mut ins = vec![disp];
        ins.extend(&st.volumes);
        let corr =
            n.g.op1(&format!("geo{sc}{suffix}"), st.lookup.clone(), &ins)?;
        if it == 0 {
            n.tap(corr, format!("geo{sc}.iter0"));
        }
        n.tap(disp, name("disp_in"));
        let last = it == ITERS - 1;
        let s = block.step(n, &suffix, net, inp, corr, disp, last || predictions)?;
        n.tap(s.delta, name("delta"));
        n.tap(s.disp, name("disp_out"));
        if it == 0 {
            n.tap(s.motion, name("motion"));
        }
        if it == 0 || last {
            n.tap(s.net, name("net_out"));
        }
        (net, disp) = (s.net, s.disp);
        let Some(mask) = s.mask else { continue };
        if it == 0 {
            n.tap(mask, name("mask"));
        }
        let up =
            n.g.op1(&format!("convex{suffix}"), ConvexUp::new(4), &[disp, mask])?;
        n.tap(up, name("up4"));
        if predictions {
            out.predictions.push(match &st.to_full {
                Some(b) => n.g.op1(&name("pred"), b.clone(), &[up])?,
                None => up,
            });
        }
        if last {
            out.up = up;
        }
    }
    Ok(out)
}

impl Model {
    pub fn build(weights: &Weights, h: usize, w: usize, opts: &ModelOptions) -> Result<Model> {
        check_size(h, w)?;
        let mut n = Net::new(weights);
        let image = n.g.input("input.image", &[1, 3, h, w]);
        let event_stack = n.g.input("input.event_stack", &[1, 1, h, w, 1, 10]);
        let event_voxel = n.g.input("input.event_voxel", &[1, 5, h, w]);
        n.stage("inputs (event stack rearrange)");
        // 'b c h w t s -> b (c s t) h w': channel k = stack level k.
        let rearrange = Permute::new(&[0, 1, 5, 4, 2, 3]).reshape(&[1, 10, h, w]);
        let ev10 =
            n.g.op1("event_stack.rearrange", rearrange, &[event_stack])?;

        // Context encoder first: its full-resolution residual stage (three 64-channel maps live
        // at once) is the network's memory peak; run later, the 1/4 and 1/8 features of both
        // branches would be live on top of it (480x640: live peak 272 -> 246 MiB).
        let s = Path::root("stereo_matching_net");
        n.stage("context encoder");
        let (fmap4, fmap8) = encoder::context_encoder(&mut n, &s.pp("f_net_V"), image)?;
        n.tap(fmap4, "stage.fnet_V.fmap4");
        n.tap(fmap8, "stage.fnet_V.fmap8");

        // imgCMPStereo: the frame, and the voxel grid adapted to a pseudo frame.
        let p = Path::root("image_modality_feat");
        n.stage("imgCMP adapter (voxel -> frame)");
        let rv = adapter::reconstruction(&mut n, &p.pp("reconstration_net"), event_voxel)?;
        n.tap(rv, "stage.img_branch.recon");
        let img_stages = [
            "imgCMP encoder (frame)",
            "imgCMP encoder (adapted voxel)",
            "imgCMP decoder x2",
        ];
        let img = cmp_features(
            &mut n,
            &p.pp("stereo_matching_net"),
            image,
            rv,
            img_stages,
            "img_branch",
        )?;

        // evCMPStereo: the concentrated event stacks, and the frame adapted to pseudo events.
        let p = Path::root("event_modality_feat");
        n.stage("evCMP concentration net");
        let conc = adapter::concentration(&mut n, &p.pp("concentration_net"), ev10)?;
        n.tap(conc, "stage.ev_branch.concentration");
        n.stage("evCMP adapter (frame -> events)");
        let ri = adapter::reconstruction(&mut n, &p.pp("reconstration_net"), image)?;
        n.tap(ri, "stage.ev_branch.recon");
        let ev_stages = [
            "evCMP encoder (adapted frame)",
            "evCMP encoder (concentration)",
            "evCMP decoder x2",
        ];
        let ev = cmp_features(
            &mut n,
            &p.pp("stereo_matching_net"),
            ri,
            conc,
            ev_stages,
            "ev_branch",
        )?;

        // Stage 1 (1/8, D = 16): a gwc volume per branch, a 2-level pyramid of each.
        n.stage("cost volumes + pyramids");
        let v0 = volume::gwc(&mut n, "vol8.gwc.0", img.image8, img.event8, 16)?;
        let v1 = volume::gwc(&mut n, "vol8.gwc.1", ev.image8, ev.event8, 16)?;
        n.tap(v0, "vol8.gwc.0");
        n.tap(v1, "vol8.gwc.1");
        let p0 = n.g.op("geo8.pyr0", DispPyramid::new(2), &[v0])?;
        let p1 = n.g.op("geo8.pyr1", DispPyramid::new(2), &[v1])?;
        n.tap(p0[1], "geo8.pyr0.l1");
        let stage1 = Stage {
            scale: 8,
            tag: "GRU stage 1/8 (6 iterations)",
            block: s.pp("update_block_stair1"),
            fmap: fmap8,
            lookup: Lookup::new(4, &[1.0, 1.0, 0.5, 0.5]),
            volumes: vec![p0[0], p1[0], p0[1], p1[1]],
            start: Start::Zero,
            to_full: Some(BilinearAC {
                out_h: h,
                out_w: w,
                scale: 2.0,
            }),
        };
        let s8 = refine(&mut n, stage1, opts.predictions)?;

        // Stage 2 (1/4, D = 32): the aggregated 3-D volume, a 3-level pyramid, starting from
        // stage 1's disparity halved.
        n.stage("cost volumes + pyramids");
        let g0 = volume::gwc(&mut n, "vol4.gwc.0", img.image4, img.event4, 32)?;
        let g1 = volume::gwc(&mut n, "vol4.gwc.1", ev.image4, ev.event4, 32)?;
        n.tap(g0, "vol4.gwc.0");
        n.tap(g1, "vol4.gwc.1");
        n.stage("3-D aggregation");
        let geo = volume::aggregate(&mut n, &s, g0, g1)?;
        n.stage("cost volumes + pyramids");
        let pyr = n.g.op("geo4.pyr", DispPyramid::new(3), &[geo])?;
        let stage2 = Stage {
            scale: 4,
            tag: "GRU stage 1/4 (6 iterations)",
            block: s.pp("update_block_stair2"),
            fmap: fmap4,
            lookup: Lookup::new(4, &[1.0, 0.5, 0.25]),
            volumes: pyr,
            start: Start::Half(s8.up),
            to_full: None,
        };
        let s4 = refine(&mut n, stage2, opts.predictions)?;

        let disparity = s4.up;
        n.tap(disparity, "output.disparity");
        let predictions: Vec<TensorId> = s8.predictions.into_iter().chain(s4.predictions).collect();
        for (k, &p) in predictions.iter().enumerate() {
            n.tap(p, format!("iter.pred.{k:02}"));
        }
        n.g.mark_output(disparity);
        for &p in &predictions {
            n.g.mark_output(p);
        }
        let dump = if opts.dump {
            n.taps().to_vec()
        } else {
            Vec::new()
        };
        Ok(Model {
            graph: Arc::new(n.g),
            height: h,
            width: w,
            image,
            event_stack,
            event_voxel,
            disparity,
            predictions,
            dump,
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
        Self::with_options(backend, model, CompileOptions::default())
    }

    /// [`Runner::new`] with compile options (e.g. the kernel policy).
    pub fn with_options(backend: &Backend, model: Model, opts: CompileOptions) -> Result<Runner> {
        let program = Program::compile(backend, model.graph.clone(), opts)?;
        Ok(Runner { model, program })
    }

    /// Upload the three inputs (what [`Self::run`] does first).
    pub fn set_inputs(&mut self, inputs: &Inputs) -> Result<()> {
        let m = &self.model;
        self.program.set_input(m.image, &inputs.image)?;
        self.program.set_input(m.event_stack, &inputs.event_stack)?;
        self.program.set_input(m.event_voxel, &inputs.event_voxel)
    }

    /// [`Self::set_inputs`], moving the tensors into the program where it keeps them on the
    /// host (the CPU backend: no second copy).
    pub fn set_inputs_owned(&mut self, inputs: Inputs) -> Result<()> {
        let m = &self.model;
        self.program.set_input_owned(m.image, inputs.image)?;
        self.program
            .set_input_owned(m.event_stack, inputs.event_stack)?;
        self.program
            .set_input_owned(m.event_voxel, inputs.event_voxel)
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
