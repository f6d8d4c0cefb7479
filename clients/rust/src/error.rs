//! `ClientError`: the critic's status codes as a typed enum, each carrying the server's message.

use tonic::{Code, Status};

/// A failed call. The status-code variants carry the server's message verbatim; `InvalidInput` and
/// `Config` are raised by the client itself, before anything is sent.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClientError {
    /// INVALID_ARGUMENT: the request is malformed; the message names the field and the limit.
    #[error("INVALID_ARGUMENT: {0}")]
    InvalidArgument(String),
    /// RESOURCE_EXHAUSTED: the server's queue is full. Back off and try later.
    #[error("RESOURCE_EXHAUSTED: {0}")]
    ResourceExhausted(String),
    /// DEADLINE_EXCEEDED: the call's deadline passed before the critic answered.
    #[error("DEADLINE_EXCEEDED: {0}")]
    DeadlineExceeded(String),
    /// UNAUTHENTICATED: auth is on and no bearer token was sent.
    #[error("UNAUTHENTICATED: {0}")]
    Unauthenticated(String),
    /// PERMISSION_DENIED: the bearer token is not one of the server's robot tokens.
    #[error("PERMISSION_DENIED: {0}")]
    PermissionDenied(String),
    /// UNAVAILABLE: unreachable, loading its model, or draining. Retried with backoff before it surfaces.
    #[error("UNAVAILABLE: {0}")]
    Unavailable(String),
    /// Any other status code.
    #[error("{code:?}: {message}")]
    Other { code: Code, message: String },
    /// The client's own check of the inputs failed (a shape that does not add up); nothing was sent.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// Bad client options (URL, TLS, token).
    #[error("client configuration: {0}")]
    Config(String),
}

impl ClientError {
    /// The gRPC status code, for the variants that come from the server.
    pub fn code(&self) -> Option<Code> {
        Some(match self {
            Self::InvalidArgument(_) => Code::InvalidArgument,
            Self::ResourceExhausted(_) => Code::ResourceExhausted,
            Self::DeadlineExceeded(_) => Code::DeadlineExceeded,
            Self::Unauthenticated(_) => Code::Unauthenticated,
            Self::PermissionDenied(_) => Code::PermissionDenied,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Other { code, .. } => *code,
            Self::InvalidInput(_) | Self::Config(_) => return None,
        })
    }

    /// The message: the server's own text for status codes.
    pub fn message(&self) -> &str {
        match self {
            Self::InvalidArgument(m)
            | Self::ResourceExhausted(m)
            | Self::DeadlineExceeded(m)
            | Self::Unauthenticated(m)
            | Self::PermissionDenied(m)
            | Self::Unavailable(m)
            | Self::InvalidInput(m)
            | Self::Config(m) => m,
            Self::Other { message, .. } => message,
        }
    }
}

impl From<Status> for ClientError {
    fn from(status: Status) -> Self {
        let message = status.message().to_string();
        match status.code() {
            Code::InvalidArgument => Self::InvalidArgument(message),
            Code::ResourceExhausted => Self::ResourceExhausted(message),
            Code::DeadlineExceeded => Self::DeadlineExceeded(message),
            Code::Unauthenticated => Self::Unauthenticated(message),
            Code::PermissionDenied => Self::PermissionDenied(message),
            Code::Unavailable => Self::Unavailable(message),
            code => Self::Other { code, message },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_status_code_maps_to_its_variant_with_the_message() {
        let cases = [
            (Code::InvalidArgument, ClientError::InvalidArgument("m".into())),
            (Code::ResourceExhausted, ClientError::ResourceExhausted("m".into())),
            (Code::DeadlineExceeded, ClientError::DeadlineExceeded("m".into())),
            (Code::Unauthenticated, ClientError::Unauthenticated("m".into())),
            (Code::PermissionDenied, ClientError::PermissionDenied("m".into())),
            (Code::Unavailable, ClientError::Unavailable("m".into())),
            (Code::Internal, ClientError::Other { code: Code::Internal, message: "m".into() }),
        ];
        for (code, want) in cases {
            let got = ClientError::from(Status::new(code, "m"));
            assert_eq!(got, want);
            assert_eq!(got.code(), Some(code));
            assert_eq!(got.message(), "m");
        }
        assert_eq!(
            ClientError::InvalidArgument("dims must be 14".into()).to_string(),
            "INVALID_ARGUMENT: dims must be 14"
        );
        assert_eq!(ClientError::Config("x".into()).code(), None);
    }

    #[test]
    fn no_status_code_is_lost() {
        // Codes without a variant of their own (OUT_OF_RANGE, INTERNAL, ...) keep theirs in `Other`.
        for n in 1..=16 {
            let code = Code::from_i32(n);
            let got = ClientError::from(Status::new(code, "m"));
            assert_eq!((got.code(), got.message()), (Some(code), "m"), "{code:?}");
        }
    }
}
