//! A first launch of each kernel on placeholder buffers, for drivers that
//! compile a pipeline at its first dispatch rather than at its creation:
//! Mesa's llvmpipe (lavapipe) only translates to NIR when the pipeline is
//! created and runs LLVM when the compute state is first bound. `Gpu::
//! prepare` launches every kernel it was given once, so that a model pays
//! its compiler when it is built and not inside its first step.
//!
//! The launch has zero workgroups: nothing runs and no buffer is touched,
//! but the driver binds the state and compiles it. Its bind group still
//! has to match the layout wgpu derives from the shader, so the bindings
//! the entry point uses are read from the WGSL with naga.

use std::collections::HashMap;

use super::kernels::{Kernel, Shader};
use crate::error::{Error, Result};

/// One binding an entry point uses: its number and the smallest buffer
/// wgpu accepts for it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Binding {
    pub binding: u32,
    pub min_bytes: u64,
}

/// The bindings (group 0) each entry point of `shader` uses, by entry name.
pub(crate) fn entry_bindings(shader: &Shader) -> Result<HashMap<String, Vec<Binding>>> {
    let bad = |e: String| Error::Gpu(format!("{}: {e}", shader.file));
    let module = naga::front::wgsl::parse_str(shader.source)
        .map_err(|e| bad(e.emit_to_string(shader.source)))?;
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .map_err(|e| bad(e.emit_to_string(shader.source)))?;
    let mut layouter = naga::proc::Layouter::default();
    layouter
        .update(module.to_ctx())
        .map_err(|e| bad(e.to_string()))?;
    let mut out = HashMap::new();
    for (i, ep) in module.entry_points.iter().enumerate() {
        let uses = info.get_entry_point(i);
        let mut bindings = Vec::new();
        for (handle, var) in module.global_variables.iter() {
            let Some(rb) = &var.binding else { continue };
            if uses[handle].is_empty() {
                continue;
            }
            // A runtime-sized array's layout size is one element, which is
            // the least wgpu asks for; round up to a whole vec4.
            let size = u64::from(layouter[var.ty].size).max(16).div_ceil(16) * 16;
            bindings.push(Binding {
                binding: rb.binding,
                min_bytes: size,
            });
        }
        bindings.sort_by_key(|b| b.binding);
        out.insert(ep.name.clone(), bindings);
    }
    Ok(out)
}

/// Record one zero-workgroup dispatch of each of `kernels` (with its
/// pipeline) on fresh placeholder buffers, submit them, and wait.
pub(crate) fn launch_once(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    kernels: &[(Kernel, wgpu::ComputePipeline)],
) -> Result<()> {
    let mut by_shader: HashMap<&'static str, HashMap<String, Vec<Binding>>> = HashMap::new();
    let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
        label: Some("dtp first launch"),
    });
    // The buffers live until the submission is done.
    let mut keep = Vec::new();
    {
        let mut cpass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("dtp first launch"),
            timestamp_writes: None,
        });
        for (kernel, pipeline) in kernels {
            if !by_shader.contains_key(kernel.shader.file) {
                by_shader.insert(kernel.shader.file, entry_bindings(kernel.shader)?);
            }
            let bindings = by_shader[kernel.shader.file]
                .get(kernel.entry)
                .ok_or_else(|| {
                    Error::Gpu(format!(
                        "{} has no entry point `{}`",
                        kernel.shader.file, kernel.entry
                    ))
                })?;
            let buffers: Vec<wgpu::Buffer> = bindings
                .iter()
                .map(|b| {
                    device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("first-launch placeholder"),
                        size: b.min_bytes,
                        usage: wgpu::BufferUsages::STORAGE,
                        mapped_at_creation: false,
                    })
                })
                .collect();
            let entries: Vec<wgpu::BindGroupEntry> = bindings
                .iter()
                .zip(&buffers)
                .map(|(b, buf)| wgpu::BindGroupEntry {
                    binding: b.binding,
                    resource: buf.as_entire_binding(),
                })
                .collect();
            let bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(kernel.entry),
                layout: &pipeline.get_bind_group_layout(0),
                entries: &entries,
            });
            cpass.set_pipeline(pipeline);
            cpass.set_bind_group(0, &bg, &[]);
            cpass.dispatch_workgroups(0, 1, 1);
            keep.push((buffers, bg));
        }
    }
    queue.submit([encoder.finish()]);
    device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| Error::Gpu(format!("waiting for the first launches: {e}")))?;
    drop(keep);
    Ok(())
}
