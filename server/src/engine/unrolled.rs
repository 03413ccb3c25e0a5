//! The unrolled layout: `sample.onnx`, the whole K-step Euler loop for one K in one graph, so a batch
//! costs one session run and, on a GPU, the sample stays on the device between steps.

use std::borrow::Cow;

use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;

use super::EngineError;
use super::denoiser::{Conditions, Denoiser, condition, copy_output, ort_error};
use crate::package::layouts::{SAMPLE_OUTPUT, Z_INPUT};

/// `sample.onnx` once, for its own step count only.
pub struct Unrolled {
    sample: Session,
    steps: u32,
    /// Encoder outputs the graph takes.
    conditions: Vec<String>,
    /// `[N, D]` of one sample.
    sample_shape: [usize; 2],
}

impl Unrolled {
    /// The layout on a checked session that runs `steps` steps.
    pub fn new(
        sample: Session,
        steps: u32,
        conditions: Vec<String>,
        sample_shape: [usize; 2],
    ) -> Self {
        Unrolled {
            sample,
            steps,
            conditions,
            sample_shape,
        }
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
        let ort_err = ort_error("sample");
        let sample_shape = [b, self.sample_shape[0], self.sample_shape[1]];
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
