//! The capsubot.v1 gRPC API: messages, server trait and client, generated at build time, and
//! their conversions from and to the core's types.
#![allow(clippy::all, missing_debug_implementations, rust_2018_idioms)]

pub mod codec;
pub mod convert;

pub mod v1 {
    tonic::include_proto!("capsubot.v1");

    /// Encoded FileDescriptorSet of capsubot.v1, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("capsubot_descriptor");
}
