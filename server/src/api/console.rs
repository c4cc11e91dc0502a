//! The operator console: a static page (`server/console/`: `index.html`, `app.js`,
//! `app.css`, written by hand, no third-party code) compiled into the binary and served at
//! `GET /console`. It holds no data: in the browser it calls the `/v1` REST routes with the key
//! typed at sign-in, sent only in the `authorization` header. The pages are served without a
//! key, under a content security policy that lets them talk to this server only.

use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

const INDEX_HTML: &str = include_str!("../../console/index.html");
const APP_JS: &str = include_str!("../../console/app.js");
const APP_CSS: &str = include_str!("../../console/app.css");

/// Scripts, styles, connections and images from this origin only; no framing.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; \
                   img-src 'self' data:; frame-ancestors 'none'; base-uri 'none'; form-action 'none'";

/// The console's routes (no state).
pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route(
            "/console",
            get(|| async { asset(INDEX_HTML, "text/html; charset=utf-8") }),
        )
        .route(
            "/console/",
            get(|| async { asset(INDEX_HTML, "text/html; charset=utf-8") }),
        )
        .route(
            "/console/app.js",
            get(|| async { asset(APP_JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/console/app.css",
            get(|| async { asset(APP_CSS, "text/css; charset=utf-8") }),
        )
}

fn asset(body: &'static str, content_type: &'static str) -> Response {
    // The pages change with the binary only; revalidate so an upgrade is seen at once.
    static_asset(body.as_bytes(), content_type, CSP, "no-cache")
}

/// A static file compiled into the binary, with its content type, content security policy
/// and cache policy, never sniffed and sending no referrer.
pub(crate) fn static_asset(
    body: &'static [u8],
    content_type: &'static str,
    csp: &'static str,
    cache_control: &'static str,
) -> Response {
    let mut r = body.into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(csp),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static(cache_control),
    );
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_loads_only_its_own_assets() {
        assert!(INDEX_HTML.contains(r#"src="/console/app.js""#));
        assert!(INDEX_HTML.contains(r#"href="/console/app.css""#));
        // No address of another origin (the SVG namespace is a name, not a fetch).
        for text in [INDEX_HTML, APP_JS, APP_CSS] {
            let other = text.replace("http://www.w3.org/2000/svg", "");
            assert!(!other.contains("http://") && !other.contains("https://"));
        }
        // The key goes in a header, never in a URL.
        assert!(APP_JS.contains("authorization: `Bearer ${state.key}`"));
        assert!(!APP_JS.contains("key=") && !APP_JS.contains("?key"));
    }
}
