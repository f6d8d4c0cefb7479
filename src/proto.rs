//! Generated protobuf and tonic code for `proto/seeq/v1`.

#[allow(clippy::all, clippy::pedantic, missing_docs)]
pub mod v1 {
    tonic::include_proto!("seeq.v1");
}

/// Encoded descriptors of every seeq proto, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("seeq_descriptor");
