//! The hoisted layout: `schedule.onnx` once per batch on `K x B` rows (row `i * B + b` is request `b` at
//! step time `t_i`), then `step.onnx` once per Euler step on `x`, that step's `B` rows of the schedule's
//! outputs, and the encoder outputs it takes. What depends only on the flow time and the condition (the
//! DiT's adaLN modulation) is computed once, its weights read once instead of K times.

use std::borrow::Cow;

use ort::session::{IoBinding, Session, SessionInputValue};
use ort::value::{DynValue, TensorRef};

use super::EngineError;
use super::binding::{BindCounts, bind_host, bind_value, host_memory};
use super::check::HoistedIo;
use super::denoiser::{Conditions, Denoiser, condition, copy_output, ort_error};
use crate::package::{T_INPUT, V_OUTPUT, X_INPUT};
use crate::sampler::flow_times;

/// `schedule.onnx` once, `step.onnx` K times.
pub struct Hoisted {
    schedule: Session,
    step: Session,
    /// With I/O binding: the step graph's binding, `v` bound to host memory.
    binding: Option<IoBinding>,
    counts: BindCounts,
    io: HoistedIo,
    /// `[N, D]` of one sample.
    sample_shape: [usize; 2],
    /// Flow time per schedule row (step-major), and per step row.
    t_rows: Vec<f32>,
    t: Vec<f32>,
    /// Each schedule condition repeated K times (step-major).
    tiled: Vec<Vec<f32>>,
    v: Vec<f32>,
}

impl Hoisted {
    /// The layout on checked sessions, with buffers for `max_batch` samples; `io_binding` binds the
    /// step's conditions once per chunk (see [`super::binding`]).
    pub fn new(
        schedule: Session,
        step: Session,
        io: HoistedIo,
        sample_shape: [usize; 2],
        max_batch: usize,
        io_binding: bool,
    ) -> Result<Self, ort::Error> {
        let tiled = vec![Vec::new(); io.schedule_conditions.len()];
        let binding = if io_binding {
            let mut binding = step.create_binding()?;
            binding.bind_output_to_device(V_OUTPUT, &host_memory()?)?;
            Some(binding)
        } else {
            None
        };
        Ok(Hoisted {
            schedule,
            step,
            binding,
            counts: BindCounts::default(),
            io,
            sample_shape,
            t_rows: Vec::new(),
            t: vec![0.0; max_batch],
            tiled,
            v: vec![0.0; max_batch * sample_shape[0] * sample_shape[1]],
        })
    }

    /// Runs the schedule for `steps` step times of `b` requests; returns its outputs in
    /// [`HoistedIo::handed`] order.
    fn run_schedule(
        &mut self,
        b: usize,
        steps: u32,
        conditions: &Conditions,
    ) -> Result<Vec<DynValue>, EngineError> {
        let ort_err = ort_error("schedule");
        let rows = b * steps as usize;
        self.t_rows.clear();
        for t in flow_times(steps) {
            self.t_rows.extend(std::iter::repeat_n(t, b));
        }
        let mut shapes = Vec::with_capacity(self.tiled.len());
        for (name, tiled) in self.io.schedule_conditions.iter().zip(&mut self.tiled) {
            let (shape, data) = condition(conditions, name)?
                .try_extract_tensor::<f32>()
                .map_err(&ort_err)?;
            let mut tiled_shape: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
            if tiled_shape.first() != Some(&b) {
                return Err(EngineError::BadOutput(format!(
                    "encoder `{name}` has shape {shape:?}, expected {b} rows"
                )));
            }
            tiled_shape[0] = rows;
            tiled.clear();
            for _ in 0..steps {
                tiled.extend_from_slice(data);
            }
            shapes.push(tiled_shape);
        }
        let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
            Vec::with_capacity(1 + self.tiled.len());
        inputs.push((
            Cow::Borrowed(T_INPUT),
            TensorRef::from_array_view(([rows], self.t_rows.as_slice()))
                .map_err(&ort_err)?
                .into(),
        ));
        for ((name, tiled), shape) in self
            .io
            .schedule_conditions
            .iter()
            .zip(&self.tiled)
            .zip(shapes)
        {
            inputs.push((
                Cow::Borrowed(name.as_str()),
                TensorRef::from_array_view((shape, tiled.as_slice()))
                    .map_err(&ort_err)?
                    .into(),
            ));
        }
        self.counts.conditions += self.io.schedule_conditions.len() as u64;
        let mut outputs = self.schedule.run(inputs).map_err(&ort_err)?;
        self.io
            .handed
            .iter()
            .map(|(name, row)| {
                let value = outputs.remove(name.as_str()).ok_or_else(|| {
                    EngineError::BadOutput(format!("schedule did not return `{name}`"))
                })?;
                let (shape, data) = value.try_extract_tensor::<f32>().map_err(&ort_err)?;
                if data.len() != rows * row.iter().product::<usize>() {
                    return Err(EngineError::BadOutput(format!(
                        "schedule `{name}` has shape {shape:?}, expected [{rows}, {row:?}]"
                    )));
                }
                Ok(value)
            })
            .collect()
    }
}

impl Denoiser for Hoisted {
    fn name(&self) -> &'static str {
        "hoisted"
    }

    fn supports(&self, _steps: u32) -> bool {
        true
    }

    fn counts(&self) -> BindCounts {
        self.counts
    }

    fn host_conditions(&self) -> &[String] {
        &self.io.schedule_conditions
    }

    fn denoise(
        &mut self,
        x: &mut [f32],
        b: usize,
        steps: u32,
        conditions: &Conditions,
    ) -> Result<(), EngineError> {
        let handed = self.run_schedule(b, steps, conditions)?;
        let ort_err = ort_error("step");
        // One step's rows of each handed tensor: [b, row...] at offset i * b * row_len.
        let mut views = Vec::with_capacity(handed.len());
        for (value, (_, row)) in handed.iter().zip(&self.io.handed) {
            let (_, data) = value.try_extract_tensor::<f32>().map_err(&ort_err)?;
            let mut shape = Vec::with_capacity(1 + row.len());
            shape.push(b);
            shape.extend_from_slice(row);
            views.push((data, shape, b * row.iter().product::<usize>()));
        }
        let sample_shape = [b, self.sample_shape[0], self.sample_shape[1]];
        let dt = 1.0 / steps as f32;
        let v = &mut self.v[..x.len()];
        self.counts.samples += 1;
        if let Some(binding) = &mut self.binding {
            // The last chunk's `v` buffer stays bound, of its batch size: bind the output afresh.
            binding
                .bind_output_to_device(V_OUTPUT, &host_memory().map_err(&ort_err)?)
                .map_err(&ort_err)?;
            for name in &self.io.step_conditions {
                bind_value(binding, name, condition(conditions, name)?).map_err(&ort_err)?;
            }
            self.counts.conditions += self.io.step_conditions.len() as u64;
            for (i, t) in flow_times(steps).enumerate() {
                bind_host(binding, X_INPUT, &sample_shape, x).map_err(&ort_err)?;
                self.counts.per_step += 1;
                if self.io.step_takes_t {
                    self.t[..b].fill(t);
                    bind_host(binding, T_INPUT, &[b], &self.t[..b]).map_err(&ort_err)?;
                    self.counts.per_step += 1;
                }
                for ((data, shape, len), (name, _)) in views.iter().zip(&self.io.handed) {
                    bind_host(binding, name, shape, &data[i * len..(i + 1) * len])
                        .map_err(&ort_err)?;
                    self.counts.per_step += 1;
                }
                let outputs = self.step.run_binding(binding).map_err(&ort_err)?;
                copy_output(&outputs, "step", V_OUTPUT, &sample_shape, v)?;
                for (xi, vi) in x.iter_mut().zip(v.iter()) {
                    *xi += dt * vi;
                }
            }
            return Ok(());
        }
        for (i, t) in flow_times(steps).enumerate() {
            let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
                Vec::with_capacity(2 + views.len() + self.io.step_conditions.len());
            inputs.push((
                Cow::Borrowed(X_INPUT),
                TensorRef::from_array_view((sample_shape, &*x))
                    .map_err(&ort_err)?
                    .into(),
            ));
            if self.io.step_takes_t {
                self.t[..b].fill(t);
                inputs.push((
                    Cow::Borrowed(T_INPUT),
                    TensorRef::from_array_view(([b], &self.t[..b]))
                        .map_err(&ort_err)?
                        .into(),
                ));
            }
            for ((data, shape, len), (name, _)) in views.iter().zip(&self.io.handed) {
                let rows = &data[i * len..(i + 1) * len];
                inputs.push((
                    Cow::Borrowed(name.as_str()),
                    TensorRef::from_array_view((shape.as_slice(), rows))
                        .map_err(&ort_err)?
                        .into(),
                ));
            }
            for name in &self.io.step_conditions {
                inputs.push((
                    Cow::Borrowed(name.as_str()),
                    SessionInputValue::from(condition(conditions, name)?),
                ));
            }
            self.counts.conditions += self.io.step_conditions.len() as u64;
            self.counts.per_step += (1 + usize::from(self.io.step_takes_t) + views.len()) as u64;
            let outputs = self.step.run(inputs).map_err(&ort_err)?;
            copy_output(&outputs, "step", V_OUTPUT, &sample_shape, v)?;
            for (xi, vi) in x.iter_mut().zip(v.iter()) {
                *xi += dt * vi;
            }
        }
        Ok(())
    }
}
