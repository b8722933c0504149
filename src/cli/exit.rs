//! Exit statuses scripts can tell apart (listed in the README):
//!
//! | status | meaning |
//! |---|---|
//! | 0 | success |
//! | 1 | internal error (a bug, or an unexpected failure) |
//! | 2 | usage: unknown flag, missing argument, bad flag value |
//! | 3 | invalid input: a spec, a file, a field the server refused |
//! | 4 | not found: no such experiment, policy, token or file |
//! | 5 | unavailable: the server or database cannot be reached or is shutting down, a limit or rate was hit (retry later) |
//! | 6 | not allowed: no token, an unknown one, or a role that may not |
//! | 7 | conflict: the request contradicts the current state (already cancelled, a reused idempotency key) |

use std::process::ExitCode;

use crate::service::error::ServiceError;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Exit {
    Internal = 1,
    Usage = 2,
    Invalid = 3,
    NotFound = 4,
    Unavailable = 5,
    Denied = 6,
    Conflict = 7,
}

impl From<Exit> for ExitCode {
    fn from(e: Exit) -> ExitCode {
        ExitCode::from(e as u8)
    }
}

/// An error that knows its exit status.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct Failure {
    pub exit: Exit,
    pub message: String,
}

pub fn fail(exit: Exit, message: impl Into<String>) -> anyhow::Error {
    Failure { exit, message: message.into() }.into()
}

fn of_grpc(code: tonic::Code) -> Exit {
    use tonic::Code;
    match code {
        Code::InvalidArgument | Code::OutOfRange => Exit::Invalid,
        Code::NotFound => Exit::NotFound,
        Code::Unavailable | Code::ResourceExhausted | Code::DeadlineExceeded | Code::Aborted => Exit::Unavailable,
        Code::Unauthenticated | Code::PermissionDenied => Exit::Denied,
        Code::FailedPrecondition | Code::AlreadyExists => Exit::Conflict,
        _ => Exit::Internal,
    }
}

fn of_service(e: &ServiceError) -> Exit {
    match e {
        ServiceError::InvalidArgument { .. } | ServiceError::UnsupportedMediaType(_) => Exit::Invalid,
        ServiceError::NotFound { .. } => Exit::NotFound,
        ServiceError::FailedPrecondition(_) => Exit::Conflict,
        ServiceError::PayloadTooLarge { .. } => Exit::Invalid,
        ServiceError::Unavailable
        | ServiceError::StorageUnavailable(_)
        | ServiceError::ResourceExhausted { .. }
        | ServiceError::RequestTimeout { .. } => Exit::Unavailable,
        ServiceError::Unauthenticated(_) | ServiceError::PermissionDenied(_) => Exit::Denied,
        ServiceError::Internal(_) => Exit::Internal,
    }
}

/// The status for an error: the first cause in its chain that says.
pub fn classify(e: &anyhow::Error) -> Exit {
    for cause in e.chain() {
        if let Some(f) = cause.downcast_ref::<Failure>() {
            return f.exit;
        }
        if let Some(s) = cause.downcast_ref::<tonic::Status>() {
            return of_grpc(s.code());
        }
        if let Some(s) = cause.downcast_ref::<ServiceError>() {
            return of_service(s);
        }
        if cause.downcast_ref::<tonic::transport::Error>().is_some() || cause.downcast_ref::<sqlx::Error>().is_some() {
            return Exit::Unavailable;
        }
        if let Some(io) = cause.downcast_ref::<std::io::Error>() {
            return match io.kind() {
                std::io::ErrorKind::NotFound => Exit::NotFound,
                std::io::ErrorKind::ConnectionRefused | std::io::ErrorKind::TimedOut => Exit::Unavailable,
                std::io::ErrorKind::InvalidData | std::io::ErrorKind::InvalidInput => Exit::Invalid,
                _ => Exit::Internal,
            };
        }
        if cause.downcast_ref::<serde_json::Error>().is_some() {
            return Exit::Invalid;
        }
    }
    Exit::Internal
}

pub fn report(e: &anyhow::Error) -> ExitCode {
    eprintln!("error: {e:#}");
    classify(e).into()
}
