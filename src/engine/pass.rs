use bytemuck::Pod;

use super::context::{Gpu, GpuTensor};
use super::kernels::Kernel;
use crate::error::{Error, Result};
use crate::tensor::Tensor;

struct Step {
    kernel: Kernel,
    /// What the dispatch belongs to (a layer name), for profiles.
    label: Option<std::sync::Arc<str>>,
    /// Direct-convolution FLOPs the op counts for this dispatch, for profiles.
    flop: f64,
    uniform_offset: u64,
    uniform_size: u64,
    /// Held as tensors so their memory counts until the pass is done.
    buffers: Vec<GpuTensor>,
    groups: [u32; 3],
}

/// A recorded sequence of dispatches. All parameters go into one uniform
/// buffer at aligned offsets; all dispatches go into one compute pass and one
/// submission; read-backs requested with `finish` ride in the same submission.
pub struct Pass<'g> {
    gpu: &'g Gpu,
    uniforms: Vec<u8>,
    steps: Vec<Step>,
    label: Option<std::sync::Arc<str>>,
    /// FLOPs from `add_flop`, given to the next dispatch.
    pending_flop: f64,
    /// Buffers for intermediates that live for a few dispatches (Winograd's
    /// transformed tiles, im2col's columns), by name, reused by every later
    /// op of the pass that asks for the same name (`Pass::scratch`).
    scratch: Vec<(&'static str, GpuTensor)>,
}

/// Wall time of the dispatches recorded under one label, from
/// `finish_profiled`.
#[derive(Clone, Debug)]
pub struct StepTime {
    pub label: String,
    pub kernel: Kernel,
    pub seconds: f64,
    /// What the op counts for it (`Pass::add_flop`): the direct-convolution
    /// FLOPs of a convolution, whatever the algorithm; 0 elsewhere.
    pub flop: f64,
}

/// Workgroup counts for `n` invocations of a kernel with `wg` invocations per
/// workgroup, folded into 2-D when one dimension would exceed the device
/// limit. Kernels rebuild the linear index as
/// `gid.x + gid.y * num_workgroups.x * wg`.
pub fn grid_1d(gpu: &Gpu, n: usize, wg: u32) -> Result<[u32; 3]> {
    let groups = n.div_ceil(wg as usize).max(1);
    let max = gpu.limits.max_compute_workgroups_per_dimension as usize;
    if groups <= max {
        return Ok([groups as u32, 1, 1]);
    }
    let y = groups.div_ceil(max);
    if y > max {
        return Err(Error::Gpu(format!(
            "{n} invocations exceed the adapter's dispatch limit ({max} workgroups per dimension)"
        )));
    }
    Ok([groups.div_ceil(y) as u32, y as u32, 1])
}

/// Workgroup counts for a grid of `groups_x` by `groups_y` workgroups, where
/// `groups_x` folds into z past the device limit. Kernels rebuild the x
/// group as `wid.x + wid.z * num_workgroups.x`.
pub fn grid_2d(gpu: &Gpu, groups_x: usize, groups_y: usize) -> Result<[u32; 3]> {
    let max = gpu.limits.max_compute_workgroups_per_dimension as usize;
    let gx = groups_x.max(1);
    let z = gx.div_ceil(max);
    if z > max || groups_y > max {
        return Err(Error::Gpu(format!(
            "a grid of {groups_x} x {groups_y} workgroups exceeds the adapter's dispatch limit ({max} per dimension)"
        )));
    }
    Ok([gx.div_ceil(z) as u32, groups_y.max(1) as u32, z as u32])
}

impl Gpu {
    /// Start recording a pass of dispatches.
    pub fn pass(&self) -> Pass<'_> {
        Pass::new(self)
    }
}

impl<'g> Pass<'g> {
    pub(crate) fn new(gpu: &'g Gpu) -> Self {
        Pass {
            gpu,
            uniforms: Vec::new(),
            steps: Vec::new(),
            label: None,
            pending_flop: 0.0,
            scratch: Vec::new(),
        }
    }

    /// A buffer of `shape` for an intermediate that only the next few
    /// dispatches of one op read (written before it is read, every time):
    /// the buffer `name` of an earlier op of this pass where it is big
    /// enough, else a new one that later ops reuse. A pass keeps every
    /// buffer it binds until it is submitted, so without this a network's
    /// layers would each hold their own (Winograd's tiles at batch 64 add up
    /// to gigabytes). Dispatches of one pass run in order, with barriers
    /// between a read and a later write, so reuse is safe; a pass is one
    /// thread's, so no other pass shares them.
    pub fn scratch(&mut self, name: &'static str, shape: &[usize]) -> Result<GpuTensor> {
        let len: usize = shape.iter().product();
        if let Some((_, t)) = self
            .scratch
            .iter()
            .find(|(n, t)| *n == name && t.len() >= len)
        {
            return t.leading_view(shape);
        }
        let t = self.gpu.alloc(&[len.max(1)])?;
        self.scratch.retain(|(n, _)| *n != name);
        self.scratch.push((name, t.clone()));
        t.leading_view(shape)
    }

    pub fn gpu(&self) -> &'g Gpu {
        self.gpu
    }

    /// Label the dispatches recorded from now on (for `finish_profiled`).
    pub fn set_label(&mut self, label: &str) {
        self.label = Some(label.into());
    }

    /// Count `flop` for the next dispatch (an op's nominal FLOPs, for
    /// profiles; a convolution counts the direct algorithm's).
    pub fn add_flop(&mut self, flop: f64) {
        self.pending_flop += flop;
    }

    /// Number of dispatches recorded so far.
    /// The kernels recorded so far, each once.
    pub fn kernels(&self) -> Vec<Kernel> {
        let mut out: Vec<Kernel> = Vec::new();
        for s in &self.steps {
            if !out.contains(&s.kernel) {
                out.push(s.kernel);
            }
        }
        out
    }

    /// Compile what this pass will run, now, without running it: its
    /// pipelines are created on all cores (`Gpu::prepare`; SwiftShader
    /// compiles there), then every step is submitted with its real params
    /// and buffers but zero workgroups, and waited for. That is where
    /// lavapipe compiles: at a pipeline's first launch, for the param
    /// values it inlines into the shader, so only a launch with the real
    /// params builds the variant the real dispatch will use. A model
    /// records a forward on an unfilled input and calls this when it is
    /// built; `-v` logs the count and time, `RUST_LOG=dtp=trace` each kernel's.
    pub fn compile(&self) -> Result<std::time::Duration> {
        let start = std::time::Instant::now();
        let gpu = self.gpu;
        let kernels = self.kernels();
        gpu.prepare(&kernels);
        let (_params, prepared) = self.prepare();
        let launch = |steps: &[(wgpu::ComputePipeline, wgpu::BindGroup)]| {
            let mut encoder = gpu.device.create_command_encoder(&Default::default());
            {
                let mut cpass = encoder.begin_compute_pass(&Default::default());
                for (pipeline, bg) in steps {
                    cpass.set_pipeline(pipeline);
                    cpass.set_bind_group(0, bg, &[]);
                    cpass.dispatch_workgroups(0, 1, 1);
                }
            }
            gpu.queue.submit([encoder.finish()]);
            gpu.wait_idle()
        };
        if log::log_enabled!(log::Level::Trace) {
            // Trace: each kernel's first launch alone, timed (where a
            // driver's compile time goes), then the rest.
            let mut seen = Vec::new();
            for (step, pair) in self.steps.iter().zip(&prepared) {
                if seen.contains(&step.kernel) {
                    continue;
                }
                seen.push(step.kernel);
                let t = std::time::Instant::now();
                launch(std::slice::from_ref(pair))?;
                log::trace!(
                    "first launch of {} ({}): {:.2} s",
                    step.kernel.entry,
                    step.kernel.shader.file,
                    t.elapsed().as_secs_f64()
                );
            }
        }
        launch(&prepared)?;
        gpu.save_pipeline_cache();
        let took = start.elapsed();
        log::debug!(
            "compiled {} pipelines ({} dispatches) in {:.2} s on {}",
            kernels.len(),
            self.steps.len(),
            took.as_secs_f64(),
            gpu.info.name
        );
        Ok(took)
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Record one dispatch. Binding 0 is `params`; bindings 1.. are `buffers`
    /// in order, as each WGSL entry point declares them.
    pub fn dispatch<P: Pod>(
        &mut self,
        kernel: Kernel,
        params: &P,
        buffers: &[&GpuTensor],
        groups: [u32; 3],
    ) {
        let align = self.gpu.limits.min_uniform_buffer_offset_alignment.max(16) as usize;
        let offset = self.uniforms.len().div_ceil(align) * align;
        self.uniforms.resize(offset, 0);
        self.uniforms.extend_from_slice(bytemuck::bytes_of(params));
        let size = std::mem::size_of::<P>() as u64;
        // Uniform bindings must be a multiple of 16 bytes.
        self.uniforms
            .resize(offset + (size as usize).div_ceil(16) * 16, 0);
        self.steps.push(Step {
            kernel,
            label: self.label.clone(),
            flop: std::mem::take(&mut self.pending_flop),
            uniform_offset: offset as u64,
            uniform_size: size.div_ceil(16) * 16,
            buffers: buffers.iter().map(|&t| t.clone()).collect(),
            groups,
        });
    }

    /// Submit the recorded work and read back `outputs` in the same submission.
    pub fn finish(self, outputs: &[&GpuTensor]) -> Result<Vec<Tensor>> {
        let gpu = self.gpu;
        let mut encoder = self.encode();
        let staging: Vec<_> = outputs
            .iter()
            .map(|t| gpu.encode_readback(&mut encoder, t))
            .collect();
        gpu.queue.submit([encoder.finish()]);
        staging
            .iter()
            .zip(outputs)
            .map(|(s, t)| gpu.finish_readback(s, &t.shape))
            .collect()
    }

    /// Like `finish`, but each dispatch is its own submission, waited for,
    /// so the wall time of every step can be measured (slower overall: use
    /// it to find hot spots, not for latency).
    pub fn finish_profiled(self, outputs: &[&GpuTensor]) -> Result<(Vec<Tensor>, Vec<StepTime>)> {
        let gpu = self.gpu;
        let (uniform, prepared) = self.prepare();
        let mut times = Vec::new();
        for (step, (pipeline, bg)) in self.steps.iter().zip(&prepared) {
            let mut encoder = gpu.device.create_command_encoder(&Default::default());
            {
                let mut cpass = encoder.begin_compute_pass(&Default::default());
                cpass.set_pipeline(pipeline);
                cpass.set_bind_group(0, bg, &[]);
                cpass.dispatch_workgroups(step.groups[0], step.groups[1], step.groups[2]);
            }
            let t = std::time::Instant::now();
            gpu.queue.submit([encoder.finish()]);
            gpu.device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))?;
            times.push(StepTime {
                label: step.label.as_deref().unwrap_or("").to_string(),
                kernel: step.kernel,
                seconds: t.elapsed().as_secs_f64(),
                flop: step.flop,
            });
        }
        drop(uniform);
        let mut encoder = gpu.device.create_command_encoder(&Default::default());
        let staging: Vec<_> = outputs
            .iter()
            .map(|t| gpu.encode_readback(&mut encoder, t))
            .collect();
        gpu.queue.submit([encoder.finish()]);
        let out = staging
            .iter()
            .zip(outputs)
            .map(|(s, t)| gpu.finish_readback(s, &t.shape))
            .collect::<Result<Vec<_>>>()?;
        Ok((out, times))
    }

    /// Submit without reading anything back (the results stay on the device).
    pub fn submit(self) -> Result<()> {
        let gpu = self.gpu;
        let encoder = self.encode();
        gpu.queue.submit([encoder.finish()]);
        gpu.check_errors()
    }

    /// The uniform buffer, and each step's pipeline and bind group.
    fn prepare(
        &self,
    ) -> (
        Option<wgpu::Buffer>,
        Vec<(wgpu::ComputePipeline, wgpu::BindGroup)>,
    ) {
        let gpu = self.gpu;
        if self.steps.is_empty() {
            return (None, Vec::new());
        }
        let uniform = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: self.uniforms.len() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        gpu.queue.write_buffer(&uniform, 0, &self.uniforms);
        let bind_groups = self
            .steps
            .iter()
            .map(|step| {
                let pipeline = gpu.pipeline(step.kernel);
                let mut entries = vec![wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &uniform,
                        offset: step.uniform_offset,
                        size: std::num::NonZeroU64::new(step.uniform_size),
                    }),
                }];
                for (i, b) in step.buffers.iter().enumerate() {
                    entries.push(wgpu::BindGroupEntry {
                        binding: i as u32 + 1,
                        resource: b.buffer.as_entire_binding(),
                    });
                }
                let bg = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some(step.kernel.entry),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &entries,
                });
                (pipeline, bg)
            })
            .collect();
        (Some(uniform), bind_groups)
    }

    fn encode(self) -> wgpu::CommandEncoder {
        let gpu = self.gpu;
        let mut encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("dtp pass"),
            });
        let (_uniform, bind_groups) = self.prepare();
        if self.steps.is_empty() {
            return encoder;
        }
        {
            let mut cpass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("dtp"),
                timestamp_writes: None,
            });
            for (step, (pipeline, bg)) in self.steps.iter().zip(&bind_groups) {
                cpass.set_pipeline(pipeline);
                cpass.set_bind_group(0, bg, &[]);
                cpass.dispatch_workgroups(step.groups[0], step.groups[1], step.groups[2]);
            }
        }
        encoder
    }
}
