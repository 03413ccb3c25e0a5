//! Conversions between the wire messages (`v1`) and the domain types (`domain`).
//!
//! Wire-to-domain conversions are `TryFrom` and check what can be checked without the served spec:
//! finite numbers, data lengths that match shapes, known enum values, required sub-messages.
//! Domain-to-wire conversions are infallible `From`.

use tonic::Code;

use crate::domain::{
    CameraImage, CameraSpec, CcrDefaults, Chunk, ControlPoints, ImageEncoding, Observation,
    ObservationSpec, PolicySpec, ServerTimings, SplineSpec, Tensor, TensorSpec,
};
use crate::error::ApiError;
use crate::v1;

fn to_u32(value: usize) -> u32 {
    u32::try_from(value).unwrap_or(u32::MAX)
}

fn to_usize(value: u32) -> usize {
    usize::try_from(value).unwrap_or(usize::MAX)
}

/// The first non-finite value of `data` as `(index, value)`.
fn first_non_finite(data: &[f32]) -> Option<(usize, f32)> {
    data.iter()
        .copied()
        .enumerate()
        .find(|(_, v)| !v.is_finite())
}

/// `Err(InvalidArgument)` naming `field[i]` when `data` holds a NaN or infinity.
pub fn check_finite(field: &str, data: &[f32]) -> Result<(), ApiError> {
    match first_non_finite(data) {
        Some((i, v)) => Err(ApiError::invalid(
            format!("{field}[{i}]"),
            format!("must be finite, got {v}"),
        )),
        None => Ok(()),
    }
}

impl TryFrom<v1::PredictRequest> for Observation {
    type Error = ApiError;

    fn try_from(req: v1::PredictRequest) -> Result<Self, Self::Error> {
        check_finite("state", &req.state)?;
        let images = req
            .images
            .into_iter()
            .map(|img| {
                let encoding = match v1::ImageEncoding::try_from(img.encoding) {
                    Ok(v1::ImageEncoding::Rgb8) => ImageEncoding::Rgb8,
                    Ok(v1::ImageEncoding::Jpeg) => ImageEncoding::Jpeg,
                    Ok(v1::ImageEncoding::Unspecified) | Err(_) => {
                        return Err(ApiError::invalid(
                            format!("images[{}].encoding", img.name),
                            format!(
                                "must be IMAGE_ENCODING_RGB8 or IMAGE_ENCODING_JPEG, got {}",
                                img.encoding
                            ),
                        ));
                    }
                };
                Ok(CameraImage {
                    name: img.name,
                    width: img.width,
                    height: img.height,
                    encoding,
                    data: img.data,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let extras = req
            .extras
            .into_iter()
            .map(|t| {
                let shape: Vec<usize> = t.shape.iter().copied().map(to_usize).collect();
                let expected = shape.iter().try_fold(1usize, |acc, d| acc.checked_mul(*d));
                if expected != Some(t.data.len()) {
                    return Err(ApiError::invalid(
                        format!("extras[{}].data", t.name),
                        format!(
                            "has {} values but shape {:?} needs {}",
                            t.data.len(),
                            t.shape,
                            expected.unwrap_or(0)
                        ),
                    ));
                }
                check_finite(&format!("extras[{}].data", t.name), &t.data)?;
                Ok(Tensor {
                    name: t.name,
                    shape,
                    data: t.data,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Observation {
            request_id: req.request_id,
            state: req.state,
            images,
            extras,
            seed: req.seed,
            steps: req.steps,
        })
    }
}

impl From<Observation> for v1::PredictRequest {
    fn from(obs: Observation) -> Self {
        v1::PredictRequest {
            request_id: obs.request_id,
            state: obs.state,
            images: obs
                .images
                .into_iter()
                .map(|img| v1::CameraImage {
                    name: img.name,
                    width: img.width,
                    height: img.height,
                    encoding: match img.encoding {
                        ImageEncoding::Rgb8 => v1::ImageEncoding::Rgb8,
                        ImageEncoding::Jpeg => v1::ImageEncoding::Jpeg,
                    } as i32,
                    data: img.data,
                })
                .collect(),
            extras: obs
                .extras
                .into_iter()
                .map(|t| v1::NamedTensor {
                    name: t.name,
                    shape: t.shape.into_iter().map(to_u32).collect(),
                    data: t.data,
                })
                .collect(),
            seed: obs.seed,
            steps: obs.steps,
        }
    }
}

impl From<&PolicySpec> for v1::PolicySpec {
    fn from(spec: &PolicySpec) -> Self {
        v1::PolicySpec {
            model_name: spec.model_name.clone(),
            model_version: spec.model_version.clone(),
            action_dim: to_u32(spec.action_dim()),
            action_names: spec.action_names.clone(),
            spline: Some(v1::SplineSpec {
                degree: to_u32(spec.spline.degree),
                num_control_points: to_u32(spec.spline.num_control_points),
                history_steps: to_u32(spec.spline.history_steps),
                horizon_steps: to_u32(spec.spline.horizon_steps),
                knots: spec.spline.knots.clone(),
            }),
            control_rate_hz: spec.control_rate_hz,
            observation: Some(v1::ObservationSpec {
                state_dim: to_u32(spec.observation.state_dim),
                state_history: to_u32(spec.observation.state_history),
                cameras: spec
                    .observation
                    .cameras
                    .iter()
                    .map(|c| v1::CameraSpec {
                        name: c.name.clone(),
                        width: c.width,
                        height: c.height,
                    })
                    .collect(),
                extras: spec
                    .observation
                    .extras
                    .iter()
                    .map(|t| v1::TensorSpec {
                        name: t.name.clone(),
                        shape: t.shape.iter().copied().map(to_u32).collect(),
                    })
                    .collect(),
            }),
            refit_dims: spec.refit_dims.iter().copied().map(to_u32).collect(),
            default_steps: spec.default_steps,
            ccr: Some(v1::CcrDefaults {
                n_free: to_u32(spec.ccr.n_free),
                last_point_weight: spec.ccr.last_point_weight,
            }),
            action_min: spec.action_min.clone(),
            action_max: spec.action_max.clone(),
            max_request_bytes: spec.max_request_bytes,
            // Load, filled in by the server per call.
            open_streams: None,
        }
    }
}

impl TryFrom<v1::PolicySpec> for PolicySpec {
    type Error = ApiError;

    /// Checks the spec is self-consistent: D names, D bounds, N + p + 1 knots, refit dims below D,
    /// a positive finite rate and at least one default step.
    fn try_from(spec: v1::PolicySpec) -> Result<Self, Self::Error> {
        let spline = spec
            .spline
            .ok_or_else(|| ApiError::malformed("spec.spline", "missing"))?;
        let observation = spec
            .observation
            .ok_or_else(|| ApiError::malformed("spec.observation", "missing"))?;
        let ccr = spec
            .ccr
            .ok_or_else(|| ApiError::malformed("spec.ccr", "missing"))?;
        let dim = to_usize(spec.action_dim);
        if spec.action_names.len() != dim {
            return Err(ApiError::malformed(
                "spec.action_names",
                format!("{} names for action_dim {dim}", spec.action_names.len()),
            ));
        }
        for (field, bounds) in [
            ("spec.action_min", &spec.action_min),
            ("spec.action_max", &spec.action_max),
        ] {
            if bounds.len() != dim {
                return Err(ApiError::malformed(
                    field,
                    format!("{} values for action_dim {dim}", bounds.len()),
                ));
            }
            if let Some((i, v)) = first_non_finite(bounds) {
                return Err(ApiError::malformed(
                    format!("{field}[{i}]"),
                    format!("must be finite, got {v}"),
                ));
            }
        }
        let (n, p) = (to_usize(spline.num_control_points), to_usize(spline.degree));
        if n <= p {
            return Err(ApiError::malformed(
                "spec.spline.num_control_points",
                format!("{n} must exceed degree {p}"),
            ));
        }
        if spline.knots.len() != n + p + 1 {
            return Err(ApiError::malformed(
                "spec.spline.knots",
                format!(
                    "{} knots, expected N + p + 1 = {}",
                    spline.knots.len(),
                    n + p + 1
                ),
            ));
        }
        if let Some(d) = spec.refit_dims.iter().find(|d| to_usize(**d) >= dim) {
            return Err(ApiError::malformed(
                "spec.refit_dims",
                format!("dimension {d} out of range 0..{dim}"),
            ));
        }
        if !(spec.control_rate_hz.is_finite() && spec.control_rate_hz > 0.0) {
            return Err(ApiError::malformed(
                "spec.control_rate_hz",
                format!("{} must be positive", spec.control_rate_hz),
            ));
        }
        if spec.default_steps == 0 {
            return Err(ApiError::malformed(
                "spec.default_steps",
                "must be at least 1",
            ));
        }
        Ok(PolicySpec {
            model_name: spec.model_name,
            model_version: spec.model_version,
            action_names: spec.action_names,
            spline: SplineSpec {
                degree: p,
                num_control_points: n,
                history_steps: to_usize(spline.history_steps),
                horizon_steps: to_usize(spline.horizon_steps),
                knots: spline.knots,
            },
            control_rate_hz: spec.control_rate_hz,
            observation: ObservationSpec {
                state_dim: to_usize(observation.state_dim),
                state_history: to_usize(observation.state_history),
                cameras: observation
                    .cameras
                    .into_iter()
                    .map(|c| CameraSpec {
                        name: c.name,
                        width: c.width,
                        height: c.height,
                    })
                    .collect(),
                extras: observation
                    .extras
                    .into_iter()
                    .map(|t| TensorSpec {
                        name: t.name,
                        shape: t.shape.into_iter().map(to_usize).collect(),
                    })
                    .collect(),
            },
            refit_dims: spec.refit_dims.into_iter().map(to_usize).collect(),
            default_steps: spec.default_steps,
            ccr: CcrDefaults {
                n_free: to_usize(ccr.n_free),
                last_point_weight: ccr.last_point_weight,
            },
            action_min: spec.action_min,
            action_max: spec.action_max,
            max_request_bytes: spec.max_request_bytes,
        })
    }
}

impl From<ServerTimings> for v1::ServerTimings {
    fn from(t: ServerTimings) -> Self {
        v1::ServerTimings {
            queue_wait_ms: t.queue_wait_ms,
            encode_ms: t.encode_ms,
            denoise_ms: t.denoise_ms,
            total_ms: t.total_ms,
            batch_size: t.batch_size,
        }
    }
}

impl From<v1::ServerTimings> for ServerTimings {
    fn from(t: v1::ServerTimings) -> Self {
        ServerTimings {
            queue_wait_ms: t.queue_wait_ms,
            encode_ms: t.encode_ms,
            denoise_ms: t.denoise_ms,
            total_ms: t.total_ms,
            batch_size: t.batch_size,
        }
    }
}

impl From<Chunk> for v1::PredictResponse {
    fn from(chunk: Chunk) -> Self {
        v1::PredictResponse {
            request_id: chunk.request_id,
            result: Some(v1::predict_response::Result::ControlPoints(
                v1::ControlPoints {
                    num_points: to_u32(chunk.control_points.num_points),
                    action_dim: to_u32(chunk.control_points.action_dim),
                    data: chunk.control_points.data,
                },
            )),
            model_version: chunk.model_version,
            timings: Some(chunk.timings.into()),
            stream_ending: false,
            advised_interval_ms: 0,
        }
    }
}

/// The in-band answer to a refused stream request: the id, the error, the model version.
pub fn error_response(request_id: u64, model_version: &str, err: &ApiError) -> v1::PredictResponse {
    v1::PredictResponse {
        request_id,
        result: Some(v1::predict_response::Result::Error(err.to_wire())),
        model_version: model_version.to_owned(),
        timings: None,
        stream_ending: false,
        advised_interval_ms: 0,
    }
}

impl TryFrom<v1::PredictResponse> for Chunk {
    type Error = ApiError;

    /// A chunk, or the in-band error the server answered with, or `Malformed` when the control
    /// points are missing, do not match their shape or are not finite.
    fn try_from(resp: v1::PredictResponse) -> Result<Self, Self::Error> {
        let cp = match resp.result {
            Some(v1::predict_response::Result::ControlPoints(cp)) => cp,
            Some(v1::predict_response::Result::Error(err)) => return Err(err.into()),
            None => {
                return Err(ApiError::malformed(
                    "response.result",
                    "neither control points nor error",
                ));
            }
        };
        let (n, d) = (to_usize(cp.num_points), to_usize(cp.action_dim));
        if n.checked_mul(d) != Some(cp.data.len()) {
            return Err(ApiError::malformed(
                "response.control_points.data",
                format!("{} values for {n} x {d}", cp.data.len()),
            ));
        }
        if let Some((i, v)) = first_non_finite(&cp.data) {
            return Err(ApiError::malformed(
                format!("response.control_points.data[{i}]"),
                format!("{v} is not finite"),
            ));
        }
        Ok(Chunk {
            request_id: resp.request_id,
            control_points: ControlPoints {
                num_points: n,
                action_dim: d,
                data: cp.data,
            },
            model_version: resp.model_version,
            timings: resp.timings.map(ServerTimings::from).unwrap_or_default(),
        })
    }
}

/// Whether a gRPC code means "try again later" (overload or shutdown) rather than a bad request.
pub fn is_retryable(code: Code) -> bool {
    matches!(code, Code::ResourceExhausted | Code::Unavailable)
}

#[cfg(test)]
mod tests {

    use super::*;

    fn spec() -> PolicySpec {
        PolicySpec {
            model_name: "m".into(),
            model_version: "1".into(),
            action_names: (0..2).map(|i| format!("a{i}")).collect(),
            spline: SplineSpec {
                degree: 3,
                num_control_points: 8,
                history_steps: 8,
                horizon_steps: 32,
                knots: SplineSpec::clamped_uniform_knots(3, 8, 40),
            },
            control_rate_hz: 30.0,
            observation: ObservationSpec {
                state_dim: 2,
                state_history: 1,
                cameras: vec![CameraSpec {
                    name: "wrist".into(),
                    width: 4,
                    height: 2,
                }],
                extras: vec![TensorSpec {
                    name: "goal".into(),
                    shape: vec![2],
                }],
            },
            refit_dims: vec![0],
            default_steps: 10,
            ccr: CcrDefaults {
                n_free: 4,
                last_point_weight: 0.05,
            },
            action_min: vec![-1.0, -2.0],
            action_max: vec![1.0, 2.0],
            max_request_bytes: 1 << 20,
        }
    }

    #[test]
    fn knots_are_clamped_uniform() {
        let k = SplineSpec::clamped_uniform_knots(3, 8, 40);
        assert_eq!(
            k,
            vec![
                0.0, 0.0, 0.0, 0.0, 7.8, 15.6, 23.4, 31.2, 39.0, 39.0, 39.0, 39.0
            ]
        );
    }

    #[test]
    fn spec_round_trips() {
        let s = spec();
        let wire = v1::PolicySpec::from(&s);
        assert_eq!(PolicySpec::try_from(wire).unwrap(), s);
    }

    #[test]
    fn spec_with_wrong_knot_count_is_malformed() {
        let mut wire = v1::PolicySpec::from(&spec());
        wire.spline.as_mut().unwrap().knots.pop();
        let err = PolicySpec::try_from(wire).unwrap_err();
        assert_eq!(
            err,
            ApiError::malformed("spec.spline.knots", "11 knots, expected N + p + 1 = 12")
        );
    }

    #[test]
    fn observation_round_trips() {
        let obs = Observation {
            request_id: 7,
            state: vec![0.5, -0.5],
            images: vec![CameraImage {
                name: "wrist".into(),
                width: 4,
                height: 2,
                encoding: ImageEncoding::Jpeg,
                data: vec![1, 2, 3],
            }],
            extras: vec![Tensor {
                name: "goal".into(),
                shape: vec![2],
                data: vec![1.0, 2.0],
            }],
            seed: Some(3),
            steps: None,
        };
        let wire = v1::PredictRequest::from(obs.clone());
        assert_eq!(Observation::try_from(wire).unwrap(), obs);
    }

    #[test]
    fn nan_state_names_the_index() {
        let req = v1::PredictRequest {
            state: vec![0.0, f32::NAN],
            ..Default::default()
        };
        let err = Observation::try_from(req).unwrap_err();
        assert_eq!(
            err,
            ApiError::invalid("state[1]", "must be finite, got NaN")
        );
        assert_eq!(tonic::Status::from(err).code(), Code::InvalidArgument);
    }

    #[test]
    fn extra_with_short_data_is_refused() {
        let req = v1::PredictRequest {
            extras: vec![v1::NamedTensor {
                name: "goal".into(),
                shape: vec![7],
                data: vec![0.0; 6],
            }],
            ..Default::default()
        };
        let err = Observation::try_from(req).unwrap_err();
        assert_eq!(
            err,
            ApiError::invalid("extras[goal].data", "has 6 values but shape [7] needs 7")
        );
    }

    #[test]
    fn unspecified_encoding_is_refused() {
        let req = v1::PredictRequest {
            images: vec![v1::CameraImage {
                name: "wrist".into(),
                ..Default::default()
            }],
            ..Default::default()
        };
        let err = Observation::try_from(req).unwrap_err();
        assert!(
            matches!(err, ApiError::InvalidArgument { ref field, .. } if field == "images[wrist].encoding")
        );
    }

    #[test]
    fn in_band_error_becomes_api_error() {
        let resp = error_response(5, "1", &ApiError::ResourceExhausted("queue full".into()));
        let err = Chunk::try_from(resp).unwrap_err();
        assert_eq!(
            err,
            ApiError::ResourceExhausted("overloaded: queue full".into())
        );
        assert!(is_retryable(err.code()));
    }

    #[test]
    fn chunk_round_trips_and_checks_shape() {
        let chunk = Chunk {
            request_id: 9,
            control_points: ControlPoints {
                num_points: 2,
                action_dim: 2,
                data: vec![1.0, 2.0, 3.0, 4.0],
            },
            model_version: "1".into(),
            timings: ServerTimings {
                batch_size: 3,
                total_ms: 1.5,
                ..Default::default()
            },
        };
        let wire = v1::PredictResponse::from(chunk.clone());
        assert_eq!(Chunk::try_from(wire.clone()).unwrap(), chunk);
        let mut bad = wire;
        if let Some(v1::predict_response::Result::ControlPoints(cp)) = bad.result.as_mut() {
            cp.data.pop();
        }
        assert!(matches!(
            Chunk::try_from(bad),
            Err(ApiError::Malformed { .. })
        ));
    }
}
