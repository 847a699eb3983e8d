//! Operations. One file per op (family; the convolutions are one family in [`conv`]):
//! parameters, shape rule, CPU implementation, GPU dispatch and tests against the CPU through
//! the shared [`harness`]; the benchmark cases at the network's shapes are one registry,
//! [`cases`].

pub mod attention3d;
pub mod cases;
pub mod cast;
pub mod concat;
pub mod conv;
pub mod convex;
pub mod elementwise;
#[cfg(test)]
mod f16_tests;
pub mod gru;
pub mod gwc;
pub mod harness;
pub mod lookup;
pub mod norm;
pub mod permute;
pub mod resize;
pub mod simd;
pub mod softmax;

pub use attention3d::WindowAttention3d;
pub use cast::Cast;
pub use concat::{Concat, Slice};
pub use conv::{Conv2d, Conv3d, ConvTranspose3d};
pub use convex::ConvexUp;
pub use elementwise::{Affine, BinOp, Binary, Unary};
pub use gru::{GruRh, GruUpdate};
pub use gwc::Gwc;
pub use lookup::{DispPyramid, Lookup};
pub use norm::{fold_bn, BatchNorm, InstanceNorm};
pub use permute::Permute;
pub use resize::{AvgPool2, BilinearAC, Upsample2Nearest};
pub use softmax::{ChannelSoftmax, SoftmaxWeightedSum};

/// Activations used by the network (applied in conv epilogues and as standalone ops).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Act {
    None,
    Relu,
    /// LeakyReLU with the given negative slope (0.1 in the adapters / concentration net).
    LeakyRelu(f32),
    /// `x * tanh(softplus(x))`, PyTorch softplus with threshold 20.
    Mish,
    Tanh,
    Sigmoid,
}

impl Act {
    /// The names of the activation codes in the shaders (`const ACT_*` in common.wgsl, which
    /// `activate()` switches on). The shader preprocessor injects [`Act::code`]'s values into
    /// those lines, so Rust and WGSL cannot drift apart.
    pub const WGSL_CONSTS: [(&'static str, Act); 6] = [
        ("ACT_NONE", Act::None),
        ("ACT_RELU", Act::Relu),
        ("ACT_LEAKY_RELU", Act::LeakyRelu(0.0)),
        ("ACT_MISH", Act::Mish),
        ("ACT_TANH", Act::Tanh),
        ("ACT_SIGMOID", Act::Sigmoid),
    ];

    /// The code passed to the shaders' `activate()` (see [`Act::WGSL_CONSTS`]).
    pub fn code(self) -> u32 {
        match self {
            Act::None => 0,
            Act::Relu => 1,
            Act::LeakyRelu(_) => 2,
            Act::Mish => 3,
            Act::Tanh => 4,
            Act::Sigmoid => 5,
        }
    }
    pub fn alpha(self) -> f32 {
        match self {
            Act::LeakyRelu(a) => a,
            _ => 0.0,
        }
    }
    /// The CPU reference (float32 results; transcendental functions evaluated in f64).
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Act::None => x,
            Act::Relu => x.max(0.0),
            Act::LeakyRelu(a) => {
                if x >= 0.0 {
                    x
                } else {
                    x * a
                }
            }
            Act::Mish => {
                // x * tanh(softplus(x)) with one exp: tanh(ln(1 + e)) = n / (n + 2),
                // n = e (e + 2), e = exp(x); softplus(x) = x above the threshold 20, where
                // tanh(x) rounds to 1 in f32.
                if x > 20.0 {
                    return x;
                }
                let xd = x as f64;
                let e = xd.exp();
                let n = e * (e + 2.0);
                (xd * (n / (n + 2.0))) as f32
            }
            Act::Tanh => (x as f64).tanh() as f32,
            Act::Sigmoid => (1.0 / (1.0 + (-(x as f64)).exp())) as f32,
        }
    }
    /// `apply` over a slice, with the activation chosen once outside the loop so that the
    /// piecewise-linear ones compile to branch-free vector code (a sign branch per value
    /// mispredicts on real data: ~10x slower). Same results as `apply`.
    #[inline]
    pub fn apply_slice(self, y: &mut [f32]) {
        match self {
            Act::None => {}
            Act::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
            Act::LeakyRelu(a) => y.iter_mut().for_each(|v| {
                let x = *v;
                *v = if x >= 0.0 { x } else { x * a };
            }),
            _ => y.iter_mut().for_each(|v| *v = self.apply(*v)),
        }
    }
}

/// Small deterministic generator (splitmix64) for test inputs and benchmarks.
#[derive(Clone, Debug)]
pub struct Rng(pub u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Uniform in [-a, a).
    pub fn sym(&mut self, a: f32) -> f32 {
        (2.0 * self.uniform() - 1.0) * a
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
    pub fn tensor(&mut self, shape: &[usize], a: f32) -> crate::Tensor {
        let n: usize = shape.iter().product();
        crate::Tensor {
            shape: shape.to_vec(),
            data: (0..n).map(|_| self.sym(a)).collect(),
        }
    }
}

/// Check helper for `Op::infer`: `shape` must have `rank` dimensions.
pub fn want_rank(what: &str, shape: &[usize], rank: usize) -> Result<(), String> {
    if shape.len() != rank {
        return Err(format!(
            "{what} must have {rank} dimensions, got {}",
            crate::tensor::shape_str(shape)
        ));
    }
    Ok(())
}
