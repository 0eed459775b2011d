//! Generated gRPC types of `freepush.v1` (`proto/freepush/v1/freepush.proto`),
//! shared by the server and the client. No solver is linked here.

pub mod v1 {
    tonic::include_proto!("freepush.v1");

    /// Encoded file descriptor set, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("freepush_descriptor");
}
