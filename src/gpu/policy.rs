//! The kernel policy: which kernel family and which precision a compiled program uses. It is
//! passed to ops through [`crate::graph::CompileOptions`] and the recording encoder, never
//! read from the environment or from thread state; the CLI maps `--kernels` and
//! `--precision` to it.

use super::Gpu;
use crate::bail;
use crate::error::Result;

/// Which kernels the ops that have two implementations use (today the convolution family:
/// `conv.wgsl`, portable, and `conv_sg.wgsl`, subgroup broadcasts; both give the same bits).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum KernelFamily {
    /// The subgroup kernels where the adapter serves them (see [`Gpu::auto_family`]), else
    /// the portable ones.
    #[default]
    Auto,
    /// Workgroup-memory tiled kernels that need no optional feature.
    Portable,
    /// Subgroup-broadcast kernels; an error on an adapter without usable subgroups.
    Subgroup,
}

/// The storage precision of activations and weights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Precision {
    #[default]
    F32,
    /// f16 storage of activations and weights with f32 accumulation (needs `SHADER_F16`;
    /// the GPU backend only; see [`crate::graph::precision`]).
    F16,
}

impl std::str::FromStr for KernelFamily {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<KernelFamily> {
        match s {
            "auto" => Ok(KernelFamily::Auto),
            "portable" => Ok(KernelFamily::Portable),
            "subgroup" => Ok(KernelFamily::Subgroup),
            other => bail!("--kernels {other}: expected auto, portable or subgroup"),
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Precision> {
        match s {
            "f32" => Ok(Precision::F32),
            "f16" => Ok(Precision::F16),
            other => bail!("--precision {other}: expected f32 or f16"),
        }
    }
}

impl KernelFamily {
    pub fn name(self) -> &'static str {
        match self {
            KernelFamily::Auto => "auto",
            KernelFamily::Portable => "portable",
            KernelFamily::Subgroup => "subgroup",
        }
    }
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        }
    }
}

/// What a compiled program's kernels may use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct KernelPolicy {
    pub family: KernelFamily,
    pub precision: Precision,
}

impl KernelPolicy {
    pub fn portable() -> KernelPolicy {
        KernelPolicy {
            family: KernelFamily::Portable,
            ..Default::default()
        }
    }
    pub fn subgroup() -> KernelPolicy {
        KernelPolicy {
            family: KernelFamily::Subgroup,
            ..Default::default()
        }
    }
    /// The policy as the CLI would spell it (`--kernels K --precision P`).
    pub fn describe(&self) -> String {
        format!(
            "--kernels {} --precision {}",
            self.family.name(),
            self.precision.name()
        )
    }
    /// Whether this policy is what the CPU backend computes (it has one family, in f32).
    pub fn is_default(&self) -> bool {
        *self == KernelPolicy::default()
    }
}

/// A policy resolved on one adapter: what the ops' kernels actually use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Kernels {
    /// `Some(lanes)`: use the subgroup kernels; every subgroup of every pipeline has at
    /// least `lanes` lanes (the adapter's minimum subgroup size). `None`: portable kernels.
    pub subgroup_lanes: Option<u32>,
    pub precision: Precision,
}

impl Kernels {
    /// The portable family in f32 (what any adapter runs).
    pub const PORTABLE: Kernels = Kernels {
        subgroup_lanes: None,
        precision: Precision::F32,
    };
    pub fn family(&self) -> KernelFamily {
        match self.subgroup_lanes {
            Some(_) => KernelFamily::Subgroup,
            None => KernelFamily::Portable,
        }
    }
}

/// What kind of adapter a program runs on, from wgpu's `AdapterInfo` (device type, vendor
/// id, name): the convolution configurations' defaults are chosen per class
/// (`ops::conv::ConvConfig::default_for`) and `bicmp tune` refines them per shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum AdapterClass {
    /// A CPU rasteriser (lavapipe/llvmpipe, SwiftShader, WARP): where the defaults were
    /// measured (subgroup kernels; tiles that minimise loads, which it executes lane by lane).
    Software,
    DiscreteNvidia,
    DiscreteAmd,
    /// Another discrete GPU (e.g. Intel Arc).
    DiscreteOther,
    /// An Intel integrated GPU.
    IntegratedIntel,
    /// Apple silicon (Metal).
    Apple,
    /// Any other integrated, virtual or unknown GPU (AMD APUs, mobile GPUs).
    IntegratedOther,
}

/// PCI vendor ids of `AdapterInfo::vendor`.
const VENDOR_NVIDIA: u32 = 0x10de;
const VENDOR_AMD: u32 = 0x1002;
const VENDOR_AMD_ALT: u32 = 0x1022;
const VENDOR_INTEL: u32 = 0x8086;
const VENDOR_APPLE: u32 = 0x106b;

impl AdapterClass {
    pub fn of(info: &wgpu::AdapterInfo) -> AdapterClass {
        AdapterClass::classify(info.device_type, info.vendor, &info.name)
    }

    /// The class of an adapter of this device type, PCI vendor id and name.
    pub fn classify(device_type: wgpu::DeviceType, vendor: u32, name: &str) -> AdapterClass {
        use wgpu::DeviceType as D;
        let name = name.to_lowercase();
        let software = [
            "llvmpipe",
            "lavapipe",
            "swiftshader",
            "microsoft basic render",
        ];
        if device_type == D::Cpu || software.iter().any(|s| name.contains(s)) {
            return AdapterClass::Software;
        }
        if vendor == VENDOR_APPLE || name.starts_with("apple") {
            return AdapterClass::Apple;
        }
        match (device_type, vendor) {
            (D::DiscreteGpu, VENDOR_NVIDIA) => AdapterClass::DiscreteNvidia,
            (D::DiscreteGpu, VENDOR_AMD | VENDOR_AMD_ALT) => AdapterClass::DiscreteAmd,
            (D::DiscreteGpu, _) => AdapterClass::DiscreteOther,
            (_, VENDOR_INTEL) => AdapterClass::IntegratedIntel,
            _ => AdapterClass::IntegratedOther,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            AdapterClass::Software => "software (CPU rasteriser)",
            AdapterClass::DiscreteNvidia => "discrete NVIDIA",
            AdapterClass::DiscreteAmd => "discrete AMD",
            AdapterClass::DiscreteOther => "discrete GPU",
            AdapterClass::IntegratedIntel => "integrated Intel",
            AdapterClass::Apple => "Apple GPU",
            AdapterClass::IntegratedOther => "integrated/other GPU",
        }
    }

    /// Whether `--kernels auto` takes the subgroup kernels (where the adapter's subgroups
    /// serve them) by default. Only on software adapters: the subgroup kernel is built for a
    /// device that executes loads lane by lane; on GPUs the workgroup-memory tiled implicit
    /// GEMM is the standard, and `bicmp tune` picks subgroup kernels per shape where they win.
    pub fn auto_subgroup(self) -> bool {
        self == AdapterClass::Software
    }

    pub fn is_discrete(self) -> bool {
        matches!(
            self,
            AdapterClass::DiscreteNvidia | AdapterClass::DiscreteAmd | AdapterClass::DiscreteOther
        )
    }
}

/// Smallest subgroup the subgroup kernels serve (they broadcast up to 8 vec4s from the
/// first lanes; narrower tiles are chosen down to 4 lanes, see `ops::conv::ConvConfig::default_for`).
pub const MIN_SUBGROUP_LANES: u32 = 4;
/// Largest subgroup they were validated at (lavapipe emulates 4..64; the kernels make no
/// assumption above the minimum).
pub const MAX_SUBGROUP_LANES: u32 = 128;

impl Gpu {
    /// The adapter's class (see [`AdapterClass`]).
    pub fn class(&self) -> AdapterClass {
        AdapterClass::of(&self.info)
    }

    /// The adapter's subgroup sizes `(min, max)`, or `None` without the SUBGROUP feature.
    pub fn subgroup_sizes(&self) -> Option<(u32, u32)> {
        self.features
            .contains(wgpu::Features::SUBGROUP)
            .then_some((self.info.subgroup_min_size, self.info.subgroup_max_size))
    }

    /// Whether the subgroup kernels can serve this adapter, with the reason either way.
    pub fn subgroup_support(&self) -> std::result::Result<u32, String> {
        match self.subgroup_sizes() {
            None => Err(format!("adapter {} has no subgroups", self.info.name)),
            Some((min, max)) if min < MIN_SUBGROUP_LANES || max > MAX_SUBGROUP_LANES => {
                Err(format!(
                    "adapter {} reports subgroups of {min}..{max} lanes, outside the {MIN_SUBGROUP_LANES}..{MAX_SUBGROUP_LANES} the subgroup kernels serve",
                    self.info.name
                ))
            }
            Some((min, _)) => Ok(min),
        }
    }

    /// What `--kernels auto` picks on this adapter, and why.
    pub fn auto_family(&self) -> (KernelFamily, String) {
        let class = self.class();
        match (self.subgroup_support(), self.subgroup_sizes()) {
            (Ok(_), Some((min, max))) if !class.auto_subgroup() => (
                KernelFamily::Portable,
                format!(
                    "a {} adapter: workgroup-memory tiles by default although it has subgroups of {min}..{max} lanes; a `bicmp tune` cache may pick subgroup kernels per shape",
                    class.name()
                ),
            ),
            (Ok(_), Some((min, max))) => (
                KernelFamily::Subgroup,
                format!("the adapter has subgroups of {min}..{max} lanes"),
            ),
            (Err(why), _) => (KernelFamily::Portable, why),
            (Ok(_), None) => unreachable!("subgroup support without sizes"),
        }
    }

    pub fn has_f16(&self) -> bool {
        self.features.contains(wgpu::Features::SHADER_F16)
    }

    /// Resolve `p` on this adapter; a family or precision the adapter cannot run is a
    /// one-line error naming the adapter.
    pub fn kernels(&self, p: &KernelPolicy) -> Result<Kernels> {
        if p.precision == Precision::F16 {
            if let Some(e) = f16_refusal(self.features, &self.info.name) {
                bail!("{e}");
            }
        }
        let subgroup_lanes = match p.family {
            KernelFamily::Portable => None,
            KernelFamily::Auto if !self.class().auto_subgroup() => None,
            KernelFamily::Auto => self.subgroup_support().ok(),
            KernelFamily::Subgroup => match self.subgroup_support() {
                Ok(l) => Some(l),
                Err(why) => bail!("--kernels subgroup: {why} (use --kernels portable or auto)"),
            },
        };
        Ok(Kernels {
            subgroup_lanes,
            precision: p.precision,
        })
    }

    /// The `bicmp info` lines on the kernel policy.
    pub fn policy_report(&self) -> String {
        let (fam, why) = self.auto_family();
        let f16 = if self.has_f16() {
            "available (SHADER_F16: f16 storage, f32 accumulation)"
        } else {
            "no SHADER_F16"
        };
        let mut s = format!(
            "  --kernels auto picks:       {} ({why})\n  --precision f16:            {f16}\n",
            fam.name()
        );
        let class = self.class();
        s.push_str(&format!(
            "  adapter class:              {} (vendor {:04x}, {:?})\n",
            class.name(),
            self.info.vendor,
            self.info.device_type
        ));
        // The default convolution configuration per output-channel band, under auto.
        if let Ok(k) = self.kernels(&KernelPolicy::default()) {
            s.push_str("  conv defaults (auto):      ");
            for (i, cout) in [8usize, 16, 32, 64, 128].into_iter().enumerate() {
                let c = crate::ops::conv::ConvConfig::default_for(class, k, cout);
                let lead = if i == 0 {
                    ""
                } else {
                    "                             "
                };
                s.push_str(&format!(
                    "{lead}{:>3} channels: {} ({} accumulators, {} invocations)\n",
                    cout,
                    c.name(),
                    c.accumulators(),
                    c.invocations()
                ));
            }
        }
        s
    }
}

/// The one-line refusal of `--precision f16` on the adapter `name` with `features`, or `None`
/// where it has `SHADER_F16`.
pub(crate) fn f16_refusal(features: wgpu::Features, name: &str) -> Option<String> {
    (!features.contains(wgpu::Features::SHADER_F16))
        .then(|| format!("--precision f16: adapter {name} has no SHADER_F16 (use --precision f32)"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_parse_and_bad_values_name_the_flag() {
        assert_eq!(
            "subgroup".parse::<KernelFamily>().unwrap(),
            KernelFamily::Subgroup
        );
        assert_eq!("f16".parse::<Precision>().unwrap(), Precision::F16);
        let e = "fast".parse::<KernelFamily>().unwrap_err().0;
        assert!(e.contains("--kernels fast") && !e.contains('\n'), "{e}");
        let e = "f64".parse::<Precision>().unwrap_err().0;
        assert!(e.contains("--precision f64"), "{e}");
    }

    #[test]
    fn adapter_classes_from_type_vendor_and_name() {
        use wgpu::DeviceType as D;
        let c = AdapterClass::classify;
        assert_eq!(
            c(D::Cpu, 0x10005, "llvmpipe (LLVM 15.0.6, 256 bits)"),
            AdapterClass::Software
        );
        assert_eq!(
            c(D::DiscreteGpu, 0x10de, "NVIDIA H100 80GB HBM3"),
            AdapterClass::DiscreteNvidia
        );
        assert_eq!(
            c(D::DiscreteGpu, 0x1002, "AMD Radeon RX 7900 XTX"),
            AdapterClass::DiscreteAmd
        );
        assert_eq!(
            c(D::DiscreteGpu, 0x8086, "Intel(R) Arc(tm) A770"),
            AdapterClass::DiscreteOther
        );
        assert_eq!(
            c(D::IntegratedGpu, 0x8086, "Intel(R) UHD Graphics 770"),
            AdapterClass::IntegratedIntel
        );
        assert_eq!(c(D::IntegratedGpu, 0, "Apple M2 Pro"), AdapterClass::Apple);
        assert_eq!(
            c(D::IntegratedGpu, 0x1002, "AMD Radeon 780M"),
            AdapterClass::IntegratedOther
        );
        assert_eq!(
            c(D::VirtualGpu, 0x1af4, "virgl"),
            AdapterClass::IntegratedOther
        );
        // A software rasteriser reporting another type is still one.
        assert_eq!(
            c(D::Other, 0x1ae0, "SwiftShader Device (Subzero)"),
            AdapterClass::Software
        );
        assert!(AdapterClass::Software.auto_subgroup());
        assert!(!AdapterClass::DiscreteNvidia.auto_subgroup());
    }

    /// `--precision f16` on an adapter without SHADER_F16 (no test adapter lacks it: lavapipe
    /// and every current discrete GPU have it) is one line naming the adapter; with it, none.
    #[test]
    fn f16_is_refused_on_one_line_without_shader_f16() {
        let e = f16_refusal(wgpu::Features::empty(), "Some GPU (driver 1.0)").unwrap();
        assert_eq!(
            e,
            "--precision f16: adapter Some GPU (driver 1.0) has no SHADER_F16 (use --precision f32)"
        );
        let others = wgpu::Features::SUBGROUP | wgpu::Features::TIMESTAMP_QUERY;
        assert!(f16_refusal(others, "x").is_some());
        assert!(f16_refusal(others | wgpu::Features::SHADER_F16, "x").is_none());
    }

    /// On the test adapter: auto resolves as `auto_family` says, an explicit family the
    /// adapter cannot serve is a one-line error, and f16 resolves where the adapter has
    /// SHADER_F16 and is refused on one line where it has not.
    #[test]
    fn policy_resolves_on_the_test_adapter() {
        let Some(crate::backend::Backend::Gpu(g)) = crate::ops::harness::test_gpu() else {
            return;
        };
        let auto = g.kernels(&KernelPolicy::default()).unwrap();
        assert_eq!(auto.family(), g.auto_family().0);
        assert_eq!(
            g.kernels(&KernelPolicy::portable()).unwrap(),
            Kernels::PORTABLE
        );
        match g.subgroup_support() {
            Ok(l) => assert_eq!(
                g.kernels(&KernelPolicy::subgroup()).unwrap().subgroup_lanes,
                Some(l)
            ),
            Err(_) => {
                let e = g.kernels(&KernelPolicy::subgroup()).unwrap_err().0;
                assert!(e.starts_with("--kernels subgroup: adapter"), "{e}");
            }
        }
        let f16 = g.kernels(&KernelPolicy {
            precision: Precision::F16,
            ..Default::default()
        });
        if g.has_f16() {
            assert_eq!(f16.unwrap().precision, Precision::F16);
        } else {
            let e = f16.unwrap_err().0;
            assert!(
                e.starts_with("--precision f16: adapter") && !e.contains('\n'),
                "{e}"
            );
        }
    }
}
