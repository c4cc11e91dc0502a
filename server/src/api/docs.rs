//! `GET /docs`: Swagger UI on the server's own REST contract (`/openapi.json`), for trying the
//! API in a browser. The page and its start-up script are this project's (`server/docs/`);
//! Swagger UI's bundle, stylesheet, icon, licence and notice come from its release archive,
//! unpacked by `build.rs` from a crates.io package and compiled into the binary, so nothing is
//! fetched from elsewhere at build or run time. Served without a key, under a content security
//! policy that lets the page talk to this server only (Swagger UI needs inline styles).
//!
//! Swagger UI's files are served under a path naming its version and cached for a year; the
//! page itself is revalidated, so an upgrade of the binary is seen at once.

use std::sync::LazyLock;

use axum::response::Response;
use axum::routing::get;
use axum::Router;

use super::console::static_asset;

/// The Swagger UI release compiled in (set by `build.rs`).
pub const SWAGGER_UI_VERSION: &str = env!("SWAGGER_UI_VERSION");

const INDEX_TEMPLATE: &str = include_str!("../../docs/index.html");
const INIT_JS: &str = include_str!("../../docs/init.js");

macro_rules! swagger_file {
    ($name:literal) => {
        include_bytes!(concat!(env!("OUT_DIR"), "/swagger-ui/", $name))
    };
}
const BUNDLE_JS: &[u8] = swagger_file!("swagger-ui-bundle.js");
const CSS: &[u8] = swagger_file!("swagger-ui.css");
const FAVICON: &[u8] = swagger_file!("favicon-32x32.png");
const LICENSE: &[u8] = swagger_file!("LICENSE");
const NOTICE: &[u8] = swagger_file!("NOTICE");

static INDEX_HTML: LazyLock<String> =
    LazyLock::new(|| INDEX_TEMPLATE.replace("@VERSION@", SWAGGER_UI_VERSION));

const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
                   connect-src 'self'; img-src 'self' data:; font-src 'self' data:; \
                   frame-ancestors 'none'; base-uri 'none'; form-action 'none'";
const VERSIONED: &str = "public, max-age=31536000, immutable";

/// Swagger UI's files: name under the versioned path, bytes, content type.
const SWAGGER_FILES: &[(&str, &[u8], &str)] = &[
    (
        "swagger-ui-bundle.js",
        BUNDLE_JS,
        "text/javascript; charset=utf-8",
    ),
    ("swagger-ui.css", CSS, "text/css; charset=utf-8"),
    ("favicon-32x32.png", FAVICON, "image/png"),
    ("LICENSE", LICENSE, "text/plain; charset=utf-8"),
    ("NOTICE", NOTICE, "text/plain; charset=utf-8"),
];

/// The docs routes (no state).
pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    let index = || async { page(INDEX_HTML.as_bytes(), "text/html; charset=utf-8") };
    let router = Router::new()
        .route("/docs", get(index))
        .route("/docs/", get(index))
        .route(
            "/docs/init.js",
            get(|| async { page(INIT_JS.as_bytes(), "text/javascript; charset=utf-8") }),
        );
    SWAGGER_FILES
        .iter()
        .fold(router, |router, &(name, body, content_type)| {
            router.route(
                &format!("/docs/swagger-ui/{SWAGGER_UI_VERSION}/{name}"),
                get(move || async move { static_asset(body, content_type, CSP, VERSIONED) }),
            )
        })
}

fn page(body: &'static [u8], content_type: &'static str) -> Response {
    static_asset(body, content_type, CSP, "no-cache")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_loads_swagger_ui_from_this_server_on_its_own_contract() {
        let html = INDEX_HTML.as_str();
        assert!(!html.contains("@VERSION@"));
        let base = format!("/docs/swagger-ui/{SWAGGER_UI_VERSION}/");
        for file in ["swagger-ui-bundle.js", "swagger-ui.css"] {
            assert!(html.contains(&format!("{base}{file}")), "{file}");
        }
        assert!(INIT_JS.contains(r#"url: "/openapi.json""#));
        assert!(INIT_JS.contains("validatorUrl: null"));
        for text in [html, INIT_JS] {
            assert!(!text.contains("http://") && !text.contains("https://"));
        }
        assert!(BUNDLE_JS.len() > 100_000 && CSS.len() > 10_000);
        assert!(String::from_utf8_lossy(LICENSE).contains("Apache License"));
    }
}
