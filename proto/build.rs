//! Generates the colabsfm.v1 messages and tonic service code. protoc: `$PROTOC` when set,
//! otherwise the binary shipped by the `protoc-bin-vendored` crate.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=colabsfm/v1/colabsfm.proto");
    println!("cargo:rerun-if-env-changed=PROTOC");
    if std::env::var_os("PROTOC").is_none() {
        let protoc = protoc_bin_vendored::protoc_bin_path()?;
        // SAFETY: build scripts are single-threaded; the variable is read by protoc invocation.
        unsafe { std::env::set_var("PROTOC", protoc) };
    }
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("colabsfm_v1_descriptor.bin"))
        .type_attribute(
            ".colabsfm.v1",
            "#[derive(serde::Serialize, schemars::JsonSchema)]",
        )
        // Label maps as BTreeMap: sorted, so JSON and comparisons are deterministic.
        .btree_map(".colabsfm.v1")
        .compile_protos(&["colabsfm/v1/colabsfm.proto"], &["."])?;
    Ok(())
}
