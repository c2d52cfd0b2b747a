use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use super::kernels::{Kernel, Shader};
use super::pipeline_cache::{self, DiskCache};
use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// How to pick the adapter. `name` is a case-insensitive substring of the
/// adapter name (the `--adapter` option); without it `WGPU_ADAPTER_NAME` is
/// read, then wgpu's default choice (`WGPU_POWER_PREF`). `WGPU_BACKEND`
/// limits the backends searched.
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    pub adapter: Option<String>,
    /// Fill every newly allocated output with NaN, so that a kernel that
    /// leaves elements unwritten fails its test.
    pub poison: bool,
    /// Which device limits to request; `DTP_LIMITS` without it (the
    /// `--limits` option).
    pub limits: Option<LimitsChoice>,
}

/// The device limits dtp asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LimitsChoice {
    /// Everything the adapter offers (the default): the largest storage
    /// bindings it has, so large weights and batches split least.
    Adapter,
    /// Exactly `wgpu::Limits::default()`, what every WebGPU implementation
    /// guarantees (128 MiB a storage binding, 256 MiB a buffer, 8 storage
    /// buffers a stage, 16 KiB of workgroup memory, 256 invocations a
    /// workgroup): a run that passes here runs in a browser or on a phone.
    Webgpu,
}

impl LimitsChoice {
    /// `DTP_LIMITS=adapter|webgpu`, adapter where it is not set.
    pub fn from_env() -> Result<LimitsChoice> {
        match std::env::var("DTP_LIMITS").ok().as_deref() {
            None | Some("adapter") => Ok(LimitsChoice::Adapter),
            Some("webgpu") => Ok(LimitsChoice::Webgpu),
            Some(v) => Err(Error::Invalid(format!(
                "DTP_LIMITS={v:?} is not a limits choice; valid values: adapter, webgpu"
            ))),
        }
    }
}

/// What the adapter is, which op families read to choose kernel variants.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterChoice {
    /// A software rasteriser such as lavapipe: register tiling, no shared memory.
    Cpu,
    /// A real GPU.
    Gpu,
}

pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub kind: AdapterChoice,
    poison: bool,
    modules: Mutex<HashMap<&'static Shader, wgpu::ShaderModule>>,
    pipelines: Mutex<HashMap<Kernel, wgpu::ComputePipeline>>,
    errors: Arc<Mutex<Vec<String>>>,
    memory: Arc<MemoryCounter>,
    /// Nanoseconds spent creating pipelines (all threads together).
    compile_nanos: AtomicU64,
    /// See `loop_limit`; found from the adapter's name once.
    loop_limit: Option<u64>,
    /// The driver's pipeline cache on disk, where the backend has one.
    disk_cache: Option<DiskCache>,
}

impl Drop for Gpu {
    /// `-v`: how many pipelines were created and the time creating them
    /// took. Drivers that compile at creation (SwiftShader) count here;
    /// lavapipe compiles at a kernel's first launch, which `Pass::compile`'s
    /// own line shows.
    fn drop(&mut self) {
        self.save_pipeline_cache();
        let (n, t) = self.compile_stats();
        if n > 0 {
            log::debug!(
                "{n} pipelines created in {:.2} s on {}",
                t.as_secs_f64(),
                self.info.name
            );
        }
    }
}

/// Bytes of device buffers alive now, and the most alive at once.
#[derive(Default, Debug)]
struct MemoryCounter {
    live: AtomicU64,
    peak: AtomicU64,
}

/// One tracked allocation: its bytes count as live until the last clone of
/// the tensor (including those held by a recorded `Pass`) is dropped.
#[derive(Debug)]
struct Lease {
    bytes: u64,
    counter: Arc<MemoryCounter>,
}

impl Drop for Lease {
    fn drop(&mut self) {
        self.counter.live.fetch_sub(self.bytes, Ordering::Relaxed);
    }
}

/// Device memory held by this engine's tensors and read-back buffers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MemoryStats {
    pub live_bytes: u64,
    /// The most bytes alive at once since the device was created or
    /// `reset_peak` was called.
    pub peak_bytes: u64,
}

/// A tensor resident on the device: an f32 storage buffer and its shape.
#[derive(Clone, Debug)]
pub struct GpuTensor {
    pub buffer: wgpu::Buffer,
    pub shape: Vec<usize>,
    _lease: Arc<Lease>,
}

impl GpuTensor {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn bytes(&self) -> u64 {
        self.len() as u64 * 4
    }

    /// The same buffer under another shape with as many elements.
    pub fn view(&self, shape: &[usize]) -> Result<GpuTensor> {
        if shape.iter().product::<usize>() != self.len() {
            return Err(Error::Invalid(format!(
                "cannot view a device tensor of shape {:?} as {shape:?}",
                self.shape
            )));
        }
        Ok(GpuTensor {
            shape: shape.to_vec(),
            ..self.clone()
        })
    }

    /// The leading elements of the buffer under a smaller shape: for kernels
    /// that write whole vec4s into a buffer padded past the tensor's end.
    pub fn leading_view(&self, shape: &[usize]) -> Result<GpuTensor> {
        if shape.iter().product::<usize>() > self.len() {
            return Err(Error::Invalid(format!(
                "a device tensor of shape {:?} has fewer elements than {shape:?}",
                self.shape
            )));
        }
        Ok(GpuTensor {
            shape: shape.to_vec(),
            ..self.clone()
        })
    }
}

/// Turn off Mesa's Vulkan device-selection layer unless the user steers it
/// (`MESA_VK_DEVICE_SELECT`, `DRI_PRIME`) or set `NODEVICE_SELECT` already.
/// The layer only reorders adapters, which wgpu and `--adapter` do
/// themselves, and while doing so it connects to Wayland, whose client
/// library prints "error: XDG_RUNTIME_DIR is invalid or not set" on
/// headless machines. `main` calls this before any thread starts; the
/// instance calls it again for library users (it runs once).
pub fn quiet_vulkan_layers() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let steered = ["NODEVICE_SELECT", "MESA_VK_DEVICE_SELECT", "DRI_PRIME"]
            .iter()
            .any(|k| std::env::var_os(k).is_some());
        if !steered {
            std::env::set_var("NODEVICE_SELECT", "1");
        }
    });
}

/// An instance over `WGPU_BACKEND`'s backends, or by default the primary
/// ones (Vulkan, Metal, DX12); `wide` adds GL, which is only probed when no
/// primary adapter exists because probing EGL prints noise on headless Linux.
fn instance(wide: bool) -> wgpu::Instance {
    quiet_vulkan_layers();
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    if std::env::var_os("WGPU_BACKEND").is_none() && !wide {
        desc.backends = wgpu::Backends::PRIMARY;
    }
    wgpu::Instance::new(desc)
}

/// One line per adapter wgpu can see: name, backend, type.
pub fn list_adapters() -> Vec<String> {
    let instance = instance(true);
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .map(|a| {
            let i = a.get_info();
            format!(
                "{} ({:?}, {:?}, driver {})",
                i.name, i.backend, i.device_type, i.driver
            )
        })
        .collect()
}

impl Gpu {
    pub fn new(opts: &GpuOptions) -> Result<Gpu> {
        pollster::block_on(Self::new_async(opts))
    }

    async fn new_async(opts: &GpuOptions) -> Result<Gpu> {
        let wanted = opts
            .adapter
            .clone()
            .or_else(|| std::env::var("WGPU_ADAPTER_NAME").ok())
            .map(|s| s.to_lowercase());
        let adapter = match wanted {
            Some(name) => {
                // The primary backends first; GL only when none of theirs matches.
                let mut adapters = instance(false)
                    .enumerate_adapters(wgpu::Backends::all())
                    .await;
                if !adapters
                    .iter()
                    .any(|a| a.get_info().name.to_lowercase().contains(&name))
                {
                    adapters = instance(true)
                        .enumerate_adapters(wgpu::Backends::all())
                        .await;
                }
                let names: Vec<String> = adapters
                    .iter()
                    .map(|a| format!("{} ({:?})", a.get_info().name, a.get_info().backend))
                    .collect();
                adapters
                    .into_iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&name))
                    .ok_or_else(|| {
                        Error::Gpu(format!(
                            "no adapter whose name contains `{name}`; available: {}",
                            if names.is_empty() {
                                "none".to_string()
                            } else {
                                names.join(", ")
                            }
                        ))
                    })?
            }
            None => {
                let options = wgpu::RequestAdapterOptions {
                    power_preference: wgpu::PowerPreference::from_env().unwrap_or_default(),
                    compatible_surface: None,
                    force_fallback_adapter: false,
                    apply_limit_buckets: false,
                };
                match instance(false).request_adapter(&options).await {
                    Ok(a) => Ok(a),
                    Err(_) => instance(true).request_adapter(&options).await,
                }
                .map_err(|e| {
                    Error::Gpu(format!(
                        "no adapter found ({e}); on Linux without a GPU install Mesa lavapipe: \
                         apt-get install mesa-vulkan-drivers libvulkan1"
                    ))
                })?
            }
        };
        let info = adapter.get_info();
        let choice = match opts.limits {
            Some(c) => c,
            None => LimitsChoice::from_env()?,
        };
        let limits = match choice {
            // Large weights and activations need the biggest storage
            // bindings the adapter has.
            LimitsChoice::Adapter => adapter.limits(),
            LimitsChoice::Webgpu => {
                let webgpu = wgpu::Limits::default();
                let mut short = Vec::new();
                webgpu.check_limits_with_fail_fn(&adapter.limits(), false, |name, want, have| {
                    short.push(format!("{name} {have} (WebGPU: {want})"))
                });
                if !short.is_empty() {
                    return Err(Error::Gpu(format!(
                        "--limits webgpu: `{}` offers less than WebGPU's default limits: {}",
                        info.name,
                        short.join(", ")
                    )));
                }
                webgpu
            }
        };
        let cache_path = pipeline_cache::path_for(&adapter);
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("dtp"),
                required_features: if cache_path.is_some() {
                    wgpu::Features::PIPELINE_CACHE
                } else {
                    wgpu::Features::empty()
                },
                required_limits: limits.clone(),
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .map_err(|e| Error::Gpu(format!("cannot open device on `{}`: {e}", info.name)))?;
        // What the device holds to, which may differ from what was asked.
        let limits = device.limits();
        let disk_cache = cache_path.map(|path| DiskCache::open(&device, path));
        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().unwrap().push(e.to_string());
        }));
        let loop_limit = info
            .name
            .to_lowercase()
            .contains("llvmpipe")
            .then_some(65535);
        let kind = if info.device_type == wgpu::DeviceType::Cpu {
            AdapterChoice::Cpu
        } else {
            AdapterChoice::Gpu
        };
        Ok(Gpu {
            device,
            queue,
            info,
            limits,
            kind,
            poison: opts.poison,
            modules: Mutex::new(HashMap::new()),
            pipelines: Mutex::new(HashMap::new()),
            errors,
            memory: Arc::new(MemoryCounter::default()),
            compile_nanos: AtomicU64::new(0),
            loop_limit,
            disk_cache,
        })
    }

    /// The largest buffer one storage binding can hold, in bytes.
    pub fn max_binding(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    /// The most loop iterations one invocation may run, all its loops
    /// together, where the driver ends them silently past a limit: Mesa's
    /// llvmpipe (lavapipe, and GL on llvmpipe) stops after 65535
    /// (`LP_MAX_TGSI_LOOP_ITERATIONS`). None elsewhere.
    pub fn loop_limit(&self) -> Option<u64> {
        self.loop_limit
    }

    /// Refuse a dispatch of `op` whose invocations would run `count` loop
    /// iterations, where the driver would cut them short (`loop_limit`):
    /// for kernels whose loop counts follow from their parameters. `layer`
    /// describes the layer for the message.
    pub fn check_loop_count(&self, op: &'static str, layer: &str, count: u64) -> Result<()> {
        match self.loop_limit {
            Some(limit) if count >= limit => Err(Error::op(
                op,
                format!(
                    "{layer} needs {count} loop iterations an invocation, and `{}` ends a \
                     kernel's loops after {limit} (it would compute only part of the layer)",
                    self.info.name
                ),
            )),
            _ => Ok(()),
        }
    }

    /// "name (backend, type)", for tables and logs.
    pub fn adapter_name(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.info.name, self.info.backend, self.info.device_type
        )
    }

    /// Live and peak bytes of the buffers this engine allocated.
    pub fn memory(&self) -> MemoryStats {
        MemoryStats {
            live_bytes: self.memory.live.load(Ordering::Relaxed),
            peak_bytes: self.memory.peak.load(Ordering::Relaxed),
        }
    }

    /// Start a new peak measurement from what is alive now.
    pub fn reset_peak(&self) {
        let live = self.memory.live.load(Ordering::Relaxed);
        self.memory.peak.store(live, Ordering::Relaxed);
    }

    fn lease(&self, bytes: u64) -> Arc<Lease> {
        let live = self.memory.live.fetch_add(bytes, Ordering::Relaxed) + bytes;
        self.memory.peak.fetch_max(live, Ordering::Relaxed);
        Arc::new(Lease {
            bytes,
            counter: self.memory.clone(),
        })
    }

    /// Errors wgpu reported asynchronously since the last check.
    pub fn check_errors(&self) -> Result<()> {
        let mut errs = self.errors.lock().unwrap();
        if errs.is_empty() {
            return Ok(());
        }
        let msg = errs.join("; ");
        errs.clear();
        Err(Error::Gpu(msg))
    }

    pub(crate) fn pipeline(&self, kernel: Kernel) -> wgpu::ComputePipeline {
        if let Some(p) = self.pipelines.lock().unwrap().get(&kernel) {
            return p.clone();
        }
        let start = std::time::Instant::now();
        let module = self.module(kernel.shader);
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(kernel.entry),
                layout: None,
                module: &module,
                entry_point: Some(kernel.entry),
                compilation_options: Default::default(),
                cache: self.disk_cache.as_ref().map(DiskCache::cache),
            });
        self.compile_nanos
            .fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
        // Two threads may have compiled the same kernel; keep the first.
        self.pipelines
            .lock()
            .unwrap()
            .entry(kernel)
            .or_insert(pipeline)
            .clone()
    }

    /// The shader module of `shader`, parsed and validated once per device.
    fn module(&self, shader: &'static Shader) -> wgpu::ShaderModule {
        if let Some(m) = self.modules.lock().unwrap().get(&shader) {
            return m.clone();
        }
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(shader.file),
                source: wgpu::ShaderSource::Wgsl(shader.source.into()),
            });
        self.modules
            .lock()
            .unwrap()
            .entry(shader)
            .or_insert(module)
            .clone()
    }

    /// Create the pipelines of `kernels` now, on all cores (one thread on
    /// GL), instead of at their first dispatch, and return the wall time.
    /// Drivers that compile at creation (SwiftShader) pay their compiler
    /// here; lavapipe compiles at a kernel's first launch instead, for the
    /// param values of that launch (`Pass::compile` does both).
    pub fn prepare(&self, kernels: &[Kernel]) -> std::time::Duration {
        let start = std::time::Instant::now();
        let mut todo: Vec<Kernel> = {
            let have = self.pipelines.lock().unwrap();
            kernels
                .iter()
                .copied()
                .filter(|k| !have.contains_key(k))
                .collect()
        };
        todo.sort_by_key(|k| (k.shader.file, k.entry));
        todo.dedup();
        // GL has one context, locked per call: its compiles are serial.
        let threads = match self.info.backend {
            wgpu::Backend::Gl => 1,
            _ => std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
        .min(todo.len());
        if threads <= 1 {
            for k in todo {
                self.pipeline(k);
            }
        } else {
            let next = std::sync::atomic::AtomicUsize::new(0);
            std::thread::scope(|scope| {
                for _ in 0..threads {
                    scope.spawn(|| loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        match todo.get(i) {
                            Some(&k) => {
                                self.pipeline(k);
                            }
                            None => break,
                        }
                    });
                }
            });
        }
        start.elapsed()
    }

    /// Write the pipeline cache to disk where pipelines were created since
    /// it was last written (models call this once built, and dropping the
    /// device does).
    pub fn save_pipeline_cache(&self) {
        if let Some(c) = &self.disk_cache {
            c.save(self.pipelines.lock().unwrap().len());
        }
    }

    /// Pipelines compiled so far and the time spent compiling them (summed
    /// over threads, so it can exceed the wall time of `prepare`).
    pub fn compile_stats(&self) -> (usize, std::time::Duration) {
        (
            self.pipelines.lock().unwrap().len(),
            std::time::Duration::from_nanos(self.compile_nanos.load(Ordering::Relaxed)),
        )
    }

    fn check_size(&self, what: &str, shape: &[usize]) -> Result<u64> {
        let bytes = shape.iter().product::<usize>().max(1) as u64 * 4;
        let max = self.max_binding();
        if bytes > max {
            return Err(Error::Gpu(format!(
                "{what} of shape {shape:?} needs {bytes} bytes, more than this adapter's largest storage binding ({max} bytes); use a smaller batch or size"
            )));
        }
        Ok(bytes)
    }

    /// A new device tensor for a kernel to write (NaN-filled when poisoning).
    pub fn alloc(&self, shape: &[usize]) -> Result<GpuTensor> {
        let bytes = self.check_size("tensor", shape)?;
        let usage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST;
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: bytes,
            usage,
            mapped_at_creation: self.poison,
        });
        if self.poison {
            let mut view = buffer
                .slice(..)
                .get_mapped_range_mut()
                .map_err(|e| Error::Gpu(format!("mapping a new buffer: {e}")))?;
            let nan: Vec<u8> = f32::NAN.to_le_bytes().repeat(bytes as usize / 4);
            view.copy_from_slice(&nan);
            drop(view);
            buffer.unmap();
        }
        Ok(GpuTensor {
            buffer,
            shape: shape.to_vec(),
            _lease: self.lease(bytes),
        })
    }

    pub fn upload(&self, t: &Tensor) -> Result<GpuTensor> {
        self.upload_slice(t.shape(), t.data())
    }

    pub fn upload_slice(&self, shape: &[usize], data: &[f32]) -> Result<GpuTensor> {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        let bytes = self.check_size("tensor", shape)?;
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: bytes,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: true,
        });
        {
            let mut view = buffer
                .slice(..)
                .get_mapped_range_mut()
                .map_err(|e| Error::Gpu(format!("mapping an upload buffer: {e}")))?;
            if data.is_empty() {
                view.copy_from_slice(&[0u8; 4]);
            } else {
                view.copy_from_slice(bytemuck::cast_slice(data));
            }
        }
        buffer.unmap();
        Ok(GpuTensor {
            buffer,
            shape: shape.to_vec(),
            _lease: self.lease(bytes),
        })
    }

    /// Copy to the host; waits for all submitted work.
    pub fn download(&self, t: &GpuTensor) -> Result<Tensor> {
        let mut encoder = self.device.create_command_encoder(&Default::default());
        let staging = self.encode_readback(&mut encoder, t);
        self.queue.submit([encoder.finish()]);
        self.finish_readback(&staging, &t.shape)
    }

    /// A read-back buffer holding a copy of `t` once the encoder runs; its
    /// bytes count towards the peak like any tensor's.
    pub(crate) fn encode_readback(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        t: &GpuTensor,
    ) -> GpuTensor {
        let bytes = t.bytes().max(4);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        encoder.copy_buffer_to_buffer(&t.buffer, 0, &staging, 0, bytes);
        GpuTensor {
            buffer: staging,
            shape: t.shape.clone(),
            _lease: self.lease(bytes),
        }
    }

    /// Wait until the device has done all work submitted so far (for
    /// timing one stage apart from the next).
    pub fn wait_idle(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))?;
        self.check_errors()
    }

    pub(crate) fn finish_readback(&self, staging: &GpuTensor, shape: &[usize]) -> Result<Tensor> {
        let staging = &staging.buffer;
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))?;
        rx.recv()
            .map_err(|_| Error::Gpu("read-back callback never ran".into()))?
            .map_err(|e| Error::Gpu(format!("mapping the read-back buffer: {e}")))?;
        self.check_errors()?;
        let n: usize = shape.iter().product();
        let data = {
            let view = slice
                .get_mapped_range()
                .map_err(|e| Error::Gpu(format!("reading the read-back buffer: {e}")))?;
            bytemuck::cast_slice::<u8, f32>(&view)[..n].to_vec()
        };
        staging.unmap();
        Tensor::new(shape.to_vec(), data)
    }
}
