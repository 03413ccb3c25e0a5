//! One worker's model: the encoder and velocity sessions of a package, checked against its
//! `policy.json`, and the batch run (normalize, encoder once, K velocity steps, denormalize) on
//! buffers allocated once for the largest batch.

use std::borrow::Cow;
use std::time::Instant;

use ort::session::{Session, SessionInputValue};
use ort::value::{DynValue, Outlet, TensorElementType, TensorRef, ValueType};

use crate::package::{
    IMAGES_INPUT, ModelPackage, PackageError, STATE_INPUT, T_INPUT, V_OUTPUT, X_INPUT,
};
use crate::runtime::{OrtRuntime, RuntimeError, SessionOptions};
use crate::sampler::{MinMax, SeedSource, euler_integrate, fill_noise};
use crate::validate::ValidRequest;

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
}

/// Names and shapes the sessions were checked to have.
#[derive(Debug, Clone)]
pub struct GraphLayout {
    /// Encoder outputs, passed to the velocity model by name.
    pub conditions: Vec<String>,
}

/// Expected (name, shape) of a graph input or output; `None` dims are the batch axis.
type Expected = (String, Vec<Option<i64>>);

fn dims(shape: &[usize]) -> Vec<Option<i64>> {
    std::iter::once(None)
        .chain(shape.iter().map(|&d| i64::try_from(d).ok()))
        .collect()
}

/// Compares one graph's outlets with the expected ones; appends every mismatch to `problems`.
fn compare(
    kind: &str,
    outlets: &[Outlet],
    expected: &[Expected],
    exact: bool,
    problems: &mut Vec<String>,
) {
    for (name, want) in expected {
        let Some(outlet) = outlets.iter().find(|o| o.name() == name) else {
            problems.push(format!("missing {kind} `{name}` {}", show(want)));
            continue;
        };
        match outlet.dtype() {
            ValueType::Tensor { ty, shape, .. } => {
                if *ty != TensorElementType::Float32 {
                    problems.push(format!("{kind} `{name}` is {ty:?}, expected float32"));
                }
                let fits = shape.len() == want.len()
                    && shape
                        .iter()
                        .zip(want)
                        .all(|(&got, w)| got < 0 || w.is_none_or(|w| w == got));
                if !fits {
                    problems.push(format!(
                        "{kind} `{name}` has shape {shape:?}, expected {}",
                        show(want)
                    ));
                }
            }
            other => problems.push(format!(
                "{kind} `{name}` is {other:?}, expected a float32 tensor"
            )),
        }
    }
    if exact {
        for o in outlets {
            if !expected.iter().any(|(n, _)| n == o.name()) {
                problems.push(format!(
                    "unexpected {kind} `{}` that policy.json does not declare",
                    o.name()
                ));
            }
        }
    }
}

fn show(dims: &[Option<i64>]) -> String {
    let parts: Vec<String> = dims
        .iter()
        .map(|d| d.map_or("batch".to_owned(), |v| v.to_string()))
        .collect();
    format!("[{}]", parts.join(", "))
}

/// Checks the graphs' inputs and outputs against the package's `policy.json` (DESIGN.md, "Model
/// package") and returns the encoder outputs the velocity model takes. Every mismatch of a graph
/// is listed in one message.
pub fn check_io(
    pkg: &ModelPackage,
    encoder: &Session,
    velocity: &Session,
) -> Result<GraphLayout, PackageError> {
    let spec = &pkg.spec;
    let o = &spec.observation;
    let mismatch = |file: &'static str, problems: Vec<String>| PackageError::GraphMismatch {
        dir: pkg.dir.clone(),
        file,
        message: problems.join("; "),
    };

    let mut enc_inputs: Vec<Expected> =
        vec![(STATE_INPUT.into(), dims(&[o.state_history, o.state_dim]))];
    if let Some(cam) = o.cameras.first() {
        enc_inputs.push((
            IMAGES_INPUT.into(),
            dims(&[o.cameras.len(), 3, cam.height as usize, cam.width as usize]),
        ));
    }
    enc_inputs.extend(o.extras.iter().map(|e| (e.name.clone(), dims(&e.shape))));
    let mut problems = Vec::new();
    compare("input", encoder.inputs(), &enc_inputs, true, &mut problems);
    let conditions: Vec<String> = encoder
        .outputs()
        .iter()
        .map(|o| o.name().to_owned())
        .collect();
    for c in &conditions {
        if c == X_INPUT || c == T_INPUT {
            problems.push(format!(
                "output `{c}` collides with the velocity model's own input `{c}`"
            ));
        }
    }
    if !problems.is_empty() {
        return Err(mismatch(crate::package::ENCODER_FILE, problems));
    }

    let (n, d) = (spec.num_control_points(), spec.action_dim());
    let mut vel_inputs: Vec<Expected> =
        vec![(X_INPUT.into(), dims(&[n, d])), (T_INPUT.into(), dims(&[]))];
    for c in &conditions {
        let shape = encoder
            .outputs()
            .iter()
            .find(|o| o.name() == c)
            .and_then(|o| o.dtype().tensor_shape())
            .map(|s| s.iter().map(|&v| (v >= 0).then_some(v)).collect::<Vec<_>>())
            .unwrap_or_default();
        // The batch axis stays free; the rest must agree with what the encoder produces.
        let shape = shape
            .into_iter()
            .enumerate()
            .map(|(i, v)| if i == 0 { None } else { v })
            .collect();
        vel_inputs.push((c.clone(), shape));
    }
    compare("input", velocity.inputs(), &vel_inputs, true, &mut problems);
    compare(
        "output",
        velocity.outputs(),
        &[(V_OUTPUT.into(), dims(&[n, d]))],
        false,
        &mut problems,
    );
    if !problems.is_empty() {
        return Err(mismatch(crate::package::VELOCITY_FILE, problems));
    }
    Ok(GraphLayout { conditions })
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
}

/// One worker's sessions and buffers for batches of up to `max_batch` requests.
pub struct PolicyRunner {
    encoder: Session,
    velocity: Session,
    layout: GraphLayout,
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
    v: Vec<f32>,
    t: Vec<f32>,
}

impl PolicyRunner {
    /// Builds both sessions for `pkg`, checks them against `policy.json`, and allocates buffers
    /// for `max_batch` requests.
    pub fn new(
        runtime: &OrtRuntime,
        pkg: &ModelPackage,
        opts: &SessionOptions,
        max_batch: usize,
        seeds: std::sync::Arc<SeedSource>,
    ) -> Result<Self, RunnerError> {
        let encoder = runtime.session(&pkg.encoder_path(), opts)?;
        let velocity = runtime.session(&pkg.velocity_path(), opts)?;
        let layout = check_io(pkg, &encoder, &velocity)?;
        let spec = &pkg.spec;
        let o = &spec.observation;
        let max_batch = max_batch.max(1);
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
        let sample_len = spec.num_control_points() * spec.action_dim();
        Ok(PolicyRunner {
            encoder,
            velocity,
            layout,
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
            sample_shape: [spec.num_control_points(), spec.action_dim()],
            state: vec![0.0; max_batch * state_len],
            images: vec![0.0; max_batch * image_len],
            extras: o
                .extras
                .iter()
                .map(|e| vec![0.0; max_batch * e.num_values()])
                .collect(),
            x: vec![0.0; max_batch * sample_len],
            v: vec![0.0; max_batch * sample_len],
            t: vec![0.0; max_batch],
        })
    }

    /// The largest batch the buffers hold.
    pub fn max_batch(&self) -> usize {
        self.max_batch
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
        let ort_err = |e: ort::Error| EngineError::Ort {
            stage: "encoder",
            message: e.to_string(),
        };
        let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
            Vec::with_capacity(2 + self.extras.len());
        let state_shape = [b, self.state_shape[0], self.state_shape[1]];
        inputs.push((
            Cow::Borrowed(STATE_INPUT),
            TensorRef::from_array_view((state_shape, &self.state[..b * self.state_len]))
                .map_err(ort_err)?
                .into(),
        ));
        if self.image_len > 0 {
            let mut shape = Vec::with_capacity(1 + self.image_shape.len());
            shape.push(b);
            shape.extend_from_slice(&self.image_shape);
            inputs.push((
                Cow::Borrowed(IMAGES_INPUT),
                TensorRef::from_array_view((shape, &self.images[..b * self.image_len]))
                    .map_err(ort_err)?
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
                    .map_err(ort_err)?
                    .into(),
            ));
        }
        let mut outputs = self.encoder.run(inputs).map_err(ort_err)?;
        self.layout
            .conditions
            .iter()
            .map(|name| {
                outputs
                    .remove(name.as_str())
                    .map(|v| (name.clone(), v))
                    .ok_or_else(|| {
                        EngineError::BadOutput(format!("encoder did not return `{name}`"))
                    })
            })
            .collect()
    }
}

impl BatchExecutor for PolicyRunner {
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
            fill_noise(seed, &mut self.x[i * sample_len..(i + 1) * sample_len]);
        }

        let started = Instant::now();
        let conditions = self.encode(b)?;
        let encoded = Instant::now();

        let sample_shape = [b, self.sample_shape[0], self.sample_shape[1]];
        let (velocity, t_buf) = (&mut self.velocity, &mut self.t);
        let (x, v) = (&mut self.x[..b * sample_len], &mut self.v[..b * sample_len]);
        euler_integrate(x, v, steps, |x, t, v| {
            let ort_err = |e: ort::Error| EngineError::Ort {
                stage: "velocity",
                message: e.to_string(),
            };
            t_buf[..b].fill(t);
            let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
                Vec::with_capacity(2 + conditions.len());
            inputs.push((
                Cow::Borrowed(X_INPUT),
                TensorRef::from_array_view((sample_shape, x))
                    .map_err(ort_err)?
                    .into(),
            ));
            inputs.push((
                Cow::Borrowed(T_INPUT),
                TensorRef::from_array_view(([b], &t_buf[..b]))
                    .map_err(ort_err)?
                    .into(),
            ));
            for (name, value) in &conditions {
                inputs.push((Cow::Borrowed(name.as_str()), SessionInputValue::from(value)));
            }
            let outputs = velocity.run(inputs).map_err(ort_err)?;
            let value = outputs.get(V_OUTPUT).ok_or_else(|| {
                EngineError::BadOutput(format!("velocity did not return `{V_OUTPUT}`"))
            })?;
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(ort_err)?;
            if data.len() != v.len() {
                return Err(EngineError::BadOutput(format!(
                    "velocity `{V_OUTPUT}` has shape {shape:?}, expected {sample_shape:?}"
                )));
            }
            v.copy_from_slice(data);
            Ok(())
        })?;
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
    use crate::package::tests::oracle_dir;
    use crate::runtime::{Device, tests::runtime};
    use rand::{Rng, SeedableRng};

    fn opts() -> SessionOptions {
        SessionOptions {
            device: Device::Cpu,
            tensorrt: false,
            device_id: 0,
            intra_threads: 1,
        }
    }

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
            PolicyRunner::new(&runtime(), &pkg, &opts(), 8, Default::default()).unwrap();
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

    #[test]
    fn oversized_or_mixed_batches_are_refused() {
        let pkg = ModelPackage::load(&oracle_dir(), None).unwrap();
        let mut runner =
            PolicyRunner::new(&runtime(), &pkg, &opts(), 2, Default::default()).unwrap();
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

    /// Copies the oracle package into a temp dir with one file replaced.
    fn broken_package(file: &str, bytes: &[u8]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for f in ["policy.json", "encoder.onnx", "velocity.onnx"] {
            std::fs::copy(oracle_dir().join(f), dir.path().join(f)).unwrap();
        }
        std::fs::write(dir.path().join(file), bytes).unwrap();
        dir
    }

    #[test]
    fn swapped_graphs_are_refused_with_one_message() {
        // encoder.onnx replaced by the velocity graph: wrong inputs and an extra input.
        let vel = std::fs::read(oracle_dir().join("velocity.onnx")).unwrap();
        let dir = broken_package("encoder.onnx", &vel);
        let pkg = ModelPackage::load(dir.path(), None).unwrap();
        let err = PolicyRunner::new(&runtime(), &pkg, &opts(), 1, Default::default())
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
        let err = PolicyRunner::new(&runtime(), &pkg, &opts(), 1, Default::default())
            .err()
            .unwrap();
        assert!(
            err.to_string().ends_with("encoder.onnx does not match policy.json: input `goal` has shape [-1, 7], expected [batch, 6]"),
            "{err}"
        );
    }

    #[test]
    fn garbage_graph_is_a_session_error() {
        let dir = broken_package("velocity.onnx", b"not an onnx file");
        let pkg = ModelPackage::load(dir.path(), None).unwrap();
        let err = PolicyRunner::new(&runtime(), &pkg, &opts(), 1, Default::default())
            .err()
            .unwrap();
        assert!(
            matches!(err, RunnerError::Runtime(RuntimeError::Session { .. })),
            "{err}"
        );
    }
}
