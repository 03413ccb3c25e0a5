//! Wire types of the ABPolicy gRPC API (`abpolicy.v1`), generated from `abpolicy/v1/policy.proto`,
//! and the domain types the server and the client use once a message has crossed the wire.
//!
//! - [`v1`]: generated messages, client and server stubs (only this crate and thin adapters see them).
//! - [`domain`]: plain data types: [`domain::PolicySpec`], [`domain::Observation`], [`domain::Chunk`].
//! - [`convert`]: `TryFrom` wire -> domain (structural checks) and `From` domain -> wire.
//! - [`error`]: [`ApiError`] and the one `From<ApiError> for tonic::Status` mapping to gRPC codes.
//! - [`jpeg`]: a structural JPEG verifier both ends run, so a cut or corrupt camera frame is refused.

pub mod convert;
pub mod domain;
pub mod error;
pub mod jpeg;

pub use error::ApiError;

/// Generated messages, client and server of `abpolicy.v1`.
#[allow(missing_docs, clippy::all, clippy::pedantic)] // generated code; the proto file documents every field
pub mod v1 {
    tonic::include_proto!("abpolicy.v1");
}

/// Encoded `FileDescriptorSet` of the API, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/abpolicy_descriptor.bin"));
