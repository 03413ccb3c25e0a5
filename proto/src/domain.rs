//! Domain types of the policy API: what the server and the client work with once a message has
//! crossed the wire. Plain data, no gRPC types; see `convert` for the conversions.

/// What the served model expects and returns (the domain form of `abpolicy.v1.PolicySpec`).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySpec {
    /// Model name from the package's policy.json.
    pub model_name: String,
    /// Model version; echoed in every response.
    pub model_version: String,
    /// One name per action dimension; its length is the action dimension D.
    pub action_names: Vec<String>,
    /// The B-spline the control points parameterise.
    pub spline: SplineSpec,
    /// Rate the chunk is sampled at, in Hz.
    pub control_rate_hz: f64,
    /// Shape of the observation a request must carry.
    pub observation: ObservationSpec,
    /// Action dimensions (0-based) that CCR refits.
    pub refit_dims: Vec<usize>,
    /// Denoising steps K used when a request names none.
    pub default_steps: u32,
    /// CCR defaults recommended for this model.
    pub ccr: CcrDefaults,
    /// Normalization minimum per action dimension, length D.
    pub action_min: Vec<f32>,
    /// Normalization maximum per action dimension, length D.
    pub action_max: Vec<f32>,
    /// Largest request the server decodes, in bytes.
    pub max_request_bytes: u64,
}

impl PolicySpec {
    /// Number of action dimensions D.
    pub fn action_dim(&self) -> usize {
        self.action_names.len()
    }

    /// Number of control points N.
    pub fn num_control_points(&self) -> usize {
        self.spline.num_control_points
    }
}

/// A clamped uniform B-spline over the chunk domain `u in [0, history_steps + horizon_steps - 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct SplineSpec {
    /// Polynomial degree p.
    pub degree: usize,
    /// Number of control points N.
    pub num_control_points: usize,
    /// Past steps P in the chunk.
    pub history_steps: usize,
    /// Future steps H in the chunk.
    pub horizon_steps: usize,
    /// Full knot vector, N + p + 1 values.
    pub knots: Vec<f64>,
}

impl SplineSpec {
    /// Chunk length T = P + H.
    pub fn chunk_len(&self) -> usize {
        self.history_steps + self.horizon_steps
    }

    /// The clamped uniform knot vector of DESIGN.md: breakpoints `linspace(0, T-1, N-p+1)` with
    /// each end repeated p + 1 times. Needs `num_control_points > degree` and `chunk_len >= 2`.
    pub fn clamped_uniform_knots(
        degree: usize,
        num_control_points: usize,
        chunk_len: usize,
    ) -> Vec<f64> {
        let domain_end = chunk_len.saturating_sub(1) as f64;
        let spans = num_control_points.saturating_sub(degree).max(1);
        let mut knots = Vec::with_capacity(num_control_points + degree + 1);
        knots.extend(std::iter::repeat_n(0.0, degree));
        knots.extend((0..=spans).map(|i| domain_end * i as f64 / spans as f64));
        knots.extend(std::iter::repeat_n(domain_end, degree));
        knots
    }
}

/// What an observation holds.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationSpec {
    /// Width of one state vector.
    pub state_dim: usize,
    /// Number of state vectors per request, oldest first.
    pub state_history: usize,
    /// Cameras, in the order the model stacks them.
    pub cameras: Vec<CameraSpec>,
    /// Extra named tensors, shapes without the batch axis.
    pub extras: Vec<TensorSpec>,
}

/// One camera stream the model takes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraSpec {
    /// Name a request's image must carry.
    pub name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

/// Name and shape (without the batch axis) of an extra input tensor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// Name, also the encoder input's name.
    pub name: String,
    /// Shape without the batch axis.
    pub shape: Vec<usize>,
}

impl TensorSpec {
    /// Number of values of one tensor of this shape.
    pub fn num_values(&self) -> usize {
        self.shape.iter().product()
    }
}

/// CCR settings the model was tuned with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CcrDefaults {
    /// Leading control points re-solved against executed history.
    pub n_free: usize,
    /// Penalty weight on moving the last free point.
    pub last_point_weight: f64,
}

/// One observation from one robot (domain form of `PredictRequest`), structurally checked:
/// every float is finite and every tensor's data matches its shape. Whether it fits the served
/// spec is checked by the server.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Caller-chosen id, echoed in the answer.
    pub request_id: u64,
    /// State history, `state_history x state_dim`, row-major, oldest first, in state units.
    pub state: Vec<f32>,
    /// Camera frames, matched to the spec by name.
    pub images: Vec<CameraImage>,
    /// Extra tensors, matched to the spec by name.
    pub extras: Vec<Tensor>,
    /// Seed of the initial noise.
    pub seed: Option<u64>,
    /// Denoising steps K for this request.
    pub steps: Option<u32>,
}

/// Pixel encoding of a camera frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageEncoding {
    /// Packed 8-bit RGB, `width x height x 3` bytes, rows top to bottom.
    Rgb8,
    /// A JPEG file.
    Jpeg,
}

/// One camera frame as sent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraImage {
    /// Camera name.
    pub name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// How `data` is encoded.
    pub encoding: ImageEncoding,
    /// The encoded pixels.
    pub data: Vec<u8>,
}

/// A named dense f32 tensor whose data length equals the product of its shape.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Name.
    pub name: String,
    /// Shape without the batch axis.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// An `N x D` row-major matrix of control points in action units.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlPoints {
    /// Number of rows N.
    pub num_points: usize,
    /// Number of columns D.
    pub action_dim: usize,
    /// `N * D` values, row-major.
    pub data: Vec<f32>,
}

impl ControlPoints {
    /// Row `i` (one control point, D values); `None` when out of range.
    pub fn row(&self, i: usize) -> Option<&[f32]> {
        self.data
            .get(i * self.action_dim..(i + 1) * self.action_dim)
    }
}

/// Where the server spent the time of one request, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ServerTimings {
    /// From arrival to the start of its batch.
    pub queue_wait_ms: f64,
    /// Encoder run of the batch.
    pub encode_ms: f64,
    /// All K velocity runs of the batch.
    pub denoise_ms: f64,
    /// From arrival to the answer being ready.
    pub total_ms: f64,
    /// Requests in the batch this one ran in.
    pub batch_size: u32,
}

/// A served chunk: the answer to one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// The request's id.
    pub request_id: u64,
    /// The chunk's control points.
    pub control_points: ControlPoints,
    /// Version of the model that answered.
    pub model_version: String,
    /// Server-side timings.
    pub timings: ServerTimings,
}
