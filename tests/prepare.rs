//! `Pass::compile` builds what a recorded pass will dispatch without running
//! it (as `GpuResNet18::prepare` uses it): the submission then creates no
//! pipeline, and its results are those of the CPU references.

mod common;

use dtp::ops::nn::activation::{activation, activation_ref};
use dtp::ops::nn::add::{add, add_ref};
use dtp::ops::Activation;
use dtp::tensor::Tensor;

#[test]
fn prepared_pass_compiles_nothing_more_and_matches_reference() {
    let gpu = common::gpu();
    let s = common::seed(41);
    // 1000 elements: not a multiple of the 64-invocation workgroup.
    let a = Tensor::random(&[10, 100], s, -1.0, 1.0);
    let b = Tensor::random(&[10, 100], s + 1, -1.0, 1.0);
    let ga = gpu.upload(&a).unwrap();
    let gb = gpu.upload(&b).unwrap();
    let mut pass = gpu.pass();
    let sum = add(&mut pass, &ga, &gb).unwrap();
    let y = activation(&mut pass, &sum, Activation::LeakyRelu(0.1)).unwrap();
    let kernels = pass.kernels();
    assert_eq!(
        kernels.len(),
        2,
        "add and leaky ReLU, each once: {kernels:?}"
    );
    pass.compile().unwrap();
    let (compiled, _) = gpu.compile_stats();
    // Compiling again finds them all there.
    pass.compile().unwrap();
    assert_eq!(gpu.compile_stats().0, compiled);
    let got = pass.finish(&[&y]).unwrap().remove(0);
    assert_eq!(
        gpu.compile_stats().0,
        compiled,
        "the submission created pipelines that compile did not"
    );
    let want = activation_ref(&add_ref(&a, &b).unwrap(), Activation::LeakyRelu(0.1));
    common::assert_close(
        "add + leaky ReLU after compile",
        got.data(),
        want.data(),
        1e-6,
    );
}
