fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("freepush_descriptor.bin"))
        .compile_protos(&["freepush/v1/freepush.proto"], &["."])?;
    println!("cargo:rerun-if-changed=freepush/v1/freepush.proto");
    Ok(())
}
