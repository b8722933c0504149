//! The service's one error type and its exhaustive mappings to HTTP and gRPC.
//! Internal causes are logged, never sent to clients.

use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde_json::json;

use crate::engine::SpecError;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// A field of the request broke a rule.
    #[error("{message}")]
    InvalidArgument { field: String, message: String },
    #[error("{what} {id:?} not found")]
    NotFound { what: &'static str, id: String },
    /// The request is valid but the resource's state forbids it.
    #[error("{0}")]
    FailedPrecondition(String),
    #[error("request body too large (limit {limit} bytes)")]
    PayloadTooLarge { limit: usize },
    #[error("the server is shutting down")]
    Unavailable,
    /// The database refused a write (disk full, read-only, I/O error, busy):
    /// nothing was stored, the client may retry.
    #[error(
        "the database cannot store this right now (disk full, read-only or failing); nothing was changed, retry later"
    )]
    StorageUnavailable(#[source] anyhow::Error),
    /// A server limit (queue length, rate) refuses the request for now.
    #[error("{message}")]
    ResourceExhausted { message: String, retry_after_seconds: u64 },
    /// No credentials, or ones the server does not know (or has revoked).
    #[error("{0}")]
    Unauthenticated(String),
    /// Known credentials whose role or channels do not allow the request.
    #[error("{0}")]
    PermissionDenied(String),
    /// The client took longer than the server allows to send its request.
    #[error("the request was not received within {seconds} s")]
    RequestTimeout { seconds: u64 },
    /// A JSON endpoint called with another content type.
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error("internal error")]
    Internal(#[source] anyhow::Error),
}

pub type Result<T> = std::result::Result<T, ServiceError>;

impl ServiceError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> ServiceError {
        ServiceError::InvalidArgument { field: field.into(), message: message.into() }
    }

    fn code(&self) -> &'static str {
        match self {
            ServiceError::InvalidArgument { .. } => "invalid_argument",
            ServiceError::NotFound { .. } => "not_found",
            ServiceError::FailedPrecondition(_) => "failed_precondition",
            ServiceError::PayloadTooLarge { .. } => "payload_too_large",
            ServiceError::Unavailable | ServiceError::StorageUnavailable(_) => "unavailable",
            ServiceError::ResourceExhausted { .. } => "resource_exhausted",
            ServiceError::Unauthenticated(_) => "unauthenticated",
            ServiceError::PermissionDenied(_) => "permission_denied",
            ServiceError::RequestTimeout { .. } => "request_timeout",
            ServiceError::UnsupportedMediaType(_) => "unsupported_media_type",
            ServiceError::Internal(_) => "internal",
        }
    }

    fn field(&self) -> Option<&str> {
        match self {
            ServiceError::InvalidArgument { field, .. } => Some(field),
            ServiceError::NotFound { .. }
            | ServiceError::FailedPrecondition(_)
            | ServiceError::PayloadTooLarge { .. }
            | ServiceError::Unavailable
            | ServiceError::StorageUnavailable(_)
            | ServiceError::ResourceExhausted { .. }
            | ServiceError::Unauthenticated(_)
            | ServiceError::PermissionDenied(_)
            | ServiceError::RequestTimeout { .. }
            | ServiceError::UnsupportedMediaType(_)
            | ServiceError::Internal(_) => None,
        }
    }

    /// Seconds a client should wait before retrying, where that is known.
    fn retry_after(&self) -> Option<u64> {
        match self {
            ServiceError::StorageUnavailable(_) => Some(STORAGE_RETRY_AFTER),
            ServiceError::ResourceExhausted { retry_after_seconds, .. } => Some(*retry_after_seconds),
            ServiceError::InvalidArgument { .. }
            | ServiceError::NotFound { .. }
            | ServiceError::FailedPrecondition(_)
            | ServiceError::PayloadTooLarge { .. }
            | ServiceError::Unavailable
            | ServiceError::Unauthenticated(_)
            | ServiceError::PermissionDenied(_)
            | ServiceError::RequestTimeout { .. }
            | ServiceError::UnsupportedMediaType(_)
            | ServiceError::Internal(_) => None,
        }
    }

    /// Internal causes are logged with their whole chain (storage faults are
    /// logged where the write failed, once).
    fn log_internal(&self) {
        if let ServiceError::Internal(cause) = self {
            tracing::error!(error = format!("{cause:#}"), "internal error");
        }
    }
}

impl From<SpecError> for ServiceError {
    fn from(e: SpecError) -> Self {
        ServiceError::InvalidArgument { field: e.field.clone(), message: e.to_string() }
    }
}

/// Seconds a client is asked to wait after a storage fault.
const STORAGE_RETRY_AFTER: u64 = 5;

impl From<sqlx::Error> for ServiceError {
    fn from(e: sqlx::Error) -> Self {
        super::store::db_error("database", e)
    }
}

/// At most a short prefix of a client's input, for error messages.
pub fn short(input: &str) -> String {
    const MAX: usize = 64;
    match input.char_indices().nth(MAX) {
        Some((cut, _)) => format!("{}...", &input[..cut]),
        None => input.to_string(),
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        self.log_internal();
        let status = match &self {
            ServiceError::InvalidArgument { .. } => StatusCode::BAD_REQUEST,
            ServiceError::NotFound { .. } => StatusCode::NOT_FOUND,
            ServiceError::FailedPrecondition(_) => StatusCode::CONFLICT,
            ServiceError::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ServiceError::Unavailable | ServiceError::StorageUnavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ServiceError::ResourceExhausted { .. } => StatusCode::TOO_MANY_REQUESTS,
            ServiceError::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
            ServiceError::PermissionDenied(_) => StatusCode::FORBIDDEN,
            ServiceError::RequestTimeout { .. } => StatusCode::REQUEST_TIMEOUT,
            ServiceError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ServiceError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        let body = json!({ "error": { "code": self.code(), "message": self.to_string(), "field": self.field() } });
        let mut response = (status, Json(body)).into_response();
        if let Some(seconds) = self.retry_after() {
            response.headers_mut().insert(axum::http::header::RETRY_AFTER, seconds.into());
        }
        if matches!(self, ServiceError::Unauthenticated(_)) {
            response
                .headers_mut()
                .insert(axum::http::header::WWW_AUTHENTICATE, axum::http::HeaderValue::from_static("Bearer"));
        }
        if matches!(self, ServiceError::RequestTimeout { .. }) {
            response
                .headers_mut()
                .insert(axum::http::header::CONNECTION, axum::http::HeaderValue::from_static("close"));
        }
        response
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        e.log_internal();
        let message = e.to_string();
        match e {
            ServiceError::InvalidArgument { .. } => tonic::Status::invalid_argument(message),
            ServiceError::NotFound { .. } => tonic::Status::not_found(message),
            ServiceError::FailedPrecondition(_) => tonic::Status::failed_precondition(message),
            ServiceError::PayloadTooLarge { .. } => tonic::Status::resource_exhausted(message),
            ServiceError::Unavailable | ServiceError::StorageUnavailable(_) => tonic::Status::unavailable(message),
            ServiceError::ResourceExhausted { retry_after_seconds, .. } => {
                let mut status = tonic::Status::resource_exhausted(message);
                if let Ok(v) = retry_after_seconds.to_string().parse() {
                    status.metadata_mut().insert("retry-after", v);
                }
                status
            }
            ServiceError::Unauthenticated(_) => tonic::Status::unauthenticated(message),
            ServiceError::PermissionDenied(_) => tonic::Status::permission_denied(message),
            ServiceError::RequestTimeout { .. } => tonic::Status::deadline_exceeded(message),
            ServiceError::UnsupportedMediaType(_) => tonic::Status::invalid_argument(message),
            ServiceError::Internal(_) => tonic::Status::internal(message),
        }
    }
}
