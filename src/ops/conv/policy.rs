//! The one kernel-selection policy for convolutions and transposed
//! convolutions: what the models, the trainer and `dtp bench` all run.

use crate::engine::{AdapterChoice, Gpu};
use crate::error::{Error, Result};

/// Which GPU convolution kernel to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvAlgo {
    /// One invocation per output element: the reference.
    Direct,
    /// One pixel per invocation, 16 channels per workgroup.
    RegisterTiled,
    /// Workgroup shared-memory tiles of 64 channels x 64 pixels (GPUs).
    WorkgroupTiled,
    /// 8 channels x 8 pixels per invocation (CPU adapters, few channels).
    Blocked,
    /// 32 channels x 8 pixels per invocation (CPU adapters).
    BlockedDeep,
    /// 32 channels x 16 pixels per invocation (CPU adapters, wide maps).
    BlockedWide,
    /// Winograd F(4x4, 3x3), 3x3 stride-1 only: input transform, 36 GEMMs
    /// of 32 channels x 8 tiles per invocation, output transform.
    Winograd,
    /// 1x1 stride-1 unpadded convolutions as a plain GEMM, 32 channels x
    /// 16 pixels per invocation, the input read as vec4s: maps of a
    /// multiple of 4 pixels only.
    Gemm1x1,
    /// As `Gemm1x1` with scalar input loads, for maps of any size.
    Gemm1x1Scalar,
    /// Explicit GEMM for any convolution: an im2col pass writes the
    /// zero-padded column matrix, then the 1x1 GEMM kernel multiplies it.
    Im2colGemm,
}

/// What the kernel choice looks at in a convolution layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub n: usize,
    pub cin: usize,
    pub cout: usize,
    pub ho: usize,
    pub wo: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: (usize, usize),
    pub pad: (usize, usize),
    /// Whether one image's im2col column matrix fits a storage binding.
    pub im2col_fits: bool,
    /// Whether the layer holds Winograd-transformed weights (made at load
    /// for 3x3 stride-1 convolutions, or on the device each step by the
    /// trainer) that fit its map.
    pub winograd_weights: bool,
}

impl ConvAlgo {
    /// The `DTP_CONV_KERNEL` values, in the enum's order.
    pub const NAMES: [(&'static str, ConvAlgo); 10] = [
        ("direct", ConvAlgo::Direct),
        ("register", ConvAlgo::RegisterTiled),
        ("workgroup", ConvAlgo::WorkgroupTiled),
        ("blocked", ConvAlgo::Blocked),
        ("deep", ConvAlgo::BlockedDeep),
        ("wide", ConvAlgo::BlockedWide),
        ("winograd", ConvAlgo::Winograd),
        ("gemm1x1", ConvAlgo::Gemm1x1),
        ("gemm1x1scalar", ConvAlgo::Gemm1x1Scalar),
        ("im2col", ConvAlgo::Im2colGemm),
    ];

    /// Whether this kernel can run a layer of shape `s` (the special-case
    /// kernels cover only some shapes; the direct ones every shape).
    pub fn applies(self, s: &ConvShape) -> bool {
        match self {
            ConvAlgo::Winograd => {
                s.winograd_weights && s.kh == 3 && s.kw == 3 && s.stride == (1, 1)
            }
            ConvAlgo::Gemm1x1 => s.is_pointwise() && (s.ho * s.wo).is_multiple_of(4),
            ConvAlgo::Gemm1x1Scalar => s.is_pointwise(),
            // It stores vec4s of 4 consecutive pixels of a row.
            ConvAlgo::BlockedWide => s.wo.is_multiple_of(4),
            ConvAlgo::Im2colGemm => s.im2col_fits,
            _ => true,
        }
    }
}

impl ConvShape {
    /// A 1x1 stride-1 unpadded convolution: a plain GEMM per image.
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == (1, 1) && self.pad == (0, 0)
    }
}

/// Which GPU transposed-convolution kernel to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeconvAlgo {
    /// One invocation per output element: the reference.
    Direct,
    /// One pixel per invocation, 16 channels per workgroup (uniform weights).
    RegisterTiled,
    /// 32 channels x 8 pixels per invocation: fastest on CPU adapters.
    Blocked,
}

impl DeconvAlgo {
    /// The `DTP_DECONV_KERNEL` values, in the enum's order.
    pub const NAMES: [(&'static str, DeconvAlgo); 3] = [
        ("direct", DeconvAlgo::Direct),
        ("register", DeconvAlgo::RegisterTiled),
        ("blocked", DeconvAlgo::Blocked),
    ];
}

/// How the trainer computes a convolution's weight gradient.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightGradAlgo {
    /// A split-K GEMM over the implicit im2col of the input, 16 channels x
    /// 8 taps per invocation, every input value a gathered tap.
    SplitK,
    /// Both operands written as rows per pixel (im2row of the input, the
    /// output gradient transposed), then the batched 1x1 GEMM kernel, one
    /// "image" per split of the pixels: 32 channels x 16 taps per
    /// invocation, whole vec4 loads and no bounds checks in its K loop.
    Im2rowGemm,
    /// 3x3 stride-1 only: Winograd F(4x4, 3x3) transposed, `dw = GT [sum
    /// over tiles of (A dy AT) . (BT d B)] G`, the sums 36 GEMMs over the
    /// tiles on the batched 1x1 GEMM kernel: 4x fewer multiplies.
    Winograd,
}

impl WeightGradAlgo {
    /// The `DTP_WEIGHT_GRAD_KERNEL` values.
    pub const NAMES: [(&'static str, WeightGradAlgo); 3] = [
        ("splitk", WeightGradAlgo::SplitK),
        ("gemm", WeightGradAlgo::Im2rowGemm),
        ("winograd", WeightGradAlgo::Winograd),
    ];
}

/// The kernel choice: a forced kernel where `conv` or `deconv` is set, else
/// per layer by adapter type (and, for convolutions, layer shape). A model
/// starts from `KernelPolicy::for_gpu` when it is made, and `set_kernels`
/// replaces it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelPolicy {
    pub adapter: AdapterChoice,
    /// `DTP_CONV_KERNEL`, one of `ConvAlgo::NAMES` (the forced kernel where
    /// a layer allows it, the adapter's default elsewhere).
    pub conv: Option<ConvAlgo>,
    /// False with `DTP_WINOGRAD=off`: the per-layer choice among the other
    /// kernels only.
    pub winograd: bool,
    /// `DTP_DECONV_KERNEL`, one of `DeconvAlgo::NAMES`.
    pub deconv: Option<DeconvAlgo>,
    /// `DTP_WEIGHT_GRAD_KERNEL`, one of `WeightGradAlgo::NAMES`.
    pub weight_grad: Option<WeightGradAlgo>,
}

impl KernelPolicy {
    /// The policy for `gpu`'s adapter with the environment's overrides:
    /// `DTP_CONV_KERNEL` and `DTP_DECONV_KERNEL` if set (an unknown value
    /// is an error listing the valid ones), `DTP_WEIGHT_GRAD_KERNEL`,
    /// `DTP_WINOGRAD=off`, and
    /// `DTP_KERNEL_TABLE=gpu|cpu`, which replaces the adapter's own type in
    /// every choice, so that a CPU adapter such as lavapipe runs the table
    /// discrete GPUs get (and the other way round).
    pub fn for_gpu(gpu: &Gpu) -> Result<Self> {
        let o = overrides()?;
        Ok(KernelPolicy {
            adapter: o.table.unwrap_or(gpu.kind),
            conv: o.conv,
            winograd: o.winograd,
            deconv: o.deconv,
            weight_grad: o.weight_grad,
        })
    }

    /// The kernel for a convolution layer: a forced one where it applies,
    /// else Winograd where `winograd_pays` says so, else the adapter's
    /// choice among the others (`non_winograd`).
    pub fn conv(&self, s: &ConvShape) -> ConvAlgo {
        match self.conv {
            Some(algo) if !algo.applies(s) => self.non_winograd(s),
            Some(algo) => algo,
            None if self.winograd
                && ConvAlgo::Winograd.applies(s)
                && winograd_pays(self.adapter, s) =>
            {
                ConvAlgo::Winograd
            }
            None => self.non_winograd(s),
        }
    }

    /// The kernel where Winograd is not chosen. On CPU adapters: the 1x1
    /// GEMM on 1x1 stride-1 layers with `GEMM_MIN_COUT`+ outputs (scalar
    /// loads where the map is not a multiple of 4 pixels); im2col plus that
    /// GEMM on strided layers where `im2col_pays`; else the register-blocked
    /// kernels (8 channels per invocation below `DEEP_MIN_COUT` outputs, as
    /// in FlowNet's flow predictions, else 32; 16 pixels on rows of
    /// `WIDE_MIN_WO`+ that are a multiple of 4, else 8). On GPUs workgroup
    /// tiling.
    pub fn non_winograd(&self, s: &ConvShape) -> ConvAlgo {
        match self.adapter {
            AdapterChoice::Cpu if s.cout >= GEMM_MIN_COUT && ConvAlgo::Gemm1x1.applies(s) => {
                ConvAlgo::Gemm1x1
            }
            AdapterChoice::Cpu if s.cout >= GEMM_MIN_COUT && s.is_pointwise() => {
                ConvAlgo::Gemm1x1Scalar
            }
            AdapterChoice::Cpu if im2col_pays(s) => ConvAlgo::Im2colGemm,
            AdapterChoice::Cpu if s.cout < DEEP_MIN_COUT => ConvAlgo::Blocked,
            AdapterChoice::Cpu if s.wo >= WIDE_MIN_WO && ConvAlgo::BlockedWide.applies(s) => {
                ConvAlgo::BlockedWide
            }
            AdapterChoice::Cpu => ConvAlgo::BlockedDeep,
            AdapterChoice::Gpu => ConvAlgo::WorkgroupTiled,
        }
    }

    /// The convolution rule in words, for benchmark reports; the numbers
    /// come from the constants the choice reads.
    pub fn summary(&self) -> String {
        let pick = |cout, wo| {
            self.non_winograd(&ConvShape {
                n: 1,
                cin: 64,
                cout,
                ho: wo,
                wo,
                kh: 3,
                kw: 3,
                stride: (1, 1),
                pad: (1, 1),
                im2col_fits: false,
                winograd_weights: false,
            })
        };
        let gemm = match self.adapter {
            AdapterChoice::Cpu => format!(
                "Gemm1x1 on 1x1 stride-1 layers with {GEMM_MIN_COUT}+ outputs (Gemm1x1Scalar \
                 where the map is not 4k pixels); Im2colGemm on strided layers with \
                 {IM2COL_MIN_COUT}+ outputs ({IM2COL_MIN_COUT_LARGE}+ above 3x3) and maps of \
                 {IM2COL_MIN_PIXELS}+ pixels; "
            ),
            AdapterChoice::Gpu => String::new(),
        };
        let rest = format!(
            "{gemm}{:?} on rows of {WIDE_MIN_WO}+ pixels, a multiple of 4, {:?} on others, \
             {:?} where cout < {DEEP_MIN_COUT}",
            pick(64, WIDE_MIN_WO),
            pick(64, WIDE_MIN_WO - 1),
            pick(DEEP_MIN_COUT - 1, WIDE_MIN_WO)
        );
        let winograd = match winograd_min_channels(self.adapter) {
            Some(c) => format!("Winograd on 3x3 stride-1 layers with {c}+ channels in and out"),
            None => "no Winograd (not measured on GPUs)".to_string(),
        };
        match self.conv {
            Some(ConvAlgo::Winograd) => format!("Winograd on every 3x3 stride-1 layer; {rest}"),
            Some(algo) => format!("{algo:?} (forced)"),
            None if !self.winograd => format!("{rest} (DTP_WINOGRAD=off)"),
            None => format!("{winograd}; {rest}"),
        }
    }

    /// The weight-gradient kernel for a layer of shape `s` (`im2col_fits`
    /// and `winograd_weights` are not read; `ho`, `wo` are the output's):
    /// on CPU adapters Winograd on 3x3 stride-1 layers where the forward
    /// would take it (unless `DTP_WINOGRAD=off`), else the GEMM path from
    /// `WEIGHT_GRAD_GEMM_MIN_K` taps, else the split-K kernel; on GPUs the
    /// split-K kernel, whose small blocks suit their registers (the GEMM's
    /// 512 accumulators would not). A forced kernel that does not apply
    /// (Winograd on other layers) gives the table's own choice.
    pub fn weight_grad(&self, s: &ConvShape) -> WeightGradAlgo {
        let winograd_applies = s.kh == 3 && s.kw == 3 && s.stride == (1, 1);
        match self.weight_grad {
            Some(WeightGradAlgo::Winograd) if !winograd_applies => {}
            Some(algo) => return algo,
            None => {}
        }
        let k = s.cin * s.kh * s.kw;
        match self.adapter {
            AdapterChoice::Cpu
                if self.winograd && winograd_applies && winograd_pays(self.adapter, s) =>
            {
                WeightGradAlgo::Winograd
            }
            AdapterChoice::Cpu if k >= WEIGHT_GRAD_GEMM_MIN_K => WeightGradAlgo::Im2rowGemm,
            _ => WeightGradAlgo::SplitK,
        }
    }

    /// Blocked on CPU adapters, register-tiled on GPUs.
    pub fn deconv(&self) -> DeconvAlgo {
        self.deconv.unwrap_or(match self.adapter {
            AdapterChoice::Cpu => DeconvAlgo::Blocked,
            AdapterChoice::Gpu => DeconvAlgo::RegisterTiled,
        })
    }
}

/// Outputs from which the 1x1 GEMM beats the blocked kernels on CPU adapters.
const GEMM_MIN_COUT: usize = 32;
/// Outputs from which the 32-channel blocked kernels beat the 8-channel one.
const DEEP_MIN_COUT: usize = 32;
/// Row width from which 16 pixels per invocation beat 8.
const WIDE_MIN_WO: usize = 32;
/// Outputs from which im2col pays, up to 3x3 kernels and above them.
const IM2COL_MIN_COUT: usize = 64;
const IM2COL_MIN_COUT_LARGE: usize = 256;
/// Output pixels from which im2col pays.
const IM2COL_MIN_PIXELS: usize = 64;
/// Taps (cin x kh x kw) from which the weight gradient's GEMM path beats
/// the split-K kernel on CPU adapters. ResNet-18 at batch 8 on lavapipe
/// (examples/weight_grad_times.rs): 1.5x faster on the 3x3 layers of 256 and
/// 512 channels (K = 2304, 4608), 1.1x at 128 (K = 1152); level with it on
/// conv1 (K = 882) and the 64-channel layers (K = 576), where its rows
/// would cost memory for nothing (355 MB at conv1, batch 8); slower on the
/// 1x1 downsamples.
const WEIGHT_GRAD_GEMM_MIN_K: usize = 1024;

/// Whether im2col plus the 1x1 GEMM beats the blocked kernels on a CPU
/// adapter (per-layer profiles of ResNet-18, FlowNet2-CSS and YOLOv3 on
/// lavapipe): on strided layers with many outputs, where the column
/// matrix's cost (cin * kh * kw * ho * wo, independent of cout) is spread
/// over enough GEMM work: 64+ outputs up to 3x3 (ResNet's and Darknet's 3x3
/// stride-2 layers, 1.2-1.7x faster), 256+ for larger kernels (FlowNet's
/// 5x5 conv3 was 1.1x faster; its conv2 with 128 outputs, and both 7x7
/// conv1s with 64, slower); on maps of 64+ pixels (ResNet's 7x7 layer4 was
/// 1.4x slower: its GEMM is one workgroup, one core); not on 1x1 layers
/// (mixed).
fn im2col_pays(s: &ConvShape) -> bool {
    let taps = s.kh * s.kw;
    let min_cout = if taps <= 9 {
        IM2COL_MIN_COUT
    } else {
        IM2COL_MIN_COUT_LARGE
    };
    s.im2col_fits
        && s.stride != (1, 1)
        && taps > 1
        && s.cout >= min_cout
        && s.ho * s.wo >= IM2COL_MIN_PIXELS
}

/// The input and output channels from which Winograd F(4x4, 3x3) beats the
/// other kernels on a 3x3 stride-1 layer, by adapter type (measurements in
/// tests/winograd.rs's notes); None where it is never chosen.
fn winograd_min_channels(adapter: AdapterChoice) -> Option<usize> {
    match adapter {
        AdapterChoice::Cpu => Some(16),
        // Not measured on a GPU yet: keep the shared-memory direct kernel.
        AdapterChoice::Gpu => None,
    }
}

fn winograd_pays(adapter: AdapterChoice, s: &ConvShape) -> bool {
    winograd_min_channels(adapter).is_some_and(|c| s.cin >= c && s.cout >= c)
}

/// What the environment forces on the kernel choice.
#[derive(Clone, Copy)]
struct Overrides {
    table: Option<AdapterChoice>,
    conv: Option<ConvAlgo>,
    winograd: bool,
    deconv: Option<DeconvAlgo>,
    weight_grad: Option<WeightGradAlgo>,
}

/// The environment's overrides, read once per process: launchers that ask
/// for the policy on every dispatch (Faster R-CNN's convolutions, the
/// input gradients, the matmul) do not parse it each time, and every
/// caller sees the same values.
fn overrides() -> Result<Overrides> {
    static ONCE: std::sync::OnceLock<std::result::Result<Overrides, String>> =
        std::sync::OnceLock::new();
    let read = || -> Result<Overrides> {
        let table = [("cpu", AdapterChoice::Cpu), ("gpu", AdapterChoice::Gpu)];
        Ok(Overrides {
            table: forced("DTP_KERNEL_TABLE", &table)?,
            conv: forced("DTP_CONV_KERNEL", &ConvAlgo::NAMES)?,
            winograd: forced("DTP_WINOGRAD", &[("on", true), ("off", false)])?.unwrap_or(true),
            deconv: forced("DTP_DECONV_KERNEL", &DeconvAlgo::NAMES)?,
            weight_grad: forced("DTP_WEIGHT_GRAD_KERNEL", &WeightGradAlgo::NAMES)?,
        })
    };
    ONCE.get_or_init(|| read().map_err(|e| e.to_string()))
        .clone()
        .map_err(Error::Invalid)
}

/// The algorithm environment variable `var` names, if it is set.
fn forced<A: Copy>(var: &str, names: &[(&str, A)]) -> Result<Option<A>> {
    std::env::var_os(var)
        .map(|v| parse(var, &v.to_string_lossy(), names))
        .transpose()
}

/// The algorithm `names` gives `value`, or an error listing the names.
fn parse<A: Copy>(var: &str, value: &str, names: &[(&str, A)]) -> Result<A> {
    match names.iter().find(|(name, _)| *name == value) {
        Some(&(_, algo)) => Ok(algo),
        None => {
            let valid: Vec<&str> = names.iter().map(|(name, _)| *name).collect();
            Err(Error::Invalid(format!(
                "{var}={value:?} is not a kernel; valid values: {}",
                valid.join(", ")
            )))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_parses_and_others_are_refused() {
        for (name, algo) in ConvAlgo::NAMES {
            assert_eq!(
                parse("DTP_CONV_KERNEL", name, &ConvAlgo::NAMES).unwrap(),
                algo
            );
        }
        for (name, algo) in DeconvAlgo::NAMES {
            assert_eq!(
                parse("DTP_DECONV_KERNEL", name, &DeconvAlgo::NAMES).unwrap(),
                algo
            );
        }
        for (name, algo) in WeightGradAlgo::NAMES {
            assert_eq!(
                parse("DTP_WEIGHT_GRAD_KERNEL", name, &WeightGradAlgo::NAMES).unwrap(),
                algo
            );
        }
        let e = parse("DTP_CONV_KERNEL", "narrow", &ConvAlgo::NAMES)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"narrow\"")
                && e.contains("direct, register, workgroup, blocked, deep, wide, winograd"),
            "{e}"
        );
    }
}
