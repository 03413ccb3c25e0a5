//! The unrolled layout: `sample.onnx`, the whole K-step Euler loop for one K in one graph, so a batch
//! costs one session run and, on a GPU, the sample stays on the device between steps.
//!
//! With fixed buffers (what `--cuda-graph` needs: ONNX Runtime replays a captured CUDA graph on the
//! addresses it was captured on), each batch size gets its own device tensors for `z`, every
//! condition and `sample`, bound once and refilled by device copies at each chunk, and its own graph
//! id (`gpu_graph_id` = the batch size), so one graph is captured per batch size.

use std::borrow::Cow;

use ort::memory::{AllocationDevice, Allocator};
use ort::session::{IoBinding, RunOptions, Session, SessionInputValue};
use ort::value::{DynTensor, DynTensorValueType, Tensor, TensorRef, ValueType};

use super::EngineError;
use super::binding::{BindCounts, bind_host, bind_value, host_memory, owned};
use super::denoiser::{Conditions, Denoiser, condition, copy_output, ort_error};
use crate::package::layouts::{SAMPLE_OUTPUT, Z_INPUT};

/// `sample.onnx` once, for its own step count only.
pub struct Unrolled {
    sample: Session,
    /// With I/O binding: the sample graph's binding, `sample` bound to host memory.
    binding: Option<IoBinding>,
    counts: BindCounts,
    steps: u32,
    /// Encoder outputs the graph takes.
    conditions: Vec<String>,
    /// `[N, D]` of one sample.
    sample_shape: [usize; 2],
    /// With fixed buffers: the device allocator and one slot per batch size seen.
    fixed: Option<(Allocator, Vec<FixedSlot>)>,
}

/// One batch size's device buffers, bound once, and its graph id.
struct FixedSlot {
    batch: usize,
    z: Tensor<f32>,
    conditions: Vec<DynTensor>,
    sample: Tensor<f32>,
    binding: IoBinding,
    options: RunOptions,
}

impl Unrolled {
    /// The layout on a checked session that runs `steps` steps; `io_binding` binds the noise and
    /// the conditions (once per chunk, as the graph runs once per chunk; see [`super::binding`]).
    pub fn new(
        sample: Session,
        steps: u32,
        conditions: Vec<String>,
        sample_shape: [usize; 2],
        io_binding: bool,
    ) -> Result<Self, ort::Error> {
        let binding = if io_binding {
            let mut binding = sample.create_binding()?;
            binding.bind_output_to_device(SAMPLE_OUTPUT, &host_memory()?)?;
            Some(binding)
        } else {
            None
        };
        Ok(Unrolled {
            sample,
            binding,
            counts: BindCounts::default(),
            steps,
            conditions,
            sample_shape,
            fixed: None,
        })
    }

    /// Runs every batch on per-batch-size device buffers at fixed addresses allocated from
    /// `memory` (the device's: what CUDA graphs replay on; on the CPU the same path runs on host
    /// memory, which is how it is tested).
    pub fn use_fixed_buffers(
        &mut self,
        memory: ort::memory::MemoryInfo<'_>,
    ) -> Result<(), ort::Error> {
        self.fixed = Some((Allocator::new(&self.sample, memory)?, Vec::new()));
        Ok(())
    }

    /// The fixed-buffer run: `x` and the conditions copied into the slot of batch size `b` (made
    /// on its first chunk), the graph run on them, `sample` copied back into `x`.
    fn denoise_fixed(
        &mut self,
        x: &mut [f32],
        b: usize,
        conditions: &Conditions,
    ) -> Result<(), EngineError> {
        let ort_err = ort_error("sample");
        let sample_shape = [b, self.sample_shape[0], self.sample_shape[1]];
        let Some((allocator, slots)) = &mut self.fixed else {
            return Err(EngineError::BadBatch("no fixed buffers".into()));
        };
        let at = match slots.iter().position(|s| s.batch == b) {
            Some(at) => at,
            None => {
                let z = Tensor::<f32>::new(allocator, sample_shape).map_err(&ort_err)?;
                let mut sample = Tensor::<f32>::new(allocator, sample_shape).map_err(&ort_err)?;
                let mut binding = self.sample.create_binding().map_err(&ort_err)?;
                binding.bind_input(Z_INPUT, &z).map_err(&ort_err)?;
                let mut bound = Vec::with_capacity(self.conditions.len());
                for name in &self.conditions {
                    let ValueType::Tensor { ty, shape, .. } = condition(conditions, name)?.dtype()
                    else {
                        return Err(EngineError::BadOutput(format!(
                            "encoder `{name}` is not a tensor"
                        )));
                    };
                    let t = DynTensor::new(allocator, *ty, shape.clone()).map_err(&ort_err)?;
                    binding.bind_input(name.as_str(), &t).map_err(&ort_err)?;
                    bound.push(t);
                }
                let mut options = RunOptions::new().map_err(&ort_err)?;
                options
                    .set("gpu_graph_id", b.to_string())
                    .map_err(&ort_err)?;
                binding
                    .bind_output(SAMPLE_OUTPUT, &mut sample)
                    .map_err(&ort_err)?;
                slots.push(FixedSlot {
                    batch: b,
                    z,
                    conditions: bound,
                    sample,
                    binding,
                    options,
                });
                slots.len() - 1
            }
        };
        let slot = &mut slots[at];
        owned(&sample_shape, x)
            .map_err(&ort_err)?
            .copy_into(&mut slot.z)
            .map_err(&ort_err)?;
        for (name, target) in self.conditions.iter().zip(&mut slot.conditions) {
            let value = condition(conditions, name)?.view();
            let value = value.downcast::<DynTensorValueType>().map_err(&ort_err)?;
            if value.shape() != target.shape() {
                return Err(EngineError::BadOutput(format!(
                    "encoder `{name}` has shape {:?}, the graph's buffer {:?}",
                    value.shape(),
                    target.shape()
                )));
            }
            value.copy_into(&mut *target).map_err(&ort_err)?;
        }
        self.counts.conditions += self.conditions.len() as u64;
        self.counts.samples += 1;
        self.sample
            .run_binding_with_options(&slot.binding, &slot.options)
            .map_err(&ort_err)?;
        let host = slot.sample.to(AllocationDevice::CPU, 0).map_err(&ort_err)?;
        let (_, data) = host.extract_tensor();
        if data.len() != x.len() {
            return Err(EngineError::BadOutput(format!(
                "sample `{SAMPLE_OUTPUT}` has {} values, expected {sample_shape:?}",
                data.len()
            )));
        }
        x.copy_from_slice(data);
        Ok(())
    }
}

impl Unrolled {
    /// The step count the graph runs.
    pub fn steps(&self) -> u32 {
        self.steps
    }
}

impl Denoiser for Unrolled {
    fn name(&self) -> &'static str {
        "unrolled"
    }

    fn supports(&self, steps: u32) -> bool {
        steps == self.steps
    }

    fn counts(&self) -> BindCounts {
        self.counts
    }

    fn denoise(
        &mut self,
        x: &mut [f32],
        b: usize,
        steps: u32,
        conditions: &Conditions,
    ) -> Result<(), EngineError> {
        if steps != self.steps {
            return Err(EngineError::BadBatch(format!(
                "sample.onnx runs {} steps, the batch asks {steps}",
                self.steps
            )));
        }
        if self.fixed.is_some() {
            return self.denoise_fixed(x, b, conditions);
        }
        let ort_err = ort_error("sample");
        let sample_shape = [b, self.sample_shape[0], self.sample_shape[1]];
        self.counts.conditions += self.conditions.len() as u64;
        self.counts.samples += 1;
        if let Some(binding) = &mut self.binding {
            // The last chunk's `sample` buffer stays bound, of its batch size: bind it afresh.
            binding
                .bind_output_to_device(SAMPLE_OUTPUT, &host_memory().map_err(&ort_err)?)
                .map_err(&ort_err)?;
            bind_host(binding, Z_INPUT, &sample_shape, x).map_err(&ort_err)?;
            for name in &self.conditions {
                bind_value(binding, name, condition(conditions, name)?).map_err(&ort_err)?;
            }
            let outputs = self.sample.run_binding(binding).map_err(&ort_err)?;
            return copy_output(&outputs, "sample", SAMPLE_OUTPUT, &sample_shape, x);
        }
        let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
            Vec::with_capacity(1 + self.conditions.len());
        inputs.push((
            Cow::Borrowed(Z_INPUT),
            TensorRef::from_array_view((sample_shape, &*x))
                .map_err(&ort_err)?
                .into(),
        ));
        for name in &self.conditions {
            inputs.push((
                Cow::Borrowed(name.as_str()),
                SessionInputValue::from(condition(conditions, name)?),
            ));
        }
        let outputs = self.sample.run(inputs).map_err(&ort_err)?;
        copy_output(&outputs, "sample", SAMPLE_OUTPUT, &sample_shape, x)
    }
}
