//! Wire types of the ABPolicy gRPC API (`abpolicy.v1`), generated from `abpolicy/v1/policy.proto`.
//!
//! This is the only crate that sees generated types; conversions between them and the domain types
//! of the server and client live here with their errors.

/// Generated messages, client and server of `abpolicy.v1`.
#[allow(missing_docs, clippy::all, clippy::pedantic)] // generated code; the proto file documents every field
pub mod v1 {
    tonic::include_proto!("abpolicy.v1");
}

/// Encoded `FileDescriptorSet` of the API, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/abpolicy_descriptor.bin"));
