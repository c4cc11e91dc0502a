//! The API error type, shared by REST and gRPC, with its mapping to HTTP statuses and gRPC
//! codes.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use crate::store::StoreError;

tokio::task_local! {
    /// The id of the request being served (set by the request middleware of `serve.rs`), so
    /// that an internal error's answer can name it.
    pub static REQUEST_ID: String;
}

/// An error answered to a client.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// Missing or unknown API key: 401 / UNAUTHENTICATED.
    #[error("{0}")]
    Unauthenticated(String),
    /// Authenticated but not allowed: 403 / PERMISSION_DENIED.
    #[error("{0}")]
    PermissionDenied(String),
    /// Unknown id, or an id of another tenant: 404 / NOT_FOUND.
    #[error("{0}")]
    NotFound(String),
    /// Malformed request or invalid geometry: 400 / INVALID_ARGUMENT.
    #[error("{0}")]
    InvalidArgument(String),
    /// A configured limit was exceeded: 413 / RESOURCE_EXHAUSTED; the message names the limit.
    #[error("{0}")]
    TooLarge(String),
    /// The job queue is full: 429 / RESOURCE_EXHAUSTED, with Retry-After. `key` names the
    /// bound (`jobs.queue_capacity` or `jobs.tenant_queue_capacity`).
    #[error("job queue is full ({capacity} queued jobs, {key}); retry after {retry_after_s} s")]
    QueueFull {
        capacity: usize,
        key: &'static str,
        retry_after_s: u64,
    },
    /// A concurrency limit or a tenant quota is reached: 429 / RESOURCE_EXHAUSTED, with
    /// Retry-After; the message names the limit.
    #[error("{message}; retry after {retry_after_s} s")]
    Busy { message: String, retry_after_s: u64 },
    /// The request took longer than allowed: 408 / DEADLINE_EXCEEDED.
    #[error("{0}")]
    Timeout(String),
    /// The server is shutting down or not ready: 503 / UNAVAILABLE.
    #[error("{0}")]
    Unavailable(String),
    /// Conflict with the current state: 409 / ALREADY_EXISTS.
    #[error("{0}")]
    Conflict(String),
    /// A bug or a storage failure: 500 / INTERNAL. The detail is logged; the client gets
    /// [`ApiError::client_message`] (a generic text with the request id).
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::Conflict(m) => ApiError::Conflict(m),
            // Logged once, when answered (`client_message`).
            other => ApiError::Internal(format!("storage failure: {other}")),
        }
    }
}

impl ApiError {
    /// Stable machine-readable code (the gRPC code name, lower case).
    pub fn code(&self) -> &'static str {
        match self {
            ApiError::Unauthenticated(_) => "unauthenticated",
            ApiError::PermissionDenied(_) => "permission_denied",
            ApiError::NotFound(_) => "not_found",
            ApiError::InvalidArgument(_) => "invalid_argument",
            ApiError::TooLarge(_) | ApiError::QueueFull { .. } | ApiError::Busy { .. } => {
                "resource_exhausted"
            }
            ApiError::Timeout(_) => "deadline_exceeded",
            ApiError::Unavailable(_) => "unavailable",
            ApiError::Conflict(_) => "already_exists",
            ApiError::Internal(_) => "internal",
        }
    }

    /// The Retry-After seconds of a 429.
    pub fn retry_after_s(&self) -> Option<u64> {
        match self {
            ApiError::QueueFull { retry_after_s, .. } | ApiError::Busy { retry_after_s, .. } => {
                Some(*retry_after_s)
            }
            _ => None,
        }
    }

    pub fn http_status(&self) -> StatusCode {
        match self {
            ApiError::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
            ApiError::PermissionDenied(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::InvalidArgument(_) => StatusCode::BAD_REQUEST,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::QueueFull { .. } | ApiError::Busy { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::Timeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// "`what` `id` not found", the id cut to its first 64 characters (a client's id is not
    /// echoed back at any length).
    pub fn not_found(what: &str, id: &str) -> Self {
        const SHOWN: usize = 64;
        match id.char_indices().nth(SHOWN) {
            None => ApiError::NotFound(format!("{what} {id:?} not found")),
            Some((cut, _)) => ApiError::NotFound(format!(
                "{what} {:?}… ({} bytes) not found",
                &id[..cut],
                id.len()
            )),
        }
    }

    /// What the client is told. For [`ApiError::Internal`] the detail is logged here (once, at
    /// error level, inside the request's span) and the answer only names the request id; every
    /// other error is its own message.
    pub fn client_message(&self) -> String {
        match self {
            ApiError::Internal(detail) => {
                let id = REQUEST_ID.try_with(Clone::clone).ok();
                tracing::error!(error = %detail, "internal error");
                match id {
                    Some(id) => format!("internal error (request id {id})"),
                    None => "internal error".to_string(),
                }
            }
            other => other.to_string(),
        }
    }
}

impl From<ApiError> for tonic::Status {
    fn from(e: ApiError) -> Self {
        let msg = e.client_message();
        let mut status = match &e {
            ApiError::Unauthenticated(_) => tonic::Status::unauthenticated(msg),
            ApiError::PermissionDenied(_) => tonic::Status::permission_denied(msg),
            ApiError::NotFound(_) => tonic::Status::not_found(msg),
            ApiError::InvalidArgument(_) => tonic::Status::invalid_argument(msg),
            ApiError::TooLarge(_) | ApiError::QueueFull { .. } | ApiError::Busy { .. } => {
                tonic::Status::resource_exhausted(msg)
            }
            ApiError::Timeout(_) => tonic::Status::deadline_exceeded(msg),
            ApiError::Unavailable(_) => tonic::Status::unavailable(msg),
            ApiError::Conflict(_) => tonic::Status::already_exists(msg),
            ApiError::Internal(_) => tonic::Status::internal(msg),
        };
        if let Some(retry_after_s) = e.retry_after_s() {
            if let Ok(v) = retry_after_s.to_string().parse() {
                status.metadata_mut().insert("retry-after", v);
            }
        }
        status
    }
}

/// The media type of every REST error body (RFC 9457).
pub const PROBLEM_JSON: &str = "application/problem+json";

impl ApiError {
    /// The RFC 9457 problem details of this error: `type` (`urn:colabsfm:problem:<code>`),
    /// `title` (the HTTP reason phrase), `status`, `detail` (what is wrong, as
    /// [`ApiError::client_message`]), and the extensions `code` (as [`ApiError::code`]) and
    /// `request_id` (the `x-request-id` of the answer, when known).
    pub fn problem(&self) -> serde_json::Value {
        problem_body(self.http_status(), self.code(), &self.client_message())
    }
}

/// The RFC 9457 problem details of an error answered with `status`, stable `code` and `detail`
/// (with the request id when there is one): the one shape of every REST error.
pub fn problem_body(status: StatusCode, code: &str, detail: &str) -> serde_json::Value {
    let mut body = serde_json::json!({
        "type": format!("urn:colabsfm:problem:{code}"),
        "title": status.canonical_reason().unwrap_or("Error"),
        "status": status.as_u16(),
        "detail": detail,
        "code": code,
    });
    if let Ok(id) = REQUEST_ID.try_with(Clone::clone) {
        body["request_id"] = serde_json::Value::String(id);
    }
    body
}

/// A problem-details response (see [`problem_body`]).
pub fn problem_response(status: StatusCode, code: &str, detail: &str) -> Response {
    let mut resp = (status, axum::Json(problem_body(status, code, detail))).into_response();
    resp.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    resp
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.http_status();
        let mut resp = (status, axum::Json(self.problem())).into_response();
        resp.headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        if let Some(retry_after_s) = self.retry_after_s() {
            if let Ok(v) = HeaderValue::from_str(&retry_after_s.to_string()) {
                resp.headers_mut().insert(header::RETRY_AFTER, v);
            }
        }
        resp
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn internal_errors_answer_only_the_request_id() {
        let e = ApiError::Internal("JoinError: task 7 panicked at src/x.rs".into());
        let msg = REQUEST_ID
            .scope("req_0123".to_string(), async { e.client_message() })
            .await;
        assert_eq!(msg, "internal error (request id req_0123)");
        let status = REQUEST_ID
            .scope("req_0123".to_string(), async {
                tonic::Status::from(ApiError::Internal("serde: trailing comma".into()))
            })
            .await;
        assert_eq!(status.message(), "internal error (request id req_0123)");
        assert_eq!(
            ApiError::InvalidArgument("bad mode".into()).client_message(),
            "bad mode"
        );
    }

    #[tokio::test]
    async fn rest_errors_are_problem_details_with_the_request_id() {
        let p = REQUEST_ID
            .scope("req_9".to_string(), async {
                ApiError::not_found("map", "m_1").problem()
            })
            .await;
        assert_eq!(p["type"], "urn:colabsfm:problem:not_found");
        assert_eq!(p["title"], "Not Found");
        assert_eq!(p["status"], 404);
        assert_eq!(p["detail"], "map \"m_1\" not found");
        assert_eq!(p["code"], "not_found");
        assert_eq!(p["request_id"], "req_9");
        // Outside a request (no id known) the member is absent, not empty.
        let p = ApiError::Busy {
            message: "busy".into(),
            retry_after_s: 2,
        }
        .problem();
        assert_eq!(p["status"], 429);
        assert!(p.get("request_id").is_none());
        let resp = ApiError::Busy {
            message: "busy".into(),
            retry_after_s: 2,
        }
        .into_response();
        assert_eq!(resp.headers()[header::CONTENT_TYPE], PROBLEM_JSON);
        assert_eq!(resp.headers()[header::RETRY_AFTER], "2");
    }
}
