//! The per-step layout every package has: `velocity.onnx` once per Euler step on `x`, `t` and the
//! encoder's outputs.

use std::borrow::Cow;

use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;

use super::EngineError;
use super::denoiser::{Conditions, Denoiser, copy_output, ort_error};
use crate::package::{T_INPUT, V_OUTPUT, X_INPUT};
use crate::sampler::euler_integrate;

/// `velocity.onnx` run K times.
pub struct PerStep {
    velocity: Session,
    /// `[N, D]` of one sample.
    sample_shape: [usize; 2],
    /// Velocity of the batch, and its flow time per row.
    v: Vec<f32>,
    t: Vec<f32>,
}

impl PerStep {
    /// The layout on a checked session, with buffers for `max_batch` samples.
    pub fn new(velocity: Session, sample_shape: [usize; 2], max_batch: usize) -> Self {
        PerStep {
            velocity,
            sample_shape,
            v: vec![0.0; max_batch * sample_shape[0] * sample_shape[1]],
            t: vec![0.0; max_batch],
        }
    }
}

impl Denoiser for PerStep {
    fn name(&self) -> &'static str {
        "per-step"
    }

    fn supports(&self, _steps: u32) -> bool {
        true
    }

    fn denoise(
        &mut self,
        x: &mut [f32],
        b: usize,
        steps: u32,
        conditions: &Conditions,
    ) -> Result<(), EngineError> {
        let sample_shape = [b, self.sample_shape[0], self.sample_shape[1]];
        let (velocity, t_buf) = (&mut self.velocity, &mut self.t);
        let v = &mut self.v[..x.len()];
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
            let outputs = velocity.run(inputs).map_err(&ort_err)?;
            copy_output(&outputs, "velocity", V_OUTPUT, &sample_shape, v)
        })
    }
}
