//! Generated gRPC types of `freepush.v1`.
