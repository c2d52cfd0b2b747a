//! Training kernels of convolution and batch norm: the GPU launchers against
//! their CPU references (random inputs, odd sizes, NaN-poisoned outputs),
//! and the backward references against finite differences of the forward
//! references.

mod common;

use common::{gpu, seed};
use dtp::ops::channels::packed_channels;
use dtp::ops::conv::conv2d::conv2d_ref;
use dtp::ops::conv::grad::{
    channel_sum, channel_sum_ref, conv2d_backward_input_ref, conv2d_backward_weight_ref,
    TrainConv2d,
};
use dtp::ops::conv::policy::WeightGradAlgo;
use dtp::ops::conv::weight_grad::{rows_plan, winograd_grad_plan, WeightGradScratch};
use dtp::ops::nn::batch_norm::{
    batch_norm_apply, batch_norm_frozen_backward, batch_norm_frozen_backward_ref, batch_norm_fused,
    batch_norm_fused_ref, batch_norm_ref, BatchNorm, BnEpilogue,
};
use dtp::ops::shape::ConvGeom;
use dtp::ops::train::batch_norm::{
    batch_norm_stats, batch_norm_train_backward, batch_norm_train_backward_ref,
    batch_norm_train_ref, update_running_stats, update_running_stats_ref, BnBatchStats,
};
use dtp::ops::{ConvAlgo, DeconvAlgo, GpuDeconv2d, KernelPolicy};
use dtp::Tensor;

const TOL: f64 = 1e-4;

/// `common::assert_close`, printing the error so `--nocapture` lists them.
fn assert_close(what: &str, actual: &[f32], reference: &[f32], tol: f64) {
    eprintln!("{what}: {}", dtp::tensor::compare(actual, reference));
    common::assert_close(what, actual, reference, tol);
}

#[derive(Clone, Copy, Debug)]
struct ConvCase {
    input: [usize; 4],
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    bias: bool,
}

impl ConvCase {
    fn weight_shape(&self) -> [usize; 4] {
        [self.cout, self.input[1], self.k, self.k]
    }

    fn output_shape(&self) -> [usize; 4] {
        let out = |i: usize| (i + 2 * self.pad - self.k) / self.stride + 1;
        [
            self.input[0],
            self.cout,
            out(self.input[2]),
            out(self.input[3]),
        ]
    }
}

/// ResNet-18's kernel/stride/padding combinations at small, odd sizes. Even
/// input sizes with stride 2 need output padding in the input gradient
/// (12 -> 6 -> 11 without it), odd ones do not.
fn conv_cases() -> Vec<ConvCase> {
    let c = |input, cout, k, stride, pad, bias| ConvCase {
        input,
        cout,
        k,
        stride,
        pad,
        bias,
    };
    vec![
        c([2, 4, 13, 17], 9, 7, 2, 3, true),
        c([1, 18, 12, 11], 12, 7, 2, 3, true),
        c([3, 5, 9, 11], 11, 3, 1, 1, false),
        c([2, 6, 12, 17], 10, 3, 2, 1, false),
        c([2, 7, 9, 12], 13, 1, 2, 0, false),
        // More than 32 channels either way: several channel blocks.
        c([1, 37, 6, 7], 40, 3, 1, 1, true),
        // Rows of 20 pixels: a multiple of 4, as BlockedWide needs.
        c([1, 5, 10, 20], 35, 3, 1, 1, true),
    ]
}

fn random(shape: &[usize], salt: u64) -> Tensor {
    Tensor::random(shape, seed(salt), -1.0, 1.0)
}

fn train_conv(case: &ConvCase, w: &Tensor, b: Option<&Tensor>) -> TrainConv2d {
    let s = (case.stride, case.stride);
    let p = (case.pad, case.pad);
    TrainConv2d::new(gpu(), w, b, s, p).unwrap()
}

#[test]
fn input_gradient_matches_cpu_in_every_deconv_algo() {
    let algos = [
        DeconvAlgo::Direct,
        DeconvAlgo::RegisterTiled,
        DeconvAlgo::Blocked,
    ];
    for (i, case) in conv_cases().iter().enumerate() {
        let salt = 100 + 10 * i as u64;
        let w = random(&case.weight_shape(), salt);
        let dy = random(&case.output_shape(), salt + 1);
        let conv = train_conv(case, &w, None);
        let dy_gpu = gpu().upload(&dy).unwrap();
        let mut pass = gpu().pass();
        conv.record_pack(&mut pass).unwrap();
        let mut outs: Vec<_> = algos
            .iter()
            .map(|&a| {
                conv.record_backward_input_with(&mut pass, &dy_gpu, &case.input, a)
                    .unwrap()
            })
            .collect();
        outs.push(
            conv.record_backward_input(&mut pass, &dy_gpu, &case.input)
                .unwrap(),
        );
        let got = pass.finish(&outs.iter().collect::<Vec<_>>()).unwrap();
        let s = (case.stride, case.stride);
        let p = (case.pad, case.pad);
        let hw = (case.input[2], case.input[3]);
        let want = conv2d_backward_input_ref(&dy, &w, hw, s, p).unwrap();
        assert_eq!(want.shape(), case.input);
        for (g, name) in got.iter().zip(["direct", "register", "blocked", "default"]) {
            assert_eq!(g.shape(), case.input, "{case:?} {name}");
            assert_close(
                &format!("conv input grad {case:?} {name}"),
                g.data(),
                want.data(),
                TOL,
            );
        }
    }
}

#[test]
fn weight_gradient_matches_cpu() {
    let mut cases = conv_cases();
    // Many pixels, few 16 x 8 blocks: the pixels split into many ranges.
    cases.push(ConvCase {
        input: [3, 3, 41, 39],
        cout: 5,
        k: 3,
        stride: 1,
        pad: 1,
        bias: false,
    });
    // 33 channels: two whole 16-channel blocks and one of a single channel,
    // over several pixel ranges.
    cases.push(ConvCase {
        input: [2, 5, 23, 19],
        cout: 33,
        k: 3,
        stride: 1,
        pad: 1,
        bias: false,
    });
    // Fewer than 64 pixels: a single range, written straight to dw.
    cases.push(ConvCase {
        input: [1, 9, 5, 6],
        cout: 17,
        k: 3,
        stride: 2,
        pad: 1,
        bias: false,
    });
    // 70 outputs (two packed rows of 64 for the GEMM path's dy rows, three
    // 32-channel blocks) and K = 99, not a whole number of vec4s.
    cases.push(ConvCase {
        input: [2, 11, 10, 9],
        cout: 70,
        k: 3,
        stride: 1,
        pad: 1,
        bias: false,
    });
    // Unpadded 3x3: Winograd's tiles overhang the output's edge.
    cases.push(ConvCase {
        input: [2, 6, 11, 13],
        cout: 9,
        k: 3,
        stride: 1,
        pad: 0,
        bias: false,
    });
    // Every kernel (Winograd on the 3x3 stride-1 cases); the GEMM path also with a budget of 16 KiB a set of
    // rows, so a layer runs in many rounds, each added to dw. One scratch
    // serves every case, as one serves every layer of a step: buffers grown
    // for one layer are reused, with stale contents, by the next.
    let mut small = WeightGradScratch::with_budget(16 << 10);
    let mut scratch = WeightGradScratch::default();
    for (i, case) in cases.iter().enumerate() {
        let salt = 200 + 10 * i as u64;
        let x = random(&case.input, salt);
        let w = random(&case.weight_shape(), salt + 1);
        let dy = random(&case.output_shape(), salt + 2);
        let conv = train_conv(case, &w, None);
        let (xg, dyg) = (gpu().upload(&x).unwrap(), gpu().upload(&dy).unwrap());
        let s = (case.stride, case.stride);
        let p = (case.pad, case.pad);
        let want = conv2d_backward_weight_ref(&x, &dy, (case.k, case.k), s, p).unwrap();
        let winograd = (case.k, case.stride) == (3, 1);
        for (algo, budget) in [
            (WeightGradAlgo::SplitK, "default"),
            (WeightGradAlgo::Im2rowGemm, "default"),
            (WeightGradAlgo::Im2rowGemm, "16 KiB"),
            (WeightGradAlgo::Winograd, "default"),
        ] {
            if algo == WeightGradAlgo::Winograd && !winograd {
                continue;
            }
            let scratch = match budget {
                "default" => &mut scratch,
                _ => &mut small,
            };
            let mut pass = gpu().pass();
            let dw = conv
                .record_backward_weight_with(&mut pass, &xg, &dyg, algo, scratch)
                .unwrap();
            let got = pass.finish(&[&dw]).unwrap().remove(0);
            assert_eq!(got.shape(), case.weight_shape());
            assert_close(
                &format!("conv weight grad {algo:?} ({budget} rows) {case:?}"),
                got.data(),
                want.data(),
                TOL,
            );
        }
    }
}

/// Where the policy takes each weight-gradient kernel: on CPU adapters
/// Winograd on 3x3 stride-1 layers of 16+ channels, the GEMM path from 1024
/// taps elsewhere (ResNet-18's 128- to 512-channel 3x3 stride-2 layers),
/// split-K below (conv1, the 1x1 downsamples); split-K on GPUs.
#[test]
fn policy_picks_each_weight_gradient_kernel_where_it_measured_fastest() {
    use dtp::engine::AdapterChoice;
    use dtp::ops::conv::policy::ConvShape;
    let cpu = KernelPolicy {
        adapter: AdapterChoice::Cpu,
        conv: None,
        winograd: true,
        deconv: None,
        weight_grad: None,
    };
    let shape = |cin, cout, k, stride| ConvShape {
        n: 8,
        cin,
        cout,
        ho: 28,
        wo: 28,
        kh: k,
        kw: k,
        stride: (stride, stride),
        pad: (k / 2, k / 2),
        im2col_fits: true,
        winograd_weights: false,
    };
    for (s, algo) in [
        (shape(64, 64, 3, 1), WeightGradAlgo::Winograd),
        (shape(512, 512, 3, 1), WeightGradAlgo::Winograd),
        (shape(128, 256, 3, 2), WeightGradAlgo::Im2rowGemm),
        (shape(1024, 512, 1, 1), WeightGradAlgo::Im2rowGemm),
        (shape(18, 64, 7, 2), WeightGradAlgo::SplitK),
        (shape(64, 128, 3, 2), WeightGradAlgo::SplitK),
        (shape(256, 512, 1, 2), WeightGradAlgo::SplitK),
        (shape(5, 7, 3, 1), WeightGradAlgo::SplitK),
    ] {
        assert_eq!(cpu.weight_grad(&s), algo, "{s:?}");
    }
    let off = KernelPolicy {
        winograd: false,
        ..cpu
    };
    assert_eq!(
        off.weight_grad(&shape(64, 64, 3, 1)),
        WeightGradAlgo::SplitK
    );
    let gpu = KernelPolicy {
        adapter: AdapterChoice::Gpu,
        ..cpu
    };
    assert_eq!(
        gpu.weight_grad(&shape(512, 512, 3, 1)),
        WeightGradAlgo::SplitK
    );
    let forced = KernelPolicy {
        weight_grad: Some(WeightGradAlgo::Winograd),
        ..gpu
    };
    assert_eq!(
        forced.weight_grad(&shape(5, 7, 3, 1)),
        WeightGradAlgo::Winograd
    );
    // Where it does not apply, the table's own choice.
    assert_eq!(
        forced.weight_grad(&shape(5, 7, 3, 2)),
        WeightGradAlgo::SplitK
    );
}

/// A square layer of kernel `k`, stride `stride` and padding k / 2.
fn geom(n: usize, cin: usize, side: usize, cout: usize, k: usize, stride: usize) -> ConvGeom {
    ConvGeom::new(
        [n, cin, side, side],
        [cout, cin, k, k],
        (stride, stride),
        (k / 2, k / 2),
    )
    .unwrap()
}

/// Winograd's cuts: every tile in one split, the rows and products within
/// the budget; None on other shapes or past the budget.
#[test]
fn winograd_weight_gradient_plan_covers_every_tile() {
    let budget = 128u64 << 20;
    for g in [
        geom(8, 64, 56, 64, 3, 1),
        geom(8, 512, 7, 512, 3, 1),
        geom(3, 5, 13, 7, 3, 1),
    ] {
        let plan = winograd_grad_plan(&g, budget).unwrap();
        let tiles = g.n * g.ho.div_ceil(4) * g.wo.div_ceil(4);
        assert!(plan.tiles_pad >= tiles && plan.tiles_pad == plan.splits * plan.tiles_per_split);
        assert!((plan.splits - 1) * plan.tiles_per_split < tiles, "{plan:?}");
        assert!(
            plan.row_pitch >= g.cin && plan.row_pitch.is_multiple_of(4),
            "{plan:?}"
        );
        let rows = 36 * plan.tiles_pad * plan.row_pitch.max(packed_channels(g.cout)) * 4;
        let products = 36 * plan.splits * g.cout * g.cin * 4;
        assert!(rows.max(products) as u64 <= budget, "{plan:?}");
    }
    // ResNet-18's layer1 at batch 8: 1568 tiles in splits for parallelism.
    assert!(
        winograd_grad_plan(&geom(8, 64, 56, 64, 3, 1), budget)
            .unwrap()
            .splits
            > 1
    );
    assert!(winograd_grad_plan(&geom(8, 64, 56, 64, 3, 2), budget).is_none());
    assert!(winograd_grad_plan(&geom(64, 64, 56, 64, 3, 1), 1 << 20).is_none());
}

/// The GEMM path's cuts: every pixel in exactly one split, splits within
/// the loop limit and the budget, enough splits in a round to fill the
/// device; ResNet-18's conv1 at batch 64 needs many rounds, its layer4 at
/// batch 8 one split.
#[test]
fn weight_gradient_rows_plan_covers_every_pixel() {
    let budget = 128u64 << 20;
    for (g, many_rounds) in [
        (geom(64, 18, 224, 64, 7, 2), true),
        (geom(8, 18, 224, 64, 7, 2), true),
        (geom(8, 512, 7, 512, 3, 1), false),
        (geom(64, 64, 56, 64, 3, 1), true),
        (geom(8, 64, 56, 64, 3, 1), false),
        (geom(1, 3, 5, 2, 3, 1), false),
    ] {
        let plan = rows_plan(&g, budget).unwrap();
        let pixels = g.n * g.ho * g.wo;
        let k = g.cin * g.kh * g.kw;
        assert!(plan.splits * plan.per_split >= pixels, "{plan:?}");
        assert!((plan.splits - 1) * plan.per_split < pixels, "{plan:?}");
        assert!(plan.per_split <= 32768, "{plan:?}");
        assert!(
            plan.k_pitch >= k && plan.k_pitch.is_multiple_of(4),
            "{plan:?}"
        );
        let rows = (plan.per_round * plan.per_split * plan.k_pitch * 4) as u64;
        assert!(rows <= budget, "{plan:?}");
        assert_eq!(
            plan.splits.div_ceil(plan.per_round) > 1,
            many_rounds,
            "{plan:?}"
        );
        // 32 x 16 GEMM blocks times the splits of a round.
        let blocks = plan.k_pitch.div_ceil(16) * g.cout.div_ceil(32);
        assert!(
            blocks * plan.per_round >= 4096
                || plan.per_split == 256
                || plan.splits == plan.per_round,
            "{plan:?}"
        );
    }
    let plan = rows_plan(&geom(8, 512, 7, 512, 3, 1), budget).unwrap();
    assert_eq!(plan.splits, 1, "{plan:?}");
    // A budget below one pixel's taps is an error, not a panic.
    assert!(rows_plan(&geom(1, 512, 7, 512, 3, 1), 1000).is_err());
}

/// A resumed training run must repeat an uninterrupted one bit for bit, so
/// the split-K weight gradient and the batch statistics (fixed reduction
/// orders, no atomics) give identical bits when run twice.
#[test]
fn weight_gradient_and_batch_statistics_repeat_bit_for_bit() {
    let case = ConvCase {
        input: [3, 3, 41, 39],
        cout: 5,
        k: 3,
        stride: 1,
        pad: 1,
        bias: false,
    };
    let x = random(&case.input, 250);
    let w = random(&case.weight_shape(), 251);
    let dy = random(&case.output_shape(), 252);
    let conv = train_conv(&case, &w, None);
    let (xg, dyg) = (gpu().upload(&x).unwrap(), gpu().upload(&dy).unwrap());
    let mut pass = gpu().pass();
    let mut outs = Vec::new();
    let mut scratch = WeightGradScratch::default();
    for _ in 0..2 {
        for algo in [WeightGradAlgo::SplitK, WeightGradAlgo::Im2rowGemm] {
            outs.push(
                conv.record_backward_weight_with(&mut pass, &xg, &dyg, algo, &mut scratch)
                    .unwrap(),
            );
        }
        let stats = batch_norm_stats(&mut pass, &xg).unwrap();
        outs.extend([stats.mean, stats.var]);
    }
    let got = pass.finish(&outs.iter().collect::<Vec<_>>()).unwrap();
    let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let names = ["dw (split-K)", "dw (GEMM)", "mean", "var"];
    for (a, name) in got[..4].iter().zip(names) {
        assert!(
            a.first_non_finite().is_none(),
            "{name} has non-finite values"
        );
    }
    for (i, name) in names.iter().enumerate() {
        assert_eq!(
            bits(&got[i]),
            bits(&got[i + 4]),
            "{name} differs between runs"
        );
    }
}

#[test]
fn channel_sum_matches_cpu() {
    for (i, shape) in [vec![3, 7, 5, 9], vec![5, 67], vec![1, 3, 11, 13]]
        .iter()
        .enumerate()
    {
        let t = random(shape, 300 + i as u64);
        let mut pass = gpu().pass();
        let s = channel_sum(&mut pass, &gpu().upload(&t).unwrap()).unwrap();
        let got = pass.finish(&[&s]).unwrap().remove(0);
        let want = channel_sum_ref(&t).unwrap();
        assert_eq!(want.shape(), [shape[1]]);
        assert_close(
            &format!("channel sum {shape:?}"),
            got.data(),
            want.data(),
            TOL,
        );
    }
}

/// After `record_pack`, the forward kernels compute `conv2d_ref` of the
/// master weight; after the master changes on the device (as Adam changes
/// it), packing again follows it.
#[test]
fn pack_then_forward_equals_conv2d_ref() {
    let algos = [
        ConvAlgo::Direct,
        ConvAlgo::RegisterTiled,
        ConvAlgo::WorkgroupTiled,
        ConvAlgo::Blocked,
        ConvAlgo::BlockedDeep,
        ConvAlgo::BlockedWide,
    ];
    for (i, case) in conv_cases().iter().enumerate() {
        let salt = 400 + 10 * i as u64;
        let x = random(&case.input, salt);
        let w = random(&case.weight_shape(), salt + 1);
        let w2 = random(&case.weight_shape(), salt + 2);
        let b = case.bias.then(|| random(&[case.cout], salt + 3));
        let conv = train_conv(case, &w, b.as_ref());
        let xg = gpu().upload(&x).unwrap();
        let s = (case.stride, case.stride);
        let p = (case.pad, case.pad);
        for (round, weight) in [&w, &w2].into_iter().enumerate() {
            if round > 0 {
                gpu().queue.write_buffer(
                    &conv.weight().buffer,
                    0,
                    bytemuck::cast_slice(weight.data()),
                );
            }
            let mut pass = gpu().pass();
            conv.record_pack(&mut pass).unwrap();
            // BlockedWide takes rows of a multiple of 4 pixels only.
            let wo = (case.input[3] + 2 * case.pad - case.k) / case.stride + 1;
            let algos: Vec<ConvAlgo> = algos
                .into_iter()
                .filter(|&a| a != ConvAlgo::BlockedWide || wo % 4 == 0)
                .collect();
            let outs: Vec<_> = algos
                .iter()
                .map(|&a| conv.record_forward(&mut pass, &xg, a).unwrap())
                .collect();
            let got = pass.finish(&outs.iter().collect::<Vec<_>>()).unwrap();
            let want = conv2d_ref(&x, weight, b.as_ref(), s, p).unwrap();
            for (g, a) in got.iter().zip(&algos) {
                assert_eq!(g.shape(), want.shape());
                assert_close(
                    &format!("packed forward {case:?} {a:?} round {round}"),
                    g.data(),
                    want.data(),
                    TOL,
                );
            }
        }
    }
}

/// On 3x3 stride-1 layers the trainer's forward and input gradient can run
/// as Winograd over weights transformed on the device at each pack: against
/// `conv2d_ref` and `conv2d_backward_input_ref`, at odd map sizes and
/// channel counts, every padding the input gradient takes (2 - pad), and
/// again after the master weight changes on the device.
#[test]
fn winograd_forward_and_input_gradient_match_cpu() {
    let c = |input, cout, pad, bias| ConvCase {
        input,
        cout,
        k: 3,
        stride: 1,
        pad,
        bias,
    };
    let cases = [
        c([3, 5, 13, 11], 7, 1, true),
        c([3, 6, 13, 11], 70, 1, false),
        c([2, 9, 11, 13], 10, 0, true),
        c([1, 4, 7, 9], 5, 2, false),
        c([1, 37, 6, 7], 40, 1, true),
    ];
    for (i, case) in cases.iter().enumerate() {
        let salt = 700 + 10 * i as u64;
        let x = random(&case.input, salt);
        let dy = random(&case.output_shape(), salt + 1);
        let b = case.bias.then(|| random(&[case.cout], salt + 2));
        let w = random(&case.weight_shape(), salt + 3);
        let w2 = random(&case.weight_shape(), salt + 4);
        let s = (case.stride, case.stride);
        let p = (case.pad, case.pad);
        // Forced, so that layers of a few channels keep Winograd weights.
        let policy = KernelPolicy {
            conv: Some(ConvAlgo::Winograd),
            ..KernelPolicy::for_gpu(gpu()).unwrap()
        };
        let conv = TrainConv2d::with_policy(gpu(), &w, b.as_ref(), s, p, &policy).unwrap();
        let (xg, dyg) = (gpu().upload(&x).unwrap(), gpu().upload(&dy).unwrap());
        let hw = (case.input[2], case.input[3]);
        for (round, weight) in [&w, &w2].into_iter().enumerate() {
            if round > 0 {
                gpu().queue.write_buffer(
                    &conv.weight().buffer,
                    0,
                    bytemuck::cast_slice(weight.data()),
                );
            }
            let mut pass = gpu().pass();
            conv.record_pack(&mut pass).unwrap();
            let y = conv
                .record_forward(&mut pass, &xg, ConvAlgo::Winograd)
                .unwrap();
            let dx = conv
                .record_backward_input_winograd(&mut pass, &dyg, &case.input)
                .unwrap();
            let got = pass.finish(&[&y, &dx]).unwrap();
            let want_y = conv2d_ref(&x, weight, b.as_ref(), s, p).unwrap();
            let want_dx = conv2d_backward_input_ref(&dy, weight, hw, s, p).unwrap();
            assert_eq!(got[0].shape(), want_y.shape());
            assert_eq!(got[1].shape(), case.input);
            assert_close(
                &format!("winograd forward {case:?} round {round}"),
                got[0].data(),
                want_y.data(),
                TOL,
            );
            assert_close(
                &format!("winograd input grad {case:?} round {round}"),
                got[1].data(),
                want_dx.data(),
                TOL,
            );
        }
    }
    // Strided layers have no Winograd input gradient.
    let strided = c([1, 4, 9, 9], 5, 1, false);
    let strided = ConvCase {
        stride: 2,
        ..strided
    };
    let conv = train_conv(&strided, &random(&strided.weight_shape(), 790), None);
    let dy = gpu().upload(&random(&strided.output_shape(), 791)).unwrap();
    let mut pass = gpu().pass();
    let Err(e) = conv.record_backward_input_winograd(&mut pass, &dy, &strided.input) else {
        panic!("a stride-2 input gradient ran as Winograd");
    };
    assert!(e.to_string().contains("stride (2, 2)"), "{e}");
    // The adapter's own policy never takes Winograd on 5 channels (from 16
    // on CPU adapters, never on GPUs), so such a layer keeps no Winograd
    // weights, and asking for them anyway is an error, not a wrong answer.
    if std::env::var_os("DTP_CONV_KERNEL").is_none() {
        let few = c([1, 5, 9, 9], 7, 1, false);
        let conv = train_conv(&few, &random(&few.weight_shape(), 792), None);
        let dy = gpu().upload(&random(&few.output_shape(), 793)).unwrap();
        let mut pass = gpu().pass();
        assert!(conv
            .record_backward_input_winograd(&mut pass, &dy, &few.input)
            .is_err());
        let x = gpu().upload(&random(&few.input, 794)).unwrap();
        assert!(conv
            .record_forward(&mut pass, &x, ConvAlgo::Winograd)
            .is_err());
    }
}

/// Central differences of `sum(r * f(x))` with respect to every element of
/// `x`, against `analytic` (the backward of `f` at dy = r).
fn finite_differences(
    what: &str,
    x: &Tensor,
    r: &Tensor,
    analytic: &Tensor,
    h: f32,
    tol: f64,
    f: impl Fn(&Tensor) -> Tensor,
) {
    let objective = |t: &Tensor| -> f64 {
        f(t).data()
            .iter()
            .zip(r.data())
            .map(|(&a, &b)| a as f64 * b as f64)
            .sum()
    };
    let numeric: Vec<f32> = (0..x.len())
        .map(|i| {
            let (mut up, mut down) = (x.clone(), x.clone());
            up.data_mut()[i] += h;
            down.data_mut()[i] -= h;
            ((objective(&up) - objective(&down)) / (2.0 * h as f64)) as f32
        })
        .collect();
    assert_eq!(analytic.shape(), x.shape(), "{what}");
    assert_close(what, analytic.data(), &numeric, tol);
}

#[test]
fn conv_backward_references_match_finite_differences() {
    let cases = [
        ConvCase {
            input: [2, 3, 6, 5],
            cout: 4,
            k: 3,
            stride: 2,
            pad: 1,
            bias: true,
        },
        ConvCase {
            input: [1, 2, 8, 7],
            cout: 3,
            k: 7,
            stride: 2,
            pad: 3,
            bias: true,
        },
        ConvCase {
            input: [2, 3, 5, 6],
            cout: 2,
            k: 1,
            stride: 2,
            pad: 0,
            bias: true,
        },
    ];
    for (i, case) in cases.iter().enumerate() {
        let salt = 500 + 10 * i as u64;
        let x = random(&case.input, salt);
        let w = random(&case.weight_shape(), salt + 1);
        let b = random(&[case.cout], salt + 2);
        let r = random(&case.output_shape(), salt + 3);
        let s = (case.stride, case.stride);
        let p = (case.pad, case.pad);
        let hw = (case.input[2], case.input[3]);
        // The convolution is linear in each argument, so a large step has
        // no truncation error and little rounding error.
        let h = 0.25;
        let dx = conv2d_backward_input_ref(&r, &w, hw, s, p).unwrap();
        finite_differences(&format!("fd conv dx {case:?}"), &x, &r, &dx, h, 1e-4, |t| {
            conv2d_ref(t, &w, Some(&b), s, p).unwrap()
        });
        let dw = conv2d_backward_weight_ref(&x, &r, (case.k, case.k), s, p).unwrap();
        finite_differences(&format!("fd conv dw {case:?}"), &w, &r, &dw, h, 1e-4, |t| {
            conv2d_ref(&x, t, Some(&b), s, p).unwrap()
        });
        let db = channel_sum_ref(&r).unwrap();
        finite_differences(&format!("fd conv db {case:?}"), &b, &r, &db, h, 1e-4, |t| {
            conv2d_ref(&x, &w, Some(t), s, p).unwrap()
        });
    }
}

#[test]
fn batch_norm_backward_references_match_finite_differences() {
    let eps = 1e-3;
    for (i, shape) in [[2, 3, 3, 5], [3, 2, 1, 3]].iter().enumerate() {
        let salt = 600 + 10 * i as u64;
        let c = shape[1];
        let x = random(shape, salt);
        let gamma = Tensor::random(&[c], seed(salt + 1), 0.5, 1.5);
        let beta = random(&[c], salt + 2);
        let r = random(shape, salt + 3);
        let (_, stats) = batch_norm_train_ref(&x, &gamma, &beta, eps).unwrap();
        let (dx, dgamma, dbeta) =
            batch_norm_train_backward_ref(&x, &r, &gamma, &stats, eps).unwrap();
        let h = 1e-2;
        let y = |x: &Tensor, g: &Tensor, b: &Tensor| batch_norm_train_ref(x, g, b, eps).unwrap().0;
        finite_differences(&format!("fd bn dx {shape:?}"), &x, &r, &dx, h, 1e-3, |t| {
            y(t, &gamma, &beta)
        });
        finite_differences(
            &format!("fd bn dgamma {shape:?}"),
            &gamma,
            &r,
            &dgamma,
            h,
            1e-3,
            |t| y(&x, t, &beta),
        );
        finite_differences(
            &format!("fd bn dbeta {shape:?}"),
            &beta,
            &r,
            &dbeta,
            h,
            1e-3,
            |t| y(&x, &gamma, t),
        );
        // Frozen: the inference norm with running statistics.
        let bn = BatchNorm {
            mean: random(&[c], salt + 4),
            var: Tensor::random(&[c], seed(salt + 5), 0.2, 2.0),
            gamma: gamma.clone(),
            beta: beta.clone(),
            eps,
        };
        let frozen = batch_norm_frozen_backward_ref(&r, &bn.gamma, &bn.var, eps).unwrap();
        finite_differences(
            &format!("fd bn frozen dx {shape:?}"),
            &x,
            &r,
            &frozen,
            h,
            1e-3,
            |t| batch_norm_ref(t, &bn).unwrap(),
        );
    }
}

/// Channel counts past one 64-lane workgroup's stride and values per
/// channel that are not multiples of 64.
const BN_SHAPES: [[usize; 4]; 3] = [[3, 5, 7, 9], [2, 67, 3, 5], [4, 3, 13, 11]];

#[test]
fn batch_norm_training_matches_cpu() {
    let eps = 1e-5;
    for (i, shape) in BN_SHAPES.iter().enumerate() {
        let salt = 700 + 10 * i as u64;
        let c = shape[1];
        // An offset mean, so a one-pass variance would lose digits.
        let x = Tensor::random(shape, seed(salt), 2.0, 4.0);
        let dy = random(shape, salt + 1);
        let gamma = Tensor::random(&[c], seed(salt + 2), 0.5, 1.5);
        let beta = random(&[c], salt + 3);
        let (y_want, stats_want) = batch_norm_train_ref(&x, &gamma, &beta, eps).unwrap();
        let (dx_want, dg_want, db_want) =
            batch_norm_train_backward_ref(&x, &dy, &gamma, &stats_want, eps).unwrap();
        let up = |t: &Tensor| gpu().upload(t).unwrap();
        let (xg, dyg, gg, bg) = (up(&x), up(&dy), up(&gamma), up(&beta));
        let mut pass = gpu().pass();
        let stats = batch_norm_stats(&mut pass, &xg).unwrap();
        let y = batch_norm_apply(&mut pass, &xg, &stats.mean, &stats.var, &gg, &bg, eps).unwrap();
        let (dx, dg, db) =
            batch_norm_train_backward(&mut pass, &xg, &dyg, &gg, &stats, eps).unwrap();
        let got = pass
            .finish(&[&stats.mean, &stats.var, &y, &dx, &dg, &db])
            .unwrap();
        let want = [
            &stats_want.mean,
            &stats_want.var,
            &y_want,
            &dx_want,
            &dg_want,
            &db_want,
        ];
        for ((g, w), name) in got
            .iter()
            .zip(want)
            .zip(["mean", "var", "y", "dx", "dgamma", "dbeta"])
        {
            assert_eq!(g.shape(), w.shape(), "{name}");
            assert_close(&format!("bn {name} {shape:?}"), g.data(), w.data(), TOL);
        }
    }
}

#[test]
fn frozen_batch_norm_backward_matches_cpu() {
    let eps = 1e-5;
    for (i, shape) in BN_SHAPES.iter().enumerate() {
        let salt = 800 + 10 * i as u64;
        let c = shape[1];
        let dy = random(shape, salt);
        let gamma = random(&[c], salt + 1);
        let var = Tensor::random(&[c], seed(salt + 2), 0.1, 3.0);
        let want = batch_norm_frozen_backward_ref(&dy, &gamma, &var, eps).unwrap();
        let up = |t: &Tensor| gpu().upload(t).unwrap();
        let mut pass = gpu().pass();
        let dx = batch_norm_frozen_backward(&mut pass, &up(&dy), &up(&gamma), &up(&var), eps, None)
            .unwrap();
        let got = pass.finish(&[&dx]).unwrap().remove(0);
        assert_close(
            &format!("bn frozen dx {shape:?}"),
            got.data(),
            want.data(),
            TOL,
        );
    }
}

/// The norm with a ReLU mask before it and a residual and ReLU after it,
/// in one pass, against the same steps on the CPU (every combination).
#[test]
fn fused_batch_norm_matches_cpu() {
    let eps = 1e-5;
    for (i, shape) in BN_SHAPES.iter().enumerate() {
        let salt = 900 + 10 * i as u64;
        let c = shape[1];
        let bn = BatchNorm {
            mean: random(&[c], salt),
            var: Tensor::random(&[c], seed(salt + 1), 0.1, 3.0),
            gamma: random(&[c], salt + 2),
            beta: random(&[c], salt + 3),
            eps,
        };
        let x = random(shape, salt + 4);
        let r = random(shape, salt + 5);
        // About half the mask is not positive, and some of it exactly 0.
        let m = Tensor::from_fn(shape, |j| {
            let v = x.data()[(j * 7 + 3) % x.len()];
            if j % 5 == 0 {
                0.0
            } else {
                v
            }
        });
        let up = |t: &Tensor| gpu().upload(t).unwrap();
        let (xg, rg, mg) = (up(&x), up(&r), up(&m));
        let stats = [up(&bn.mean), up(&bn.var), up(&bn.gamma), up(&bn.beta)];
        for flags in 0..8u32 {
            let pick = |bit: u32| flags & bit != 0;
            let want = batch_norm_fused_ref(
                &x,
                &bn,
                BnEpilogue {
                    mask: pick(4).then_some(&m),
                    residual: pick(1).then_some(&r),
                    relu: pick(2),
                },
            )
            .unwrap();
            let mut pass = gpu().pass();
            let e = BnEpilogue {
                mask: pick(4).then_some(&mg),
                residual: pick(1).then_some(&rg),
                relu: pick(2),
            };
            let y = batch_norm_fused(
                &mut pass,
                &xg,
                [&stats[0], &stats[1], &stats[2], &stats[3]],
                eps,
                e,
            )
            .unwrap();
            let got = pass.finish(&[&y]).unwrap().remove(0);
            assert_close(
                &format!("fused bn {flags:03b} {shape:?}"),
                got.data(),
                want.data(),
                TOL,
            );
        }
        // The frozen backward with the mask is the fused kernel's scaling.
        let want = batch_norm_frozen_backward_ref(&x, &bn.gamma, &bn.var, eps).unwrap();
        let masked = Tensor::from_fn(shape, |j| {
            if m.data()[j] > 0.0 {
                want.data()[j]
            } else {
                0.0
            }
        });
        let mut pass = gpu().pass();
        let dx = batch_norm_frozen_backward(&mut pass, &xg, &stats[2], &stats[1], eps, Some(&mg))
            .unwrap();
        let got = pass.finish(&[&dx]).unwrap().remove(0);
        assert_close(
            &format!("masked frozen dx {shape:?}"),
            got.data(),
            masked.data(),
            TOL,
        );
    }
}

/// PyTorch's update by hand: momentum 0.1, 4 values per channel, so the
/// running variance takes the batch variance times 4 / 3.
#[test]
fn running_stats_update_matches_hand_computation() {
    let stats = BnBatchStats {
        mean: Tensor::new(vec![2], vec![1.0, -2.0]).unwrap(),
        var: Tensor::new(vec![2], vec![3.0, 0.75]).unwrap(),
    };
    let rm0 = Tensor::new(vec![2], vec![0.5, 0.0]).unwrap();
    let rv0 = Tensor::new(vec![2], vec![1.0, 2.0]).unwrap();
    // 0.9 * 0.5 + 0.1 * 1, 0.9 * 0 + 0.1 * -2; 0.9 * 1 + 0.1 * 4, 0.9 * 2 + 0.1 * 1.
    let hand_mean = [0.55, -0.2];
    let hand_var = [1.3, 1.9];
    let (mut rm, mut rv) = (rm0.clone(), rv0.clone());
    update_running_stats_ref(&mut rm, &mut rv, &stats, 4, 0.1).unwrap();
    assert_close("running mean (cpu)", rm.data(), &hand_mean, 1e-6);
    assert_close("running var (cpu)", rv.data(), &hand_var, 1e-6);

    let up = |t: &Tensor| gpu().upload(t).unwrap();
    let (rmg, rvg) = (up(&rm0), up(&rv0));
    let sg = BnBatchStats {
        mean: up(&stats.mean),
        var: up(&stats.var),
    };
    let mut pass = gpu().pass();
    update_running_stats(&mut pass, &rmg, &rvg, &sg, 4, 0.1).unwrap();
    let got = pass.finish(&[&rmg, &rvg]).unwrap();
    assert_close("running mean (gpu)", got[0].data(), &hand_mean, 1e-6);
    assert_close("running var (gpu)", got[1].data(), &hand_var, 1e-6);
}

#[test]
fn bad_shapes_give_errors() {
    let w = Tensor::zeros(&[4, 3, 3, 3]);
    let x = Tensor::zeros(&[1, 3, 8, 8]);
    let dy = Tensor::zeros(&[1, 4, 8, 8]);
    // An output gradient of the wrong size, channel count or rank.
    assert!(
        conv2d_backward_input_ref(&Tensor::zeros(&[1, 4, 7, 8]), &w, (8, 8), (1, 1), (1, 1))
            .is_err()
    );
    assert!(
        conv2d_backward_input_ref(&Tensor::zeros(&[1, 5, 8, 8]), &w, (8, 8), (1, 1), (1, 1))
            .is_err()
    );
    assert!(
        conv2d_backward_weight_ref(&x, &Tensor::zeros(&[4, 8, 8]), (3, 3), (1, 1), (1, 1)).is_err()
    );
    assert!(conv2d_backward_weight_ref(&x, &dy, (3, 3), (2, 2), (1, 1)).is_err());
    assert!(channel_sum_ref(&Tensor::zeros(&[2, 3, 4])).is_err());

    let conv = TrainConv2d::new(gpu(), &w, None, (1, 1), (1, 1)).unwrap();
    assert!(TrainConv2d::new(gpu(), &w, Some(&Tensor::zeros(&[3])), (1, 1), (1, 1)).is_err());
    let up = |t: &Tensor| gpu().upload(t).unwrap();
    let (xg, dyg) = (up(&x), up(&dy));
    let mut pass = gpu().pass();
    assert!(conv
        .record_backward_input(&mut pass, &up(&Tensor::zeros(&[1, 4, 6, 8])), &[1, 3, 8, 8])
        .is_err());
    assert!(conv
        .record_backward_input(&mut pass, &dyg, &[1, 2, 8, 8])
        .is_err());
    let mut scratch = WeightGradScratch::default();
    assert!(conv
        .record_backward_weight(
            &mut pass,
            &up(&Tensor::zeros(&[1, 2, 8, 8])),
            &dyg,
            &mut scratch
        )
        .is_err());
    assert!(conv
        .record_backward_weight(
            &mut pass,
            &xg,
            &up(&Tensor::zeros(&[2, 4, 8, 8])),
            &mut scratch
        )
        .is_err());
    assert!(channel_sum(&mut pass, &up(&Tensor::zeros(&[2, 3, 4]))).is_err());
    // Output padding must stay below the stride.
    let d = GpuDeconv2d::new(gpu(), &w, None, (2, 2), (1, 1)).unwrap();
    assert!(d.clone().with_output_padding((1, 1)).is_ok());
    assert!(d.with_output_padding((2, 0)).is_err());

    // Batch norm: per-channel parameters of the wrong length, mismatched
    // gradients, and a single value per channel (no unbiased variance).
    let c3 = Tensor::zeros(&[3]);
    let c4 = Tensor::zeros(&[4]);
    let bx = Tensor::zeros(&[2, 3, 2, 2]);
    assert!(batch_norm_train_ref(&bx, &c4, &c3, 1e-5).is_err());
    let (_, stats) = batch_norm_train_ref(&bx, &c3, &c3, 1e-5).unwrap();
    assert!(
        batch_norm_train_backward_ref(&bx, &Tensor::zeros(&[2, 3, 2, 1]), &c3, &stats, 1e-5)
            .is_err()
    );
    assert!(batch_norm_frozen_backward_ref(&bx, &c3, &c4, 1e-5).is_err());
    let (mut rm, mut rv) = (c3.clone(), c3.clone());
    assert!(update_running_stats_ref(&mut rm, &mut rv, &stats, 1, 0.1).is_err());
    assert!(update_running_stats_ref(&mut rm, &mut c4.clone(), &stats, 8, 0.1).is_err());

    let (bxg, c3g, c4g) = (up(&bx), up(&c3), up(&c4));
    let sg = BnBatchStats {
        mean: c3g.clone(),
        var: c3g.clone(),
    };
    assert!(batch_norm_stats(&mut pass, &up(&Tensor::zeros(&[2, 3]))).is_err());
    assert!(batch_norm_apply(&mut pass, &bxg, &c3g, &c3g, &c4g, &c3g, 1e-5).is_err());
    assert!(update_running_stats(&mut pass, &c3g, &c3g, &sg, 1, 0.1).is_err());
    assert!(update_running_stats(&mut pass, &c4g, &c4g, &sg, 8, 0.1).is_err());
    assert!(batch_norm_train_backward(
        &mut pass,
        &bxg,
        &up(&Tensor::zeros(&[2, 3, 2, 1])),
        &c3g,
        &sg,
        1e-5
    )
    .is_err());
    assert!(batch_norm_train_backward(&mut pass, &bxg, &bxg, &c4g, &sg, 1e-5).is_err());
    assert!(batch_norm_frozen_backward(&mut pass, &bxg, &c3g, &c4g, 1e-5, None).is_err());
}

/// A batch-norm channel reduction loops over a 64th of the channel's values
/// per invocation: just below lavapipe's 65535-iteration limit it matches
/// the reference (f64 sums here); past it, it is refused instead of summing
/// a prefix.
#[test]
fn batch_norm_reductions_at_the_loop_limit() {
    let g = gpu();
    let Some(limit) = g.loop_limit() else {
        common::skip(&format!(
            "{} has no loop limit to test at",
            g.adapter_name()
        ));
        return;
    };
    // 64 x (limit - 8) values: limit - 2 iterations with the 6 halvings.
    let m = 64 * (limit as usize - 8);
    let x = Tensor::random(&[1, 1, 1, m], seed(260), -1.0, 1.0);
    let mut pass = g.pass();
    let stats = batch_norm_stats(&mut pass, &g.upload(&x).unwrap()).unwrap();
    let got = pass.finish(&[&stats.mean, &stats.var]).unwrap();
    let mean = x.data().iter().map(|&v| v as f64).sum::<f64>() / m as f64;
    let var = x
        .data()
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / m as f64;
    assert!(
        (got[0].data()[0] as f64 - mean).abs() < 1e-5,
        "mean {} vs {mean}",
        got[0].data()[0]
    );
    assert!(
        (got[1].data()[0] as f64 / var - 1.0).abs() < 1e-4,
        "var {} vs {var}",
        got[1].data()[0]
    );
    let past = g.alloc(&[1, 1, 1, 64 * limit as usize]).unwrap();
    let mut pass = g.pass();
    let e = match batch_norm_stats(&mut pass, &past) {
        Ok(_) => panic!("a reduction past the limit was recorded"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("loop iterations") && e.contains("65535"), "{e}");
}
