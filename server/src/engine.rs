//! One worker's model: the encoder and denoising sessions of a package, checked against its
//! `policy.json`, and the batch run (normalize, encoder once, the K Euler steps in the layout chosen
//! for the step count, denormalize) on buffers allocated once for the largest batch.
//!
//! - [`check`]: the graphs' inputs and outputs against `policy.json` and each other;
//! - [`binding`]: I/O binding, the conditions kept on the device and bound once per chunk;
//! - [`denoiser`]: what a denoising layout does; [`per_step`], [`hoisted`], [`unrolled`]: the layouts;
//! - [`chunk_fit`]: a raw-chunk package's step in their place, the least-squares fit of its chunk
//!   graph's output onto the spline (the chunk graph runs where the encoder does).

pub mod binding;
#[cfg(test)]
mod binding_tests;
pub mod check;
pub mod chunk_fit;
pub mod denoiser;
pub mod hoisted;
pub mod per_step;
#[cfg(test)]
mod raw_chunk_tests;
pub mod unrolled;

use std::borrow::Cow;
use std::time::Instant;

use ort::memory::MemoryInfo;
use ort::session::{IoBinding, Session, SessionInputValue};
use ort::value::{DynValue, TensorRef};

use crate::package::layouts::Selected;
use crate::package::raw_chunk::{ACTIONS_OUTPUT, CHUNK_FILE, NOISE_INPUT, RawChunk};
use crate::package::{IMAGES_INPUT, ModelPackage, PackageError, STATE_INPUT};
use crate::runtime::{OrtRuntime, RuntimeError, SessionOptions};
use crate::sampler::{MinMax, SeedSource, fill_noise};
use crate::validate::ValidRequest;
use binding::{BindCounts, bind_host, device_memory, host_memory};
use chunk_fit::{ChunkFit, FitResidual};
use denoiser::{Denoiser, ort_error};

/// Seed of the noise of the load-time probe of a raw-chunk package (any fixed value: the probe must
/// be the same at every start).
const PROBE_SEED: u64 = 0;

/// Why a runner refuses `cuda_graph` for a package or layout that never runs `sample.onnx`.
const CUDA_GRAPH_LAYOUT_MESSAGE: &str = "--cuda-graph needs the unrolled layout (sample.onnx), which this package or layout choice does not run";

/// Why a batch could not be run.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// ONNX Runtime failed.
    #[error("{stage}: {message}")]
    Ort {
        /// `encoder` or `velocity`.
        stage: &'static str,
        /// ONNX Runtime's message.
        message: String,
    },
    /// A graph returned something of the wrong shape.
    #[error("{0}")]
    BadOutput(String),
    /// The batch is empty, larger than the worker's buffers, or mixes step counts.
    #[error("bad batch: {0}")]
    BadBatch(String),
}

/// The time one batch spent in the model, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BatchTimings {
    /// Encoder run.
    pub encode_ms: f64,
    /// All K velocity runs.
    pub denoise_ms: f64,
}

/// Something that turns a batch of requests with the same step count into control points:
/// the ONNX [`PolicyRunner`] in production, fakes in tests of the batcher.
pub trait BatchExecutor: Send + 'static {
    /// Runs `batch` (all with `steps` steps) and writes `batch.len() x N x D` denormalized control
    /// points into `out` (row-major, request by request).
    fn execute(
        &mut self,
        batch: &[ValidRequest],
        steps: u32,
        out: &mut Vec<f32>,
    ) -> Result<BatchTimings, EngineError>;

    /// The fit residual of each request of the last successful batch, in batch order, when the model
    /// fits raw chunks (empty otherwise); a request whose chunk was not finite has a NaN residual.
    fn fit_residuals(&self) -> &[FitResidual] {
        &[]
    }
}

/// Why a runner could not be built.
#[derive(Debug, thiserror::Error)]
pub enum RunnerError {
    /// ONNX Runtime could not create a session.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// The graphs do not match `policy.json`.
    #[error(transparent)]
    Package(#[from] PackageError),
    /// The chosen layout is not in the package.
    #[error("model package {dir}: {message}")]
    Layout {
        /// The package directory.
        dir: std::path::PathBuf,
        /// What is missing.
        message: String,
    },
}

/// What turns the first graph's outputs into control points.
enum Head {
    /// A flow package: the encoder's outputs condition the K Euler steps.
    Flow {
        /// Runs any step count: hoisted or per-step.
        stepper: Box<dyn Denoiser>,
        /// Runs its own step count in one call, when the package has it and it was chosen.
        unrolled: Option<Box<unrolled::Unrolled>>,
    },
    /// A raw-chunk package: the first graph returns the chunk, fitted onto the spline.
    Chunk {
        /// The fit, its buffers sized once.
        fit: Box<ChunkFit>,
        /// Per request of the last batch.
        residuals: Vec<FitResidual>,
        /// Where the chunk lies and the residual of the load-time probe, for the start-up line.
        summary: String,
    },
}

/// One worker's sessions and buffers for batches of up to `max_batch` requests.
pub struct PolicyRunner {
    /// The encoder of a flow package, the chunk graph of a raw-chunk package.
    encoder: Session,
    /// With I/O binding (flow packages): the encoder's binding, its outputs bound to the device.
    encoder_binding: Option<IoBinding>,
    /// Where each encoder output goes, rebound before each run (ONNX Runtime keeps the last
    /// run's output buffer bound, whose batch size may not be this run's).
    encoder_outputs: Vec<(String, MemoryInfo<'static>)>,
    head: Head,
    state_norm: MinMax,
    action_norm: MinMax,
    seeds: std::sync::Arc<SeedSource>,
    max_batch: usize,
    /// Per request: values of the state, images, each extra and one sample (N x D).
    state_len: usize,
    image_len: usize,
    extra_shapes: Vec<(String, Vec<usize>)>,
    state_shape: [usize; 2],
    image_shape: Vec<usize>,
    sample_shape: [usize; 2],
    state: Vec<f32>,
    images: Vec<f32>,
    extras: Vec<Vec<f32>>,
    x: Vec<f32>,
    /// Shape and values of a raw-chunk graph's `noise` input (`None`, empty: it takes none).
    noise_shape: Option<[usize; 2]>,
    noise: Vec<f32>,
    /// Every request's initial noise is multiplied by this (`SessionOptions::noise_scale`).
    noise_scale: f32,
}

impl PolicyRunner {
    /// Builds the sessions of the layout `opts.layout` selects for `pkg`, checks them against
    /// `policy.json` and each other, and allocates buffers for `max_batch` requests.
    pub fn new(
        runtime: &OrtRuntime,
        pkg: &ModelPackage,
        opts: &SessionOptions,
        max_batch: usize,
        seeds: std::sync::Arc<SeedSource>,
    ) -> Result<Self, RunnerError> {
        let spec = &pkg.spec;
        let max_batch = max_batch.max(1);
        let sample_shape = [spec.num_control_points(), spec.action_dim()];
        if opts.cuda_graph && pkg.raw_chunk.is_some() {
            return Err(RunnerError::Layout {
                dir: pkg.dir.clone(),
                message: CUDA_GRAPH_LAYOUT_MESSAGE.into(),
            });
        }
        if let Some(raw) = &pkg.raw_chunk {
            let chunk = runtime.session(&pkg.chunk_path(), opts)?;
            check::check_chunk(pkg, raw, &chunk)?;
            let head = Head::Chunk {
                fit: Box::new(ChunkFit::new(raw, spec.action_dim())),
                residuals: Vec::with_capacity(max_batch),
                summary: String::new(),
            };
            let mut runner = Self::with_head(pkg, chunk, head, sample_shape, max_batch, seeds);
            runner.noise_scale = opts.noise_scale;
            runner.probe(pkg, raw)?;
            return Ok(runner);
        }
        let selected = pkg
            .layouts
            .select(opts.layout)
            .map_err(|message| RunnerError::Layout {
                dir: pkg.dir.clone(),
                message,
            })?;
        // CUDA graphs for sample.onnx alone (`unrolled::Unrolled` keeps its inputs at fixed
        // addresses); the other graphs run on inputs that move.
        let (sample_opts, opts) = (
            opts,
            &SessionOptions {
                cuda_graph: false,
                ..opts.clone()
            },
        );
        if sample_opts.cuda_graph && selected.unrolled_steps.is_none() {
            return Err(RunnerError::Layout {
                dir: pkg.dir.clone(),
                message: CUDA_GRAPH_LAYOUT_MESSAGE.into(),
            });
        }
        let encoder = runtime.session(&pkg.encoder_path(), opts)?;
        let conditions = check::check_encoder(pkg, &encoder)?;
        let Selected {
            hoisted,
            unrolled_steps,
        } = selected;
        let stepper: Box<dyn Denoiser> = if hoisted {
            let schedule = runtime.session(&pkg.schedule_path(), opts)?;
            let step = runtime.session(&pkg.step_path(), opts)?;
            let io = check::check_hoisted(pkg, &schedule, &step, &conditions)?;
            Box::new(
                hoisted::Hoisted::new(schedule, step, io, sample_shape, max_batch, opts.io_binding)
                    .map_err(|e| RunnerError::Runtime(RuntimeError::Ort(e)))?,
            )
        } else {
            let velocity = runtime.session(&pkg.velocity_path(), opts)?;
            check::check_velocity(pkg, &velocity, &conditions)?;
            Box::new(
                per_step::PerStep::new(velocity, sample_shape, max_batch, opts.io_binding)
                    .map_err(|e| RunnerError::Runtime(RuntimeError::Ort(e)))?,
            )
        };
        let unrolled = match unrolled_steps {
            Some(steps) => {
                let sample = runtime.session(&pkg.sample_path(), sample_opts)?;
                let names = check::check_sample(pkg, &sample, &conditions)?;
                let ort_err = |e: ort::Error| RunnerError::Runtime(RuntimeError::Ort(e));
                let mut u =
                    unrolled::Unrolled::new(sample, steps, names, sample_shape, opts.io_binding)
                        .map_err(ort_err)?;
                if sample_opts.cuda_graph {
                    u.use_fixed_buffers(device_memory(sample_opts).map_err(ort_err)?)
                        .map_err(ort_err)?;
                }
                Some(Box::new(u))
            }
            None => None,
        };
        let encoder_binding = if opts.io_binding {
            let ort_err = |e: ort::Error| RunnerError::Runtime(RuntimeError::Ort(e));
            let binding = encoder.create_binding().map_err(ort_err)?;
            let (host, device) = (
                host_memory().map_err(ort_err)?,
                device_memory(opts).map_err(ort_err)?,
            );
            let outputs = conditions
                .iter()
                .map(|c| {
                    let on_host = stepper.host_conditions().contains(&c.name);
                    (
                        c.name.clone(),
                        if on_host { &host } else { &device }.clone(),
                    )
                })
                .collect();
            Some((binding, outputs))
        } else {
            None
        };
        let head = Head::Flow { stepper, unrolled };
        let mut runner = Self::with_head(pkg, encoder, head, sample_shape, max_batch, seeds);
        runner.noise_scale = opts.noise_scale;
        if let Some((binding, outputs)) = encoder_binding {
            runner.encoder_binding = Some(binding);
            runner.encoder_outputs = outputs;
        }
        Ok(runner)
    }

    /// The runner around its first graph and head, buffers allocated for `max_batch` requests.
    fn with_head(
        pkg: &ModelPackage,
        encoder: Session,
        head: Head,
        sample_shape: [usize; 2],
        max_batch: usize,
        seeds: std::sync::Arc<SeedSource>,
    ) -> Self {
        let o = &pkg.spec.observation;
        let noise_shape = pkg.raw_chunk.as_ref().and_then(|r| r.noise);
        let noise_len = noise_shape.map_or(0, |[rows, cols]| rows * cols);
        let state_len = o.state_history * o.state_dim;
        let image_shape: Vec<usize> = o
            .cameras
            .first()
            .map(|c| vec![o.cameras.len(), 3, c.height as usize, c.width as usize])
            .unwrap_or_default();
        let image_len = if image_shape.is_empty() {
            0
        } else {
            image_shape.iter().product()
        };
        let sample_len = sample_shape[0] * sample_shape[1];
        PolicyRunner {
            encoder,
            encoder_binding: None,
            encoder_outputs: Vec::new(),
            head,
            state_norm: pkg.state_norm.clone(),
            action_norm: pkg.action_norm.clone(),
            seeds,
            max_batch,
            state_len,
            image_len,
            extra_shapes: o
                .extras
                .iter()
                .map(|e| (e.name.clone(), e.shape.clone()))
                .collect(),
            state_shape: [o.state_history, o.state_dim],
            image_shape,
            sample_shape,
            state: vec![0.0; max_batch * state_len],
            images: vec![0.0; max_batch * image_len],
            extras: o
                .extras
                .iter()
                .map(|e| vec![0.0; max_batch * e.num_values()])
                .collect(),
            x: vec![0.0; max_batch * sample_len],
            noise_shape,
            noise: vec![0.0; max_batch * noise_len],
            noise_scale: 1.0,
        }
    }

    /// The package check of a raw-chunk package: runs the chunk graph once on a probe observation
    /// (every state at the middle of its range, images mid-grey, every extra at the middle of its
    /// range or 0, seeded noise) and refuses a chunk of the wrong shape, one that is not finite, or
    /// one whose fit residual exceeds `raw_chunk.fit`.
    fn probe(&mut self, pkg: &ModelPackage, raw: &RawChunk) -> Result<(), RunnerError> {
        let fail = |message: String| {
            RunnerError::Package(PackageError::FitCheck {
                dir: pkg.dir.clone(),
                message,
            })
        };
        self.state[..self.state_len].fill(0.0);
        self.images[..self.image_len].fill(0.5);
        for ((buf, (_, shape)), (_, range)) in self
            .extras
            .iter_mut()
            .zip(&self.extra_shapes)
            .zip(&pkg.extra_ranges)
        {
            let per: usize = shape.iter().product();
            match range {
                Some((lo, hi)) => {
                    for ((v, lo), hi) in buf[..per].iter_mut().zip(lo).zip(hi) {
                        *v = 0.5 * (lo + hi);
                    }
                }
                None => buf[..per].fill(0.0),
            }
        }
        let noise_len = self.noise_len();
        fill_noise(PROBE_SEED, &mut self.noise[..noise_len]);
        let mut out = vec![0.0; self.sample_len()];
        self.run_chunk(1, &mut out)
            .map_err(|e| fail(format!("on the probe observation: {e}")))?;
        let Head::Chunk {
            residuals, summary, ..
        } = &mut self.head
        else {
            return Ok(());
        };
        let r = residuals.first().copied().unwrap_or(FitResidual {
            rms: f64::NAN,
            max_abs: f64::NAN,
        });
        if !r.is_finite() {
            return Err(fail(
                "the chunk graph returned a non-finite action on the probe observation (every input at the middle of its range)".into(),
            ));
        }
        if r.rms > raw.max_rms || r.max_abs > raw.max_abs {
            return Err(fail(format!(
                "the fit residual on the probe observation, RMS {:.3e} and largest {:.3e} (action units), exceeds raw_chunk.fit max_rms {:.3e} / max_abs {:.3e}",
                r.rms, r.max_abs, raw.max_rms, raw.max_abs
            )));
        }
        *summary = format!(
            "raw chunk ({} steps from u = {}, fitted; probe fit residual RMS {:.2e}, largest {:.2e})",
            raw.chunk_steps, raw.first_step, r.rms, r.max_abs
        );
        Ok(())
    }

    /// Values of one request's noise input (0 without one).
    fn noise_len(&self) -> usize {
        self.noise_shape.map_or(0, |[rows, cols]| rows * cols)
    }

    /// Runs the chunk graph on the first `b` requests' buffers and fits each chunk into `out`
    /// (`b x N x D`), recording the residuals; returns when the graph had returned.
    fn run_chunk(&mut self, b: usize, out: &mut [f32]) -> Result<Instant, EngineError> {
        let outputs = self.encode(b)?;
        let encoded = Instant::now();
        let Head::Chunk { fit, residuals, .. } = &mut self.head else {
            return Err(EngineError::BadBatch("not a raw-chunk model".into()));
        };
        let (_, value) = outputs
            .iter()
            .find(|(name, _)| name == ACTIONS_OUTPUT)
            .ok_or_else(|| {
                EngineError::BadOutput(format!("{CHUNK_FILE} did not return `{ACTIONS_OUTPUT}`"))
            })?;
        let (shape, data) = value
            .try_extract_tensor::<f32>()
            .map_err(ort_error("chunk"))?;
        let (len, per) = (fit.chunk_len(), fit.points_len());
        let want = [b, len / self.sample_shape[1].max(1), self.sample_shape[1]];
        let got: &[i64] = shape;
        let fits = got.len() == 3
            && got
                .iter()
                .zip(want)
                .all(|(&g, w)| usize::try_from(g).ok() == Some(w));
        if !fits || data.len() != b * len || out.len() != b * per {
            return Err(EngineError::BadOutput(format!(
                "{CHUNK_FILE} `{ACTIONS_OUTPUT}` has shape {got:?}, expected {want:?} (batch, raw_chunk.chunk_steps, action_dim)"
            )));
        }
        residuals.clear();
        for (chunk, points) in data.chunks_exact(len).zip(out.chunks_exact_mut(per)) {
            residuals.push(fit.fit(chunk, &self.action_norm, points));
        }
        Ok(encoded)
    }

    /// What went into the denoising graphs since the runner was built, summed over its layouts: the
    /// seam of the tests that I/O binding hands the conditions over once per chunk.
    pub fn bind_counts(&self) -> BindCounts {
        match &self.head {
            Head::Flow { stepper, unrolled } => unrolled
                .as_ref()
                .map_or(stepper.counts(), |u| stepper.counts().plus(u.counts())),
            Head::Chunk { .. } => BindCounts::default(),
        }
    }

    /// Switches the unrolled layout to the fixed per-batch-size buffers of `--cuda-graph`, here on
    /// host memory: the CPU test of that path.
    #[cfg(test)]
    pub(crate) fn use_fixed_buffers(&mut self) {
        if let Head::Flow {
            unrolled: Some(u), ..
        } = &mut self.head
        {
            u.use_fixed_buffers(host_memory().expect("host memory info"))
                .expect("fixed buffers");
        }
    }

    /// Whether the runner binds its graphs' inputs and outputs (`SessionOptions::io_binding`).
    pub fn io_binding(&self) -> bool {
        self.encoder_binding.is_some()
    }

    /// The largest batch the buffers hold.
    pub fn max_batch(&self) -> usize {
        self.max_batch
    }

    /// The layouts this runner uses: the stepping one, and the unrolled one with its step count.
    pub fn layout(&self) -> String {
        match &self.head {
            Head::Flow {
                stepper,
                unrolled: Some(u),
            } => format!("{} (unrolled for {} steps)", stepper.name(), u.steps()),
            Head::Flow { stepper, .. } => stepper.name().to_owned(),
            Head::Chunk { summary, .. } => summary.clone(),
        }
    }

    /// Whether a request's values have the sizes the buffers expect (`validate` ensures it; this
    /// keeps a wrong caller from panicking a worker).
    fn fits(&self, r: &ValidRequest) -> bool {
        r.state.len() == self.state_len
            && r.images.len() == self.image_len
            && r.extras.len() == self.extra_shapes.len()
            && r.extras
                .iter()
                .zip(&self.extra_shapes)
                .all(|(data, (_, shape))| data.len() == shape.iter().product::<usize>())
    }

    fn sample_len(&self) -> usize {
        self.sample_shape[0] * self.sample_shape[1]
    }

    /// Runs the encoder on the first `b` requests' buffers; returns the condition tensors.
    fn encode(&mut self, b: usize) -> Result<Vec<(String, DynValue)>, EngineError> {
        if self.encoder_binding.is_some() {
            return self.encode_bound(b);
        }
        let ort_err = ort_error("encoder");
        let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
            Vec::with_capacity(2 + self.extras.len());
        let state_shape = [b, self.state_shape[0], self.state_shape[1]];
        inputs.push((
            Cow::Borrowed(STATE_INPUT),
            TensorRef::from_array_view((state_shape, &self.state[..b * self.state_len]))
                .map_err(&ort_err)?
                .into(),
        ));
        if self.image_len > 0 {
            let mut shape = Vec::with_capacity(1 + self.image_shape.len());
            shape.push(b);
            shape.extend_from_slice(&self.image_shape);
            inputs.push((
                Cow::Borrowed(IMAGES_INPUT),
                TensorRef::from_array_view((shape, &self.images[..b * self.image_len]))
                    .map_err(&ort_err)?
                    .into(),
            ));
        }
        for ((name, shape), data) in self.extra_shapes.iter().zip(&self.extras) {
            let per: usize = shape.iter().product();
            let mut full = Vec::with_capacity(1 + shape.len());
            full.push(b);
            full.extend_from_slice(shape);
            inputs.push((
                Cow::Borrowed(name.as_str()),
                TensorRef::from_array_view((full, &data[..b * per]))
                    .map_err(&ort_err)?
                    .into(),
            ));
        }
        if let Some([rows, cols]) = self.noise_shape {
            inputs.push((
                Cow::Borrowed(NOISE_INPUT),
                TensorRef::from_array_view(([b, rows, cols], &self.noise[..b * rows * cols]))
                    .map_err(&ort_err)?
                    .into(),
            ));
        }
        let outputs = self.encoder.run(inputs).map_err(&ort_err)?;
        Ok(outputs
            .into_iter()
            .map(|(name, value)| (name.to_owned(), value))
            .collect())
    }
}

impl PolicyRunner {
    /// [`Self::encode`] through the encoder's binding: inputs copied in once, outputs left where
    /// [`PolicyRunner::new`] bound them (the device, or host memory for what a layout reads there).
    fn encode_bound(&mut self, b: usize) -> Result<Vec<(String, DynValue)>, EngineError> {
        let ort_err = ort_error("encoder");
        let Some(binding) = self.encoder_binding.as_mut() else {
            return Err(EngineError::BadBatch("the encoder is not bound".into()));
        };
        for (name, memory) in &self.encoder_outputs {
            binding
                .bind_output_to_device(name.as_str(), memory)
                .map_err(&ort_err)?;
        }
        let state_shape = [b, self.state_shape[0], self.state_shape[1]];
        bind_host(
            binding,
            STATE_INPUT,
            &state_shape,
            &self.state[..b * self.state_len],
        )
        .map_err(&ort_err)?;
        if self.image_len > 0 {
            let mut shape = Vec::with_capacity(1 + self.image_shape.len());
            shape.push(b);
            shape.extend_from_slice(&self.image_shape);
            bind_host(
                binding,
                IMAGES_INPUT,
                &shape,
                &self.images[..b * self.image_len],
            )
            .map_err(&ort_err)?;
        }
        for ((name, shape), data) in self.extra_shapes.iter().zip(&self.extras) {
            let per: usize = shape.iter().product();
            let mut full = Vec::with_capacity(1 + shape.len());
            full.push(b);
            full.extend_from_slice(shape);
            bind_host(binding, name, &full, &data[..b * per]).map_err(&ort_err)?;
        }
        let outputs = self.encoder.run_binding(binding).map_err(&ort_err)?;
        Ok(outputs
            .into_iter()
            .map(|(name, value)| (name.to_owned(), value))
            .collect())
    }
}

impl BatchExecutor for PolicyRunner {
    fn fit_residuals(&self) -> &[FitResidual] {
        match &self.head {
            Head::Chunk { residuals, .. } => residuals,
            Head::Flow { .. } => &[],
        }
    }

    fn execute(
        &mut self,
        batch: &[ValidRequest],
        steps: u32,
        out: &mut Vec<f32>,
    ) -> Result<BatchTimings, EngineError> {
        let b = batch.len();
        if b == 0 || b > self.max_batch {
            return Err(EngineError::BadBatch(format!(
                "{b} requests for buffers of {}",
                self.max_batch
            )));
        }
        if let Some(r) = batch.iter().find(|r| r.steps != steps) {
            return Err(EngineError::BadBatch(format!(
                "request {} has {} steps, batch {steps}",
                r.request_id, r.steps
            )));
        }
        if let Some(r) = batch.iter().find(|r| !self.fits(r)) {
            return Err(EngineError::BadBatch(format!(
                "request {} does not match the model's input sizes",
                r.request_id
            )));
        }
        let sample_len = self.sample_len();
        for (i, r) in batch.iter().enumerate() {
            let (s0, s1) = (i * self.state_len, (i + 1) * self.state_len);
            self.state_norm
                .normalize_into(&r.state, &mut self.state[s0..s1]);
            if self.image_len > 0 {
                self.images[i * self.image_len..(i + 1) * self.image_len]
                    .copy_from_slice(&r.images);
            }
            for ((buf, data), (_, shape)) in self
                .extras
                .iter_mut()
                .zip(&r.extras)
                .zip(&self.extra_shapes)
            {
                let per: usize = shape.iter().product();
                buf[i * per..(i + 1) * per].copy_from_slice(data);
            }
            let seed = r.seed.unwrap_or_else(|| self.seeds.next_seed());
            let z = if matches!(self.head, Head::Chunk { .. }) {
                let per = self.noise_len();
                &mut self.noise[i * per..(i + 1) * per]
            } else {
                &mut self.x[i * sample_len..(i + 1) * sample_len]
            };
            fill_noise(seed, z);
            if self.noise_scale != 1.0 {
                z.iter_mut().for_each(|v| *v *= self.noise_scale);
            }
        }

        let started = Instant::now();
        if matches!(self.head, Head::Chunk { .. }) {
            // The chunk graph is the encoder's stage; the fit is the denoising stage's. The fit
            // writes action units: nothing to denormalize.
            out.clear();
            out.resize(b * sample_len, 0.0);
            let encoded = self.run_chunk(b, out)?;
            let fitted = Instant::now();
            return Ok(BatchTimings {
                encode_ms: (encoded - started).as_secs_f64() * 1e3,
                denoise_ms: (fitted - encoded).as_secs_f64() * 1e3,
            });
        }
        let conditions = self.encode(b)?;
        let encoded = Instant::now();
        let x = &mut self.x[..b * sample_len];
        match &mut self.head {
            Head::Flow {
                unrolled: Some(u), ..
            } if u.supports(steps) => u.denoise(x, b, steps, &conditions)?,
            Head::Flow { stepper, .. } => stepper.denoise(x, b, steps, &conditions)?,
            Head::Chunk { .. } => {}
        }
        let denoised = Instant::now();

        out.clear();
        out.extend_from_slice(&self.x[..b * sample_len]);
        // Non-finite or wild values are the batcher's per-request check: one robot's rows must not
        // fail the others'.
        self.action_norm.denormalize_in_place(out);
        Ok(BatchTimings {
            encode_ms: (encoded - started).as_secs_f64() * 1e3,
            denoise_ms: (denoised - encoded).as_secs_f64() * 1e3,
        })
    }
}

#[cfg(test)]
mod tests {

    use super::*;
    use crate::package::layouts::LayoutChoice;
    use crate::package::tests::oracle_dir;
    use crate::runtime::tests::{cpu_options, runtime};
    use rand::{Rng, SeedableRng};

    fn oracle_request(rng: &mut impl Rng, id: u64, steps: u32) -> (ValidRequest, Vec<f32>) {
        let state: Vec<f32> = (0..56).map(|_| rng.random_range(-2.0..2.0)).collect();
        let goal: Vec<f32> = (0..7).map(|_| rng.random_range(-2.0..2.0)).collect();
        let s = &state[49..56];
        let want: Vec<f32> = (0..8)
            .flat_map(|i| {
                s.iter()
                    .zip(&goal)
                    .map(move |(s, g)| s + (g - s) * i as f32 / 7.0)
            })
            .collect();
        let req = ValidRequest {
            request_id: id,
            state,
            images: vec![],
            extras: vec![goal],
            seed: Some(id),
            steps,
        };
        (req, want)
    }

    #[test]
    fn oracle_batches_match_the_closed_form() {
        let pkg = ModelPackage::load(&oracle_dir(), None).unwrap();
        let mut runner =
            PolicyRunner::new(&runtime(), &pkg, &cpu_options(), 8, Default::default()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut out = Vec::new();
        for (b, steps) in [(1, 10), (3, 1), (8, 25)] {
            let (batch, wants): (Vec<_>, Vec<_>) =
                (0..b).map(|i| oracle_request(&mut rng, i, steps)).unzip();
            runner.execute(&batch, steps, &mut out).unwrap();
            assert_eq!(out.len(), b as usize * 56);
            for (got, want) in out.iter().zip(wants.iter().flatten()) {
                assert!((got - want).abs() <= 1e-5, "{got} vs {want}");
            }
        }
    }

    fn oracle_fast_dir() -> std::path::PathBuf {
        oracle_dir().join("../oracle-fast")
    }

    fn opts_with(layout: LayoutChoice) -> SessionOptions {
        SessionOptions {
            layout,
            ..cpu_options()
        }
    }

    #[test]
    fn every_layout_of_the_oracle_matches_the_closed_form() {
        // models/oracle-fast: hoisted + unrolled for 10 steps. Other step counts run hoisted.
        let pkg = ModelPackage::load(&oracle_fast_dir(), None).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut out = Vec::new();
        for (choice, name) in [
            (LayoutChoice::Auto, "hoisted (unrolled for 10 steps)"),
            (LayoutChoice::Unrolled, "hoisted (unrolled for 10 steps)"),
            (LayoutChoice::Hoisted, "hoisted"),
            (LayoutChoice::PerStep, "per-step"),
        ] {
            let mut runner =
                PolicyRunner::new(&runtime(), &pkg, &opts_with(choice), 8, Default::default())
                    .unwrap();
            assert_eq!(runner.layout(), name);
            for (b, steps) in [(1, 10), (8, 10), (3, 1), (5, 25)] {
                let (batch, wants): (Vec<_>, Vec<_>) =
                    (0..b).map(|i| oracle_request(&mut rng, i, steps)).unzip();
                runner.execute(&batch, steps, &mut out).unwrap();
                assert_eq!(out.len(), b as usize * 56);
                for (got, want) in out.iter().zip(wants.iter().flatten()) {
                    assert!(
                        (got - want).abs() <= 1e-5,
                        "{name} b={b} K={steps}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn at_noise_scale_0_a_flow_policy_answers_one_chunk_per_observation() {
        // models/turntable: a trained flow policy, whose chunk depends on the noise at scale 1.
        let pkg = ModelPackage::load(&oracle_dir().join("../turntable"), None).unwrap();
        let request = |seed: u64| ValidRequest {
            request_id: seed,
            state: (0..28).map(|i| 0.1 * (i % 7) as f32).collect(),
            images: vec![],
            extras: vec![vec![0.25, 0.0, 0.02, 0.0, 0.0, 0.05]],
            seed: Some(seed),
            steps: 10,
        };
        let batch = [request(1), request(2)];
        let half = pkg.spec.num_control_points() * pkg.spec.action_dim();
        let mut out = Vec::new();
        for (scale, same) in [(1.0f32, false), (0.0, true)] {
            let opts = SessionOptions {
                noise_scale: scale,
                ..cpu_options()
            };
            let mut runner =
                PolicyRunner::new(&runtime(), &pkg, &opts, 2, Default::default()).unwrap();
            runner.execute(&batch, 10, &mut out).unwrap();
            assert_eq!(out[..half] == out[half..], same, "scale {scale}");
        }
    }

    #[test]
    fn a_layout_the_package_lacks_is_refused_by_name() {
        let pkg = ModelPackage::load(&oracle_dir(), None).unwrap();
        for choice in [LayoutChoice::Hoisted, LayoutChoice::Unrolled] {
            let err =
                PolicyRunner::new(&runtime(), &pkg, &opts_with(choice), 1, Default::default())
                    .err()
                    .unwrap();
            assert!(
                err.to_string().contains(&format!(
                    "--layout {choice}: the package has no {choice} layout"
                )),
                "{err}"
            );
        }
    }

    /// Copies every file of the package `src` into a temp dir, with `file` replaced by `bytes`.
    fn broken_copy(src: &std::path::Path, file: &str, bytes: &[u8]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for entry in std::fs::read_dir(src).unwrap() {
            let path = entry.unwrap().path();
            std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
        }
        std::fs::write(dir.path().join(file), bytes).unwrap();
        dir
    }

    /// The oracle package with one file replaced.
    fn broken_package(file: &str, bytes: &[u8]) -> tempfile::TempDir {
        broken_copy(&oracle_dir(), file, bytes)
    }

    #[test]
    fn swapped_or_foreign_layout_graphs_are_refused_with_the_file() {
        let read = |f: &str| std::fs::read(oracle_fast_dir().join(f)).unwrap();
        let cases = [
            // The step graph where the schedule belongs: it takes `x`, which no schedule may.
            (
                "schedule.onnx",
                read("step.onnx"),
                LayoutChoice::Hoisted,
                "schedule.onnx does not match policy.json: input `x` is neither `t` nor an encoder output",
            ),
            // The per-step velocity as the step: it takes `t` and `target` but not the handed tensor.
            (
                "step.onnx",
                read("velocity.onnx"),
                LayoutChoice::Hoisted,
                "step.onnx does not match policy.json: missing input",
            ),
            // The velocity graph as the sampler: no `z`, no `sample`.
            (
                "sample.onnx",
                read("velocity.onnx"),
                LayoutChoice::Auto,
                "sample.onnx does not match policy.json:",
            ),
        ];
        for (file, bytes, choice, want) in cases {
            let dir = broken_copy(&oracle_fast_dir(), file, &bytes);
            let pkg = ModelPackage::load(dir.path(), None).unwrap();
            let err =
                PolicyRunner::new(&runtime(), &pkg, &opts_with(choice), 1, Default::default())
                    .err()
                    .unwrap();
            let msg = err.to_string();
            assert!(msg.contains(want), "{file}: {msg}");
            assert!(!msg.contains('\n'));
        }
    }

    #[test]
    fn oversized_or_mixed_batches_are_refused() {
        let pkg = ModelPackage::load(&oracle_dir(), None).unwrap();
        let mut runner =
            PolicyRunner::new(&runtime(), &pkg, &cpu_options(), 2, Default::default()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let batch: Vec<_> = (0..3).map(|i| oracle_request(&mut rng, i, 10).0).collect();
        assert!(matches!(
            runner.execute(&batch, 10, &mut Vec::new()),
            Err(EngineError::BadBatch(_))
        ));
        assert!(matches!(
            runner.execute(&batch[..2], 5, &mut Vec::new()),
            Err(EngineError::BadBatch(_))
        ));
        let mut short = batch[0].clone();
        short.extras[0].pop();
        assert!(matches!(
            runner.execute(&[short], 10, &mut Vec::new()),
            Err(EngineError::BadBatch(_))
        ));
    }

    #[test]
    fn swapped_graphs_are_refused_with_one_message() {
        // encoder.onnx replaced by the velocity graph: wrong inputs and an extra input.
        let vel = std::fs::read(oracle_dir().join("velocity.onnx")).unwrap();
        let dir = broken_package("encoder.onnx", &vel);
        let pkg = ModelPackage::load(dir.path(), None).unwrap();
        let err = PolicyRunner::new(&runtime(), &pkg, &cpu_options(), 1, Default::default())
            .err()
            .unwrap();
        let msg = err.to_string();
        assert!(
            msg.contains("encoder.onnx does not match policy.json"),
            "{msg}"
        );
        assert!(msg.contains("missing input `state` [batch, 8, 7]"), "{msg}");
        assert!(msg.contains("missing input `goal` [batch, 7]"), "{msg}");
        assert!(msg.contains("unexpected input `x`"), "{msg}");
        assert!(!msg.contains('\n'));
    }

    #[test]
    fn policy_json_disagreeing_with_the_graphs_is_refused() {
        // policy.json says the goal has 6 values; the graph takes 7.
        let mut v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(oracle_dir().join("policy.json")).unwrap(),
        )
        .unwrap();
        v["observation"]["extras"][0] = serde_json::json!({"name": "goal", "shape": [6]});
        let dir = broken_package("policy.json", v.to_string().as_bytes());
        let pkg = ModelPackage::load(dir.path(), None).unwrap();
        let err = PolicyRunner::new(&runtime(), &pkg, &cpu_options(), 1, Default::default())
            .err()
            .unwrap();
        assert!(
            err.to_string().ends_with("encoder.onnx does not match policy.json: input `goal` has shape [-1, 7], expected [batch, 6]"),
            "{err}"
        );
    }

    #[test]
    fn garbage_graphs_are_session_errors() {
        let fast = oracle_fast_dir();
        for (src, file, bytes) in [
            (oracle_dir(), "velocity.onnx", &b"not an onnx file"[..]),
            (fast.clone(), "schedule.onnx", &b"\x08\x07garbage"[..]),
            (fast.clone(), "step.onnx", &b"\x08\x07garbage"[..]),
            (fast, "sample.onnx", &b"\x08\x07garbage"[..]),
        ] {
            let dir = broken_copy(&src, file, bytes);
            let pkg = ModelPackage::load(dir.path(), None).unwrap();
            let err = PolicyRunner::new(&runtime(), &pkg, &cpu_options(), 1, Default::default())
                .err()
                .unwrap();
            assert!(
                matches!(err, RunnerError::Runtime(RuntimeError::Session { .. })),
                "{file}: {err}"
            );
        }
    }
}
