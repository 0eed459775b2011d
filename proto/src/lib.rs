//! Generated gRPC types of `freepush.v1` (`proto/freepush/v1/freepush.proto`),
//! shared by the server and the clients, with the short names of their
//! enum values and the one latency summary everybody reports. No solver is
//! linked here.

pub mod latency;
pub mod names;

pub mod v1 {
    tonic::include_proto!("freepush.v1");

    /// Encoded file descriptor set, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("freepush_descriptor");
}
