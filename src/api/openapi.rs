//! `GET /v1/openapi.json`: an OpenAPI 3.1 document generated from the route table that also
//! builds the router ([`super::routes::routes`]), so every path and method it lists exists,
//! every route is listed, and what a route asks (token, lease, idempotency key, body) is what
//! its layers check. Errors are RFC 9457 problem documents, described once.

use super::routes::{routes, Access, Body, LeaseRule, Param};
use super::state::AppState;
use crate::optics::Axis;
use axum::extract::State;
use axum::Json;
use serde_json::{json, Map, Value};

/// What the document says of the rig it is served by: its axes with their soft limits, and its
/// sensor. With it, a request the schema allows is one this rig can do (a move within the
/// limits, an ROI within the sensor).
#[derive(Debug, Clone)]
pub struct RigFacts {
    pub axes: Vec<(Axis, Option<(f64, f64)>)>,
    pub sensor_px: (u32, u32),
}

fn problem_response(description: &str) -> Value {
    json!({
        "description": description,
        "content": { "application/problem+json": { "schema": { "$ref": "#/components/schemas/Problem" } } },
    })
}

/// A query-string type's schema, as OpenAPI parameters (one per property).
fn query_parameters(schema: &Value, defs: &Map<String, Value>) -> Vec<Value> {
    let schema = match schema.get("$ref").and_then(|r| r.as_str()) {
        Some(r) => r
            .rsplit('/')
            .next()
            .and_then(|name| defs.get(name))
            .unwrap_or(schema),
        None => schema,
    };
    let required: Vec<&str> = schema["required"]
        .as_array()
        .map(|r| r.iter().filter_map(|v| v.as_str()).collect())
        .unwrap_or_default();
    schema["properties"]
        .as_object()
        .map(|props| {
            props
                .iter()
                .map(|(name, s)| {
                    let mut s = s.clone();
                    let description = s
                        .as_object_mut()
                        .and_then(|o| o.remove("description"))
                        .unwrap_or(Value::Null);
                    json!({
                        "name": name, "in": "query", "required": required.contains(&name.as_str()),
                        "description": description, "schema": s,
                    })
                })
                .collect()
        })
        .unwrap_or_default()
}

/// The document as it stands for any rig.
pub fn generate() -> Value {
    generate_for(None)
}

/// The document, for `rig` when given ([`RigFacts`]).
pub fn generate_for(rig: Option<&RigFacts>) -> Value {
    let settings = schemars::generate::SchemaSettings::draft2020_12().with(|s| {
        s.definitions_path = "/components/schemas".into();
        s.meta_schema = None;
    });
    let mut generator = settings.into_generator();
    let mut paths = Map::new();
    for r in routes() {
        let mut responses = Map::new();
        for &(status, media) in r.ok {
            let entry = responses
                .entry(status.to_string())
                .or_insert_with(|| json!({ "description": "success" }));
            if let Some(media) = media {
                let schema = match (media, r.response) {
                    ("application/json", Some(f)) => f(&mut generator).to_value(),
                    ("application/json", None) => json!({}),
                    ("text/plain" | "application/openmetrics-text", _) => {
                        json!({ "type": "string" })
                    }
                    (m, _) => {
                        json!({ "type": "string", "format": "binary", "contentMediaType": m })
                    }
                };
                entry["content"][media] = json!({ "schema": schema });
                // A stream of server-sent events: the schema of each event's `data` (the
                // stream itself is text; OpenAPI 3.2 would call this `itemSchema`).
                if let ("text/event-stream", Some(f)) = (media, r.response) {
                    entry["content"][media]["x-event-data"] = f(&mut generator).to_value();
                }
            }
        }
        for l in r.links.iter() {
            let params: Map<String, Value> = l
                .parameters
                .iter()
                // Strings, constants too: the OpenAPI 3.1 schema types a link's parameters so
                // (openapi-spec-validator refuses a number), and a path parameter is text.
                .map(|(k, v)| (k.to_string(), json!(v)))
                .collect();
            if let Some(entry) = responses.get_mut(&l.status.to_string()) {
                entry["links"][l.name] =
                    json!({ "operationId": l.operation_id, "parameters": params });
            }
        }
        responses.insert(
            "4XX".into(),
            problem_response("refused: the problem's `field` names what to change"),
        );
        responses.insert(
            "5XX".into(),
            problem_response("the hardware is unavailable or failed"),
        );
        let mut op = json!({
            "summary": r.summary,
            "operationId": r.operation_id,
            "responses": responses,
        });
        let mut params: Vec<Value> = r
            .params
            .iter()
            .map(|(name, ty)| {
                let schema = match ty {
                    Param::Integer(max) => {
                        json!({ "type": "integer", "minimum": 0, "maximum": max })
                    }
                    Param::Id => json!({ "type": "string", "pattern": "^[A-Za-z0-9_-]{1,64}$" }),
                };
                json!({ "name": name, "in": "path", "required": true, "schema": schema })
            })
            .collect();
        if let Some(q) = r.query {
            let s = q(&mut generator).to_value();
            let defs = generator.definitions().clone();
            params.extend(query_parameters(&s, &defs));
        }
        if r.lease != LeaseRule::None {
            params.push(json!({
                "name": "Motion-Lease", "in": "header", "required": false,
                "description": if r.lease == LeaseRule::Always {
                    "The motion lease's id; needed while a lease is held"
                } else {
                    "The motion lease's id; needed with \"apply\": true while a lease is held"
                },
                "schema": { "type": "string" },
            }));
        }
        if r.idempotent {
            params.push(json!({
                "name": "Idempotency-Key", "in": "header", "required": false,
                "description": "A retry with the same key and body gets the first answer again",
                "schema": { "type": "string", "pattern": super::idempotency::KEY_PATTERN },
            }));
        }
        if !params.is_empty() {
            op["parameters"] = Value::Array(params);
        }
        let body = match r.body {
            Body::None => None,
            Body::Required(d) => Some((d, true)),
            Body::Optional(d) => Some((d, false)),
        };
        if let Some((description, required)) = body {
            let schema = r
                .request
                .map(|f| json!({ "schema": f(&mut generator) }))
                .unwrap_or(json!({}));
            op["requestBody"] = json!({
                "description": description, "required": required,
                "content": { "application/json": schema },
            });
        }
        op["security"] = match r.access {
            Access::Mutate => json!([{}, { "bearer": [] }]),
            Access::Read | Access::Anyone => json!([{}]),
        };
        let entry = paths
            .entry(r.path.to_string())
            .or_insert_with(|| Value::Object(Map::new()));
        entry[r.method.as_str().to_ascii_lowercase()] = op;
    }
    let mut document = json!({
        "openapi": "3.1.0",
        "info": {
            "title": "scheimd",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Controller of a motorized Scheimpflug iris camera. Degrees and mm at every interface; vectors in the camera frame {C} (OPTICS.md).",
        },
        "servers": [{ "url": "/", "description": "this daemon" }],
        "paths": paths,
        "components": {
            "schemas": for_rig(problem_and(generator.take_definitions(true)), rig),
            "securitySchemes": { "bearer": { "type": "http", "scheme": "bearer", "description": "http.token; required for the calls that change state, but the stops, when one is configured" } },
        },
    });
    plain_enums(&mut document);
    document
}

/// The document as code generators read it. Every `oneOf` whose alternatives are all string
/// constants (schemars's form of a unit enum with documented values) made a plain
/// `{"type": "string", "enum": [...]}`, the values' descriptions moved into its description:
/// generators (openapi-python-client among them) read a `oneOf` of `const`s as its first value
/// only, and crash on the others. And boolean schemas where a property's or an item's schema
/// goes written as objects, which they refuse.
fn plain_enums(schema: &mut Value) {
    match schema {
        Value::Object(map) => {
            if let Some(values) = map.get("oneOf").and_then(string_constants) {
                let lines: Vec<String> = values
                    .iter()
                    .filter_map(|(v, d)| {
                        d.as_ref()
                            .map(|d| format!("- `{v}`: {}", d.replace('\n', " ")))
                    })
                    .collect();
                let mut description = map
                    .get("description")
                    .and_then(Value::as_str)
                    .unwrap_or_default()
                    .to_string();
                if !lines.is_empty() {
                    if !description.is_empty() {
                        description.push_str("\n\n");
                    }
                    description.push_str(&lines.join("\n"));
                }
                map.remove("oneOf");
                map.insert("type".into(), json!("string"));
                map.insert(
                    "enum".into(),
                    Value::Array(values.into_iter().map(|(v, _)| Value::String(v)).collect()),
                );
                if !description.is_empty() {
                    map.insert("description".into(), Value::String(description));
                }
            }
            // A boolean schema (`true`: anything, schemars's form of a JSON value) where a
            // generator expects an object: the same as `{}`.
            for key in ["items", "additionalItems", "not"] {
                if let Some(v) = map.get_mut(key) {
                    object_schema(v);
                }
            }
            for key in ["properties", "$defs", "patternProperties"] {
                if let Some(Value::Object(props)) = map.get_mut(key) {
                    props.values_mut().for_each(object_schema);
                }
            }
            for key in ["anyOf", "oneOf", "allOf", "prefixItems"] {
                if let Some(Value::Array(alts)) = map.get_mut(key) {
                    alts.iter_mut().for_each(object_schema);
                }
            }
            for v in map.values_mut() {
                plain_enums(v);
            }
        }
        Value::Array(items) => items.iter_mut().for_each(plain_enums),
        _ => {}
    }
}

/// `true` as `{}`, `false` as `{"not": {}}`.
fn object_schema(v: &mut Value) {
    match v {
        Value::Bool(true) => *v = json!({}),
        Value::Bool(false) => *v = json!({ "not": {} }),
        _ => {}
    }
}

/// The values (and their descriptions) of a `oneOf` of string constants and string enums,
/// or `None` when any alternative is something else.
fn string_constants(alternatives: &Value) -> Option<Vec<(String, Option<String>)>> {
    let mut out = Vec::new();
    for alt in alternatives.as_array()? {
        let alt = alt.as_object()?;
        if alt
            .keys()
            .any(|k| !matches!(k.as_str(), "const" | "enum" | "type" | "description"))
            || alt.get("type").is_some_and(|t| t != "string")
        {
            return None;
        }
        let description = alt
            .get("description")
            .and_then(Value::as_str)
            .map(str::to_string);
        match (alt.get("const"), alt.get("enum")) {
            (Some(Value::String(c)), None) => out.push((c.clone(), description)),
            (None, Some(Value::Array(values))) => {
                for v in values {
                    out.push((v.as_str()?.to_string(), description.clone()));
                }
            }
            _ => return None,
        }
    }
    (!out.is_empty()).then_some(out)
}

/// The schemas, narrowed to `rig`'s axes, soft limits and sensor.
fn for_rig(mut schemas: Value, rig: Option<&RigFacts>) -> Value {
    let Some(rig) = rig else {
        return schemas;
    };
    if let Some(props) = schemas["AxisTargets"]["properties"].as_object_mut() {
        props.retain(|name, _| {
            rig.axes
                .iter()
                .any(|(a, _)| format!("{}_{}", a.name(), a.external_unit()) == *name)
        });
        for (a, limits) in &rig.axes {
            let name = format!("{}_{}", a.name(), a.external_unit());
            if let (Some(p), Some((min, max))) = (props.get_mut(&name), limits) {
                p["minimum"] = json!(min);
                p["maximum"] = json!(max);
                if let Some(o) = p.as_object_mut() {
                    o.remove("exclusiveMinimum");
                }
            }
        }
    }
    let names: Vec<Value> = rig.axes.iter().map(|(a, _)| json!(a.name())).collect();
    schemas["HomeRequest"]["properties"]["axes"]["items"] =
        json!({ "type": "string", "enum": names });
    schemas["HomeRequest"]["properties"]["axes"]["maxItems"] = json!(names.len());
    let (w, h) = rig.sensor_px;
    if let Some(roi) = schemas["Roi"]["properties"].as_object_mut() {
        roi["x"]["maximum"] = json!(w.saturating_sub(1));
        roi["y"]["maximum"] = json!(h.saturating_sub(1));
        roi["width"]["maximum"] = json!(w);
        roi["height"]["maximum"] = json!(h);
    }
    schemas
}

/// Drops `"default": null` where the schema does not allow `null` (serde's default of an
/// `Option` the API refuses `null` for): a default the schema forbids would be a contradiction.
fn drop_impossible_defaults(v: &mut Value) {
    match v {
        Value::Object(o) => {
            let nullable = match o.get("type") {
                Some(Value::String(t)) => t == "null",
                Some(Value::Array(ts)) => ts.iter().any(|t| t == "null"),
                _ => o.contains_key("anyOf") || o.contains_key("oneOf"),
            };
            if o.get("default") == Some(&Value::Null) && !nullable {
                o.remove("default");
            }
            o.values_mut().for_each(drop_impossible_defaults);
        }
        Value::Array(a) => a.iter_mut().for_each(drop_impossible_defaults),
        _ => {}
    }
}

/// The generated schemas and the problem document's.
fn problem_and(mut schemas: Map<String, Value>) -> Value {
    for v in schemas.values_mut() {
        drop_impossible_defaults(v);
    }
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
                "field": { "type": "string", "description": "JSON path of the offending field, or the header's name" },
            },
        }),
    );
    Value::Object(schemas)
}

/// `GET /v1/openapi.json`, for the rig this daemon drives.
pub async fn document(State(st): State<AppState>) -> Json<Value> {
    let axes = st
        .acq
        .axes()
        .into_iter()
        .map(|a| (a, st.acq.stage().soft_limits(a)))
        .collect();
    let sensor_px = {
        let (i, _) = st.acq.camera_view();
        (i.width_px, i.height_px)
    };
    Json(generate_for(Some(&RigFacts { axes, sensor_px })))
}

#[cfg(test)]
mod tests {
    /// Unit enums are plain string enums with every value (a `oneOf` of `const`s is read by
    /// generators as its first value), their values' descriptions kept; no `oneOf` of string
    /// constants is left anywhere in the document.
    #[test]
    fn unit_enums_are_plain_string_enums() {
        let doc = super::generate();
        let schemas = &doc["components"]["schemas"];
        let values = |name: &str| -> Vec<String> {
            let s = &schemas[name];
            assert_eq!(s["type"], "string", "{name}: {s}");
            assert!(s.get("oneOf").is_none(), "{name}: {s}");
            s["enum"]
                .as_array()
                .unwrap_or_else(|| panic!("{name}: {s}"))
                .iter()
                .map(|v| v.as_str().unwrap().to_string())
                .collect()
        };
        let axes: Vec<String> = crate::optics::Axis::ALL
            .iter()
            .map(|a| a.name().to_string())
            .collect();
        assert_eq!(values("Axis"), axes);
        for (name, value) in [
            ("MoveState", "accepted"),
            ("MoveState", "idle"),
            ("SweepState", "cancelled"),
            ("SweepState", "running"),
            ("TriggerMode", "software"),
        ] {
            assert!(values(name).contains(&value.to_string()), "{name} {value}");
        }
        assert!(schemas["Axis"]["description"]
            .as_str()
            .unwrap()
            .contains("- `lens_tilt`: "));
        fn no_constant_one_of(v: &serde_json::Value) {
            match v {
                serde_json::Value::Object(m) => {
                    if let Some(alts) = m.get("oneOf") {
                        assert!(super::string_constants(alts).is_none(), "{v}");
                    }
                    m.values().for_each(no_constant_one_of);
                }
                serde_json::Value::Array(a) => a.iter().for_each(no_constant_one_of),
                _ => {}
            }
        }
        no_constant_one_of(&doc);
    }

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
        let said = schemas["Pose"]["description"].as_str().unwrap_or_default();
        assert!(
            said.contains("degrees") && !said.contains("Radians"),
            "{said}"
        );
        // Operation ids are unique.
        let mut ids: Vec<String> = Vec::new();
        for (_, methods) in doc["paths"].as_object().unwrap() {
            for (_, op) in methods.as_object().unwrap() {
                let id = op["operationId"].as_str().unwrap().to_string();
                assert!(!ids.contains(&id), "{id} twice");
                ids.push(id);
            }
        }
    }
}
