//! The viewer page at `/`: plain HTML, CSS and JavaScript modules from `viewer/`, compiled into
//! the binary so the page needs neither network nor files at run time. The page talks to the
//! same API as any client: `/v1/cameras` for the list, `/v1/cameras/{id}/live` for pictures and
//! results, `/v1/detect` and `/v1/uploads` for what the user sends.

use std::sync::Arc;

use axum::http::{header, HeaderValue};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;

use crate::App;

/// Each file with its path and content type.
const FILES: [(&str, &str, &str); 4] = [
    ("/", include_str!("../viewer/index.html"), "text/html; charset=utf-8"),
    ("/viewer/app.js", include_str!("../viewer/app.js"), "text/javascript; charset=utf-8"),
    ("/viewer/draw.js", include_str!("../viewer/draw.js"), "text/javascript; charset=utf-8"),
    ("/viewer/style.css", include_str!("../viewer/style.css"), "text/css; charset=utf-8"),
];

pub fn routes() -> Router<Arc<App>> {
    FILES.iter().fold(Router::new(), |router, &(path, body, content_type)| {
        router.route(
            path,
            get(move || async move {
                (
                    [
                        (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
                        // The page changes with the binary, never under one.
                        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
                    ],
                    body,
                )
                    .into_response()
            }),
        )
    })
}
