//! Backward kernels, the MSE loss and Adam: each GPU kernel against its CPU
//! reference on awkward sizes (outputs poisoned with NaN), each backward CPU
//! reference against finite differences, and the shape errors.

mod common;

use common::{gpu, seed};
use dtp::ops::nn::activation::{activation_ref, relu_backward, relu_backward_ref};
use dtp::ops::nn::linear::{linear, linear_backward, linear_backward_ref, linear_ref, GpuLinear};
use dtp::ops::nn::pool::{
    global_avg_pool_backward, global_avg_pool_backward_ref, global_avg_pool_ref,
    max_pool2d_backward, max_pool2d_backward_ref, max_pool2d_ref,
};
use dtp::ops::train::adam::{adam, adam_ref, AdamConfig};
use dtp::ops::train::loss::{mse_loss, mse_loss_ref};
use dtp::ops::Activation;
use dtp::tensor::compare;
use dtp::Tensor;

const TOL: f64 = 1e-4;
/// Central differences of f32 forward references are good to about this.
const FD_TOL: f64 = 1e-3;

/// `common::assert_close`, printing the error it measured (`--nocapture`).
fn assert_close(what: &str, actual: &[f32], reference: &[f32], tol: f64) {
    assert_eq!(actual.len(), reference.len(), "{what}: length differs");
    let c = compare(actual, reference);
    eprintln!("{what}: {c}");
    assert!(c.rel_l2 < tol, "{what}: {c} (tolerance {tol:.1e})");
}

/// `x` with every value rounded to a multiple of `q`, after a ReLU: many
/// exact zeros and repeated values, so pooling windows hold ties.
fn with_ties(x: &Tensor, q: f32) -> Tensor {
    let mut t = activation_ref(x, Activation::Relu);
    t.data_mut()
        .iter_mut()
        .for_each(|v| *v = (*v / q).round() * q);
    t
}

/// Distinct values spaced 0.01 apart in a seeded random order, so no window
/// has a tie and a small perturbation never moves an argmax.
fn distinct(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let keys = Tensor::random(&[n], seed, 0.0, 1.0);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| keys.data()[a].total_cmp(&keys.data()[b]));
    let mut t = Tensor::zeros(shape);
    for (rank, &at) in order.iter().enumerate() {
        t.data_mut()[at] = (rank as f32 - n as f32 / 2.0) * 0.01;
    }
    t
}

/// Central differences of `sum_i r_i f(x)_i` with respect to every element
/// of `x`, where `r` is the random weighting also used as dy.
fn finite_differences(x: &Tensor, r: &Tensor, h: f32, f: impl Fn(&Tensor) -> Tensor) -> Vec<f32> {
    let functional = |t: &Tensor| -> f64 {
        let y = f(t);
        assert_eq!(y.shape(), r.shape(), "the weighting must match the output");
        y.data()
            .iter()
            .zip(r.data())
            .map(|(&a, &b)| a as f64 * b as f64)
            .sum()
    };
    (0..x.len())
        .map(|i| {
            let (mut plus, mut minus) = (x.clone(), x.clone());
            plus.data_mut()[i] += h;
            minus.data_mut()[i] -= h;
            // The step the f32 values really took.
            let step = plus.data()[i] as f64 - minus.data()[i] as f64;
            ((functional(&plus) - functional(&minus)) / step) as f32
        })
        .collect()
}

// ---------------------------------------------------------------- ReLU

#[test]
fn relu_backward_matches_reference() {
    let gpu = gpu();
    let s = seed(1);
    let shape = [3, 5, 7, 11];
    // Exact zeros in y, as real ReLU outputs have.
    let y = activation_ref(&Tensor::random(&shape, s, -1.0, 1.0), Activation::Relu);
    let dy = Tensor::random(&shape, s + 1, -1.0, 1.0);
    let expect = relu_backward_ref(&y, &dy).unwrap();
    let mut pass = gpu.pass();
    let dx = relu_backward(
        &mut pass,
        &gpu.upload(&y).unwrap(),
        &gpu.upload(&dy).unwrap(),
    )
    .unwrap();
    let got = pass.finish(&[&dx]).unwrap().remove(0);
    assert_eq!(got.shape(), &shape);
    assert_close("relu_backward", got.data(), expect.data(), TOL);
    // A pure select: bit-identical, zeros where y is not positive.
    assert_eq!(got.data(), expect.data());
    assert!(y
        .data()
        .iter()
        .zip(got.data())
        .all(|(&y, &g)| y > 0.0 || g == 0.0));
}

#[test]
fn relu_backward_reference_matches_finite_differences() {
    let s = seed(2);
    let shape = [2, 3, 4, 5];
    // Keep every input at least 0.1 away from the kink at 0.
    let mut x = Tensor::random(&shape, s, -1.0, 1.0);
    x.data_mut()
        .iter_mut()
        .for_each(|v| *v = if *v < 0.0 { *v - 0.1 } else { *v + 0.1 });
    let r = Tensor::random(&shape, s + 1, -1.0, 1.0);
    let y = activation_ref(&x, Activation::Relu);
    let analytic = relu_backward_ref(&y, &r).unwrap();
    let fd = finite_differences(&x, &r, 1e-2, |t| activation_ref(t, Activation::Relu));
    assert_close(
        "relu_backward vs finite differences",
        analytic.data(),
        &fd,
        FD_TOL,
    );
}

// ------------------------------------------------------------- pooling

/// (input shape, kernel, stride, pad)
const POOL_CASES: [([usize; 4], usize, usize, usize); 4] = [
    ([2, 3, 13, 17], 3, 2, 1), // ResNet's stem pool
    ([1, 4, 12, 9], 2, 2, 0),
    ([1, 2, 11, 7], 3, 1, 1), // every element in up to nine windows
    ([3, 1, 5, 6], 2, 3, 1),  // gaps between windows
];

fn check_max_pool_backward(
    what: &str,
    x: &Tensor,
    dy: &Tensor,
    kernel: usize,
    stride: usize,
    pad: usize,
) {
    let gpu = gpu();
    let expect = max_pool2d_backward_ref(x, dy, kernel, stride, pad).unwrap();
    let mut pass = gpu.pass();
    let dx = max_pool2d_backward(
        &mut pass,
        &gpu.upload(x).unwrap(),
        &gpu.upload(dy).unwrap(),
        kernel,
        stride,
        pad,
    )
    .unwrap();
    let got = pass.finish(&[&dx]).unwrap().remove(0);
    assert_eq!(got.shape(), x.shape(), "{what}");
    assert_close(what, got.data(), expect.data(), TOL);
}

#[test]
fn max_pool2d_backward_matches_reference() {
    for (i, &(shape, k, st, p)) in POOL_CASES.iter().enumerate() {
        let s = seed(10 + i as u64);
        let x = Tensor::random(&shape, s, -1.0, 1.0);
        let out = max_pool2d_ref(&x, k, st, p).unwrap();
        let dy = Tensor::random(out.shape(), s + 1, -1.0, 1.0);
        check_max_pool_backward(&format!("max_pool2d_backward case {i}"), &x, &dy, k, st, p);
    }
}

#[test]
fn max_pool2d_backward_with_ties_matches_reference() {
    for (i, &(shape, k, st, p)) in POOL_CASES.iter().enumerate() {
        let s = seed(20 + i as u64);
        let x = with_ties(&Tensor::random(&shape, s, -1.0, 1.0), 0.25);
        let zeros = x.data().iter().filter(|&&v| v == 0.0).count();
        assert!(zeros * 3 > x.len(), "the input should be mostly ties");
        let out = max_pool2d_ref(&x, k, st, p).unwrap();
        let dy = Tensor::random(out.shape(), s + 1, -1.0, 1.0);
        check_max_pool_backward(
            &format!("max_pool2d_backward ties case {i}"),
            &x,
            &dy,
            k,
            st,
            p,
        );
    }
}

#[test]
fn max_pool2d_backward_gives_ties_to_the_first_maximum() {
    // All zeros, 2x2 windows at stride 1: each window's first element wins.
    let x = Tensor::zeros(&[1, 1, 2, 3]);
    let dy = Tensor::new(vec![1, 1, 1, 2], vec![1.0, 2.0]).unwrap();
    let expect = [1.0, 2.0, 0.0, 0.0, 0.0, 0.0];
    assert_eq!(
        max_pool2d_backward_ref(&x, &dy, 2, 1, 0).unwrap().data(),
        &expect
    );
    check_max_pool_backward("ties to the first maximum", &x, &dy, 2, 1, 0);

    // Negative inputs with padding: the padding never wins.
    let x = Tensor::new(vec![1, 1, 2, 2], vec![-1.0; 4]).unwrap();
    let dy = Tensor::new(vec![1, 1, 1, 1], vec![3.0]).unwrap();
    let expect = [3.0, 0.0, 0.0, 0.0];
    assert_eq!(
        max_pool2d_backward_ref(&x, &dy, 3, 2, 1).unwrap().data(),
        &expect
    );
    check_max_pool_backward("padding never wins", &x, &dy, 3, 2, 1);
}

#[test]
fn max_pool2d_backward_reference_matches_finite_differences() {
    for (i, &(shape, k, st, p)) in [([1, 2, 5, 7], 3, 2, 1), ([2, 1, 4, 6], 2, 2, 0)]
        .iter()
        .enumerate()
    {
        let s = seed(30 + i as u64);
        let x = distinct(&shape, s);
        let out = max_pool2d_ref(&x, k, st, p).unwrap();
        let r = Tensor::random(out.shape(), s + 1, -1.0, 1.0);
        let analytic = max_pool2d_backward_ref(&x, &r, k, st, p).unwrap();
        // Half the spacing of the values: no argmax moves.
        let fd = finite_differences(&x, &r, 2e-3, |t| max_pool2d_ref(t, k, st, p).unwrap());
        assert_close(
            &format!("max_pool2d_backward case {i} vs finite differences"),
            analytic.data(),
            &fd,
            FD_TOL,
        );
    }
}

#[test]
fn global_avg_pool_backward_matches_reference() {
    let gpu = gpu();
    let s = seed(40);
    let (h, w) = (5, 9);
    let dy = Tensor::random(&[3, 7], s, -1.0, 1.0);
    let expect = global_avg_pool_backward_ref(&dy, h, w).unwrap();
    let mut pass = gpu.pass();
    let dx = global_avg_pool_backward(&mut pass, &gpu.upload(&dy).unwrap(), h, w).unwrap();
    let got = pass.finish(&[&dx]).unwrap().remove(0);
    assert_eq!(got.shape(), &[3, 7, h, w]);
    assert_close("global_avg_pool_backward", got.data(), expect.data(), TOL);
}

#[test]
fn global_avg_pool_backward_reference_matches_finite_differences() {
    let s = seed(41);
    let x = Tensor::random(&[2, 3, 3, 5], s, -1.0, 1.0);
    let r = Tensor::random(&[2, 3], s + 1, -1.0, 1.0);
    let analytic = global_avg_pool_backward_ref(&r, 3, 5).unwrap();
    let fd = finite_differences(&x, &r, 1e-2, |t| global_avg_pool_ref(t).unwrap());
    assert_close(
        "global_avg_pool_backward vs finite differences",
        analytic.data(),
        &fd,
        FD_TOL,
    );
}

// -------------------------------------------------------------- linear

#[test]
fn linear_forward_with_device_weights_matches_reference() {
    let gpu = gpu();
    let s = seed(50);
    let x = Tensor::random(&[5, 37], s, -1.0, 1.0);
    let w = Tensor::random(&[30, 37], s + 1, -0.5, 0.5);
    let b = Tensor::random(&[30], s + 2, -1.0, 1.0);
    for bias in [Some(&b), None] {
        let expect = linear_ref(&x, &w, bias).unwrap();
        let gb = bias.map(|b| gpu.upload(b).unwrap());
        let mut pass = gpu.pass();
        let y = linear(
            &mut pass,
            &gpu.upload(&x).unwrap(),
            &gpu.upload(&w).unwrap(),
            gb.as_ref(),
        )
        .unwrap();
        // GpuLinear records through the same launcher.
        let layer = GpuLinear::new(gpu, &w, bias).unwrap();
        let y2 = layer.record(&mut pass, &gpu.upload(&x).unwrap()).unwrap();
        let got = pass.finish(&[&y, &y2]).unwrap();
        let what = format!("linear, bias {}", bias.is_some());
        assert_close(&what, got[0].data(), expect.data(), TOL);
        assert_close(
            &format!("GpuLinear, bias {}", bias.is_some()),
            got[1].data(),
            expect.data(),
            TOL,
        );
    }
}

#[test]
fn linear_backward_matches_reference() {
    let gpu = gpu();
    let s = seed(51);
    let (n, k, o) = (5, 37, 30);
    let x = Tensor::random(&[n, k], s, -1.0, 1.0);
    let w = Tensor::random(&[o, k], s + 1, -0.5, 0.5);
    let dy = Tensor::random(&[n, o], s + 2, -1.0, 1.0);
    let expect = linear_backward_ref(&x, &w, &dy).unwrap();
    let mut pass = gpu.pass();
    let g = linear_backward(
        &mut pass,
        &gpu.upload(&x).unwrap(),
        &gpu.upload(&w).unwrap(),
        &gpu.upload(&dy).unwrap(),
    )
    .unwrap();
    let got = pass.finish(&[&g.dx, &g.dw, &g.db]).unwrap();
    for (name, got, expect) in [
        ("dx", &got[0], &expect.dx),
        ("dw", &got[1], &expect.dw),
        ("db", &got[2], &expect.db),
    ] {
        assert_eq!(got.shape(), expect.shape(), "{name}");
        assert_close(
            &format!("linear_backward {name}"),
            got.data(),
            expect.data(),
            TOL,
        );
    }
    assert_eq!(expect.dx.shape(), &[n, k]);
    assert_eq!(expect.dw.shape(), &[o, k]);
    assert_eq!(expect.db.shape(), &[o]);
}

#[test]
fn linear_backward_reference_matches_finite_differences() {
    let s = seed(52);
    let (n, k, o) = (3, 4, 5);
    let x = Tensor::random(&[n, k], s, -1.0, 1.0);
    let w = Tensor::random(&[o, k], s + 1, -1.0, 1.0);
    let b = Tensor::random(&[o], s + 2, -1.0, 1.0);
    let r = Tensor::random(&[n, o], s + 3, -1.0, 1.0);
    let g = linear_backward_ref(&x, &w, &r).unwrap();
    let h = 1e-2;
    let fd_x = finite_differences(&x, &r, h, |t| linear_ref(t, &w, Some(&b)).unwrap());
    let fd_w = finite_differences(&w, &r, h, |t| linear_ref(&x, t, Some(&b)).unwrap());
    let fd_b = finite_differences(&b, &r, h, |t| linear_ref(&x, &w, Some(t)).unwrap());
    assert_close(
        "linear dx vs finite differences",
        g.dx.data(),
        &fd_x,
        FD_TOL,
    );
    assert_close(
        "linear dw vs finite differences",
        g.dw.data(),
        &fd_w,
        FD_TOL,
    );
    assert_close(
        "linear db vs finite differences",
        g.db.data(),
        &fd_b,
        FD_TOL,
    );
}

// ---------------------------------------------------------------- loss

#[test]
fn mse_loss_matches_reference() {
    let gpu = gpu();
    for (i, shape) in [vec![7, 151], vec![1], vec![3, 2, 5, 13]]
        .into_iter()
        .enumerate()
    {
        let s = seed(60 + i as u64);
        let pred = Tensor::random(&shape, s, -1.0, 1.0);
        let target = Tensor::random(&shape, s + 1, -1.0, 1.0);
        let (loss, grad) = mse_loss_ref(&pred, &target).unwrap();
        let mut pass = gpu.pass();
        let (gl, gg) = mse_loss(
            &mut pass,
            &gpu.upload(&pred).unwrap(),
            &gpu.upload(&target).unwrap(),
        )
        .unwrap();
        let got = pass.finish(&[&gl, &gg]).unwrap();
        assert_eq!(got[0].shape(), &[1]);
        assert_eq!(got[1].shape(), &shape[..]);
        assert_close(
            &format!("mse loss case {i}"),
            got[0].data(),
            &[loss as f32],
            TOL,
        );
        assert_close(
            &format!("mse grad case {i}"),
            got[1].data(),
            grad.data(),
            TOL,
        );
    }
}

#[test]
fn mse_loss_is_the_mean_of_squares() {
    let pred = Tensor::new(vec![2, 2], vec![1.0, 2.0, 3.0, 4.0]).unwrap();
    let target = Tensor::new(vec![2, 2], vec![0.0, 2.0, 5.0, 1.0]).unwrap();
    let (loss, grad) = mse_loss_ref(&pred, &target).unwrap();
    assert_eq!(loss, (1.0 + 0.0 + 4.0 + 9.0) / 4.0);
    assert_eq!(grad.data(), &[0.5, 0.0, -1.0, 1.5]);
}

#[test]
fn mse_loss_reference_matches_finite_differences() {
    let s = seed(62);
    let pred = Tensor::random(&[3, 7], s, -1.0, 1.0);
    let target = Tensor::random(&[3, 7], s + 1, -1.0, 1.0);
    let (_, grad) = mse_loss_ref(&pred, &target).unwrap();
    // The loss is a scalar: weight it by 1.
    let one = Tensor::new(vec![1], vec![1.0]).unwrap();
    let fd = finite_differences(&pred, &one, 1e-2, |t| {
        let (loss, _) = mse_loss_ref(t, &target).unwrap();
        Tensor::new(vec![1], vec![loss as f32]).unwrap()
    });
    assert_close("mse grad vs finite differences", grad.data(), &fd, FD_TOL);
}

// ---------------------------------------------------------------- Adam

#[test]
fn adam_matches_reference_over_three_steps() {
    let gpu = gpu();
    let s = seed(70);
    let len = 1237;
    let cfg = AdamConfig {
        lr: 1e-2,
        weight_decay: 0.05,
        ..Default::default()
    };
    // Small parameters so each step's change is well above their f32 spacing.
    let start = Tensor::random(&[len], s, -0.1, 0.1);
    let (mut param, mut m, mut v) = (start.clone(), Tensor::zeros(&[len]), Tensor::zeros(&[len]));
    let (gp, gm, gv) = (
        gpu.upload(&param).unwrap(),
        gpu.upload(&m).unwrap(),
        gpu.upload(&v).unwrap(),
    );
    for step in 1..=3u64 {
        let grad = Tensor::random(&[len], s + step, -1.0, 1.0);
        adam_ref(&mut param, &grad, &mut m, &mut v, step, &cfg).unwrap();
        let mut pass = gpu.pass();
        adam(
            &mut pass,
            &gp,
            &gpu.upload(&grad).unwrap(),
            &gm,
            &gv,
            step,
            &cfg,
        )
        .unwrap();
        pass.submit().unwrap();
    }
    let got = gpu.pass().finish(&[&gp, &gm, &gv]).unwrap();
    let change = |t: &Tensor| -> Vec<f32> {
        t.data()
            .iter()
            .zip(start.data())
            .map(|(a, b)| a - b)
            .collect()
    };
    assert_close("adam param", got[0].data(), param.data(), TOL);
    assert_close("adam param change", &change(&got[0]), &change(&param), TOL);
    assert_close("adam m", got[1].data(), m.data(), TOL);
    assert_close("adam v", got[2].data(), v.data(), TOL);
}

#[test]
fn adam_reference_matches_a_hand_computation() {
    let cfg = AdamConfig {
        lr: 0.01,
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay: 0.1,
    };
    let one = |v: f32| Tensor::new(vec![1], vec![v]).unwrap();
    let (mut p, mut m, mut v) = (one(0.5), one(0.0), one(0.0));
    adam_ref(&mut p, &one(0.2), &mut m, &mut v, 1, &cfg).unwrap();
    // Step 1: g = 0.2 + 0.1 * 0.5 = 0.25, m = 0.1 g, v = 0.001 g^2,
    // bc1 = 0.1, bc2 = 0.001, sqrt(v) / sqrt(bc2) = 0.25.
    let (m1, v1) = (0.025, 6.25e-5);
    let p1 = 0.5 - (0.01 / 0.1) * m1 / (0.25 + 1e-8);
    near("m after step 1", m.data()[0], m1);
    near("v after step 1", v.data()[0], v1);
    near("param after step 1", p.data()[0], p1);
    adam_ref(&mut p, &one(-0.1), &mut m, &mut v, 2, &cfg).unwrap();
    // Step 2: bc1 = 1 - 0.81 = 0.19, bc2 = 1 - 0.998001 = 0.001999.
    let g2 = -0.1 + 0.1 * p1;
    let m2 = 0.9 * m1 + 0.1 * g2;
    let v2 = 0.999 * v1 + 0.001 * g2 * g2;
    let p2 = p1 - (0.01 / 0.19) * m2 / (v2.sqrt() / 0.001999f64.sqrt() + 1e-8);
    near("m after step 2", m.data()[0], m2);
    near("v after step 2", v.data()[0], v2);
    near("param after step 2", p.data()[0], p2);
}

/// Within a few f32 roundings of the hand value.
fn near(what: &str, got: f32, want: f64) {
    let err = (got as f64 - want).abs() / want.abs();
    assert!(
        err < 1e-6,
        "{what}: {got} vs {want} (relative error {err:.1e})"
    );
}

// ---------------------------------------------------------- bad shapes

fn assert_op_error<T>(r: dtp::Result<T>, op: &str, mentions: &[&str]) {
    let Err(e) = r else {
        panic!("{op}: expected an error")
    };
    let msg = e.to_string();
    assert!(msg.starts_with(&format!("{op}:")), "{msg}");
    for m in mentions {
        assert!(msg.contains(m), "{msg} should mention {m}");
    }
}

#[test]
fn bad_shapes_are_errors() {
    let gpu = gpu();
    let t = |shape: &[usize]| Tensor::zeros(shape);
    let g = |shape: &[usize]| gpu.upload(&Tensor::zeros(shape)).unwrap();
    let mut pass = gpu.pass();

    assert_op_error(
        relu_backward_ref(&t(&[2, 3]), &t(&[3, 2])),
        "relu_backward",
        &["[2, 3]", "[3, 2]"],
    );
    assert_op_error(
        relu_backward(&mut pass, &g(&[2, 3]), &g(&[6])),
        "relu_backward",
        &["[2, 3]", "[6]"],
    );

    // 13x17 with k3 s2 p1 pools to 7x9.
    let x = [1, 2, 13, 17];
    let wrong = [1, 2, 7, 8];
    assert_op_error(
        max_pool2d_backward_ref(&t(&x), &t(&wrong), 3, 2, 1),
        "max_pool2d_backward",
        &["[1, 2, 7, 8]", "[1, 2, 7, 9]"],
    );
    assert_op_error(
        max_pool2d_backward(&mut pass, &g(&x), &g(&wrong), 3, 2, 1),
        "max_pool2d_backward",
        &["[1, 2, 7, 8]", "[1, 2, 7, 9]"],
    );
    assert_op_error(
        global_avg_pool_backward_ref(&t(&[2, 3, 1, 1]), 4, 4),
        "global_avg_pool_backward",
        &["[2, 3, 1, 1]"],
    );
    assert_op_error(
        global_avg_pool_backward(&mut pass, &g(&[2, 3]), 0, 4),
        "global_avg_pool_backward",
        &["[2, 3]"],
    );

    assert_op_error(
        linear_backward_ref(&t(&[5, 37]), &t(&[30, 37]), &t(&[5, 31])),
        "linear_backward",
        &["[5, 31]", "[5, 30]"],
    );
    assert_op_error(
        linear_backward(&mut pass, &g(&[5, 37]), &g(&[30, 36]), &g(&[5, 30])),
        "linear_backward",
        &["[5, 37]", "[30, 36]"],
    );
    assert_op_error(
        linear(&mut pass, &g(&[5, 37]), &g(&[30, 37]), Some(&g(&[31]))),
        "linear",
        &["[31]"],
    );

    assert_op_error(
        mse_loss_ref(&t(&[4, 2]), &t(&[8])),
        "mse_loss",
        &["[4, 2]", "[8]"],
    );
    assert_op_error(
        mse_loss(&mut pass, &g(&[4, 2]), &g(&[2, 4])),
        "mse_loss",
        &["[4, 2]", "[2, 4]"],
    );
    assert_op_error(
        mse_loss_ref(&t(&[0, 3]), &t(&[0, 3])),
        "mse_loss",
        &["[0, 3]"],
    );

    let cfg = AdamConfig::default();
    let (mut p, mut m, mut v) = (t(&[10]), t(&[10]), t(&[9]));
    assert_op_error(
        adam_ref(&mut p, &t(&[10]), &mut m, &mut v, 1, &cfg),
        "adam",
        &["[9]", "[10]"],
    );
    assert_op_error(
        adam(
            &mut pass,
            &g(&[10]),
            &g(&[11]),
            &g(&[10]),
            &g(&[10]),
            1,
            &cfg,
        ),
        "adam",
        &["[11]", "[10]"],
    );
    let mut v = t(&[10]);
    assert_op_error(
        adam_ref(&mut p, &t(&[10]), &mut m, &mut v, 0, &cfg),
        "adam",
        &["step"],
    );
    // Nothing was recorded by the failed calls.
    assert!(pass.is_empty());
}
