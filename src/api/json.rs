//! Request bodies: JSON of the expected shape, or a problem that names the field.
//!
//! [`JsonBody`] is the one extractor every handler with a body uses. It keeps the body's bytes
//! (the idempotency layer fingerprints them), insists on `Content-Type: application/json` for a
//! non-empty body (a browser sends `text/plain` from any web page without asking first; JSON it
//! may only send after a CORS preflight this server never grants), refuses bodies over
//! [`MAX_BODY`], and parses with [`parse_json`]. A leaf module: no handler is imported here.

use super::error::ApiError;
use super::strict::Strict;
use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::header;
use serde::de::DeserializeOwned;

/// Largest request body accepted (bytes).
pub const MAX_BODY: usize = 1 << 20;

/// Parses a JSON body into `T`, naming the path of the first bad field
/// (`lens.focal_length_mm`, `axes[2]`) on failure. Objects only where `T` has named fields
/// ([`Strict`]).
pub fn parse_json<T: DeserializeOwned>(body: &str) -> Result<T, ApiError> {
    let de = &mut serde_json::Deserializer::from_str(body);
    let value: T = serde_path_to_error::deserialize(Strict(&mut *de)).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        // A syntax error is the body's, not a field's: serde's path there reads "?".
        let at = (inner.is_data() && path != "." && !path.is_empty() && !path.contains('?'))
            .then_some(path);
        ApiError::malformed(inner.to_string(), missing_field(at.clone(), &inner).or(at))
    })?;
    de.end()
        .map_err(|e| ApiError::malformed(e.to_string(), None))?;
    Ok(value)
}

/// The field a "missing field" error is about, under the path of the object that lacks it:
/// the path alone names the object, not what it lacks.
fn missing_field(at: Option<String>, e: &serde_json::Error) -> Option<String> {
    let text = e.to_string();
    let name = text.strip_prefix("missing field `")?.split('`').next()?;
    Some(match at {
        Some(object) => format!("{object}.{name}"),
        None => name.to_string(),
    })
}

/// A JSON body parsed into `T`, with its bytes kept. An empty body is refused as malformed;
/// handlers whose body may be absent take [`OptionalJsonBody`].
pub struct JsonBody<T> {
    pub value: T,
    pub bytes: Bytes,
}

/// The body's bytes, after the size and media-type checks.
async fn checked_bytes(req: Request) -> Result<Bytes, ApiError> {
    let is_json = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| {
            let essence = v
                .split(';')
                .next()
                .unwrap_or("")
                .trim()
                .to_ascii_lowercase();
            essence == "application/json" || essence.ends_with("+json")
        });
    let bytes = axum::body::to_bytes(req.into_body(), MAX_BODY)
        .await
        .map_err(|_| {
            ApiError::problem(
                413,
                "body-too-large",
                "The request body is too large",
                format!("at most {MAX_BODY} bytes"),
            )
        })?;
    if !bytes.iter().all(u8::is_ascii_whitespace) && is_json != Some(true) {
        return Err(ApiError::problem(
            415,
            "unsupported-media-type",
            "The body must be JSON",
            "send the body with Content-Type: application/json",
        )
        .with_field("Content-Type"));
    }
    Ok(bytes)
}

fn text(bytes: &Bytes) -> Result<&str, ApiError> {
    std::str::from_utf8(bytes).map_err(|_| ApiError::malformed("the body is not UTF-8", None))
}

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for JsonBody<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, _state: &S) -> Result<Self, Self::Rejection> {
        let bytes = checked_bytes(req).await?;
        let value = parse_json(text(&bytes)?)?;
        Ok(JsonBody { value, bytes })
    }
}

/// A body that may be absent: empty (or only white space) is `None`.
pub struct OptionalJsonBody<T>(pub Option<T>);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for OptionalJsonBody<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, _state: &S) -> Result<Self, Self::Rejection> {
        let bytes = checked_bytes(req).await?;
        let t = text(&bytes)?;
        if t.trim().is_empty() {
            return Ok(OptionalJsonBody(None));
        }
        Ok(OptionalJsonBody(Some(parse_json(t)?)))
    }
}

/// A query string parsed into `T`; a problem naming the parameter otherwise (axum's `Query`
/// answers in plain text and names nothing).
pub struct QueryParams<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> axum::extract::FromRequestParts<S> for QueryParams<T> {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        _state: &S,
    ) -> Result<Self, Self::Rejection> {
        let q = parts.uri.query().unwrap_or("");
        let de = serde_urlencoded::Deserializer::new(url_parse(q));
        serde_path_to_error::deserialize(de)
            .map(QueryParams)
            .map_err(|e| {
                let path = e.path().to_string();
                let field = (path != "." && !path.is_empty()).then_some(path);
                let mut p = ApiError::malformed(e.into_inner().to_string(), field);
                p.title = "A query parameter is not valid".into();
                p
            })
    }
}

fn url_parse(q: &str) -> form_urlencoded::Parse<'_> {
    form_urlencoded::parse(q.as_bytes())
}

/// A query flag of `0` or `1` (absent: 0), or a 422 naming `field`; `what` says what 1 asks
/// for.
pub fn query_flag(field: &str, value: Option<u8>, what: &str) -> Result<bool, ApiError> {
    match value {
        None | Some(0) => Ok(false),
        Some(1) => Ok(true),
        Some(other) => Err(ApiError::invalid_field(
            field,
            format!("{other}: 1 {what}, 0 (or nothing) not to"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        a: f64,
    }

    #[derive(Debug, serde::Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        #[serde(default)]
        x: Option<f64>,
        #[serde(default)]
        inner: Option<Inner>,
        #[serde(default)]
        list: Vec<Inner>,
    }

    /// A syntax error names no field ("?" was serde's path there); a bad value names its own.
    #[test]
    fn a_syntax_error_names_no_field() {
        for body in [r#"{"x": 1,"#, r#"{"inner": {"a": }"#, "{x: 1}"] {
            let e = parse_json::<Outer>(body).unwrap_err();
            assert_eq!(e.field, None, "{body}");
        }
        let e = parse_json::<Outer>(r#"{"inner": {"a": "two"}}"#).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("inner.a"));
    }

    #[test]
    fn objects_only_where_fields_are_named_at_every_depth() {
        let ok: Outer = parse_json(r#"{"x": 1, "inner": {"a": 2}, "list": [{"a": 3}]}"#).unwrap();
        assert_eq!(ok.inner, Some(Inner { a: 2.0 }));
        // serde alone accepts each of these positionally.
        for (body, field) in [
            ("[1]", None),
            (r#"{"inner": [2]}"#, Some("inner")),
            (r#"{"list": [[3]]}"#, Some("list[0]")),
        ] {
            let e = parse_json::<Outer>(body).unwrap_err();
            assert_eq!(e.status, 400, "{body}");
            assert_eq!(e.field.as_deref(), field, "{body}: {e}");
        }
        // Trailing text after the value is refused too.
        assert!(parse_json::<Outer>(r#"{"x": 1} {"x": 2}"#).is_err());
    }

    /// A missing field is named, under the object that lacks it; so is a bad tag of an enum
    /// the scene's textures are, and a value in a list.
    #[test]
    fn a_missing_field_and_an_unknown_kind_are_named() {
        use scheim_sim::camera::scene::Scene;
        let e = parse_json::<Scene>(r#"{"background": 0.1}"#).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("planes"), "{e}");
        let e = parse_json::<Outer>(r#"{"inner": {}}"#).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("inner.a"), "{e}");
        let e = parse_json::<Outer>(r#"{"list": [{"a": 1}, {}]}"#).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("list[1].a"), "{e}");
        let plane = r#"{"center_mm": [0, 0, -2000], "normal": [0, 0, 1], "width_mm": 30,
            "height_mm": 30, "rotation_deg": 0, "texture": {"kind": "nonesuch"}}"#;
        let e = parse_json::<Scene>(&format!(r#"{{"background": 0.1, "planes": [{plane}]}}"#))
            .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("planes[0].texture.kind"), "{e}");
        for texture in [r#"{"square_mm": 2}"#, r#""checkerboard""#, r#"{"kind": 3}"#] {
            let body = format!(
                r#"{{"background": 0.1, "planes": [{}]}}"#,
                plane.replace(r#"{"kind": "nonesuch"}"#, texture)
            );
            let e = parse_json::<Scene>(&body).unwrap_err();
            assert!(
                e.field
                    .as_deref()
                    .is_some_and(|f| f.starts_with("planes[0].texture")),
                "{texture}: {e} names {:?}",
                e.field
            );
        }
    }
}
