//! The model spec as the client uses it, converted from the wire `PolicySpec` and checked against the
//! robot and the extras the user gives. A model that does not fit is refused before streaming.

use std::collections::BTreeMap;

use abp_proto::domain::{CameraSpec, PolicySpec};
use abp_proto::v1;
use abp_spline::{BSplineBasis, CcrConfig};

use abp_robot::RobotProfile;

/// Largest relative difference between the spec's knots and the clamped uniform knots of DESIGN.md.
pub const KNOT_TOLERANCE: f64 = 1e-9;

/// Sane bounds on what a served spec may ask the client to allocate or run. A spec outside them is
/// refused with one line before anything is sized from it: a hostile or broken server must not make
/// the robot PC allocate gigabytes or freeze its control loop.
pub mod bounds {
    /// Most action dimensions (and state width): the control tick's fixed-size records hold this many.
    pub const MAX_ACTION_DIM: usize = crate::control::record::MAX_DOF;
    /// Most state vectors per observation (the paper uses 8).
    pub const MAX_STATE_HISTORY: usize = 256;
    /// Most control points per chunk.
    pub const MAX_CONTROL_POINTS: usize = 256;
    /// Most chunk steps P + H (the executed-history ring and CCR windows scale with it).
    pub const MAX_CHUNK_STEPS: usize = 4096;
    /// Highest chunk rate, Hz (a 1 kHz servo loop is the fastest arm the client drives).
    pub const MAX_CONTROL_RATE_HZ: f64 = 1000.0;
    /// Shortest future a chunk must cover past its observation, s: `(T - 1 - P) / rate` shorter than
    /// this makes every reply over a real network stale.
    pub const MIN_CHUNK_FUTURE_S: f64 = 0.1;
    /// Most extra tensors.
    pub const MAX_EXTRAS: usize = 32;
    /// Most values in one extra tensor.
    pub const MAX_EXTRA_VALUES: usize = 65_536;
    /// Most cameras.
    pub const MAX_CAMERAS: usize = 8;
    /// Longest camera side, pixels.
    pub const MAX_CAMERA_SIDE: u32 = abp_camera::MAX_CAMERA_SIDE;
    /// Highest spline degree (abp-spline's limit).
    pub const MAX_DEGREE: usize = abp_spline::MAX_DEGREE;
    /// How far the model's action range may reach past the robot's position limits, in widths of
    /// the robot's range (trained ranges lie inside the limits; the oracle's +-2 rad passes the
    /// gripper's [0, 1] by 2).
    pub const MAX_ACTION_RANGE_BEYOND_LIMITS: f64 = 10.0;
    /// Largest CCR penalty weight on the last free point (the spec's `ccr.last_point_weight`, or
    /// `[merge] last_point_weight`): the paper uses 0.05; far above 1e6 the normal equations lose
    /// their precision and every refit would fall back to the raw chunk.
    pub const MAX_LAST_POINT_WEIGHT: f64 = 1e6;
}

/// Why a model spec is malformed or does not fit this robot.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpecError {
    /// The spec is inconsistent in itself.
    #[error("policy spec is malformed: {0}")]
    Malformed(String),
    /// The spec does not fit the robot or the given extras.
    #[error("model does not fit this robot: {0}")]
    Mismatch(String),
}

/// Name and shape of an extra input the model takes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExtraSpec {
    /// Tensor name (e.g. `goal`).
    pub name: String,
    /// Shape without the batch axis.
    pub shape: Vec<usize>,
}

impl ExtraSpec {
    /// Number of values (product of the shape).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the tensor has no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What the served model expects and returns.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    /// Model name.
    pub name: String,
    /// Model version.
    pub version: String,
    /// Action dimensions D.
    pub action_dim: usize,
    /// Spline degree p.
    pub degree: usize,
    /// Control points N.
    pub num_control_points: usize,
    /// History steps P.
    pub history_steps: usize,
    /// Horizon steps H.
    pub horizon_steps: usize,
    /// Chunk rate, Hz (one u step is 1 / rate).
    pub control_rate_hz: f64,
    /// State width.
    pub state_dim: usize,
    /// States per observation.
    pub state_history: usize,
    /// The cameras the model sees, in the order it takes them, with the size each image must have.
    pub cameras: Vec<CameraSpec>,
    /// Extra inputs.
    pub extras: Vec<ExtraSpec>,
    /// Dimensions CCR refits.
    pub refit_dims: Vec<usize>,
    /// Recommended CCR settings.
    pub ccr: CcrConfig,
    /// Largest request in bytes (0 = unknown).
    pub max_request_bytes: u64,
    /// Lowest value per action dimension the model was trained on.
    pub action_min: Vec<f64>,
    /// Highest value per action dimension the model was trained on.
    pub action_max: Vec<f64>,
}

impl ModelSpec {
    /// Converts and checks a wire spec: abp-proto's structural checks, then every dimension positive
    /// and the knot vector equal to DESIGN.md's clamped uniform one.
    ///
    /// # Errors
    /// [`SpecError::Malformed`].
    pub fn from_wire(spec: v1::PolicySpec) -> Result<Self, SpecError> {
        let domain = PolicySpec::try_from(spec).map_err(|e| SpecError::Malformed(e.to_string()))?;
        Self::from_domain(&domain)
    }

    /// Converts and checks abp-proto's domain spec (see [`ModelSpec::from_wire`]); refuses a spec
    /// outside the client's [`bounds`] before anything is allocated from it.
    ///
    /// # Errors
    /// [`SpecError::Malformed`].
    pub fn from_domain(spec: &PolicySpec) -> Result<Self, SpecError> {
        check_bounds(spec)?;
        let out = Self {
            name: spec.model_name.clone(),
            version: spec.model_version.clone(),
            action_dim: spec.action_dim(),
            degree: spec.spline.degree,
            num_control_points: spec.spline.num_control_points,
            history_steps: spec.spline.history_steps,
            horizon_steps: spec.spline.horizon_steps,
            control_rate_hz: spec.control_rate_hz,
            state_dim: spec.observation.state_dim,
            state_history: spec.observation.state_history,
            cameras: spec.observation.cameras.clone(),
            extras: spec
                .observation
                .extras
                .iter()
                .map(|e| ExtraSpec {
                    name: e.name.clone(),
                    shape: e.shape.clone(),
                })
                .collect(),
            refit_dims: spec.refit_dims.clone(),
            ccr: CcrConfig {
                n_free: spec.ccr.n_free,
                last_point_weight: spec.ccr.last_point_weight,
            },
            max_request_bytes: spec.max_request_bytes,
            action_min: spec.action_min.iter().map(|&v| f64::from(v)).collect(),
            action_max: spec.action_max.iter().map(|&v| f64::from(v)).collect(),
        };
        let positive = [
            ("action_dim", out.action_dim),
            ("spline.num_control_points", out.num_control_points),
            ("spline.horizon_steps", out.horizon_steps),
            ("observation.state_dim", out.state_dim),
            ("observation.state_history", out.state_history),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(SpecError::Malformed(format!("{name} is 0")));
            }
        }
        if !(out.control_rate_hz.is_finite() && out.control_rate_hz > 0.0) {
            return Err(SpecError::Malformed(format!(
                "control_rate_hz = {} must be > 0",
                out.control_rate_hz
            )));
        }
        check_ccr(&out.ccr, out.num_control_points)?;
        if let Some(d) = (0..out.action_dim).find(|&d| out.action_min[d] >= out.action_max[d]) {
            return Err(SpecError::Malformed(format!(
                "action range of dimension {d} is [{}, {}]: min must be below max",
                out.action_min[d], out.action_max[d]
            )));
        }
        if let Some(&d) = out.refit_dims.iter().find(|&&d| d >= out.action_dim) {
            return Err(SpecError::Malformed(format!(
                "refit dimension {d} is not below action_dim {}",
                out.action_dim
            )));
        }
        // Each at most once: a repeated dimension would be refitted again per chunk (a hostile list
        // of a million zeros costs a million solves on the link).
        if let Some((k, d)) = out
            .refit_dims
            .iter()
            .enumerate()
            .find(|&(k, d)| out.refit_dims[..k].contains(d))
        {
            return Err(SpecError::Malformed(format!(
                "refit dimension {d} is listed twice (refit_dims[{k}])"
            )));
        }
        let basis = out.basis()?;
        let knots = &spec.spline.knots;
        if knots.len() != basis.knots().len()
            || knots
                .iter()
                .zip(basis.knots())
                .any(|(a, b)| (a - b).abs() > KNOT_TOLERANCE * (1.0 + b.abs()))
        {
            return Err(SpecError::Malformed(format!(
                "knots {:?} are not the clamped uniform knots {:?} of degree {}, N = {}, T = {}",
                knots,
                basis.knots(),
                out.degree,
                out.num_control_points,
                out.chunk_len()
            )));
        }
        Ok(out)
    }

    /// The interval each action dimension's control points must lie in: the trained range widened
    /// by `margin` range widths on either side.
    pub fn action_bounds(&self, margin: f64) -> Vec<(f64, f64)> {
        self.action_min
            .iter()
            .zip(&self.action_max)
            .map(|(&lo, &hi)| (lo - margin * (hi - lo), hi + margin * (hi - lo)))
            .collect()
    }

    /// Chunk length T = P + H.
    pub fn chunk_len(&self) -> usize {
        self.history_steps + self.horizon_steps
    }

    /// Seconds per chunk step.
    pub fn step_s(&self) -> f64 {
        1.0 / self.control_rate_hz
    }

    /// The chunk's basis, `[0, T - 1]`.
    ///
    /// # Errors
    /// [`SpecError::Malformed`] if degree, N and T do not make a clamped basis.
    pub fn basis(&self) -> Result<BSplineBasis, SpecError> {
        BSplineBasis::for_chunk(self.degree, self.num_control_points, self.chunk_len())
            .map_err(|e| SpecError::Malformed(e.to_string()))
    }

    /// Checks that the model drives this robot with these extras: D and the state width equal the
    /// robot's dimensions, and every extra is given with the right size (and no unknown one is).
    /// Cameras are checked by [`ModelSpec::check_cameras`].
    ///
    /// # Errors
    /// [`SpecError::Mismatch`] naming what differs.
    pub fn check_fits(
        &self,
        profile: &RobotProfile,
        extras: &BTreeMap<String, Vec<f32>>,
    ) -> Result<(), SpecError> {
        let dof = profile.dof();
        if self.action_dim != dof {
            return Err(SpecError::Mismatch(format!(
                "model {} has {} action dimensions, robot {} has {dof}",
                self.name, self.action_dim, profile.name
            )));
        }
        if self.state_dim != dof {
            return Err(SpecError::Mismatch(format!(
                "model {} takes states of {} values, robot {} measures {dof}",
                self.name, self.state_dim, profile.name
            )));
        }
        // The out-of-range guard widens the model's range: a range far beyond the robot's limits
        // (a hostile +-1e30) would let any control point through, to be driven into a limit.
        let beyond = bounds::MAX_ACTION_RANGE_BEYOND_LIMITS;
        for d in 0..dof {
            let (lo, hi) = (profile.position_min[d], profile.position_max[d]);
            let width = hi - lo;
            let (a, b) = (self.action_min[d], self.action_max[d]);
            if a < lo - beyond * width || b > hi + beyond * width {
                return Err(SpecError::Mismatch(format!(
                    "model {} has action range [{}, {}] for dimension {d} ({}), more than {beyond} \
                     range widths beyond the robot's limits [{lo}, {hi}]: its out-of-range guard \
                     would let absurd control points through",
                    self.name,
                    crate::refusal::readable(a),
                    crate::refusal::readable(b),
                    profile.joint_names[d]
                )));
            }
        }
        self.check_extras(extras)
    }

    /// Checks the cameras given (by name) against the model's: each of the model's has a source, and
    /// none is given that the model does not take.
    ///
    /// # Errors
    /// [`SpecError::Mismatch`] naming the camera and how to give it.
    pub fn check_cameras<'a>(
        &self,
        given: impl IntoIterator<Item = &'a str> + Clone,
    ) -> Result<(), SpecError> {
        let wanted: Vec<&str> = self.cameras.iter().map(|c| c.name.as_str()).collect();
        if let Some(missing) = self
            .cameras
            .iter()
            .find(|c| !given.clone().into_iter().any(|g| g == c.name))
        {
            return Err(SpecError::Mismatch(format!(
                "model {} needs camera `{}` ({}x{}; it takes {wanted:?}); give it with --camera {}=SOURCE \
                 (v4l2:/dev/videoN, replay:DIR) or a [[camera]] table",
                self.name, missing.name, missing.width, missing.height, missing.name
            )));
        }
        if let Some(unknown) = given.into_iter().find(|g| !wanted.contains(g)) {
            return Err(SpecError::Mismatch(format!(
                "model {} takes no camera `{unknown}` (it takes {wanted:?})",
                self.name
            )));
        }
        Ok(())
    }

    /// Checks one set of extras: each model extra present with its size, nothing unknown.
    ///
    /// # Errors
    /// [`SpecError::Mismatch`] naming the extra.
    pub fn check_extras(&self, extras: &BTreeMap<String, Vec<f32>>) -> Result<(), SpecError> {
        for e in &self.extras {
            match extras.get(&e.name) {
                None => {
                    return Err(SpecError::Mismatch(format!(
                        "model {} needs extra `{}` of shape {:?} ({} values); give it with --{} or --extra {}=V,V,...",
                        self.name,
                        e.name,
                        e.shape,
                        e.len(),
                        if e.name == "goal" { "goal" } else { "extra" },
                        e.name
                    )));
                }
                Some(v) if v.len() != e.len() => {
                    return Err(SpecError::Mismatch(format!(
                        "extra `{}` has {} values, model {} expects shape {:?} ({} values)",
                        e.name,
                        v.len(),
                        self.name,
                        e.shape,
                        e.len()
                    )));
                }
                Some(v) if v.iter().any(|x| !x.is_finite()) => {
                    return Err(SpecError::Mismatch(format!(
                        "extra `{}` holds a non-finite value",
                        e.name
                    )));
                }
                Some(_) => {}
            }
        }
        if let Some(unknown) = extras
            .keys()
            .find(|k| !self.extras.iter().any(|e| &e.name == *k))
        {
            let known: Vec<&str> = self.extras.iter().map(|e| e.name.as_str()).collect();
            return Err(SpecError::Mismatch(format!(
                "model {} takes no extra `{unknown}` (it takes {known:?})",
                self.name
            )));
        }
        Ok(())
    }

    /// Whether `other` has the same shapes and timing (a reconnect may land on a new model version of
    /// the same contract, never on a different one).
    pub fn same_contract(&self, other: &Self) -> bool {
        self.action_dim == other.action_dim
            && self.degree == other.degree
            && self.num_control_points == other.num_control_points
            && self.history_steps == other.history_steps
            && self.horizon_steps == other.horizon_steps
            && self.control_rate_hz == other.control_rate_hz
            && self.state_dim == other.state_dim
            && self.state_history == other.state_history
            && self.cameras == other.cameras
            && self.extras == other.extras
    }
}

/// The spec's CCR defaults, bounded: `n_free` in `1..=N` and `last_point_weight` finite in
/// `[0, MAX_LAST_POINT_WEIGHT]`. Outside them every refit would fail and fall back to the raw chunk
/// silently (NaN, -1e308, 4e9 free points), so the spec is refused at connect.
fn check_ccr(ccr: &CcrConfig, num_control_points: usize) -> Result<(), SpecError> {
    if !(1..=num_control_points).contains(&ccr.n_free) {
        return Err(SpecError::Malformed(format!(
            "ccr.n_free = {} must be in 1..={num_control_points} (spline.num_control_points)",
            ccr.n_free
        )));
    }
    let w = ccr.last_point_weight;
    if !(w.is_finite() && (0.0..=bounds::MAX_LAST_POINT_WEIGHT).contains(&w)) {
        return Err(SpecError::Malformed(format!(
            "ccr.last_point_weight = {} must be a finite number in [0, {:e}]",
            crate::refusal::readable(w),
            bounds::MAX_LAST_POINT_WEIGHT
        )));
    }
    Ok(())
}

/// One line naming the first value of `spec` outside the client's [`bounds`].
fn check_bounds(spec: &PolicySpec) -> Result<(), SpecError> {
    use bounds::*;
    let too_big = |what: &str, v: String, max: String| {
        Err(SpecError::Malformed(format!(
            "{what} = {v} is beyond this client's bound of {max}; refusing the model before sizing anything from it"
        )))
    };
    let o = &spec.observation;
    let s = &spec.spline;
    let counts = [
        ("action_dim", spec.action_dim(), MAX_ACTION_DIM),
        ("observation.state_dim", o.state_dim, MAX_ACTION_DIM),
        (
            "observation.state_history",
            o.state_history,
            MAX_STATE_HISTORY,
        ),
        ("spline.degree", s.degree, MAX_DEGREE),
        (
            "spline.num_control_points",
            s.num_control_points,
            MAX_CONTROL_POINTS,
        ),
        ("spline.history_steps", s.history_steps, MAX_CHUNK_STEPS),
        ("spline.horizon_steps", s.horizon_steps, MAX_CHUNK_STEPS),
        (
            "spline.history_steps + horizon_steps",
            s.history_steps.saturating_add(s.horizon_steps),
            MAX_CHUNK_STEPS,
        ),
        ("observation.extras (count)", o.extras.len(), MAX_EXTRAS),
        ("observation.cameras (count)", o.cameras.len(), MAX_CAMERAS),
    ];
    for (what, v, max) in counts {
        if v > max {
            return too_big(what, v.to_string(), max.to_string());
        }
    }
    for e in &o.extras {
        let values = e
            .shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .unwrap_or(usize::MAX);
        if values > MAX_EXTRA_VALUES {
            return too_big(
                &format!("extra `{}` shape {:?} (values)", e.name, e.shape),
                values.to_string(),
                MAX_EXTRA_VALUES.to_string(),
            );
        }
    }
    for c in &o.cameras {
        if c.width.max(c.height) > MAX_CAMERA_SIDE {
            return too_big(
                &format!("camera `{}` size", c.name),
                format!("{}x{}", c.width, c.height),
                format!("{MAX_CAMERA_SIDE} pixels a side"),
            );
        }
    }
    let rate = spec.control_rate_hz;
    if !(rate.is_finite() && rate > 0.0 && rate <= MAX_CONTROL_RATE_HZ) {
        return too_big(
            "control_rate_hz",
            rate.to_string(),
            format!("{MAX_CONTROL_RATE_HZ} Hz"),
        );
    }
    let future_s = (s.history_steps + s.horizon_steps) as f64 - 1.0 - s.history_steps as f64;
    let future_s = future_s / rate;
    if future_s < MIN_CHUNK_FUTURE_S {
        return Err(SpecError::Malformed(format!(
            "a chunk reaches only {future_s:.3e} s past its observation ((horizon_steps - 1) / control_rate_hz              = ({} - 1) / {rate}); below {MIN_CHUNK_FUTURE_S} s every reply would be stale",
            s.horizon_steps
        )));
    }
    Ok(())
}

/// The oracle test model's spec as DESIGN.md states it (D = 7, N = 8, P = 8, H = 32, 30 Hz, a `goal`
/// extra), for tests and mock servers that need a valid spec without a model package.
pub fn oracle_wire_spec() -> v1::PolicySpec {
    #[allow(clippy::expect_used)] // constant, valid arguments: degree 3, 8 points over 40 steps
    let basis = BSplineBasis::for_chunk(3, 8, 40).expect("the oracle's basis");
    v1::PolicySpec {
        model_name: "oracle".into(),
        model_version: "1".into(),
        action_dim: 7,
        action_names: (0..7).map(|i| format!("a{i}")).collect(),
        spline: Some(v1::SplineSpec {
            degree: 3,
            num_control_points: 8,
            history_steps: 8,
            horizon_steps: 32,
            knots: basis.knots().to_vec(),
        }),
        control_rate_hz: 30.0,
        observation: Some(v1::ObservationSpec {
            state_dim: 7,
            state_history: 8,
            cameras: vec![],
            extras: vec![v1::TensorSpec {
                name: "goal".into(),
                shape: vec![7],
            }],
        }),
        refit_dims: (0..6).collect(),
        default_steps: 10,
        ccr: Some(v1::CcrDefaults {
            n_free: 4,
            last_point_weight: 0.05,
        }),
        action_min: vec![-2.0; 7],
        action_max: vec![2.0; 7],
        max_request_bytes: 4 << 20,
        open_streams: None,
    }
}

#[cfg(test)]
mod tests;
