//! REST front end (axum). JSON bodies mirror the `colabsfm.v1` messages field for field.
//! Every API route below is served under `/v1` (`/v1/maps`, …) and at the same path without
//! the prefix; `/healthz`, `/readyz` and `/metrics` only without it.
//!
//! | route | |
//! |---|---|
//! | `POST /maps` | upload: raw body (`?format=ply|colmap|packed&name=..&auto_merge=bool&labels=k=v&geo=lat,lon,h,acc`, format detected when absent) or multipart (`name`, `format`, `auto_merge` fields; one `file`, or the COLMAP files `cameras.bin`/`images.bin`/`points3D.bin` or `.txt`) → `Map` |
//! | `GET /maps`, `GET /maps/{id}`, `DELETE /maps/{id}` | `ListMapsResponse`, `Map`, `DeleteMapResponse` |
//! | `GET /maps/{id}/points.ply` | the stored geometry as binary PLY |
//! | `GET /maps/{id}/colmap?frame=component\|map&format=bin\|txt` | the stored geometry as a COLMAP model (tar), by default in its component's frame |
//! | `POST /register` | JSON `{source_map_id, target_map_id, mode?, method?, async?}` or multipart with `source` and `target` files; query `mode`, `method`, `async` → `RegisterResponse` (202 when not finished) |
//! | `GET /registrations/{id}`, `GET /jobs/{id}` | `Registration`, `Job` |
//! | `GET /jobs?state=&map_id=&tenant=&page_size=&page_token=` | `ListJobsResponse`: the job queue, newest first |
//! | `GET /graph?tenant=` | `GetGraphResponse` |
//! | `GET /graph/events` | the key's tenant's `GraphEvent`s (as `WatchGraph`) as server-sent events |
//! | `GET /graph/components/{id}/merged.ply` | every map of the component in its frame |
//! | `GET /openapi.json` | the REST contract, OpenAPI 3.1 ([`crate::api::openapi`]; no key) |
//! | `GET /console` | the operator console (static page, [`crate::api::console`]) |
//! | `GET /docs` | Swagger UI on `/openapi.json` ([`crate::api::docs`]) |
//! | `GET /healthz`, `GET /readyz`, `GET /metrics` | liveness, readiness, Prometheus (no key needed) |
//!
//! Only geometry is kept from uploads: image names, keypoints and descriptors are never stored.

use std::time::Duration;

use axum::body::Body;
use axum::extract::{
    DefaultBodyLimit, FromRequest, FromRequestParts, Multipart, Path, Query, Request, State,
};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use colabsfm_proto::v1 as pb;
use serde::de::DeserializeOwned;
use serde::Deserialize;
use tokio_stream::StreamExt;

use crate::app::{
    parse_bool, parse_device_frame, parse_geo, parse_labels, upload_too_large, App, BodySize,
    Labels, RegisterInput, Side, UploadInput,
};
use crate::domain::Principal;
use crate::error::ApiError;
use crate::ingest::{self, UploadData, UploadFormat};

/// The CORS layer of `http.cors_allowed_origins` (validated at load), `None` when it is
/// empty. Browsers may send the key (`authorization`), `content-type` and `idempotency-key`,
/// and read `retry-after` and `x-request-id`; a preflight is cached for 10 minutes.
fn cors(config: &crate::config::HttpConfig) -> Option<tower_http::cors::CorsLayer> {
    cors_for(config, false)
}

/// [`cors`] for the gRPC routes, whose browser clients speak gRPC-Web: they may also send
/// `x-grpc-web`, `x-user-agent` and `grpc-timeout`, and read `grpc-status` and `grpc-message`.
pub fn grpc_web_cors(config: &crate::config::HttpConfig) -> Option<tower_http::cors::CorsLayer> {
    cors_for(config, true)
}

fn cors_for(
    config: &crate::config::HttpConfig,
    grpc_web: bool,
) -> Option<tower_http::cors::CorsLayer> {
    use tower_http::cors::{AllowOrigin, CorsLayer};
    let origins = &config.cors_allowed_origins;
    if origins.is_empty() {
        return None;
    }
    let allow = if origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        AllowOrigin::list(origins.iter().filter_map(|o| o.parse().ok()))
    };
    Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods(ALLOWED_METHODS)
            .allow_headers(allowed_headers(grpc_web))
            .expose_headers(
                [
                    header::RETRY_AFTER,
                    header::HeaderName::from_static("x-request-id"),
                ]
                .into_iter()
                .chain(
                    ["grpc-status", "grpc-message"]
                        .into_iter()
                        .filter(|_| grpc_web)
                        .map(header::HeaderName::from_static),
                )
                .collect::<Vec<_>>(),
            )
            .max_age(std::time::Duration::from_secs(600)),
    )
}

/// The methods a browser may use across origins.
const ALLOWED_METHODS: [axum::http::Method; 4] = [
    axum::http::Method::GET,
    axum::http::Method::POST,
    axum::http::Method::PATCH,
    axum::http::Method::DELETE,
];

/// The request headers a browser may send across origins ([`cors`], [`grpc_web_cors`]).
fn allowed_headers(grpc_web: bool) -> Vec<header::HeaderName> {
    [
        header::AUTHORIZATION,
        header::CONTENT_TYPE,
        header::HeaderName::from_static("idempotency-key"),
    ]
    .into_iter()
    .chain(
        ["x-grpc-web", "x-user-agent", "grpc-timeout"]
            .into_iter()
            .filter(|_| grpc_web)
            .map(header::HeaderName::from_static),
    )
    .collect()
}

/// With `http.cors_allowed_origins` set, a CORS preflight that the layer would not allow (an
/// origin not listed, a method or a header not allowed) is 403 in the problem shape naming
/// what was refused, instead of an empty answer without the allow headers.
fn preflight_refusal(
    config: &crate::config::HttpConfig,
    grpc_web: bool,
    req: &axum::http::Request<Body>,
) -> Option<Response> {
    let origins = &config.cors_allowed_origins;
    let h = req.headers();
    if origins.is_empty() || req.method() != axum::http::Method::OPTIONS {
        return None;
    }
    let origin = h.get(header::ORIGIN)?.to_str().unwrap_or("");
    let asked = h.get(header::ACCESS_CONTROL_REQUEST_METHOD)?;
    let refuse = |what: String| {
        Some(crate::error::problem_response(
            StatusCode::FORBIDDEN,
            "cors_refused",
            &format!("CORS preflight refused: {what}"),
        ))
    };
    if !origins.iter().any(|o| o == "*" || o == origin) {
        return refuse(format!(
            "origin {origin:?} is not in http.cors_allowed_origins"
        ));
    }
    let method = asked.to_str().unwrap_or("");
    if !ALLOWED_METHODS.iter().any(|m| m.as_str() == method) {
        return refuse(format!(
            "method {method:?} is not allowed (GET, POST, PATCH, DELETE)"
        ));
    }
    let allowed = allowed_headers(grpc_web);
    let requested = h
        .get(header::ACCESS_CONTROL_REQUEST_HEADERS)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    for name in requested
        .split(',')
        .map(str::trim)
        .filter(|n| !n.is_empty())
    {
        if !allowed
            .iter()
            .any(|a| a.as_str().eq_ignore_ascii_case(name))
        {
            return refuse(format!(
                "header {name:?} is not allowed ({})",
                allowed
                    .iter()
                    .map(|a| a.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
    }
    None
}

/// [`preflight_refusal`] as middleware; the state's flag says whether the routes are gRPC-Web.
pub async fn refuse_preflight(
    axum::extract::State((app, grpc_web)): axum::extract::State<(App, bool)>,
    req: axum::http::Request<Body>,
    next: axum::middleware::Next,
) -> Response {
    match preflight_refusal(&app.config.http, grpc_web, &req) {
        Some(refusal) => refusal,
        None => next.run(req).await,
    }
}

/// The REST routes (state applied), with CORS when `http.cors_allowed_origins` names origins.
/// The API is served under `/v1` and, unchanged, at the unversioned paths it had before the
/// prefix; the probes and metrics are unversioned only.
pub fn router(app: App) -> Router {
    let cors = cors(&app.config.http);
    let api: Router<App> = Router::new()
        .route("/maps", post(upload).get(list_maps))
        .route(
            "/maps/{id}",
            get(get_map).delete(delete_map).patch(update_map),
        )
        .route("/maps/{id}/points.ply", get(map_ply))
        .route("/maps/{id}/colmap", get(map_colmap))
        .route("/register", post(register))
        .route("/registrations/{id}", get(get_registration))
        .route("/jobs", get(list_jobs))
        .route("/jobs/{id}", get(get_job))
        .route("/graph", get(graph))
        .route("/graph/events", get(graph_events))
        .route("/graph/components/{id}/merged.ply", get(merged_ply));
    Router::new()
        .nest("/v1", api.clone())
        .merge(api)
        .merge(crate::api::console::routes())
        .merge(crate::api::docs::routes())
        .route("/openapi.json", get(openapi))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::disable())
        .layer(axum::middleware::from_fn_with_state(
            app.clone(),
            crate::api::drain::drain_after_error,
        ))
        .layer(tower::util::option_layer(cors))
        .layer(axum::middleware::from_fn_with_state(
            (app.clone(), false),
            refuse_preflight,
        ))
        .with_state(app)
}

/// A method the path does not take: 405 in the problem-details shape of every error.
async fn method_not_allowed(method: axum::http::Method, uri: axum::http::Uri) -> Response {
    crate::error::problem_response(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        &format!(
            "{method} is not a method of {} (see GET /openapi.json)",
            uri.path().chars().take(128).collect::<String>()
        ),
    )
}

async fn principal(app: &App, headers: &HeaderMap) -> Result<Principal, ApiError> {
    let h = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    app.authenticate(h).await
}

fn parse_format(v: Option<&str>) -> Result<Option<UploadFormat>, ApiError> {
    match v.filter(|s| !s.is_empty()) {
        None => Ok(None),
        Some(s) => UploadFormat::from_name(s).map(Some).ok_or_else(|| {
            ApiError::InvalidArgument(format!("unknown format {s:?} (ply, colmap, packed)"))
        }),
    }
}

/// The query string as `T`; a malformed one is the JSON 400 of every other error (axum's own
/// rejection is plain text).
struct QueryArgs<T>(T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for QueryArgs<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        Query::<T>::from_request_parts(parts, state)
            .await
            .map(|Query(q)| QueryArgs(q))
            .map_err(|e| ApiError::InvalidArgument(format!("query string: {}", e.body_text())))
    }
}

/// A route that takes no query parameters: any is refused, named (a misspelt parameter must
/// not be ignored silently).
struct NoQuery;

impl<S: Send + Sync> FromRequestParts<S> for NoQuery {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, ApiError> {
        let Some(q) = parts.uri.query().filter(|q| !q.is_empty()) else {
            return Ok(NoQuery);
        };
        let first = q.split('&').next().unwrap_or(q);
        let name = first.split('=').next().unwrap_or(first);
        Err(ApiError::InvalidArgument(format!(
            "query string: unknown parameter {:?}: this route takes none",
            name.chars().take(64).collect::<String>()
        )))
    }
}

/// The id in the path; one that is not valid UTF-8 is the JSON 400 of every other error.
struct PathId(String);

impl<S: Send + Sync> FromRequestParts<S> for PathId {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        Path::<String>::from_request_parts(parts, state)
            .await
            .map(|Path(id)| PathId(id))
            .map_err(|e| ApiError::InvalidArgument(format!("path: {}", e.body_text())))
    }
}

/// Reads a whole body of at most `limit` bytes; a longer one is `too_large(got, limit)`.
async fn read_body(
    body: Body,
    limit: u64,
    too_large: impl FnOnce(BodySize, u64) -> ApiError,
) -> Result<Vec<u8>, ApiError> {
    // The 413 names a declared length as the body's size. The body is still read up to the
    // limit (and the rest drained after the answer), so a client writing it all first reads
    // the 413 instead of a broken pipe.
    let declared = axum::body::HttpBody::size_hint(&body).exact();
    let mut stream = body.into_data_stream();
    let mut out = Vec::new();
    while let Some(chunk) = stream.next().await {
        let chunk =
            chunk.map_err(|e| crate::api::drain::body_error(&e, "cannot read the request body"))?;
        let got = (out.len() + chunk.len()) as u64;
        if got > limit {
            // The rest of the body is read after the error by `drain::drain_after_error`.
            let size = declared.map_or(BodySize::AtLeast(got), BodySize::Declared);
            return Err(too_large(size, limit));
        }
        out.extend_from_slice(&chunk);
    }
    Ok(out)
}

/// A JSON request body (`what` names it in the 413), at most `limits.max_json_bytes`, read
/// under `limits.request_timeout_s`.
async fn read_json_body(app: &App, body: Body, what: &str) -> Result<Vec<u8>, ApiError> {
    with_timeout(
        app,
        read_body(body, app.config.limits.max_json_bytes, |size, limit| {
            ApiError::TooLarge(format!(
                "{what} body of {size} exceeds limits.max_json_bytes = {limit}"
            ))
        }),
    )
    .await
}

#[derive(Default)]
struct Form {
    fields: Vec<(String, String)>,
    files: Vec<(String, Option<String>, Vec<u8>)>,
}

impl Form {
    fn field(&self, name: &str) -> Option<&str> {
        self.fields
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }
}

/// The form fields the routes read as text, at any length.
const TEXT_FIELDS: [&str; 17] = [
    "name",
    "format",
    "auto_merge",
    "up",
    "metric",
    "up_accuracy_deg",
    "scale_accuracy",
    "mode",
    "method",
    "source_up",
    "source_metric",
    "source_up_accuracy_deg",
    "source_scale_accuracy",
    "target_up",
    "target_metric",
    "target_up_accuracy_deg",
    "target_scale_accuracy",
];

/// Reads a multipart form, counting every byte against `limit`.
async fn read_form(mut mp: Multipart, limit: u64) -> Result<Form, ApiError> {
    let mut form = Form::default();
    let mut total: u64 = 0;
    while let Some(mut field) = mp
        .next_field()
        .await
        .map_err(|e| crate::api::drain::body_error(&e, "bad multipart body"))?
    {
        let name = field.name().unwrap_or_default().to_string();
        let file_name = field.file_name().map(str::to_string);
        let mut data = Vec::new();
        while let Some(chunk) = field
            .chunk()
            .await
            .map_err(|e| crate::api::drain::body_error(&e, "bad multipart body"))?
        {
            total += chunk.len() as u64;
            if total > limit {
                // The rest of the body is read after the error by `drain::drain_after_error`.
                return Err(upload_too_large(BodySize::AtLeast(total), limit));
            }
            data.extend_from_slice(&chunk);
        }
        // A part without a file name is a text field when it is small or one of the fields
        // the routes read (a long `name` is then refused by its check, never taken as data).
        let text_field =
            file_name.is_none() && (data.len() <= 4096 || TEXT_FIELDS.contains(&name.as_str()));
        if !text_field {
            form.files.push((name, file_name, data));
        } else {
            let text = String::from_utf8(data).map_err(|_| {
                ApiError::InvalidArgument(format!("form field {name:?} is not UTF-8"))
            })?;
            form.fields.push((name, text));
        }
    }
    Ok(form)
}

fn is_multipart(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("multipart/form-data"))
}

fn is_protobuf(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| {
            v.starts_with("application/x-protobuf") || v.starts_with("application/protobuf")
        })
}

async fn with_timeout<T>(
    app: &App,
    fut: impl std::future::Future<Output = Result<T, ApiError>>,
) -> Result<T, ApiError> {
    let secs = app.config.limits.request_timeout_s;
    tokio::time::timeout(Duration::from_secs_f64(secs), fut)
        .await
        .map_err(|_| {
            ApiError::Timeout(format!(
                "request took longer than limits.request_timeout_s = {secs} s"
            ))
        })?
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct UploadQuery {
    name: Option<String>,
    format: Option<String>,
    auto_merge: Option<String>,
    /// `k=v,k2=v2`.
    labels: Option<String>,
    /// `latitude,longitude,height_m,accuracy_m`.
    geo: Option<String>,
    /// The device frame: `x,y,z` of the up direction in the map's frame.
    up: Option<String>,
    /// `true`: the map's units are metres.
    metric: Option<String>,
    up_accuracy_deg: Option<String>,
    scale_accuracy: Option<String>,
}

impl UploadQuery {
    /// The device frame of the query, with form fields (multipart) taking precedence.
    fn device_frame(
        &self,
        field: impl Fn(&str) -> Option<String>,
    ) -> Result<Option<pb::DeviceFrame>, ApiError> {
        let pick = |name: &str, q: &Option<String>| field(name).or_else(|| q.clone());
        parse_device_frame(
            pick("up", &self.up).as_deref(),
            pick("metric", &self.metric).as_deref(),
            pick("up_accuracy_deg", &self.up_accuracy_deg).as_deref(),
            pick("scale_accuracy", &self.scale_accuracy).as_deref(),
        )
    }
}

/// Turns the files of a form into upload data: a single `file` (or any one file), or COLMAP files.
fn form_upload(
    files: Vec<(String, Option<String>, Vec<u8>)>,
    format: Option<UploadFormat>,
) -> Result<UploadData, ApiError> {
    let colmap: Vec<(String, Vec<u8>)> = files
        .iter()
        .filter_map(|(n, f, d)| {
            let name = f.clone().unwrap_or_else(|| n.clone());
            let base = name.rsplit('/').next().unwrap_or(&name).to_string();
            model::sfm::formats::colmap::is_model_file_name(&base).then(|| (base, d.clone()))
        })
        .collect();
    if !colmap.is_empty() {
        return Ok(UploadData::ColmapFiles(colmap));
    }
    let mut files = files;
    match files.len() {
        0 => Err(ApiError::InvalidArgument(
            "multipart upload has no file".into(),
        )),
        1 => Ok(UploadData::Bytes {
            format,
            data: files.remove(0).2,
        }),
        _ => {
            let pos = files
                .iter()
                .position(|(n, _, _)| n == "file")
                .ok_or_else(|| {
                    ApiError::InvalidArgument(
                        "several files but none named 'file' and no COLMAP model files".into(),
                    )
                })?;
            Ok(UploadData::Bytes {
                format,
                data: files.swap_remove(pos).2,
            })
        }
    }
}

/// What a multipart upload carries besides its data: name, `auto_merge`, device frame.
pub struct FormMeta {
    pub name: String,
    pub auto_merge: Option<bool>,
    pub device_frame: Option<pb::DeviceFrame>,
}

/// A multipart upload's name, `auto_merge`, device frame and data (form fields over query
/// arguments).
async fn multipart_upload(
    req: Request,
    limit: u64,
    q: &UploadQuery,
) -> Result<(FormMeta, UploadData), ApiError> {
    let mp = Multipart::from_request(req, &())
        .await
        .map_err(|e| ApiError::InvalidArgument(format!("bad multipart request: {e}")))?;
    let form = read_form(mp, limit).await?;
    let format = parse_format(form.field("format").or(q.format.as_deref()))?;
    let name = form
        .field("name")
        .map(str::to_string)
        .or(q.name.clone())
        .unwrap_or_default();
    let auto_merge = parse_bool(
        form.field("auto_merge").or(q.auto_merge.as_deref()),
        "auto_merge",
    )?;
    let device_frame = q.device_frame(|k| form.field(k).map(str::to_string))?;
    let data = form_upload(form.files, format)?;
    Ok((
        FormMeta {
            name,
            auto_merge,
            device_frame,
        },
        data,
    ))
}

/// The decoders of REST bodies without a server, for fuzzing (`server/fuzz`) and tests: what
/// `POST /maps` makes of a multipart body, and `POST /register` of its JSON body.
pub mod decode {
    use super::*;

    /// A multipart `POST /maps` body under `content_type` (with its boundary), `limit` bytes at
    /// most: its name, `auto_merge`, device frame and upload data.
    pub async fn multipart_upload(
        content_type: &str,
        body: Vec<u8>,
        limit: u64,
    ) -> Result<(FormMeta, UploadData), ApiError> {
        let req = Request::builder()
            .method("POST")
            .uri("/maps")
            .header(header::CONTENT_TYPE, content_type)
            .body(axum::body::Body::from(body))
            .map_err(|e| ApiError::InvalidArgument(format!("bad request: {e}")))?;
        super::multipart_upload(req, limit, &UploadQuery::default()).await
    }

    /// A `POST /register` JSON body.
    pub fn register_json(body: &[u8]) -> Result<RegisterInput, ApiError> {
        super::register_json(body, RegisterQuery::default(), None)
    }
}

async fn upload(
    State(app): State<App>,
    QueryArgs(q): QueryArgs<UploadQuery>,
    req: Request,
) -> Result<Response, ApiError> {
    let p = principal(&app, req.headers()).await?;
    let _slot = app.upload_slot(&p.tenant_id)?;
    let idempotency_key = req
        .headers()
        .get("idempotency-key")
        .map(|v| {
            v.to_str().map(str::to_string).map_err(|_| {
                ApiError::InvalidArgument("Idempotency-Key must be printable ASCII".into())
            })
        })
        .transpose()?;
    let labels = parse_labels(q.labels.as_deref().unwrap_or(""))?;
    let geo = parse_geo(q.geo.as_deref().unwrap_or(""))?;
    let limit = app.config.limits.max_upload_bytes;
    let app2 = app.clone();
    let input = with_timeout(&app, async move {
        if is_multipart(req.headers()) {
            let (meta, data) = multipart_upload(req, limit, &q).await?;
            Ok(UploadInput {
                name: meta.name,
                data,
                auto_merge: meta.auto_merge,
                idempotency_key,
                labels,
                geo,
                device_frame: meta.device_frame,
            })
        } else {
            let proto = is_protobuf(req.headers());
            let data = read_body(req.into_body(), limit, upload_too_large).await?;
            let format = if proto {
                Some(UploadFormat::Packed)
            } else {
                parse_format(q.format.as_deref())?
            };
            Ok(UploadInput {
                name: q.name.clone().unwrap_or_default(),
                data: UploadData::Bytes { format, data },
                auto_merge: parse_bool(q.auto_merge.as_deref(), "auto_merge")?,
                idempotency_key,
                labels,
                geo,
                device_frame: q.device_frame(|_| None)?,
            })
        }
    })
    .await?;
    let map = app2.upload(&p, input).await?;
    Ok((StatusCode::CREATED, Json(map)).into_response())
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    page_size: Option<i32>,
    page_token: Option<String>,
    /// Only maps carrying all of these labels, `k=v,k2=v2`.
    labels: Option<String>,
}

async fn list_maps(
    State(app): State<App>,
    headers: HeaderMap,
    QueryArgs(q): QueryArgs<ListQuery>,
) -> Result<Json<pb::ListMapsResponse>, ApiError> {
    let p = principal(&app, &headers).await?;
    let req = pb::ListMapsRequest {
        page_size: q.page_size.unwrap_or(0),
        page_token: q.page_token.unwrap_or_default(),
        labels: parse_labels(q.labels.as_deref().unwrap_or(""))?,
    };
    Ok(Json(app.list_maps(&p, &req).await?))
}

async fn get_map(
    State(app): State<App>,
    headers: HeaderMap,
    PathId(id): PathId,
    _: NoQuery,
) -> Result<Json<pb::Map>, ApiError> {
    let p = principal(&app, &headers).await?;
    Ok(Json(app.get_map(&p, &id).await?))
}

async fn delete_map(
    State(app): State<App>,
    headers: HeaderMap,
    PathId(id): PathId,
    _: NoQuery,
) -> Result<Json<pb::DeleteMapResponse>, ApiError> {
    let p = principal(&app, &headers).await?;
    Ok(Json(app.delete_map(&p, &id).await?))
}

/// `PATCH /maps/{id}` body: absent fields stay as they are.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct UpdateBody {
    name: Option<String>,
    /// Replaces all labels.
    labels: Option<Labels>,
    /// Sets the device frame (`{"up": [x, y, z], "metric": bool, "up_accuracy_deg": n,
    /// "scale_accuracy": n}`); `null` removes it; absent: unchanged.
    #[serde(default, deserialize_with = "present")]
    device_frame: Option<Option<FrameBody>>,
}

/// A device frame in a JSON body.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameBody {
    up: [f64; 3],
    #[serde(default)]
    metric: bool,
    #[serde(default)]
    up_accuracy_deg: f64,
    #[serde(default)]
    scale_accuracy: f64,
}

impl FrameBody {
    fn to_pb(&self) -> pb::DeviceFrame {
        pb::DeviceFrame {
            up: Some(pb::Vec3 {
                x: self.up[0],
                y: self.up[1],
                z: self.up[2],
            }),
            metric: self.metric,
            up_accuracy_deg: self.up_accuracy_deg,
            scale_accuracy: self.scale_accuracy,
        }
    }
}

/// A field that is present (`null` included) deserialises as `Some(...)`.
fn present<'de, D, T>(d: D) -> Result<Option<Option<T>>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    Option::<T>::deserialize(d).map(Some)
}

async fn update_map(
    State(app): State<App>,
    PathId(id): PathId,
    _: NoQuery,
    req: Request,
) -> Result<Json<pb::Map>, ApiError> {
    let p = principal(&app, req.headers()).await?;
    let body = read_json_body(&app, req.into_body(), "update").await?;
    let u: UpdateBody = json_object(&body).map_err(|e| {
        ApiError::InvalidArgument(format!(
            "PATCH /maps/{{id}} takes {{\"name\": string, \"labels\": {{key: value}}, \
             \"device_frame\": {{\"up\": [x, y, z], \"metric\": bool}} or null}}: {e}"
        ))
    })?;
    let req = pb::UpdateMapRequest {
        id,
        name: u.name,
        labels: u.labels.map(|values| pb::Labels { values }),
        device_frame: u
            .device_frame
            .as_ref()
            .and_then(|f| f.as_ref().map(FrameBody::to_pb)),
        clear_device_frame: matches!(u.device_frame, Some(None)),
    };
    Ok(Json(app.update_map(&p, &req).await?))
}

fn ply_response(bytes: Vec<u8>, name: &str) -> Response {
    (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
        ],
        bytes,
    )
        .into_response()
}

async fn map_ply(
    State(app): State<App>,
    headers: HeaderMap,
    PathId(id): PathId,
    _: NoQuery,
) -> Result<Response, ApiError> {
    let p = principal(&app, &headers).await?;
    Ok(ply_response(app.map_ply(&p, &id).await?, "points.ply"))
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ColmapQuery {
    frame: Option<String>,
    format: Option<String>,
}

/// `GET /maps/{id}/colmap?frame=component|map&format=bin|txt`: the map's geometry as a COLMAP
/// model in a tar (`AppState::map_colmap`); by default in its component's frame, binary.
async fn map_colmap(
    State(app): State<App>,
    headers: HeaderMap,
    PathId(id): PathId,
    QueryArgs(q): QueryArgs<ColmapQuery>,
) -> Result<Response, ApiError> {
    use crate::app::{ExportEncoding, ExportFrame};
    let frame = match q.frame.as_deref() {
        None | Some("") | Some("component") => ExportFrame::Component,
        Some("map") => ExportFrame::Map,
        Some(other) => {
            return Err(ApiError::InvalidArgument(format!(
                "frame={other:?}: expected component or map"
            )))
        }
    };
    let encoding = match q.format.as_deref() {
        None | Some("") | Some("bin") | Some("binary") => ExportEncoding::Binary,
        Some("txt") | Some("text") => ExportEncoding::Text,
        Some(other) => {
            return Err(ApiError::InvalidArgument(format!(
                "format={other:?}: expected bin or txt"
            )))
        }
    };
    let p = principal(&app, &headers).await?;
    let tar = app.map_colmap(&p, &id, frame, encoding).await?;
    let mut r = tar.into_response();
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        header::HeaderValue::from_static("application/x-tar"),
    );
    h.insert(
        header::CONTENT_DISPOSITION,
        header::HeaderValue::from_static("attachment; filename=\"colmap.tar\""),
    );
    Ok(r)
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RegisterQuery {
    mode: Option<String>,
    method: Option<String>,
    #[serde(rename = "async")]
    run_async: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RegisterJson {
    source_map_id: String,
    target_map_id: String,
    #[serde(default)]
    mode: Option<String>,
    #[serde(default)]
    method: Option<String>,
    #[serde(default, rename = "async")]
    run_async: Option<bool>,
}

/// A JSON body that must be an object. serde would also fill a struct from an array of its
/// fields in order (`["name", {…}]`), which no client means: that is refused.
fn json_object<T: DeserializeOwned>(body: &[u8]) -> Result<T, String> {
    let value: serde_json::Value = serde_json::from_slice(body).map_err(|e| e.to_string())?;
    if !value.is_object() {
        return Err("expected a JSON object".into());
    }
    serde_json::from_value(value).map_err(|e| e.to_string())
}

/// A register JSON body, with the query's `mode`, `method` and `async` as defaults.
fn register_json(
    body: &[u8],
    q: RegisterQuery,
    query_async: Option<bool>,
) -> Result<RegisterInput, ApiError> {
    let j: RegisterJson =
        json_object(body).map_err(|e| ApiError::InvalidArgument(format!("register body: {e}")))?;
    Ok(RegisterInput {
        source: Side::Map(j.source_map_id),
        target: Side::Map(j.target_map_id),
        mode: j.mode.or(q.mode),
        method: j.method.or(q.method),
        run_async: j.run_async.or(query_async).unwrap_or(false),
        frames: [None, None],
    })
}

/// The device frame of one inline cloud of a multipart register: fields `<side>_up`,
/// `<side>_metric`, `<side>_up_accuracy_deg`, `<side>_scale_accuracy`.
fn side_frame(form: &Form, side: &str) -> Result<Option<pb::DeviceFrame>, ApiError> {
    let field = |k: &str| form.field(&format!("{side}_{k}"));
    parse_device_frame(
        field("up"),
        field("metric"),
        field("up_accuracy_deg"),
        field("scale_accuracy"),
    )
    .map_err(|e| ApiError::InvalidArgument(format!("{side}: {e}")))
}

fn side_from_file(data: Vec<u8>, max_points: u64) -> Result<Side, ApiError> {
    let (cloud, _) = ingest::parse(
        &UploadData::Bytes {
            format: None,
            data: data.clone(),
        },
        max_points,
    )
    .or_else(|_| {
        ingest::parse(
            &UploadData::Bytes {
                format: Some(UploadFormat::Packed),
                data,
            },
            max_points,
        )
    })?;
    Ok(Side::Cloud(cloud))
}

async fn register(
    State(app): State<App>,
    QueryArgs(q): QueryArgs<RegisterQuery>,
    req: Request,
) -> Result<Response, ApiError> {
    let p = principal(&app, req.headers()).await?;
    let limit = app.config.limits.max_upload_bytes;
    let max_points = app.config.limits.max_points;
    let query_async = parse_bool(q.run_async.as_deref(), "async")?;
    let input = if is_multipart(req.headers()) {
        // Inline clouds are uploads: they take an upload slot while they are read and parsed.
        let _slot = app.upload_slot(&p.tenant_id)?;
        let mp = Multipart::from_request(req, &())
            .await
            .map_err(|e| ApiError::InvalidArgument(format!("bad multipart request: {e}")))?;
        let form = with_timeout(&app, read_form(mp, limit)).await?;
        let frames = [side_frame(&form, "source")?, side_frame(&form, "target")?];
        let mut source = None;
        let mut target = None;
        for (name, _, data) in form.files {
            match name.as_str() {
                "source" => source = Some(data),
                "target" => target = Some(data),
                _ => {}
            }
        }
        let (Some(s), Some(t)) = (source, target) else {
            return Err(ApiError::InvalidArgument(
                "multipart register needs files 'source' and 'target'".into(),
            ));
        };
        let (s, t) = tokio::task::spawn_blocking(move || {
            Ok::<_, ApiError>((
                side_from_file(s, max_points)?,
                side_from_file(t, max_points)?,
            ))
        })
        .await
        .map_err(|e| ApiError::Internal(format!("cloud parser crashed: {e}")))??;
        RegisterInput {
            source: s,
            target: t,
            mode: form
                .fields
                .iter()
                .find(|(n, _)| n == "mode")
                .map(|(_, v)| v.clone())
                .or(q.mode),
            method: form
                .fields
                .iter()
                .find(|(n, _)| n == "method")
                .map(|(_, v)| v.clone())
                .or(q.method),
            run_async: query_async.unwrap_or(false),
            frames,
        }
    } else {
        let body = read_json_body(&app, req.into_body(), "register").await?;
        register_json(&body, q, query_async)?
    };
    let outcome = app.register(&p, input).await?;
    let status = if outcome.finished() {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    Ok((status, Json(outcome.to_pb())).into_response())
}

async fn get_registration(
    State(app): State<App>,
    headers: HeaderMap,
    PathId(id): PathId,
    _: NoQuery,
) -> Result<Json<pb::Registration>, ApiError> {
    let p = principal(&app, &headers).await?;
    Ok(Json(app.get_registration(&p, &id).await?))
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct JobsQuery {
    page_size: Option<i32>,
    page_token: Option<String>,
    state: Option<String>,
    map_id: Option<String>,
    tenant: Option<String>,
}

async fn list_jobs(
    State(app): State<App>,
    headers: HeaderMap,
    QueryArgs(q): QueryArgs<JobsQuery>,
) -> Result<Json<pb::ListJobsResponse>, ApiError> {
    let p = principal(&app, &headers).await?;
    let req = pb::ListJobsRequest {
        page_size: q.page_size.unwrap_or(0),
        page_token: q.page_token.unwrap_or_default(),
        state: q.state.unwrap_or_default(),
        map_id: q.map_id.unwrap_or_default(),
        tenant_id: q.tenant.unwrap_or_default(),
    };
    Ok(Json(app.list_jobs(&p, &req).await?))
}

async fn get_job(
    State(app): State<App>,
    headers: HeaderMap,
    PathId(id): PathId,
    _: NoQuery,
) -> Result<Json<pb::Job>, ApiError> {
    let p = principal(&app, &headers).await?;
    Ok(Json(app.get_job(&p, &id).await?))
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct GraphQuery {
    tenant: Option<String>,
}

async fn graph(
    State(app): State<App>,
    headers: HeaderMap,
    QueryArgs(q): QueryArgs<GraphQuery>,
) -> Result<Json<pb::GetGraphResponse>, ApiError> {
    let p = principal(&app, &headers).await?;
    Ok(Json(app.graphs(&p, q.tenant.as_deref()).await?))
}

/// `GET /graph/events`: the graph events of the key's tenant (those of `WatchGraph`) as
/// server-sent events: `event:` is the kind (`snapshot` first), `data:` the `GraphEvent` JSON
/// with the whole graph. A failure to read the graph ends the stream with an `error` event
/// whose data is `{"code", "message"}`. A comment every 15 s keeps idle proxies from closing
/// it; it ends when the server shuts down.
async fn graph_events(
    State(app): State<App>,
    headers: HeaderMap,
    QueryArgs(q): QueryArgs<GraphQuery>,
) -> Result<Sse<impl tokio_stream::Stream<Item = Result<Event, std::convert::Infallible>>>, ApiError>
{
    let p = principal(&app, &headers).await?;
    let events = crate::app::watch_graph(app, &p, q.tenant.as_deref()).await?;
    let stream = events.map(|event| {
        let sent = match event {
            Ok(ev) => Event::default().event(ev.kind.clone()).json_data(&ev),
            Err(e) => Event::default()
                .event("error")
                .json_data(serde_json::json!({ "code": e.code(), "message": e.client_message() })),
        };
        // Serialising a generated message or a JSON value cannot fail; an event that did
        // would carry no data rather than end the stream.
        Ok(sent.unwrap_or_else(|_| Event::default().event("error")))
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

async fn merged_ply(
    State(app): State<App>,
    headers: HeaderMap,
    PathId(id): PathId,
    QueryArgs(q): QueryArgs<GraphQuery>,
) -> Result<Response, ApiError> {
    let p = principal(&app, &headers).await?;
    Ok(ply_response(
        app.merged_ply(&p, &id, q.tenant.as_deref()).await?,
        "merged.ply",
    ))
}

/// `GET /openapi.json` (no key): the REST contract ([`crate::api::openapi`]), built once.
async fn openapi() -> Response {
    static DOC: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    let text = DOC.get_or_init(|| crate::api::openapi::document().to_string());
    ([(header::CONTENT_TYPE, "application/json")], text.as_str()).into_response()
}

async fn healthz() -> &'static str {
    "ok\n"
}

async fn readyz(State(app): State<App>) -> Response {
    if app.is_shutting_down() {
        return (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n").into_response();
    }
    match app.store.ping().await {
        Ok(()) => "ready\n".into_response(),
        Err(e) => (
            StatusCode::SERVICE_UNAVAILABLE,
            format!("database unavailable: {e}\n"),
        )
            .into_response(),
    }
}

async fn metrics(State(app): State<App>) -> Response {
    let (queued, running) = app.store.job_counts().await.unwrap_or((-1, -1));
    let (maps, regs) = app.store.totals().await.unwrap_or((-1, -1));
    let text = app
        .metrics
        .render(queued, running, maps, regs, app.workers());
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}
