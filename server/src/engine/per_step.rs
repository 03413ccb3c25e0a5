//! The per-step layout every package has: `velocity.onnx` once per Euler step on `x`, `t` and the
//! encoder's outputs.

use std::borrow::Cow;

use ort::session::{IoBinding, Session, SessionInputValue};
use ort::value::TensorRef;

use super::EngineError;
use super::binding::{BindCounts, bind_host, bind_value, host_memory};
use super::denoiser::{Conditions, Denoiser, copy_output, ort_error};
use crate::package::{T_INPUT, V_OUTPUT, X_INPUT};
use crate::sampler::euler_integrate;

/// `velocity.onnx` run K times.
pub struct PerStep {
    velocity: Session,
    /// With I/O binding: the velocity graph's binding, `v` bound to host memory.
    binding: Option<IoBinding>,
    counts: BindCounts,
    /// `[N, D]` of one sample.
    sample_shape: [usize; 2],
    /// Velocity of the batch, and its flow time per row.
    v: Vec<f32>,
    t: Vec<f32>,
}

impl PerStep {
    /// The layout on a checked session, with buffers for `max_batch` samples; `io_binding` binds
    /// the conditions once per chunk (see [`super::binding`]).
    pub fn new(
        velocity: Session,
        sample_shape: [usize; 2],
        max_batch: usize,
        io_binding: bool,
    ) -> Result<Self, ort::Error> {
        let binding = if io_binding {
            let mut binding = velocity.create_binding()?;
            binding.bind_output_to_device(V_OUTPUT, &host_memory()?)?;
            Some(binding)
        } else {
            None
        };
        Ok(PerStep {
            velocity,
            binding,
            counts: BindCounts::default(),
            sample_shape,
            v: vec![0.0; max_batch * sample_shape[0] * sample_shape[1]],
            t: vec![0.0; max_batch],
        })
    }
}

impl Denoiser for PerStep {
    fn name(&self) -> &'static str {
        "per-step"
    }

    fn supports(&self, _steps: u32) -> bool {
        true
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
        let sample_shape = [b, self.sample_shape[0], self.sample_shape[1]];
        let (velocity, t_buf, counts) = (&mut self.velocity, &mut self.t, &mut self.counts);
        let v = &mut self.v[..x.len()];
        if let Some(binding) = &mut self.binding {
            let ort_err = ort_error("velocity");
            // The last chunk's `v` buffer stays bound, of its batch size: bind the output afresh.
            binding
                .bind_output_to_device(V_OUTPUT, &host_memory().map_err(&ort_err)?)
                .map_err(&ort_err)?;
            for (name, value) in conditions {
                bind_value(binding, name, value).map_err(&ort_err)?;
            }
            counts.conditions += conditions.len() as u64;
            counts.samples += 1;
            return euler_integrate(x, v, steps, |x, t, v| {
                t_buf[..b].fill(t);
                bind_host(binding, X_INPUT, &sample_shape, x).map_err(&ort_err)?;
                bind_host(binding, T_INPUT, &[b], &t_buf[..b]).map_err(&ort_err)?;
                counts.per_step += 2;
                let outputs = velocity.run_binding(binding).map_err(&ort_err)?;
                copy_output(&outputs, "velocity", V_OUTPUT, &sample_shape, v)
            });
        }
        counts.samples += 1;
        euler_integrate(x, v, steps, |x, t, v| {
            let ort_err = ort_error("velocity");
            t_buf[..b].fill(t);
            let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
                Vec::with_capacity(2 + conditions.len());
            inputs.push((
                Cow::Borrowed(X_INPUT),
                TensorRef::from_array_view((sample_shape, x))
                    .map_err(&ort_err)?
                    .into(),
            ));
            inputs.push((
                Cow::Borrowed(T_INPUT),
                TensorRef::from_array_view(([b], &t_buf[..b]))
                    .map_err(&ort_err)?
                    .into(),
            ));
            for (name, value) in conditions {
                inputs.push((Cow::Borrowed(name.as_str()), SessionInputValue::from(value)));
            }
            counts.conditions += conditions.len() as u64;
            counts.per_step += 2;
            let outputs = velocity.run(inputs).map_err(&ort_err)?;
            copy_output(&outputs, "velocity", V_OUTPUT, &sample_shape, v)
        })
    }
}
