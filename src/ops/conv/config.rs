//! The GPU configuration of one convolution, as a value: which kernel and with which tile
//! ([`ConvConfig`]), chosen per convolution shape ([`ConvShape`]) from the adapter's class
//! ([`AdapterClass`], defaults in [`ConvConfig::default_for`]) unless a `bicmp tune` cache
//! ([`crate::tune::TuneTable`], passed in `CompileOptions::tuning`) names a measured winner
//! ([`choose`]: the one place the choice is made).
//!
//! Every configuration accumulates every output in the same order (taps outer, input
//! channels inner, one accumulator per output), so all of them give the same bits; the
//! candidates ([`candidates`]) only differ in how work and loads are spread.

use super::{packed_cout, sg_tile, Geo};
use crate::gpu::{AdapterClass, Gpu, Kernel, KernelFamily, Kernels};
use crate::graph::Encoder;

/// Staging depth (input channels per workgroup-memory stage) of the tiled kernel by default.
const TILED_BK: usize = 8;
/// Invocations per workgroup of the subgroup kernel by default.
const SG_NT: usize = 64;

/// The geometry that identifies a convolution for tuning: everything its speed depends on
/// (the epilogue aside).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct ConvShape {
    /// The k3 s2 p1 op1 ConvTranspose3d (then `i` is its input, `k`, `s`, `p` unused).
    pub transposed: bool,
    pub n: usize,
    pub cin: usize,
    pub cout: usize,
    pub i: [usize; 3],
    pub k: [usize; 3],
    pub s: [usize; 3],
    pub p: [usize; 3],
}

fn dims(v: &[usize; 3]) -> String {
    format!("{}x{}x{}", v[0], v[1], v[2])
}

fn parse_dims(s: &str) -> Option<[usize; 3]> {
    let v: Vec<usize> = s
        .split('x')
        .map(|d| d.parse().ok())
        .collect::<Option<_>>()?;
    v.try_into().ok()
}

impl ConvShape {
    pub(crate) fn of(g: &Geo, transposed: bool) -> ConvShape {
        ConvShape {
            transposed,
            n: g.n,
            cin: g.cin,
            cout: g.cout,
            i: g.i,
            k: g.k,
            s: g.s,
            p: g.p,
        }
    }

    /// The key of the shape in a tuning cache, e.g. `conv n1 ci3 co32 i1x48x64 k1x3x3 s1x2x2
    /// p0x1x1` or `convt n1 ci64 co32 i6x12x16`.
    pub fn key(&self) -> String {
        if self.transposed {
            return format!(
                "convt n{} ci{} co{} i{}",
                self.n,
                self.cin,
                self.cout,
                dims(&self.i)
            );
        }
        format!(
            "conv n{} ci{} co{} i{} k{} s{} p{}",
            self.n,
            self.cin,
            self.cout,
            dims(&self.i),
            dims(&self.k),
            dims(&self.s),
            dims(&self.p)
        )
    }

    /// The inverse of [`ConvShape::key`].
    pub fn parse(key: &str) -> Option<ConvShape> {
        let mut it = key.split(' ');
        let transposed = match it.next()? {
            "conv" => false,
            "convt" => true,
            _ => return None,
        };
        let mut num = |p: &str| it.next()?.strip_prefix(p)?.parse::<usize>().ok();
        let (n, cin, cout) = (num("n")?, num("ci")?, num("co")?);
        let mut tri = |p: &str| parse_dims(it.next()?.strip_prefix(p)?);
        let i = tri("i")?;
        let (k, s, p) = if transposed {
            ([3; 3], [2; 3], [1; 3])
        } else {
            (tri("k")?, tri("s")?, tri("p")?)
        };
        if it.next().is_some() {
            return None;
        }
        let sh = ConvShape {
            transposed,
            n,
            cin,
            cout,
            i,
            k,
            s,
            p,
        };
        (sh.key() == key).then_some(sh)
    }
}

/// The kernel and tile of one convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ConvConfig {
    /// `shaders/conv_sg.wgsl`, no staging: `4 bq` output channels of `rn` positions per
    /// invocation (`4 bq rn` accumulators), `nt` invocations per workgroup; the weights are
    /// vec4 loads broadcast from the first `bq` lanes (needs subgroups of at least `bq`).
    Subgroup { bq: usize, rn: usize, nt: usize },
    /// `shaders/conv.wgsl`, workgroup-memory staging of `bk` input channels per stage:
    /// `tm x tn` invocations, each `4 rq` output channels x `4 cq` positions (`16 rq cq`
    /// accumulators); `w4`: the weight tile is loaded as vec4s.
    Tiled {
        tm: usize,
        tn: usize,
        rq: usize,
        cq: usize,
        bk: usize,
        w4: bool,
    },
}

impl ConvConfig {
    pub fn family(&self) -> KernelFamily {
        match self {
            ConvConfig::Subgroup { .. } => KernelFamily::Subgroup,
            ConvConfig::Tiled { .. } => KernelFamily::Portable,
        }
    }

    /// The configuration as a cache writes it, e.g. `tiled tm8 tn16 rq2 cq2 bk16 w4` or
    /// `subgroup bq8 rn1 nt64`.
    pub fn name(&self) -> String {
        match *self {
            ConvConfig::Subgroup { bq, rn, nt } => format!("subgroup bq{bq} rn{rn} nt{nt}"),
            ConvConfig::Tiled {
                tm,
                tn,
                rq,
                cq,
                bk,
                w4,
            } => format!(
                "tiled tm{tm} tn{tn} rq{rq} cq{cq} bk{bk} {}",
                if w4 { "w4" } else { "w1" }
            ),
        }
    }

    /// The inverse of [`ConvConfig::name`] (any values; [`ConvConfig::check`] validates).
    pub fn parse(s: &str) -> Option<ConvConfig> {
        let mut it = s.split(' ');
        let kind = it.next()?;
        let mut num = |p: &str| {
            it.next()?
                .strip_prefix(p)?
                .parse::<usize>()
                .ok()
                .filter(|&v| v > 0 && v <= 1024)
        };
        let c = match kind {
            "subgroup" => ConvConfig::Subgroup {
                bq: num("bq")?,
                rn: num("rn")?,
                nt: num("nt")?,
            },
            "tiled" => {
                let (tm, tn, rq, cq, bk) =
                    (num("tm")?, num("tn")?, num("rq")?, num("cq")?, num("bk")?);
                let w4 = match it.next()? {
                    "w4" => true,
                    "w1" => false,
                    _ => return None,
                };
                ConvConfig::Tiled {
                    tm,
                    tn,
                    rq,
                    cq,
                    bk,
                    w4,
                }
            }
            _ => return None,
        };
        (it.next().is_none() && c.name() == s).then_some(c)
    }

    /// Accumulators per invocation.
    pub fn accumulators(&self) -> usize {
        match *self {
            ConvConfig::Subgroup { bq, rn, .. } => 4 * bq * rn,
            ConvConfig::Tiled { rq, cq, .. } => 16 * rq * cq,
        }
    }

    /// Invocations per workgroup.
    pub fn invocations(&self) -> usize {
        match *self {
            ConvConfig::Subgroup { nt, .. } => nt,
            ConvConfig::Tiled { tm, tn, .. } => tm * tn,
        }
    }

    /// (output channels, output positions) of one workgroup.
    pub(crate) fn block(&self) -> (usize, usize) {
        match *self {
            ConvConfig::Subgroup { bq, rn, nt } => (4 * bq, nt * rn),
            ConvConfig::Tiled { tm, tn, rq, cq, .. } => (4 * tm * rq, 4 * tn * cq),
        }
    }

    /// B-tile columns each invocation of the tiled kernel loads (`CPT` in conv.wgsl).
    fn cpt(&self) -> usize {
        let (_, bn) = self.block();
        (bn / self.invocations()).max(1)
    }

    /// Workgroup-memory bytes.
    pub fn workgroup_bytes(&self) -> usize {
        match *self {
            ConvConfig::Subgroup { .. } => 0,
            ConvConfig::Tiled { bk, .. } => {
                let (bm, bn) = self.block();
                4 * bk * (bm + bn)
            }
        }
    }

    /// Whether this configuration runs correctly for `cout` output channels on an adapter
    /// with these limits and (for the subgroup kernel) subgroups of at least `lanes` lanes;
    /// the reason when not.
    pub fn check(
        &self,
        cout: usize,
        lanes: Option<u32>,
        limits: &wgpu::Limits,
    ) -> std::result::Result<(), String> {
        let nt = self.invocations();
        let max_nt = (limits.max_compute_invocations_per_workgroup as usize)
            .min(crate::gpu::shaders::MAX_INVOCATIONS as usize)
            .min(limits.max_compute_workgroup_size_x as usize);
        if nt == 0 || nt > max_nt {
            return Err(format!("{nt} invocations (at most {max_nt})"));
        }
        let max_wg = (limits.max_compute_workgroup_storage_size as usize)
            .min(crate::gpu::shaders::MAX_WORKGROUP_BYTES as usize);
        if self.workgroup_bytes() > max_wg {
            return Err(format!(
                "{} bytes of workgroup memory (at most {max_wg})",
                self.workgroup_bytes()
            ));
        }
        let acc = self.accumulators();
        if !(4..=64).contains(&acc) {
            return Err(format!("{acc} accumulators (4 to 64)"));
        }
        match *self {
            ConvConfig::Subgroup { bq, rn, .. } => {
                let Some(lanes) = lanes else {
                    return Err("the subgroup kernel on an adapter without usable subgroups".into());
                };
                if !bq.is_power_of_two() || bq > 8 || bq as u32 > lanes {
                    return Err(format!(
                        "bq {bq}: broadcasts from lanes a {lanes}-lane subgroup lacks (or over 8)"
                    ));
                }
                if packed_cout(cout) % (4 * bq) != 0 {
                    return Err(format!(
                        "bq {bq} does not divide the packed {} channels",
                        packed_cout(cout)
                    ));
                }
                if rn > 16 {
                    return Err(format!("rn {rn} (at most 16)"));
                }
                Ok(())
            }
            ConvConfig::Tiled { rq, cq, bk, .. } => {
                // What conv.wgsl's load pattern assumes (LW, KSTEP and RPC there).
                let (_, bn) = self.block();
                let cpt = self.cpt();
                if rq > 4 || cq > 4 || bn % cpt != 0 {
                    return Err("tile out of range".into());
                }
                let lw = bn / cpt;
                if nt % lw != 0 || bk % (nt / lw) != 0 || bk > 32 {
                    return Err(format!(
                        "{nt} invocations cannot load a {bk}x{bn} B tile evenly"
                    ));
                }
                Ok(())
            }
        }
    }

    /// The kernel with this configuration's defines.
    pub(crate) fn kernel(&self, transposed: bool) -> Kernel {
        let k = match *self {
            ConvConfig::Subgroup { bq, rn, nt } => Kernel::new("conv_sg.wgsl", "main")
                .define("BQ", bq as i64)
                .define("RN", rn as i64)
                .define("NT", nt as i64),
            ConvConfig::Tiled {
                tm,
                tn,
                rq,
                cq,
                bk,
                w4,
            } => Kernel::new("conv.wgsl", "main")
                .define("TM", tm as i64)
                .define("TN", tn as i64)
                .define("RQ", rq as i64)
                .define("CQ", cq as i64)
                .define("CPT", self.cpt() as i64)
                .define("BK", bk as i64)
                .define("W4", w4 as i64)
                .define("W1", !w4 as i64),
        };
        k.define("TRANSPOSED", transposed as i64)
    }

    fn tiled(tm: usize, tn: usize, rq: usize, cq: usize, bk: usize, w4: bool) -> ConvConfig {
        ConvConfig::Tiled {
            tm,
            tn,
            rq,
            cq,
            bk,
            w4,
        }
    }

    /// The default for `cout` output channels on an adapter of `class` under the resolved
    /// policy `k` (its `subgroup_lanes` decide the family). Narrow layers get narrow tiles so
    /// that the 8- and 16-channel convolutions don't waste most of a tile.
    ///
    /// - Software adapters (lavapipe, where these were measured): the subgroup kernel with 32
    ///   accumulators (its `bq` weight vec4s broadcast from the first `bq` lanes: on narrower
    ///   subgroups `bq` shrinks and `rn` grows), or tiles of 32 to 64 accumulators with
    ///   scalar weight loads (it gathers loads lane by lane, so what counts is how many
    ///   multiply-adds each load feeds).
    /// - Discrete GPUs (unmeasured: what is known of them): 128-invocation workgroups, 64x128
    ///   tiles of 64 accumulators per invocation for wide layers, vec4 weight loads and
    ///   16-channel staging where the workgroup memory allows; the subgroup kernel, when
    ///   asked for, with 64 accumulators in 128-invocation workgroups.
    /// - Integrated and other GPUs (unmeasured): 128 invocations, 32 accumulators (smaller
    ///   register files), vec4 weight loads, 8-channel staging.
    pub fn default_for(class: AdapterClass, k: Kernels, cout: usize) -> ConvConfig {
        let t = ConvConfig::tiled;
        if let Some(lanes) = k.subgroup_lanes.filter(|&l| l >= 4) {
            let (bm, rn) = sg_tile(cout);
            let bq = (bm / 4).min(lanes as usize);
            let rn = rn * (bm / 4) / bq;
            return match class {
                AdapterClass::Software => ConvConfig::Subgroup { bq, rn, nt: SG_NT },
                c if c.is_discrete() => ConvConfig::Subgroup {
                    bq,
                    rn: 2 * rn,
                    nt: 128,
                },
                _ => ConvConfig::Subgroup { bq, rn, nt: 128 },
            };
        }
        match class {
            AdapterClass::Software => match cout {
                0..=8 => t(1, 64, 2, 1, TILED_BK, false),
                9..=16 => t(2, 64, 2, 1, TILED_BK, false),
                17..=32 => t(4, 64, 2, 1, TILED_BK, false),
                33..=64 => t(8, 32, 2, 1, TILED_BK, false),
                _ => t(16, 16, 2, 2, TILED_BK, false),
            },
            c if c.is_discrete() => match cout {
                0..=8 => t(2, 64, 1, 1, 8, true),
                9..=16 => t(2, 64, 2, 1, 8, true),
                17..=32 => t(4, 32, 2, 2, 8, true),
                _ => t(8, 16, 2, 2, 16, true),
            },
            _ => match cout {
                0..=8 => t(2, 64, 1, 1, 8, true),
                9..=16 => t(2, 64, 2, 1, 8, true),
                17..=32 => t(4, 32, 2, 1, 8, true),
                _ => t(8, 16, 2, 1, 8, true),
            },
        }
    }
}

/// Every configuration `bicmp tune` times for `cout` output channels in `family` (Portable:
/// the tiled kernel; Subgroup: the subgroup kernel, on subgroups of at least `lanes`), valid
/// on an adapter with `limits` ([`ConvConfig::check`]). Tile shapes per channel band (no
/// tile much wider than the layer; every class's default among them), each with scalar or
/// vec4 weight loads and 8- or 16-channel staging; subgroup tiles of the two widest channel
/// blocks with 32 or 64 accumulators in 64 or 128 invocations.
pub fn candidates(
    family: KernelFamily,
    cout: usize,
    lanes: Option<u32>,
    limits: &wgpu::Limits,
) -> Vec<ConvConfig> {
    let mut out = Vec::new();
    match family {
        KernelFamily::Subgroup => {
            // The widest channel block the packed layout allows and half of it; 32 or 64
            // accumulators; 64 or 128 invocations.
            let bq_max = (sg_tile(cout).0 / 4).min(8);
            for bq in [bq_max, bq_max / 2] {
                for acc in [32, 64] {
                    for nt in [64, 128] {
                        if bq >= 2 {
                            out.push(ConvConfig::Subgroup {
                                bq,
                                rn: acc / (4 * bq),
                                nt,
                            });
                        }
                    }
                }
            }
        }
        _ => {
            // (tm, tn, rq, cq): the defaults of every class (software, discrete, integrated)
            // and one or two more per band.
            let shapes: &[(usize, usize, usize, usize)] = match cout {
                0..=8 => &[(1, 64, 2, 1), (2, 64, 1, 1), (2, 32, 1, 2)],
                9..=16 => &[(2, 64, 2, 1), (4, 32, 1, 2), (2, 32, 2, 2)],
                17..=32 => &[(4, 64, 2, 1), (4, 32, 2, 2), (4, 32, 2, 1), (4, 16, 2, 2)],
                33..=64 => &[(8, 32, 2, 1), (8, 16, 2, 2), (8, 16, 2, 1), (8, 8, 2, 2)],
                _ => &[
                    (16, 16, 2, 2),
                    (8, 16, 2, 2),
                    (8, 16, 2, 1),
                    (16, 8, 2, 2),
                    (4, 32, 2, 2),
                ],
            };
            for &(tm, tn, rq, cq) in shapes {
                for (bk, w4) in [(8, false), (8, true), (16, true)] {
                    out.push(ConvConfig::tiled(tm, tn, rq, cq, bk, w4));
                }
            }
        }
    }
    out.retain(|c| c.check(cout, lanes, limits).is_ok());
    out
}

/// The families a program compiled under `k` may use for a convolution, with the subgroup
/// width each needs: the policy's own family, and under `--kernels auto` both where the
/// adapter's subgroups serve the subgroup kernels (a tuning cache may pick either).
pub(crate) fn allowed_families(
    gpu: &Gpu,
    policy: KernelFamily,
    k: Kernels,
) -> Vec<(KernelFamily, Option<u32>)> {
    match (policy, k.subgroup_lanes) {
        (KernelFamily::Auto, _) => {
            let mut v = vec![(KernelFamily::Portable, None)];
            if let Ok(l) = gpu.subgroup_support() {
                v.push((KernelFamily::Subgroup, Some(l)));
            }
            v
        }
        (_, Some(l)) => vec![(KernelFamily::Subgroup, Some(l))],
        (_, None) => vec![(KernelFamily::Portable, None)],
    }
}

/// The configuration of the convolution `shape` in the program being recorded: the tuning
/// cache's fastest valid entry among the families the policy allows, else the class
/// default. Records the choice in the encoder (`bicmp` reports how many shapes were tuned).
pub(crate) fn choose(enc: &mut Encoder<'_>, shape: &ConvShape) -> ConvConfig {
    let k = enc.kernels();
    let gpu = enc.gpu();
    let mut best: Option<(f64, ConvConfig)> = None;
    if let Some(t) = enc.tuning() {
        let key = shape.key();
        for (fam, lanes) in allowed_families(gpu, enc.policy().family, k) {
            if let Some(e) = t.get(&key, fam) {
                let ok = e.config.family() == fam
                    && e.config.check(shape.cout, lanes, &gpu.limits).is_ok();
                if ok && best.is_none_or(|(s, _)| e.seconds < s) {
                    best = Some((e.seconds, e.config));
                }
            }
        }
    }
    let tuned = best.is_some();
    let cfg = best
        .map(|(_, c)| c)
        .unwrap_or_else(|| ConvConfig::default_for(gpu.class(), k, shape.cout));
    enc.note_conv(shape.key(), tuned);
    cfg
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::Precision;

    fn limits() -> wgpu::Limits {
        wgpu::Limits::default()
    }

    const CLASSES: [AdapterClass; 7] = [
        AdapterClass::Software,
        AdapterClass::DiscreteNvidia,
        AdapterClass::DiscreteAmd,
        AdapterClass::DiscreteOther,
        AdapterClass::IntegratedIntel,
        AdapterClass::Apple,
        AdapterClass::IntegratedOther,
    ];

    /// Every default of every class, at every subgroup width the policy can resolve to, is a
    /// valid configuration under WebGPU's default limits and one of the tuning candidates
    /// (so `bicmp tune` always times the default it compares against); narrow layers get
    /// narrow tiles.
    #[test]
    fn defaults_are_valid_candidates_for_every_class() {
        for class in CLASSES {
            for lanes in [
                None,
                Some(4u32),
                Some(8),
                Some(16),
                Some(32),
                Some(64),
                Some(128),
            ] {
                let k = Kernels {
                    subgroup_lanes: lanes,
                    precision: Precision::F32,
                };
                for cout in [1, 7, 8, 9, 16, 17, 32, 33, 64, 65, 96, 130, 1000] {
                    let c = ConvConfig::default_for(class, k, cout);
                    let what = format!("{class:?} lanes {lanes:?} cout {cout}: {}", c.name());
                    c.check(cout, lanes, &limits())
                        .unwrap_or_else(|e| panic!("{what}: {e}"));
                    assert!(
                        candidates(c.family(), cout, lanes, &limits()).contains(&c),
                        "{what}: not a candidate"
                    );
                    assert!(
                        c.block().0 <= 8usize.max(2 * cout.next_power_of_two()),
                        "{what}"
                    );
                    if let ConvConfig::Subgroup { bq, .. } = c {
                        assert!(bq as u32 <= lanes.unwrap(), "{what}");
                    }
                }
            }
        }
        // On lavapipe the defaults are the ones measured there (unchanged kernels).
        let sw = |cout| ConvConfig::default_for(AdapterClass::Software, Kernels::PORTABLE, cout);
        assert_eq!(sw(64), ConvConfig::tiled(8, 32, 2, 1, 8, false));
        assert_eq!(sw(128), ConvConfig::tiled(16, 16, 2, 2, 8, false));
        // Discrete: larger tiles, vec4 loads, 64 accumulators for wide layers.
        let d = ConvConfig::default_for(AdapterClass::DiscreteNvidia, Kernels::PORTABLE, 128);
        assert_eq!(
            (d.accumulators(), d.invocations(), d.block()),
            (64, 128, (64, 128))
        );
        assert!(matches!(d, ConvConfig::Tiled { w4: true, .. }));
    }

    /// Every candidate is valid, the lists are short enough to time (`bicmp tune`), and
    /// both spellings round-trip.
    #[test]
    fn candidates_are_valid_and_round_trip() {
        for (fam, lanes) in [
            (KernelFamily::Portable, None),
            (KernelFamily::Subgroup, Some(4)),
            (KernelFamily::Subgroup, Some(8)),
            (KernelFamily::Subgroup, Some(32)),
        ] {
            for cout in [1, 8, 9, 16, 17, 32, 33, 64, 65, 128, 1000] {
                let c = candidates(fam, cout, lanes, &limits());
                assert!(
                    !c.is_empty() && c.len() <= 24,
                    "{fam:?} {cout}: {}",
                    c.len()
                );
                for x in &c {
                    assert_eq!(x.family(), fam);
                    x.check(cout, lanes, &limits()).unwrap();
                    assert_eq!(ConvConfig::parse(&x.name()), Some(*x), "{}", x.name());
                }
            }
        }
        for bad in [
            "",
            "tiled",
            "tiled tm8 tn16 rq2 cq2 bk16",
            "subgroup bq8 rn1 nt64 x",
            "subgroup bq0 rn1 nt64",
            "tiled tm8 tn16 rq2 cq2 bk16 w3",
        ] {
            assert_eq!(ConvConfig::parse(bad), None, "{bad}");
        }
        let s = ConvShape {
            transposed: false,
            n: 1,
            cin: 3,
            cout: 32,
            i: [1, 48, 64],
            k: [1, 3, 3],
            s: [1, 2, 2],
            p: [0, 1, 1],
        };
        assert_eq!(s.key(), "conv n1 ci3 co32 i1x48x64 k1x3x3 s1x2x2 p0x1x1");
        assert_eq!(ConvShape::parse(&s.key()), Some(s.clone()));
        let t = ConvShape {
            transposed: true,
            k: [3; 3],
            s: [2; 3],
            p: [1; 3],
            ..s
        };
        assert_eq!(ConvShape::parse(&t.key()), Some(t));
        assert_eq!(ConvShape::parse("conv n1 ci3"), None);
    }

    /// Every candidate configuration of every family the test adapter serves, on odd-size
    /// conv2d (three channel bands, strides 1 and 2, a 1x5 kernel), conv3d and
    /// ConvTranspose3d cases with guard words: within the op tests' bound of the CPU
    /// reference, and bit for bit the output of the adapter's default configuration (every
    /// configuration accumulates in the same order). The program must report the shape as
    /// tuned, so the forced configuration is the one that ran.
    #[test]
    fn every_candidate_matches_cpu_with_guard_words() {
        every_candidate(false);
    }

    /// [`every_candidate_matches_cpu_with_guard_words`] with every candidate on the
    /// transposed case too (CI runs the transposed kernel with the default and the first and
    /// last candidates of each family: the tile code the candidates differ in does not depend
    /// on TRANSPOSED, and each kernel is one more pipeline for lavapipe's LLVM to compile).
    #[test]
    #[ignore = "compiles every candidate's transposed pipeline: minutes on lavapipe; run by hand"]
    fn every_candidate_matches_cpu_with_guard_words_transposed_too() {
        every_candidate(true);
    }

    fn every_candidate(all_transposed: bool) {
        use crate::backend::Backend;
        use crate::graph::CompileOptions;
        use crate::ops::harness::{check_case_opts, test_gpu, test_seed, Case};
        use crate::ops::{Conv2d, Conv3d, ConvTranspose3d};
        use crate::tune::TuneTable;
        use std::sync::Arc;
        let Some(gpu) = test_gpu() else { return };
        let Backend::Gpu(g) = &gpu else {
            unreachable!()
        };
        let seed = test_seed();
        let cases = || {
            vec![
                Case::new(Conv2d::new(1, 1).with_bias())
                    .input(&[1, 5, 13, 17], 1.0)
                    .constant(&[7, 5, 3, 3], 0.3)
                    .input(&[7], 0.5),
                Case::new(Conv2d::new(2, 1))
                    .input(&[1, 6, 15, 11], 1.0)
                    .constant(&[37, 6, 3, 3], 0.3),
                Case::new(Conv2d::new(1, 0).pad2(0, 2).with_residual())
                    .input(&[2, 9, 7, 9], 1.0)
                    .constant(&[70, 9, 1, 5], 0.3)
                    .input(&[2, 70, 7, 9], 1.0),
                Case::new(Conv3d::new(1, 1))
                    .input(&[1, 4, 3, 5, 7], 1.0)
                    .constant(&[37, 4, 3, 3, 3], 0.3),
                Case::new(ConvTranspose3d::new())
                    .input(&[1, 6, 3, 5, 4], 1.0)
                    .constant(&[6, 37, 3, 3, 3], 0.3),
            ]
        };
        let mut families = vec![(KernelFamily::Portable, None)];
        if let Ok(l) = g.subgroup_support() {
            families.push((KernelFamily::Subgroup, Some(l)));
        }
        let mut ran = 0;
        for (ci, _) in cases().into_iter().enumerate() {
            // The case's shape key, from the program that records it.
            let built = cases().remove(ci).build(seed).unwrap();
            let shapes =
                crate::graph::record::conv_shapes(g, &built.graph, &CompileOptions::default())
                    .unwrap();
            assert_eq!(shapes.len(), 1);
            let key = shapes[0].0.clone();
            let cout = ConvShape::parse(&key).unwrap().cout;
            for &(fam, lanes) in &families {
                let policy = crate::gpu::KernelPolicy {
                    family: fam,
                    ..Default::default()
                };
                let run = |tuning: Option<ConvConfig>| {
                    let opts = CompileOptions {
                        kernels: policy,
                        tuning: tuning.map(|c| Arc::new(TuneTable::forced(g, &key, c))),
                        ..Default::default()
                    };
                    let what = format!(
                        "{key} {}: {}",
                        fam.name(),
                        tuning.map(|c| c.name()).unwrap_or("default".into())
                    );
                    let r = check_case_opts(cases().remove(ci), &gpu, seed, opts)
                        .unwrap_or_else(|e| panic!("{what}: {e} (seed {seed})"));
                    assert!(r.passed(), "{what}: {:?} (seed {seed})", r.diffs);
                    (r.outputs, what)
                };
                let (want, _) = run(None);
                let mut cands = candidates(fam, cout, lanes, &g.limits);
                if key.starts_with("convt") && !all_transposed {
                    let last = cands.len() - 1;
                    cands = vec![cands[0], cands[last]];
                }
                for c in cands {
                    let (got, what) = run(Some(c));
                    assert!(
                        got.iter().zip(&want).all(|(a, b)| a.data == b.data),
                        "{what}: not the default configuration's bits"
                    );
                    ran += 1;
                }
            }
        }
        assert!(ran >= 4 * 12, "only {ran} configurations ran");
    }

    /// Configurations the adapter cannot run are refused with the reason.
    #[test]
    fn invalid_configurations_are_refused() {
        let l = limits();
        let big = ConvConfig::tiled(16, 32, 2, 2, 8, false);
        assert!(big
            .check(128, None, &l)
            .unwrap_err()
            .contains("invocations"));
        let mem = ConvConfig::tiled(4, 64, 2, 2, 16, true);
        assert!(mem
            .check(32, None, &l)
            .unwrap_err()
            .contains("workgroup memory"));
        let sg = ConvConfig::Subgroup {
            bq: 8,
            rn: 1,
            nt: 64,
        };
        assert!(sg.check(64, Some(4), &l).is_err());
        assert!(sg.check(64, None, &l).is_err());
        assert!(
            sg.check(8, Some(8), &l).is_err(),
            "bq 8 on 8 packed channels"
        );
        assert!(sg.check(64, Some(8), &l).is_ok());
    }
}
