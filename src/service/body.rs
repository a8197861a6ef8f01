//! Request bodies read up to the configured limit and parsed, with the service's error answers:
//! a syntax error is 400 `malformed_json`, a well-formed body of the wrong shape 422
//! `invalid_field`, a body over the limit 413 `body_too_large`.

use super::error::{ApiError, ApiResult, ErrorKind};
use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, header};
use serde::de::DeserializeOwned;

/// Reads the body up to the limit and parses it as JSON `T`.
pub async fn json_body<T: DeserializeOwned>(
    limit: usize,
    headers: &HeaderMap,
    body: Body,
) -> ApiResult<T> {
    if let Some(ct) = headers.get(header::CONTENT_TYPE)
        && !ct
            .to_str()
            .unwrap_or("")
            .to_ascii_lowercase()
            .starts_with("application/json")
    {
        return Err(ApiError::new(
            ErrorKind::UnsupportedMediaType,
            "send the body as application/json",
        ));
    }
    let bytes = read_limited(limit, body).await?;
    parse_json(&bytes)
}

/// Reads the body up to `limit` bytes (`max_body_bytes`). A larger body is still read to its end, up to
/// [`drain_limit`] more bytes and thrown away, before the 413 is answered: a client that
/// writes its whole body before it reads then gets the 413 instead of a reset connection
/// (closing with unread bytes makes the kernel send a reset). Past that bound the connection is
/// closed after the answer.
pub async fn read_limited(limit: usize, body: Body) -> ApiResult<Bytes> {
    use http_body_util::BodyExt;
    let too_large = || {
        ApiError::new(
            ErrorKind::BodyTooLarge,
            format!("the body is larger than {limit} bytes"),
        )
    };
    let mut body = body;
    let mut kept = Vec::new();
    let mut read = 0usize;
    let bound = limit.saturating_add(drain_limit(limit));
    while let Some(frame) = body.frame().await {
        let Ok(frame) = frame else {
            // The client went away or sent a broken chunk: the body is not whole.
            return Err(ApiError::new(
                ErrorKind::MalformedJson,
                "the body ended before it was complete",
            ));
        };
        let Ok(data) = frame.into_data() else {
            continue;
        };
        read = read.saturating_add(data.len());
        if read <= limit {
            kept.extend_from_slice(&data);
        } else if read > bound {
            return Err(too_large().closing());
        }
    }
    if read > limit {
        return Err(too_large());
    }
    Ok(Bytes::from(kept))
}

/// How much of a body over the limit is read and discarded before a 413: as much again as the
/// limit, at least 8 MiB.
pub fn drain_limit(limit: usize) -> usize {
    limit.max(8 << 20)
}

/// Parses a body that must be a JSON object into `T`: malformed JSON is 400, well-formed JSON
/// of the wrong shape (an array, a number out of `f64`'s range, a bad field) 422. serde would
/// take a JSON array for a struct (its fields in order); the API's bodies are objects only.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> ApiResult<T> {
    let first = bytes.iter().find(|b| !b.is_ascii_whitespace());
    let value = serde_json::from_slice::<serde::de::IgnoredAny>(bytes);
    if value.is_ok() && first != Some(&b'{') {
        return Err(ApiError::new(
            ErrorKind::InvalidField,
            "the body must be a JSON object",
        ));
    }
    serde_json::from_slice(bytes).map_err(|e| {
        use serde_json::error::Category;
        let out_of_range = e.to_string().starts_with("number out of range");
        match e.classify() {
            Category::Data => ApiError::new(ErrorKind::InvalidField, e.to_string()),
            Category::Syntax if out_of_range => {
                ApiError::new(ErrorKind::InvalidField, e.to_string())
            }
            Category::Syntax | Category::Eof | Category::Io => {
                ApiError::new(ErrorKind::MalformedJson, e.to_string())
            }
        }
    })
}
