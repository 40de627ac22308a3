//! `GET /v1/openapi.json`: an OpenAPI 3.1 document generated from the route table that also
//! builds the router ([`super::server::routes`]), so every path and method it lists exists and
//! every route is listed. Errors are RFC 9457 problem documents, described once.

use super::server::routes;
use axum::Json;
use serde_json::{json, Map, Value};

pub fn generate() -> Value {
    let settings = schemars::generate::SchemaSettings::draft2020_12().with(|s| {
        s.definitions_path = "/components/schemas".into();
        s.meta_schema = None;
    });
    let mut generator = settings.into_generator();
    let mut paths = Map::new();
    for r in routes() {
        let mut op = json!({
            "summary": r.summary,
            "operationId": format!("{} {}", r.method, r.path),
            "responses": {
                r.ok.0.to_string(): {
                    "description": "success",
                    "content": { r.ok.1: r.response.map(|f| json!({ "schema": f(&mut generator) })).unwrap_or(json!({})) },
                },
                "4XX": { "description": "refused; the problem names the field", "content": { "application/problem+json": { "schema": { "$ref": "#/components/schemas/Problem" } } } },
                "5XX": { "description": "hardware unavailable or failed", "content": { "application/problem+json": { "schema": { "$ref": "#/components/schemas/Problem" } } } },
            },
        });
        let params: Vec<Value> = r
            .path
            .split('/')
            .filter_map(|seg| seg.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
            .map(|name| json!({ "name": name, "in": "path", "required": true, "schema": { "type": "string" } }))
            .chain(r.needs_lease.then(|| json!({
                "name": "Motion-Lease", "in": "header", "required": false,
                "description": "The lease's id; needed while a lease is held",
                "schema": { "type": "string" },
            })))
            .chain(r.body.is_some().then(|| json!({
                "name": "Idempotency-Key", "in": "header", "required": false,
                "description": "A retry with the same key and body gets the first answer",
                "schema": { "type": "string" },
            })))
            .collect();
        if !params.is_empty() {
            op["parameters"] = Value::Array(params);
        }
        if let Some(body) = r.body {
            let schema = r
                .request
                .map(|f| json!({ "schema": f(&mut generator) }))
                .unwrap_or(json!({}));
            op["requestBody"] =
                json!({ "description": body, "content": { "application/json": schema } });
        }
        if r.method != axum::http::Method::GET {
            op["security"] = json!([{}, { "bearer": [] }]);
        }
        let entry = paths
            .entry(r.path.to_string())
            .or_insert_with(|| Value::Object(Map::new()));
        entry[r.method.as_str().to_ascii_lowercase()] = op;
    }
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "scheimd",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Controller of a motorized Scheimpflug iris camera. Degrees and mm at every interface; vectors in the camera frame {C} (OPTICS.md).",
        },
        "paths": paths,
        "components": {
            "schemas": problem_and(generator.take_definitions(true)),
            "securitySchemes": { "bearer": { "type": "http", "scheme": "bearer", "description": "http.token; required for mutating calls when one is configured" } },
        },
    })
}

/// The generated schemas and the problem document's.
fn problem_and(mut schemas: Map<String, Value>) -> Value {
    schemas.insert(
        "Problem".into(),
        json!({
                    "type": "object",
                    "required": ["type", "title", "status", "detail"],
                    "properties": {
                        "type": { "type": "string", "format": "uri" },
                        "title": { "type": "string" },
                        "status": { "type": "integer" },
                        "detail": { "type": "string" },
                        "field": { "type": "string", "description": "JSON path of the offending field" },
                    },
        }),
    );
    Value::Object(schemas)
}

pub async fn document() -> Json<Value> {
    Json(generate())
}

#[cfg(test)]
mod tests {
    #[test]
    fn bodies_have_schemas_that_resolve() {
        let doc = super::generate();
        let schemas = doc["components"]["schemas"].as_object().unwrap();
        let body = &doc["paths"]["/v1/sweeps"]["post"]["requestBody"]["content"]
            ["application/json"]["schema"];
        assert_eq!(body["$ref"], "#/components/schemas/SweepRequest", "{body}");
        // Every reference in the document names a schema that is there.
        let text = doc.to_string();
        for part in text.split("\"$ref\":\"#/components/schemas/").skip(1) {
            let name = part.split('"').next().unwrap();
            assert!(schemas.contains_key(name), "dangling $ref {name}");
        }
        for name in [
            "AxisTargets",
            "SweepRequest",
            "VolumeRequest",
            "Pose",
            "Manifest",
            "StatusResponse",
            "CameraSettings",
        ] {
            assert!(schemas.contains_key(name), "{name} missing");
        }
        // Pose is described in degrees, as it is on the wire.
        assert!(schemas["Pose"]["properties"]["lens_tilt_deg"].is_object());
    }
}
