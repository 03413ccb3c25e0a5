//! I/O binding: the encoder's conditions stay where the execution provider computed them (GPU memory
//! on CUDA, host memory on the CPU) and are bound to the denoising graph once per chunk, not passed
//! again at each of the K steps (a plain `Session::run` copies every host input to the device at
//! every run).
//!
//! On the CPU provider the same code binds host memory, so its tests run everywhere; the CUDA case
//! differs only in the [`MemoryInfo`] that [`device_memory`] returns. What crosses into a binding is
//! counted in [`BindCounts`], the seam of the tests that the conditions go in once per chunk.

use ort::memory::{AllocationDevice, AllocatorType, MemoryInfo, MemoryType};
use ort::session::IoBinding;
use ort::value::{DynValue, Tensor};

use crate::runtime::{Device, SessionOptions};

/// How many tensors went into the denoising graphs' bindings (or, unbound, into their runs) since
/// the runner was built: counted per tensor, whatever its size.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BindCounts {
    /// Encoder outputs handed to a denoising graph: once per chunk and condition when bound, once
    /// per step and condition when not.
    pub conditions: u64,
    /// Noise (the sample's start) handed in from host memory: once per chunk.
    pub samples: u64,
    /// Other host tensors handed in at each step (the sample and `t` of the per-step and hoisted
    /// layouts, whose Euler update runs on the host, and the hoisted schedule's rows of the step).
    pub per_step: u64,
}

impl BindCounts {
    /// The sum of two counts (the stepping and the unrolled layout of one runner).
    pub fn plus(self, o: BindCounts) -> BindCounts {
        BindCounts {
            conditions: self.conditions + o.conditions,
            samples: self.samples + o.samples,
            per_step: self.per_step + o.per_step,
        }
    }
}

/// Host memory, where the Euler update and the output readers work.
pub fn host_memory() -> Result<MemoryInfo<'static>, ort::Error> {
    MemoryInfo::new(
        AllocationDevice::CPU,
        0,
        AllocatorType::Device,
        MemoryType::Default,
    )
}

/// Where the chosen execution provider keeps its tensors: the GPU `device_id` on CUDA (TensorRT
/// shares CUDA's memory), host memory on the CPU.
pub fn device_memory(opts: &SessionOptions) -> Result<MemoryInfo<'static>, ort::Error> {
    match opts.device {
        Device::Cpu => host_memory(),
        Device::Cuda => MemoryInfo::new(
            AllocationDevice::CUDA,
            opts.device_id,
            AllocatorType::Device,
            MemoryType::Default,
        ),
    }
}

/// Binds a copy of the host slice `data` of shape `shape` to the input `name` (copied on to the
/// device at this call on CUDA), so `data` may change afterwards.
///
/// The copy is an owned tensor (one allocation of `data`'s size): `ort` 2.0.0-rc.15 binds a
/// borrowed `TensorRef` by cloning it through its identity session, whose lock the clone takes
/// again, and that deadlocks (seen here: every thread parked in `IdentitySessionHandle::new`).
pub fn bind_host(
    binding: &mut IoBinding,
    name: &str,
    shape: &[usize],
    data: &[f32],
) -> Result<(), ort::Error> {
    binding.bind_input(name, &owned(shape, data)?)
}

/// An owned host tensor holding a copy of `data` (what [`bind_host`] binds; also the source of the
/// device copies of the fixed-buffer path, for the same reason).
pub fn owned(shape: &[usize], data: &[f32]) -> Result<Tensor<f32>, ort::Error> {
    Tensor::from_array((shape.to_vec(), data.to_vec()))
}

/// Binds an existing value (an encoder output, wherever it lives) to the input `name`.
pub fn bind_value(binding: &mut IoBinding, name: &str, value: &DynValue) -> Result<(), ort::Error> {
    binding.bind_input(name, value)
}
