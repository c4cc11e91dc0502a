//! The REST contract as an OpenAPI 3.1 document, served at `GET /openapi.json`.
//!
//! Response and request bodies are the `colabsfm.v1` messages, which is what the handlers
//! serialise, so their schemas are generated from the same Rust types (`schemars`, JSON
//! Schema 2020-12, the dialect of OpenAPI 3.1) and cannot drift from the wire. The operations
//! (paths, parameters, status codes) are listed here by hand, one entry per route of
//! [`crate::api::rest::router`]; `tests/e2e/ops.rs::the_openapi_document_lists_every_route`
//! calls every one of them. Every operation may also answer an RFC 9457 problem
//! ([`crate::error::ApiError::problem`]).

use colabsfm_proto::v1 as pb;
use schemars::generate::SchemaSettings;
use schemars::JsonSchema;
use serde_json::{json, Map, Value};

/// A query or path parameter: name, where, its JSON Schema (as JSON text), description.
type Param = (&'static str, &'static str, &'static str, &'static str);

const ID: Param = ("id", "path", r#"{"type": "string"}"#, "The object's id.");
/// A boolean as the query string spells it.
const BOOL: &str =
    r#"{"type": "string", "enum": ["", "true", "false", "1", "0", "yes", "no", "on", "off"]}"#;
/// `k=v,k2=v2` (see `Map.labels`: keys `[a-z][a-z0-9_-]{0,62}`, values printable ASCII
/// without space, `,` or `=`, at most 128; each key once).
const LABELS: &str = r#"{"type": "string", "pattern": "^([a-z][a-z0-9_-]{0,62}=[!-+\\-.-<>-~]{0,128}(,[a-z][a-z0-9_-]{0,62}=[!-+\\-.-<>-~]{0,128}){0,31})?$"}"#;
/// A map name: 1–256 characters, no control characters.
const NAME: &str = r#"{"type": "string", "pattern": "^[^\u0000-\u001f\u007f-\u009f]{1,256}$"}"#;

/// One operation of the contract.
struct Op {
    method: &'static str,
    path: &'static str,
    id: &'static str,
    summary: &'static str,
    params: &'static [Param],
    /// The JSON request body's schema (a message name), if any.
    body: Option<&'static str>,
    /// (status, media type, schema name or `None` for an opaque body).
    ok: &'static [(u16, &'static str, Option<&'static str>)],
    /// Whether it needs the API key.
    auth: bool,
}

const JSON: &str = "application/json";
/// The request body of `POST /maps`: the map's bytes (not a JSON schema: a marker that
/// [`operation`] describes as binary content).
const UPLOAD_BODY: &str = "<map bytes>";
const BINARY: &str = "application/octet-stream";

const OPS: &[Op] = &[
    Op {
        method: "post",
        path: "/maps",
        id: "uploadMap",
        summary: "Upload a map: a raw PLY, COLMAP tar or packed cloud body, or multipart",
        params: &[
            ("name", "query", NAME, "Map name (default: the file's)."),
            (
                "format",
                "query",
                r#"{"type": "string", "enum": ["", "ply", "colmap", "colmap-tar", "colmap_tar", "tar", "packed"]}"#,
                "The body's format (detected when absent).",
            ),
            (
                "auto_merge",
                "query",
                BOOL,
                "Register against the tenant's maps.",
            ),
            ("labels", "query", LABELS, "Labels, k=v,k2=v2."),
            (
                "geo",
                "query",
                r#"{"type": "string", "pattern": "^$|^-?[0-9]+(\\.[0-9]+)?,-?[0-9]+(\\.[0-9]+)?,-?[0-9]+(\\.[0-9]+)?,[0-9]+(\\.[0-9]+)?$"}"#,
                "Geo hint latitude,longitude,height_m,accuracy_m (WGS84; latitude within ±90, longitude within ±180, accuracy in (0, 100000]).",
            ),
        ],
        body: Some(UPLOAD_BODY),
        ok: &[(201, JSON, Some("Map"))],
        auth: true,
    },
    Op {
        method: "get",
        path: "/maps",
        id: "listMaps",
        summary: "The tenant's maps, oldest first, one page",
        params: &[
            (
                "page_size",
                "query",
                r#"{"type": "integer", "minimum": 0, "maximum": 2147483647}"#,
                "Maps per page (0: limits.max_page_size; larger: lowered to it).",
            ),
            (
                "page_token",
                "query",
                r#"{"type": "string", "pattern": "^(m1\\.[0-9a-f]{1,16})?$"}"#,
                "The previous page's next_page_token (anything else: 400).",
            ),
            (
                "labels",
                "query",
                LABELS,
                "Only maps with all these labels, k=v,k2=v2.",
            ),
        ],
        body: None,
        ok: &[(200, JSON, Some("ListMapsResponse"))],
        auth: true,
    },
    Op {
        method: "get",
        path: "/maps/{id}",
        id: "getMap",
        summary: "One map",
        params: &[ID],
        body: None,
        ok: &[(200, JSON, Some("Map"))],
        auth: true,
    },
    Op {
        method: "patch",
        path: "/maps/{id}",
        id: "updateMap",
        summary: "Rename a map and/or replace its labels",
        params: &[ID],
        body: Some("UpdateMapBody"),
        ok: &[(200, JSON, Some("Map"))],
        auth: true,
    },
    Op {
        method: "delete",
        path: "/maps/{id}",
        id: "deleteMap",
        summary: "Delete a map and its registrations",
        params: &[ID],
        body: None,
        ok: &[(200, JSON, Some("DeleteMapResponse"))],
        auth: true,
    },
    Op {
        method: "get",
        path: "/maps/{id}/points.ply",
        id: "getMapPly",
        summary: "The stored geometry as binary PLY",
        params: &[ID],
        body: None,
        ok: &[(200, BINARY, None)],
        auth: true,
    },
    Op {
        method: "get",
        path: "/maps/{id}/colmap",
        id: "getMapColmap",
        summary: "The stored geometry as a COLMAP model (tar)",
        params: &[
            ID,
            (
                "frame",
                "query",
                r#"{"type": "string", "enum": ["", "component", "map"]}"#,
                "component (default) or map.",
            ),
            (
                "format",
                "query",
                r#"{"type": "string", "enum": ["", "bin", "binary", "txt", "text"]}"#,
                "bin (default) or txt.",
            ),
        ],
        body: None,
        ok: &[(200, "application/x-tar", None)],
        auth: true,
    },
    Op {
        method: "post",
        path: "/register",
        id: "register",
        summary: "Register two stored maps (JSON) or two uploaded clouds (multipart)",
        params: &[
            (
                "mode",
                "query",
                r#"{"type": "string", "enum": ["", "se3", "sim3"]}"#,
                "se3 or sim3 (default: the server's).",
            ),
            (
                "method",
                "query",
                r#"{"type": "string", "enum": ["", "auto", "fpfh", "network", "hybrid"]}"#,
                "The method (network and hybrid need the server's model).",
            ),
            ("async", "query", BOOL, "Answer at once (202) with the job."),
        ],
        body: Some("RegisterBody"),
        ok: &[
            (200, JSON, Some("RegisterResponse")),
            (202, JSON, Some("RegisterResponse")),
        ],
        auth: true,
    },
    Op {
        method: "get",
        path: "/registrations/{id}",
        id: "getRegistration",
        summary: "One registration",
        params: &[ID],
        body: None,
        ok: &[(200, JSON, Some("Registration"))],
        auth: true,
    },
    Op {
        method: "get",
        path: "/jobs",
        id: "listJobs",
        summary: "The job queue, newest first, one page (operators: ?tenant=, or every tenant)",
        params: &[
            (
                "page_size",
                "query",
                r#"{"type": "integer", "minimum": 0, "maximum": 2147483647}"#,
                "Jobs per page (0: limits.max_page_size; larger: lowered to it).",
            ),
            (
                "page_token",
                "query",
                r#"{"type": "string", "pattern": "^(j1\\.[0-9a-f]{1,16}\\.[A-Za-z0-9_]{1,64})?$"}"#,
                "The previous page's next_page_token (anything else: 400).",
            ),
            (
                "state",
                "query",
                r#"{"type": "string", "enum": ["", "queued", "running", "done", "failed"]}"#,
                "Only jobs in this state.",
            ),
            (
                "map_id",
                "query",
                r#"{"type": "string"}"#,
                "Only jobs registering this map (source or target).",
            ),
            (
                "tenant",
                "query",
                r#"{"type": "string"}"#,
                "Operators: a tenant id or name (default: every tenant).",
            ),
        ],
        body: None,
        ok: &[(200, JSON, Some("ListJobsResponse"))],
        auth: true,
    },
    Op {
        method: "get",
        path: "/jobs/{id}",
        id: "getJob",
        summary: "One job",
        params: &[ID],
        body: None,
        ok: &[(200, JSON, Some("Job"))],
        auth: true,
    },
    Op {
        method: "get",
        path: "/graph",
        id: "getGraph",
        summary: "The merged-map graph (operators: ?tenant=, or every tenant)",
        params: &[(
            "tenant",
            "query",
            r#"{"type": "string"}"#,
            "Operators: a tenant id or name.",
        )],
        body: None,
        ok: &[(200, JSON, Some("GetGraphResponse"))],
        auth: true,
    },
    Op {
        method: "get",
        path: "/graph/events",
        id: "watchGraph",
        summary: "The tenant's graph events as server-sent events (data: GraphEvent JSON)",
        params: &[],
        body: None,
        ok: &[(200, "text/event-stream", None)],
        auth: true,
    },
    Op {
        method: "get",
        path: "/graph/components/{id}/merged.ply",
        id: "getMergedPly",
        summary: "A component's maps in its frame as one PLY (map_index per point)",
        params: &[ID],
        body: None,
        ok: &[(200, BINARY, None)],
        auth: true,
    },
];

/// The unversioned routes outside the API (no key).
const PROBES: &[(&str, &str, &str)] = &[
    ("/healthz", "healthz", "Liveness"),
    (
        "/readyz",
        "readyz",
        "Readiness: the database answers and the server is not draining",
    ),
    ("/metrics", "metrics", "Prometheus metrics"),
];

/// The `PATCH /maps/{id}` body.
#[derive(JsonSchema)]
#[schemars(deny_unknown_fields)]
#[allow(dead_code)]
struct UpdateMapBody {
    /// New name (absent: unchanged): 1–256 characters, no control characters.
    #[schemars(
        length(min = 1, max = 256),
        regex(pattern = r"^[^\u0000-\u001f\u007f-\u009f]+$")
    )]
    name: Option<String>,
    /// Replaces every label (absent: unchanged; `{}` clears them): at most 32, keys
    /// `[a-z][a-z0-9_-]{0,62}`, values printable ASCII without space, `,` or `=`, at most 128.
    #[schemars(schema_with = "labels_schema")]
    #[serde(default)]
    labels: Option<std::collections::BTreeMap<String, String>>,
}

fn labels_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
    schemars::json_schema!({
        "type": ["object", "null"],
        "maxProperties": 32,
        "propertyNames": { "pattern": "^[a-z][a-z0-9_-]{0,62}$" },
        "additionalProperties": { "type": "string", "pattern": "^[!-+\\-.-<>-~]{0,128}$" },
    })
}

/// The JSON body of `POST /register`.
#[derive(JsonSchema)]
#[schemars(deny_unknown_fields)]
#[allow(dead_code)]
struct RegisterBody {
    source_map_id: String,
    target_map_id: String,
    /// se3 or sim3 (default: the server's).
    #[schemars(regex(pattern = "^(se3|sim3)?$"))]
    mode: Option<String>,
    /// auto, fpfh, network or hybrid (default: the server's).
    #[schemars(regex(pattern = "^(auto|fpfh|network|hybrid)?$"))]
    method: Option<String>,
    /// Answer 202 at once with the job.
    #[schemars(rename = "async")]
    run_async: Option<bool>,
}

/// The document (see the module docs).
pub fn document() -> Value {
    let mut generator = SchemaSettings::draft2020_12()
        .with(|s| s.definitions_path = "#/components/schemas/".into())
        .into_generator();
    for name in schema_names() {
        add_schema(&mut generator, name);
    }
    let mut schemas: Map<String, Value> = generator.take_definitions(true).into_iter().collect();
    schemas.insert("Problem".into(), problem_schema());

    let mut paths: Map<String, Value> = Map::new();
    for op in OPS {
        for prefix in ["/v1", ""] {
            let path = format!("{prefix}{}", op.path);
            let id = if prefix.is_empty() {
                format!("{}Unversioned", op.id)
            } else {
                op.id.to_string()
            };
            let entry = paths.entry(path).or_insert_with(|| json!({}));
            entry[op.method] = operation(op, &id, !prefix.is_empty());
        }
    }
    for (path, id, summary) in PROBES {
        paths.insert(
            (*path).into(),
            json!({ "get": {
                "operationId": id, "summary": summary, "security": [],
                "responses": {
                    "200": { "description": "OK", "content": { "text/plain": { "schema": { "type": "string" } } } },
                    "503": { "description": "Not ready", "content": { "text/plain": { "schema": { "type": "string" } } } },
                },
            }}),
        );
    }
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "colabsfm REST API",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Register and merge SfM maps from geometry alone. The same service \
                            over gRPC: proto/colabsfm/v1/colabsfm.proto. The unversioned paths \
                            are the /v1 routes under their names from before the prefix.",
        },
        "jsonSchemaDialect": "https://json-schema.org/draft/2020-12/schema",
        "security": [{ "bearer": [] }],
        "paths": paths,
        "components": {
            "schemas": schemas,
            "securitySchemes": {
                "bearer": { "type": "http", "scheme": "bearer", "description": "An API key: authorization: Bearer csfm_…" },
            },
        },
    })
}

fn operation(op: &Op, id: &str, versioned: bool) -> Value {
    let params: Vec<Value> = op
        .params
        .iter()
        .map(|(name, place, schema, description)| {
            let schema: Value = serde_json::from_str(schema).unwrap_or_else(|_| json!({}));
            json!({
                "name": name, "in": place, "required": *place == "path",
                "description": description, "schema": schema,
            })
        })
        .collect();
    let mut responses = Map::new();
    for (status, media, schema) in op.ok {
        let schema = schema.map_or_else(
            || json!({ "type": "string", "contentMediaType": media }),
            |s| json!({ "$ref": format!("#/components/schemas/{s}") }),
        );
        responses.insert(
            status.to_string(),
            json!({ "description": "OK", "content": { *media: { "schema": schema } } }),
        );
    }
    responses.insert(
        "default".into(),
        json!({
            "description": "An error (4xx, 5xx) as RFC 9457 problem details",
            "content": { crate::error::PROBLEM_JSON: { "schema": { "$ref": "#/components/schemas/Problem" } } },
        }),
    );
    let mut out = json!({
        "operationId": id,
        "summary": op.summary,
        "parameters": params,
        "responses": responses,
    });
    if !versioned {
        out["tags"] = json!(["unversioned"]);
    }
    if !op.auth {
        out["security"] = json!([]);
    }
    match op.body {
        Some(UPLOAD_BODY) => {
            let bytes = json!({ "type": "string", "contentMediaType": BINARY, "minLength": 1 });
            out["requestBody"] = json!({
                "required": true,
                "description": "A PLY file, a tar of a COLMAP model (cameras, images, points3D \
                                as .bin or .txt) or an encoded PackedCloud; or multipart with \
                                name, format, auto_merge and the file(s).",
                "content": {
                    BINARY: { "schema": bytes },
                    "multipart/form-data": { "schema": { "type": "object" } },
                },
            });
        }
        Some(body) => {
            out["requestBody"] = json!({
                "required": true,
                "content": { JSON: { "schema": { "$ref": format!("#/components/schemas/{body}") } } },
            });
        }
        None => {}
    }
    out
}

/// Every schema an operation names.
fn schema_names() -> Vec<&'static str> {
    let mut names: Vec<&str> = OPS
        .iter()
        .flat_map(|op| {
            op.ok
                .iter()
                .filter_map(|(_, _, s)| *s)
                .chain(op.body.filter(|b| *b != UPLOAD_BODY))
        })
        .collect();
    names.extend(["GraphEvent"]);
    names.sort_unstable();
    names.dedup();
    names
}

fn add_schema(generator: &mut schemars::SchemaGenerator, name: &str) {
    let _ = match name {
        "Map" => generator.subschema_for::<pb::Map>(),
        "ListMapsResponse" => generator.subschema_for::<pb::ListMapsResponse>(),
        "DeleteMapResponse" => generator.subschema_for::<pb::DeleteMapResponse>(),
        "RegisterResponse" => generator.subschema_for::<pb::RegisterResponse>(),
        "Registration" => generator.subschema_for::<pb::Registration>(),
        "Job" => generator.subschema_for::<pb::Job>(),
        "ListJobsResponse" => generator.subschema_for::<pb::ListJobsResponse>(),
        "GetGraphResponse" => generator.subschema_for::<pb::GetGraphResponse>(),
        "GraphEvent" => generator.subschema_for::<pb::GraphEvent>(),
        "UpdateMapBody" => generator.subschema_for::<UpdateMapBody>(),
        "RegisterBody" => generator.subschema_for::<RegisterBody>(),
        _ => return,
    };
}

fn problem_schema() -> Value {
    json!({
        "type": "object",
        "description": "RFC 9457 problem details with the service's code and the request id",
        "required": ["type", "title", "status", "detail", "code"],
        "properties": {
            "type": { "type": "string", "description": "urn:colabsfm:problem:<code>" },
            "title": { "type": "string" },
            "status": { "type": "integer", "minimum": 400, "maximum": 599 },
            "detail": { "type": "string" },
            "code": { "type": "string", "enum": [
                "unauthenticated", "permission_denied", "not_found", "invalid_argument",
                "resource_exhausted", "deadline_exceeded", "unavailable", "already_exists",
                "internal"] },
            "request_id": { "type": "string" },
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_parameter_schema_is_json() {
        for op in OPS {
            for (name, _, schema, _) in op.params {
                let v: Value = serde_json::from_str(schema)
                    .unwrap_or_else(|e| panic!("{} {name}: {e}", op.path));
                assert!(v.get("type").is_some(), "{} {name}", op.path);
            }
        }
    }

    #[test]
    fn every_reference_resolves_and_every_schema_is_there() {
        let doc = document();
        let text = doc.to_string();
        let schemas = doc["components"]["schemas"].as_object().expect("schemas");
        for name in schema_names()
            .into_iter()
            .chain(["Problem", "Sim3", "Quality"])
        {
            assert!(schemas.contains_key(name), "{name}");
        }
        for r in text.split("\"$ref\":\"").skip(1) {
            let target = r.split('"').next().unwrap_or_default();
            let name = target
                .strip_prefix("#/components/schemas/")
                .expect("a local ref");
            assert!(schemas.contains_key(name), "dangling {target}");
        }
        // Both the /v1 and the unversioned path of every operation, with unique ids.
        let paths = doc["paths"].as_object().expect("paths");
        let mut distinct: Vec<&str> = OPS.iter().map(|o| o.path).collect();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(paths.len(), 2 * distinct.len() + PROBES.len());
        let mut ids: Vec<&str> = paths
            .values()
            .flat_map(|p| p.as_object().into_iter().flat_map(|m| m.values()))
            .filter_map(|o| o["operationId"].as_str())
            .collect();
        let n = ids.len();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), n);
        assert_eq!(n, 2 * OPS.len() + PROBES.len());
    }
}
