//! The one place where errors become gRPC statuses, each with a short reason label for metrics.

use tonic::{Code, Status};

use crate::engine::EngineError;
use crate::error::{Error, InputError};

/// A failed RPC: what the client sees and the `reason` label it is counted under.
#[derive(Debug)]
pub struct Failure {
    pub status: Status,
    pub reason: &'static str,
}

impl Failure {
    pub fn new(code: Code, reason: &'static str, message: impl Into<String>) -> Self {
        Self { status: Status::new(code, message), reason }
    }

    pub fn invalid(message: impl Into<String>) -> Self {
        Self::new(Code::InvalidArgument, "invalid_argument", message)
    }

    pub fn unavailable(message: impl Into<String>) -> Self {
        Self::new(Code::Unavailable, "unavailable", message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(Code::Internal, "internal", message)
    }

    /// The payload that arrived is not the one announced (truncated, too long, wrong checksum): resend it.
    pub fn data_loss(message: impl Into<String>) -> Self {
        Self::new(Code::DataLoss, "data_loss", message)
    }

    /// A well-formed request for something that cannot be done as things are (e.g. a broken checkpoint).
    pub fn failed_precondition(reason: &'static str, message: impl Into<String>) -> Self {
        Self::new(Code::FailedPrecondition, reason, message)
    }
}

/// The gRPC name of a status code (`INVALID_ARGUMENT`), the `code` label of the request metrics.
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

impl Failure {
    /// The call's deadline had passed on arrival, or passed while it waited.
    pub fn deadline_passed() -> Self {
        EngineError::DeadlineExceeded.into()
    }

    /// A critic call not received and answered within the server's `request_timeout_s` (e.g. a body that never
    /// ends).
    pub fn request_timed_out(limit: std::time::Duration) -> Self {
        Self::new(
            Code::DeadlineExceeded,
            "request_timeout",
            format!(
                "the request was not received and answered within this server's request_timeout_s of {} s",
                limit.as_secs_f64()
            ),
        )
    }

    /// The status tonic gave a request it could not read (before any handler ran), made the documented one:
    /// a body that is not the RPC's message, or one over the size limit, is INVALID_ARGUMENT (tonic says INTERNAL
    /// and OUT_OF_RANGE). None for any other status.
    pub fn from_transport(status: &Status) -> Option<Self> {
        let message = status.message();
        match status.code() {
            Code::Internal if message.starts_with("failed to decode Protobuf message") => {
                Some(Self::invalid(format!("the request body is not a valid protobuf message of this RPC ({message})")))
            }
            Code::OutOfRange if message.contains("decoded message length too large") => {
                let sizes = message.split_once("found ").map_or(message, |(_, rest)| rest);
                Some(Self::invalid(format!("request too large: {}", sizes.replace("the limit is:", "the limit is"))))
            }
            _ => None,
        }
    }
}

impl From<InputError> for Failure {
    fn from(e: InputError) -> Self {
        Self::invalid(e.to_string())
    }
}

impl From<EngineError> for Failure {
    fn from(e: EngineError) -> Self {
        let (code, reason) = match &e {
            EngineError::QueueFull(_) => (Code::ResourceExhausted, "queue_full"),
            EngineError::DeadlineExceeded => (Code::DeadlineExceeded, "deadline_exceeded"),
            EngineError::ShuttingDown => (Code::Unavailable, "shutting_down"),
            EngineError::BackendDead => (Code::Unavailable, "backend_dead"),
            EngineError::Internal(_) => (Code::Internal, "internal"),
        };
        Self::new(code, reason, e.to_string())
    }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        match e {
            Error::Input(input) => input.into(),
            other => Self::new(Code::Internal, "internal", other.to_string()),
        }
    }
}
