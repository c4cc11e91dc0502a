//! Build steps of the server:
//! - rebuilds when a migration is added (`sqlx::migrate!` embeds `../migrations` at compile
//!   time);
//! - unpacks the Swagger UI files that `GET /docs` serves (`src/api/docs.rs`) from the release
//!   archive the `utoipa-swagger-ui-vendored` crate carries (a registry package, so nothing is
//!   downloaded from elsewhere) into `$OUT_DIR/swagger-ui/`, where `include_bytes!` finds them.

use std::io::Read;
use std::path::PathBuf;

/// The Swagger UI release inside the vendored archive, and the files taken from it.
const SWAGGER_UI_VERSION: &str = "5.32.6";
const SWAGGER_UI_FILES: &[&str] = &[
    "dist/swagger-ui-bundle.js",
    "dist/swagger-ui.css",
    "dist/favicon-32x32.png",
    "LICENSE",
    "NOTICE",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=../migrations");
    println!("cargo:rerun-if-changed=../migrations/postgres");
    println!("cargo:rerun-if-changed=build.rs");
    let out = PathBuf::from(std::env::var("OUT_DIR")?).join("swagger-ui");
    std::fs::create_dir_all(&out)?;
    let archive = std::io::Cursor::new(utoipa_swagger_ui_vendored::SWAGGER_UI_VENDORED);
    let mut zip = zip::ZipArchive::new(archive)?;
    for file in SWAGGER_UI_FILES {
        let name = format!("swagger-ui-{SWAGGER_UI_VERSION}/{file}");
        let mut entry = zip
            .by_name(&name)
            .map_err(|e| format!("{name} is not in the vendored Swagger UI archive: {e}"))?;
        let mut bytes = Vec::new();
        entry.read_to_end(&mut bytes)?;
        let base = file.rsplit('/').next().unwrap_or(file);
        std::fs::write(out.join(base), bytes)?;
    }
    println!("cargo:rustc-env=SWAGGER_UI_VERSION={SWAGGER_UI_VERSION}");
    Ok(())
}
