//! What the denoising layouts have in common: the K Euler steps of a batch, from the noise to the
//! normalized sample, given the encoder's outputs. One file per layout implements it.

use ort::session::SessionOutputs;
use ort::value::DynValue;

use super::EngineError;
use super::binding::BindCounts;

/// The encoder's outputs of one batch, by name.
pub type Conditions = [(String, DynValue)];

/// One way of running the K Euler steps of DESIGN.md's sampler on a batch.
pub trait Denoiser: Send {
    /// The layout's name, for logs.
    fn name(&self) -> &'static str;

    /// Whether it runs batches of `steps` steps.
    fn supports(&self, steps: u32) -> bool;

    /// What went into the denoising graphs since the layout was built (the upload-once seam).
    fn counts(&self) -> BindCounts;

    /// The encoder outputs this layout reads on the host: with I/O binding the encoder writes these
    /// to host memory and the others to the device's.
    fn host_conditions(&self) -> &[String] {
        &[]
    }

    /// Integrates `x` (`b` samples, row-major `[b, N, D]`: the noise on entry, the normalized sample on
    /// exit) with `steps` Euler steps on the grid `t_i = i / K`.
    fn denoise(
        &mut self,
        x: &mut [f32],
        b: usize,
        steps: u32,
        conditions: &Conditions,
    ) -> Result<(), EngineError>;
}

/// The ONNX Runtime error of a stage as an [`EngineError`].
pub(crate) fn ort_error(stage: &'static str) -> impl Fn(ort::Error) -> EngineError {
    move |e| EngineError::Ort {
        stage,
        message: e.to_string(),
    }
}

/// The value of the encoder output `name`.
pub(crate) fn condition<'a>(
    conditions: &'a Conditions,
    name: &str,
) -> Result<&'a DynValue, EngineError> {
    conditions
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, v)| v)
        .ok_or_else(|| EngineError::BadOutput(format!("encoder did not return `{name}`")))
}

/// Copies the float output `name` of a run into `into`, refusing a missing output or one of another
/// size than `into` (`shape` is what was expected, for the message).
pub(crate) fn copy_output(
    outputs: &SessionOutputs<'_>,
    stage: &'static str,
    name: &str,
    shape: &[usize],
    into: &mut [f32],
) -> Result<(), EngineError> {
    let value = outputs
        .get(name)
        .ok_or_else(|| EngineError::BadOutput(format!("{stage} did not return `{name}`")))?;
    let (got, data) = value
        .try_extract_tensor::<f32>()
        .map_err(ort_error(stage))?;
    if data.len() != into.len() {
        return Err(EngineError::BadOutput(format!(
            "{stage} `{name}` has shape {got:?}, expected {shape:?}"
        )));
    }
    into.copy_from_slice(data);
    Ok(())
}
