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
            ServiceError::Unavailable => "unavailable",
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
            | ServiceError::Internal(_) => None,
        }
    }

    fn log_internal(&self) {
        if let ServiceError::Internal(cause) = self {
            tracing::error!(error = ?cause, "internal error");
        }
    }
}

impl From<SpecError> for ServiceError {
    fn from(e: SpecError) -> Self {
        ServiceError::InvalidArgument { field: e.field.clone(), message: e.to_string() }
    }
}

impl From<sqlx::Error> for ServiceError {
    fn from(e: sqlx::Error) -> Self {
        ServiceError::Internal(e.into())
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
            ServiceError::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            ServiceError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        let body = json!({ "error": { "code": self.code(), "message": self.to_string(), "field": self.field() } });
        (status, Json(body)).into_response()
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
            ServiceError::Unavailable => tonic::Status::unavailable(message),
            ServiceError::Internal(_) => tonic::Status::internal(message),
        }
    }
}
