//! The server's errors: start-up failures, and the JSON error bodies clients receive.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// What can stop the server from starting or serving.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error(transparent)]
    Pipeline(#[from] darf_core::Error),
    #[error("inference worker {index}: {detail}")]
    Worker { index: usize, detail: String },
    #[error("metrics: {0}")]
    Metrics(String),
    #[error("{context}: {source}")]
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
}

impl From<prometheus::Error> for ServerError {
    fn from(e: prometheus::Error) -> Self {
        ServerError::Metrics(e.to_string())
    }
}

/// The body of every error response and stream error message: a stable code and a sentence.
#[derive(Debug, Clone, Serialize)]
pub struct ErrorBody {
    pub error: &'static str,
    pub detail: String,
}

/// An HTTP error: status plus [`ErrorBody`] as JSON.
#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub body: ErrorBody,
}

impl ApiError {
    pub fn new(status: StatusCode, error: &'static str, detail: impl Into<String>) -> Self {
        ApiError { status, body: ErrorBody { error, detail: detail.into() } }
    }

    pub fn bad_request(detail: impl Into<String>) -> Self {
        ApiError::new(StatusCode::BAD_REQUEST, "bad_request", detail)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut response = (self.status, axum::Json(self.body)).into_response();
        if self.status == StatusCode::UNAUTHORIZED {
            response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

/// Why one frame could not be processed.
#[derive(Debug, Clone)]
pub enum FrameError {
    /// Not a decodable image (garbage, truncated, 0×0).
    BadImage(String),
    /// Decodable, but more pixels than the server accepts.
    TooLarge(String),
    /// The request's options were refused by the pipeline.
    BadOptions(String),
    /// A stream frame's timestamp does not come after the previous frame's.
    BadTimestamp(String),
    /// The pipeline failed on a valid image.
    Internal(String),
}

impl FrameError {
    pub fn body(&self) -> ErrorBody {
        match self {
            FrameError::BadImage(d) => ErrorBody { error: "bad_image", detail: d.clone() },
            FrameError::TooLarge(d) => ErrorBody { error: "image_too_large", detail: d.clone() },
            FrameError::BadOptions(d) => ErrorBody { error: "bad_request", detail: d.clone() },
            FrameError::BadTimestamp(d) => ErrorBody { error: "bad_timestamp", detail: d.clone() },
            FrameError::Internal(d) => ErrorBody { error: "internal", detail: d.clone() },
        }
    }

    pub fn status(&self) -> StatusCode {
        match self {
            FrameError::BadImage(_) | FrameError::TooLarge(_) | FrameError::BadOptions(_) | FrameError::BadTimestamp(_) => {
                StatusCode::BAD_REQUEST
            }
            FrameError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }
}

impl From<FrameError> for ApiError {
    fn from(e: FrameError) -> Self {
        ApiError { status: e.status(), body: e.body() }
    }
}
