// TEMPORARY placeholder until the device kernels land (not committed).
use super::graph::{Graph, TrainOps, BnLayer, ConvGrads, ConvLayer};
use crate::engine::{Gpu, GpuTensor};
use crate::error::{Error, Result};
use crate::ops::adam::AdamConfig;
use crate::ops::batch_norm::BnBatchStats;
use crate::tensor::Tensor;
pub struct GpuOps<'g> { gpu: &'g Gpu, pub slots: Vec<GpuTensor>, pub m: Vec<Option<GpuTensor>>, pub v: Vec<Option<GpuTensor>>, pub adam: AdamConfig }
impl<'g> GpuOps<'g> {
  pub fn new(gpu: &'g Gpu, graph: &Graph, values: &[Tensor], adam: AdamConfig) -> Result<Self> { let _=(gpu,graph,values,adam); Err(Error::Invalid("gpu training not ready".into())) }
  pub fn gpu(&self) -> &'g Gpu { self.gpu }
  pub fn begin(&mut self) -> Result<()> { unreachable!() }
  pub fn finish(&mut self, _o: &[&GpuTensor]) -> Result<Vec<Tensor>> { unreachable!() }
}
#[allow(unused_variables)]
impl TrainOps for GpuOps<'_> {
  type T = GpuTensor;
  fn conv(&mut self, c: &ConvLayer, x: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn conv_backward(
        &mut self,
        c: &ConvLayer,
        x: &GpuTensor,
        dy: &GpuTensor,
        input_grad: bool,
    ) -> Result<ConvGrads<GpuTensor>> { unreachable!() }
  fn bn_train(
        &mut self,
        bn: &BnLayer,
        x: &GpuTensor,
        momentum: f64,
    ) -> Result<(GpuTensor, BnBatchStats<GpuTensor>)> { unreachable!() }
  fn bn_eval(&mut self, bn: &BnLayer, x: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn bn_train_backward(
        &mut self,
        bn: &BnLayer,
        x: &GpuTensor,
        dy: &GpuTensor,
        stats: &BnBatchStats<GpuTensor>,
    ) -> Result<(GpuTensor, GpuTensor, GpuTensor)> { unreachable!() }
  fn bn_frozen_backward(&mut self, bn: &BnLayer, dy: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn relu(&mut self, x: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn relu_backward(&mut self, y: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn max_pool(&mut self, x: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn max_pool_backward(&mut self, x: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn avg_pool(&mut self, x: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn avg_pool_backward(&mut self, dy: &GpuTensor, h: usize, w: usize) -> Result<GpuTensor> { unreachable!() }
  fn add(&mut self, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn linear(&mut self, weight: usize, bias: usize, x: &GpuTensor) -> Result<GpuTensor> { unreachable!() }
  fn linear_backward(
        &mut self,
        weight: usize,
        x: &GpuTensor,
        dy: &GpuTensor,
    ) -> Result<(GpuTensor, GpuTensor, GpuTensor)> { unreachable!() }
  fn mse(&mut self, pred: &GpuTensor, target: &GpuTensor) -> Result<(GpuTensor, GpuTensor)> { unreachable!() }
  fn adam(&mut self, slot: usize, grad: &GpuTensor, step: u64) -> Result<()> { unreachable!() }
  fn hw(&self, t: &GpuTensor) -> (usize, usize) { unreachable!() }
}
