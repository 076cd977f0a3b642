//! Error codes mapped once onto gRPC status codes.
//!
//! Servers build a `tonic::Status` only through [`Code::status`]; clients decide what to
//! retry through [`retryable`].

/// Gallop's error kinds on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Code {
    /// A request or chunk failed validation.
    InvalidArgument,
    /// A bounded resource (queue bytes) is full.
    ResourceExhausted,
    /// Unknown version or tag.
    NotFound,
    /// The server is shutting down or not ready.
    Unavailable,
    /// Internal failure (I/O); the cause is logged, not sent.
    Internal,
    /// No valid credentials (missing or unknown token).
    Unauthenticated,
    /// Valid credentials whose role may not make the call.
    PermissionDenied,
    /// The system is not in the state the call needs (a promotion that does not beat the
    /// promoted version, or raced another one).
    FailedPrecondition,
}

impl Code {
    /// The matching gRPC code.
    pub fn grpc(self) -> tonic::Code {
        match self {
            Code::InvalidArgument => tonic::Code::InvalidArgument,
            Code::ResourceExhausted => tonic::Code::ResourceExhausted,
            Code::NotFound => tonic::Code::NotFound,
            Code::Unavailable => tonic::Code::Unavailable,
            Code::Internal => tonic::Code::Internal,
            Code::Unauthenticated => tonic::Code::Unauthenticated,
            Code::PermissionDenied => tonic::Code::PermissionDenied,
            Code::FailedPrecondition => tonic::Code::FailedPrecondition,
        }
    }

    /// A status with this code and message.
    pub fn status(self, msg: impl Into<String>) -> tonic::Status {
        tonic::Status::new(self.grpc(), msg)
    }
}

/// Whether a client should retry a call that failed with `code` (with backoff).
pub fn retryable(code: tonic::Code) -> bool {
    matches!(
        code,
        tonic::Code::Unavailable
            | tonic::Code::DeadlineExceeded
            | tonic::Code::ResourceExhausted
            | tonic::Code::Unknown
            | tonic::Code::Cancelled
    )
}
