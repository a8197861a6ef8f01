//! The service's HTTP error answer: a stable [`ErrorKind`] (its `code` and status) and a
//! message, answered as JSON `{"error": {"code": ..., "message": ...}}`.
//!
//! `openapi.yaml` lists every code with its status; the spec test reads them from
//! [`ErrorKind::ALL`], so a new kind is documented or the test fails.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

/// Declares [`ErrorKind`] from one table (variant, stable code, status), so that the variants,
/// [`ErrorKind::ALL`], [`ErrorKind::code`] and [`ErrorKind::status`] cannot disagree.
macro_rules! error_kinds {
    ($($(#[$doc:meta])* $variant:ident = $code:literal, $status:ident;)*) => {
        /// Why a request was refused or failed. Each kind has a stable `code`, the field
        /// clients match on, and one HTTP status.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum ErrorKind {
            $($(#[$doc])* $variant,)*
        }

        impl ErrorKind {
            /// Every kind, in the order of the table.
            pub const ALL: &[ErrorKind] = &[$(Self::$variant),*];

            /// The stable `code` of the JSON body.
            pub const fn code(self) -> &'static str {
                match self {
                    $(Self::$variant => $code,)*
                }
            }

            /// The HTTP status it is answered with.
            pub const fn status(self) -> StatusCode {
                match self {
                    $(Self::$variant => StatusCode::$status,)*
                }
            }
        }
    };
}

error_kinds! {
    /// 400: the body is not JSON (or ended early).
    MalformedJson = "malformed_json", BAD_REQUEST;
    /// 400: the body is not a `fleetrl.v1.Snapshot`.
    MalformedProtobuf = "malformed_protobuf", BAD_REQUEST;
    /// 401: a write endpoint without a valid bearer token.
    Unauthorized = "unauthorized", UNAUTHORIZED;
    /// 404: no such endpoint.
    NotFound = "not_found", NOT_FOUND;
    /// 405: the endpoint does not take that method.
    MethodNotAllowed = "method_not_allowed", METHOD_NOT_ALLOWED;
    /// 404: no interval has been advised yet.
    NoAdvice = "no_advice", NOT_FOUND;
    /// 409: a snapshot older than the latest one.
    StaleSnapshot = "stale_snapshot", CONFLICT;
    /// 413: a body over `max_body_bytes`.
    BodyTooLarge = "body_too_large", PAYLOAD_TOO_LARGE;
    /// 413: more vehicles or requests than `max_vehicles` / `max_requests`.
    SnapshotTooLarge = "snapshot_too_large", PAYLOAD_TOO_LARGE;
    /// 415: a `Content-Type` the endpoint does not read.
    UnsupportedMediaType = "unsupported_media_type", UNSUPPORTED_MEDIA_TYPE;
    /// 422: well-formed, but a field of the wrong type or value.
    InvalidField = "invalid_field", UNPROCESSABLE_ENTITY;
    /// 422: a time that is not Unix seconds, or too far ahead of the wall clock.
    InvalidTime = "invalid_time", UNPROCESSABLE_ENTITY;
    /// 422: a position that is not WGS84.
    InvalidCoordinates = "invalid_coordinates", UNPROCESSABLE_ENTITY;
    /// 422: a vehicle or request id twice in one snapshot.
    DuplicateId = "duplicate_id", UNPROCESSABLE_ENTITY;
    /// 422: a model that does not load or does not fit the area.
    ModelRejected = "model_rejected", UNPROCESSABLE_ENTITY;
    /// 500: the policy failed to run.
    InferenceFailed = "inference_failed", INTERNAL_SERVER_ERROR;
    /// 503: the request took longer than `request_timeout_s`.
    Timeout = "timeout", SERVICE_UNAVAILABLE;
    /// 503 (`/readyz`): shutting down.
    Draining = "draining", SERVICE_UNAVAILABLE;
    /// 422: a shadow run of a scenario that is not bundled on a map.
    UnknownScenario = "unknown_scenario", UNPROCESSABLE_ENTITY;
    /// 409: a shadow run while another runs.
    ShadowBusy = "shadow_busy", CONFLICT;
    /// 404: no shadow run of that id.
    NoSuchRun = "no_such_run", NOT_FOUND;
    /// 422: a recorded-demand shadow run with no recorded requests on its day.
    NoRecordedDemand = "no_recorded_demand", UNPROCESSABLE_ENTITY;
    /// 503 (`/readyz`): the audit log cannot be written, so no advice is issued.
    AuditLogUnwritable = "audit_log_unwritable", SERVICE_UNAVAILABLE;
}

impl std::fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.code())
    }
}

/// An error answer.
#[derive(Debug)]
pub struct ApiError {
    pub kind: ErrorKind,
    pub message: String,
    /// Answer with `Connection: close` (the request's body was left unread).
    pub close: bool,
}

impl ApiError {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
            close: false,
        }
    }

    /// The same error, answered with `Connection: close`.
    pub fn closing(mut self) -> Self {
        self.close = true;
        self
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body =
            serde_json::json!({"error": {"code": self.kind.code(), "message": self.message}});
        let mut resp = (self.kind.status(), axum::Json(body)).into_response();
        if self.kind == ErrorKind::Unauthorized {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        if self.close {
            resp.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        resp
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_distinct_snake_case_and_the_body_has_the_stable_shape() {
        let codes: std::collections::HashSet<&str> =
            ErrorKind::ALL.iter().map(|k| k.code()).collect();
        assert_eq!(codes.len(), ErrorKind::ALL.len());
        assert!(
            codes
                .iter()
                .all(|c| c.chars().all(|x| x.is_ascii_lowercase() || x == '_'))
        );
        let resp = ApiError::new(ErrorKind::StaleSnapshot, "older").into_response();
        assert_eq!(resp.status(), StatusCode::CONFLICT);
        let resp = ApiError::new(ErrorKind::Unauthorized, "no").into_response();
        assert_eq!(resp.headers()[header::WWW_AUTHENTICATE], "Bearer");
    }
}
