//! Compiles the committed protos under `proto/` (the Open Inference Protocol's
//! `inference.GRPCInferenceService` and `phaseshift.v1`) into the gRPC server and client code of
//! `src/server/grpc/`, with the protoc of the `protoc-bin-vendored` crate: nothing is downloaded
//! or installed at build time.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["proto/inference/open_inference_grpc.proto", "proto/phaseshift/v1/phaseshift.proto"];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    tonic_prost_build::configure().compile_with_config(config, &protos, &["proto"])?;
    Ok(())
}
