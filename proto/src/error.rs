//! The API's error type and the one place that maps it to gRPC codes.

use tonic::{Code, Status};

use crate::v1;

/// Why a request was refused or a message could not be used.
///
/// `From<ApiError> for Status` is the single mapping to gRPC codes; [`ApiError::to_wire`] gives the
/// same code and message as the in-band error of `StreamPredict`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ApiError {
    /// The request is malformed or does not fit the served spec (gRPC INVALID_ARGUMENT).
    #[error("{field}: {message}")]
    InvalidArgument {
        /// Dotted path of the offending field, e.g. `extras[goal].shape`.
        field: String,
        /// What was wrong and what was expected.
        message: String,
    },
    /// The server is overloaded and refused the request instead of queueing it (RESOURCE_EXHAUSTED).
    #[error("overloaded: {0}")]
    ResourceExhausted(String),
    /// The server is shutting down or not ready (UNAVAILABLE).
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// The model failed or produced an unusable result (INTERNAL).
    #[error("internal: {0}")]
    Internal(String),
    /// A message from the peer does not decode into a domain value (DATA_LOSS): a missing required
    /// field, a length that does not match, a non-finite number.
    #[error("malformed {field}: {message}")]
    Malformed {
        /// Dotted path of the offending field.
        field: String,
        /// What was wrong.
        message: String,
    },
    /// An error the peer reported in-band with a code not covered above.
    #[error("{code:?}: {message}")]
    Remote {
        /// The reported gRPC code.
        code: Code,
        /// The reported message.
        message: String,
    },
}

impl ApiError {
    /// An [`ApiError::InvalidArgument`] for `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            message: message.into(),
        }
    }

    /// An [`ApiError::Malformed`] for `field`.
    pub fn malformed(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Malformed {
            field: field.into(),
            message: message.into(),
        }
    }

    /// The gRPC code of this error.
    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument { .. } => Code::InvalidArgument,
            Self::ResourceExhausted(_) => Code::ResourceExhausted,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Internal(_) => Code::Internal,
            Self::Malformed { .. } => Code::DataLoss,
            Self::Remote { code, .. } => *code,
        }
    }

    /// The in-band form of this error on `StreamPredict`.
    pub fn to_wire(&self) -> v1::PredictError {
        v1::PredictError {
            code: self.code() as i32,
            message: self.to_string(),
        }
    }
}

impl From<ApiError> for Status {
    fn from(err: ApiError) -> Self {
        Status::new(err.code(), err.to_string())
    }
}

impl From<v1::PredictError> for ApiError {
    /// An in-band error received on a stream. INVALID_ARGUMENT keeps the server's whole message
    /// in `message` (the field is then `request`).
    fn from(err: v1::PredictError) -> Self {
        match Code::from_i32(err.code) {
            Code::InvalidArgument => Self::invalid("request", err.message),
            Code::ResourceExhausted => Self::ResourceExhausted(err.message),
            Code::Unavailable => Self::Unavailable(err.message),
            Code::Internal => Self::Internal(err.message),
            code => Self::Remote {
                code,
                message: err.message,
            },
        }
    }
}

impl From<Status> for ApiError {
    /// A failed call's status, as an error a caller can match on.
    fn from(status: Status) -> Self {
        ApiError::from(v1::PredictError {
            code: status.code() as i32,
            message: status.message().to_owned(),
        })
    }
}
