fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    // The configuration messages double as the partial JSON configuration
    // (the offline commands' `config`, `--config FILE`): a field absent in
    // JSON stays unset, exactly as on the wire, so the one merge over the
    // defaults (`freepush-config`) serves both.
    let mut builder = tonic_prost_build::configure();
    for message in [
        "Config",
        "RobotParams",
        "ObjectParams",
        "MpcSettings",
        "AdaptationSettings",
    ] {
        builder = builder.type_attribute(
            format!(".freepush.v1.{message}"),
            "#[derive(serde::Serialize, serde::Deserialize)] #[serde(default, deny_unknown_fields)]",
        );
    }
    builder = builder.type_attribute(".freepush.v1.LatencySummary", "#[derive(serde::Serialize)]");
    for (field, with) in [
        ("ObjectParams.friction_model", "friction_model"),
        ("MpcSettings.hessian", "hessian"),
        ("MpcSettings.linear_solver", "linear_solver"),
        ("MpcSettings.mode", "mpc_mode"),
    ] {
        builder = builder.field_attribute(
            format!(".freepush.v1.{field}"),
            format!("#[serde(with = \"crate::names::serde_{with}\")]"),
        );
    }
    builder
        .file_descriptor_set_path(out.join("freepush_descriptor.bin"))
        .compile_protos(&["freepush/v1/freepush.proto"], &["."])?;
    println!("cargo:rerun-if-changed=freepush/v1/freepush.proto");
    Ok(())
}
