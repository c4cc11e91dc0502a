//! The learned matcher as the service and the CLI load it: the bundled model (compiled into the
//! binary from `model/weights/`), or a manifest file, or none.
//!
//! Every worker thread loads its own [`NetworkMatcher`] (ONNX Runtime's `Session::run` takes
//! `&mut self`); a model that cannot be loaded (e.g. the ONNX Runtime library is missing) leaves
//! the registrar classical, and the reason is reported to anyone asking for `network`.

use std::path::Path;

use model::registration::method::Method;
use model::registration::network::{Manifest, NetworkError, NetworkMatcher, NetworkModel};
use model::registration::pipeline::Registrar;

/// The bundled model's manifest (`model/weights/refine-roitr-v2-r2.json`) with its graphs
/// embedded (hashes checked when opened). It shares the encoder and coarse graphs of
/// `refine-roitr-v2` (the same weights; its refinement stage was distilled from v2's).
pub fn bundled_manifest() -> Result<Manifest, NetworkError> {
    Manifest::embedded(
        include_str!("../../model/weights/refine-roitr-v2-r2.json"),
        [
            (
                "encoder",
                include_bytes!("../../model/weights/refine-roitr-v2.encoder.onnx"),
            ),
            (
                "coarse",
                include_bytes!("../../model/weights/refine-roitr-v2.coarse.onnx"),
            ),
            (
                "fine",
                include_bytes!("../../model/weights/refine-roitr-v2-r2.fine.onnx"),
            ),
        ],
    )
}

/// Which network model to load: `"bundled"`, `"none"` (or empty), or a path to a manifest
/// `<name>.json` whose graphs lie next to it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    Bundled,
    None,
    File(std::path::PathBuf),
}

impl ModelSource {
    /// Parses the configuration / flag value.
    pub fn parse(s: &str) -> Self {
        match s.trim() {
            "bundled" => ModelSource::Bundled,
            "" | "none" => ModelSource::None,
            path => ModelSource::File(Path::new(path).to_path_buf()),
        }
    }
}

/// Network loading settings.
#[derive(Debug, Clone)]
pub struct NetworkSettings {
    pub source: ModelSource,
    /// Threads of the process-wide ONNX Runtime pool (see `model::registration::network::runtime::environment`).
    pub threads: usize,
    /// Encoded clouds kept per matcher.
    pub encoder_cache: usize,
    /// ONNX Runtime's CPU memory arena (`network.memory_arena`).
    pub memory_arena: bool,
}

/// Loads the network matcher (`Ok(None)` for [`ModelSource::None`]).
pub fn load_matcher(s: &NetworkSettings) -> Result<Option<NetworkMatcher>, NetworkError> {
    let manifest = match &s.source {
        ModelSource::None => return Ok(None),
        ModelSource::Bundled => bundled_manifest()?,
        ModelSource::File(p) => Manifest::load(p)?,
    };
    model::registration::network::runtime::set_memory_arena(s.memory_arena);
    let model = NetworkModel::from_manifest(manifest, s.threads)?;
    Ok(Some(
        NetworkMatcher::from_model(model).with_cache_capacity(s.encoder_cache),
    ))
}

/// The manifest `s` names, read without loading ONNX Runtime (`Ok(None)` for
/// [`ModelSource::None`]).
pub fn manifest(s: &NetworkSettings) -> Result<Option<Manifest>, NetworkError> {
    match &s.source {
        ModelSource::None => Ok(None),
        ModelSource::Bundled => bundled_manifest().map(Some),
        ModelSource::File(p) => Manifest::load(p).map(Some),
    }
}

/// A registrar for runs of one `method`: the network is loaded (and with it ONNX Runtime) only
/// when that method, with `auto` resolved by the model's manifest, uses it. Otherwise the
/// registrar is classical and says why the network was not loaded.
pub fn registrar_for(s: &NetworkSettings, method: Method) -> Registrar {
    let resolved = match method.concrete() {
        Some(m) => m,
        None => match manifest(s) {
            Ok(Some(m)) => m.default_method,
            // No model, or an unreadable one: `registrar` says why.
            Ok(None) | Err(_) => return registrar(s),
        },
    };
    if resolved.needs_network() {
        registrar(s)
    } else {
        Registrar::without_network(format!(
            "the network model is not loaded for method \"{method}\""
        ))
    }
}

/// A registrar with the configured network, or a classical one that remembers why not.
pub fn registrar(s: &NetworkSettings) -> Registrar {
    match load_matcher(s) {
        Ok(Some(m)) => Registrar::with_network(m),
        Ok(None) => Registrar::without_network("no network model is configured (model = \"none\")"),
        Err(e) => {
            tracing::warn!("network matcher unavailable, method \"auto\" is \"fpfh\": {e}");
            Registrar::without_network(e.to_string())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::registration::method::ResolvedMethod;

    #[test]
    fn bundled_manifest_is_valid_and_named() {
        let m = bundled_manifest().expect("the bundled manifest checks");
        assert!(m.embedded.is_some());
        for g in ["encoder", "coarse", "fine"] {
            // sha256 of the embedded bytes equals the manifest's.
            let bytes = m.read_graph(g).expect("embedded graph hashes match");
            assert!(bytes.len() > 1000, "{g}: {} bytes", bytes.len());
        }
    }

    #[test]
    fn model_source_parses() {
        assert_eq!(ModelSource::parse("bundled"), ModelSource::Bundled);
        assert_eq!(ModelSource::parse(""), ModelSource::None);
        assert_eq!(ModelSource::parse("none"), ModelSource::None);
        assert_eq!(
            ModelSource::parse("/x/m.json"),
            ModelSource::File("/x/m.json".into())
        );
    }

    #[test]
    fn missing_model_file_leaves_a_classical_registrar_that_says_why() {
        let r = registrar(&NetworkSettings {
            source: ModelSource::File("/nonexistent/m.json".into()),
            threads: 1,
            encoder_cache: 4,
            memory_arena: true,
        });
        assert_eq!(r.available(), vec![ResolvedMethod::Fpfh]);
        assert_eq!(r.resolve(Method::Auto).unwrap(), ResolvedMethod::Fpfh);
        let e = r.resolve(Method::Network).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/m.json"), "{e}");
    }

    #[test]
    fn the_fpfh_method_does_not_load_the_network() {
        let settings = NetworkSettings {
            source: ModelSource::Bundled,
            threads: 1,
            encoder_cache: 4,
            memory_arena: true,
        };
        let r = registrar_for(&settings, Method::Fpfh);
        assert!(r.network().is_none());
        let e = r.resolve(Method::Network).unwrap_err().to_string();
        assert!(e.contains("not loaded for method \"fpfh\""), "{e}");
        // The bundled manifest's default is read without ONNX Runtime.
        let m = manifest(&settings).unwrap().expect("bundled");
        assert!(m.default_method.needs_network());
    }
}
