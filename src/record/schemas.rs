//! The JSON Schemas embedded in every recording, one per topic.
//!
//! Foxglove recognises its well-known schemas by name (`foxglove.Log`, ...), so those are named
//! exactly and list every field of Foxglove's definitions. The `cannula.*` schemas describe our
//! own messages precisely (`additionalProperties: false`) so an independent reader can validate
//! them.

use serde_json::{json, Value};

pub const STATE: &str = "cannula.State";
pub const CAN_FRAME: &str = "cannula.CanFrame";
pub const COMMAND: &str = "cannula.Command";
pub const RECORDER_STATS: &str = "cannula.RecorderStats";
pub const LOG: &str = "foxglove.Log";
pub const FRAME_TRANSFORMS: &str = "foxglove.FrameTransforms";
pub const SCENE_UPDATE: &str = "foxglove.SceneUpdate";

fn object(title: Option<&str>, properties: Value, closed: bool) -> Value {
    let required: Vec<Value> = properties
        .as_object()
        .map(|p| p.keys().map(|k| Value::String(k.clone())).collect())
        .unwrap_or_default();
    let mut o = json!({ "type": "object", "properties": properties, "required": required });
    if closed {
        o["additionalProperties"] = Value::Bool(false);
    }
    if let Some(t) = title {
        o["title"] = Value::String(t.to_string());
    }
    o
}

fn time() -> Value {
    json!({
        "type": "object", "title": "time",
        "properties": {
            "sec": { "type": "integer", "minimum": 0 },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 }
        },
        "required": ["sec", "nsec"]
    })
}

fn duration() -> Value {
    json!({
        "type": "object", "title": "duration",
        "properties": {
            "sec": { "type": "integer" },
            "nsec": { "type": "integer", "minimum": 0, "maximum": 999_999_999 }
        },
        "required": ["sec", "nsec"]
    })
}

fn numbers(names: &[&str], nullable: bool) -> Value {
    let t = if nullable {
        json!({ "type": ["number", "null"] })
    } else {
        json!({ "type": "number" })
    };
    Value::Object(names.iter().map(|n| (n.to_string(), t.clone())).collect())
}

fn vector3(nullable: bool) -> Value {
    object(
        Some("foxglove.Vector3"),
        numbers(&["x", "y", "z"], nullable),
        false,
    )
}

fn quaternion(nullable: bool) -> Value {
    object(
        Some("foxglove.Quaternion"),
        numbers(&["x", "y", "z", "w"], nullable),
        false,
    )
}

fn color() -> Value {
    object(
        Some("foxglove.Color"),
        numbers(&["r", "g", "b", "a"], false),
        false,
    )
}

fn pose() -> Value {
    object(
        Some("foxglove.Pose"),
        json!({ "position": vector3(false), "orientation": quaternion(false) }),
        false,
    )
}

fn float_array(nullable: bool) -> Value {
    let item = if nullable {
        json!({ "type": ["number", "null"] })
    } else {
        json!({ "type": "number" })
    };
    json!({ "type": "array", "items": item, "maxItems": super::types::MAX_TUBES })
}

fn with_title(mut schema: Value, title: &str, description: &str) -> Value {
    schema["title"] = Value::String(title.to_string());
    schema["description"] = Value::String(description.to_string());
    schema
}

/// `/cannula/state`.
pub fn state() -> Value {
    let joints = object(
        None,
        json!({ "translation_mm": float_array(true), "rotation_rad": float_array(true) }),
        true,
    );
    let tip = object(
        None,
        json!({ "position_mm": vector3(true), "orientation": quaternion(true) }),
        true,
    );
    let drive = object(
        None,
        json!({
            "node": { "type": "integer", "minimum": 0, "maximum": 127 },
            "statusword": { "type": "integer", "minimum": 0, "maximum": 65535 },
            "state": { "type": "string" },
            "position": { "type": "integer" }
        }),
        true,
    );
    let nullable = json!({ "type": ["number", "null"] });
    let s = object(
        None,
        json!({
            "cycle": { "type": "integer", "minimum": 0 },
            "missed_cycles": { "type": "integer", "minimum": 0 },
            "timestamp": time(),
            "lateness_ns": { "type": "integer" },
            "mode": { "type": "string" },
            "measured": joints,
            "commanded": joints,
            "tip_measured": tip,
            "tip_target": tip,
            "ik": object(None, json!({
                "iterations": { "type": "integer", "minimum": 0 },
                "residual": nullable
            }), true),
            "stability_margin": nullable,
            "max_strain": nullable,
            "drives": { "type": "array", "items": drive, "maxItems": super::types::MAX_DRIVES }
        }),
        true,
    );
    with_title(
        s,
        STATE,
        "One control cycle: joints in mm and rad, tip poses in mm, drive feedback",
    )
}

/// `/cannula/can`.
pub fn can_frame() -> Value {
    let s = object(
        None,
        json!({
            "timestamp": time(),
            "direction": { "enum": ["rx", "tx"] },
            "id": { "type": "integer", "minimum": 0, "maximum": 2047 },
            "len": { "type": "integer", "minimum": 0, "maximum": 8 },
            "data": { "type": "array", "maxItems": 8,
                      "items": { "type": "integer", "minimum": 0, "maximum": 255 } }
        }),
        true,
    );
    with_title(
        s,
        CAN_FRAME,
        "A classic CAN frame sent (tx) or received (rx) by the controller",
    )
}

/// `/cannula/command`.
pub fn command() -> Value {
    let s = object(
        None,
        json!({ "timestamp": time(), "request": {}, "reply": {} }),
        true,
    );
    with_title(
        s,
        COMMAND,
        "An operator request and the daemon's reply, as JSON values",
    )
}

/// `/cannula/recorder`.
pub fn recorder_stats() -> Value {
    let count = json!({ "type": "integer", "minimum": 0 });
    let s = object(
        None,
        json!({
            "timestamp": time(),
            "state_dropped": count, "can_dropped": count, "event_dropped": count,
            "async_dropped": count,
            "state_written": count, "can_written": count, "messages_written": count
        }),
        true,
    );
    with_title(
        s,
        RECORDER_STATS,
        "Recorder counters: records dropped because a ring or queue was full, records written",
    )
}

/// `/cannula/events`: foxglove.Log (levels 1 debug .. 5 fatal; 0 unknown is never written).
pub fn log() -> Value {
    let mut s = object(
        None,
        json!({
            "timestamp": time(),
            "level": { "title": "foxglove.LogLevel", "type": "integer", "minimum": 0, "maximum": 5 },
            "message": { "type": "string" },
            "name": { "type": "string" },
            "file": { "type": "string" },
            "line": { "type": "integer", "minimum": 0 }
        }),
        false,
    );
    s["title"] = json!(LOG);
    s["description"] = json!("A log message");
    s
}

/// `/cannula/tf`: foxglove.FrameTransforms.
pub fn frame_transforms() -> Value {
    let transform = object(
        Some("foxglove.FrameTransform"),
        json!({
            "timestamp": time(),
            "parent_frame_id": { "type": "string" },
            "child_frame_id": { "type": "string" },
            "translation": vector3(false),
            "rotation": quaternion(false)
        }),
        false,
    );
    let mut s = object(
        None,
        json!({ "transforms": { "type": "array", "items": transform } }),
        false,
    );
    s["title"] = json!(FRAME_TRANSFORMS);
    s["description"] = json!("An array of FrameTransform messages");
    s
}

/// `/cannula/backbone`: foxglove.SceneUpdate. The line primitive is spelled out in full; the
/// other primitive arrays are declared (the recorder always writes them empty).
pub fn scene_update() -> Value {
    let line = object(
        Some("foxglove.LinePrimitive"),
        json!({
            "type": { "title": "foxglove.LineType", "type": "integer", "minimum": 0, "maximum": 2 },
            "pose": pose(),
            "thickness": { "type": "number", "minimum": 0 },
            "scale_invariant": { "type": "boolean" },
            "points": { "type": "array", "items": object(Some("foxglove.Point3"), numbers(&["x", "y", "z"], false), false) },
            "color": color(),
            "colors": { "type": "array", "items": color() },
            "indices": { "type": "array", "items": { "type": "integer", "minimum": 0 } }
        }),
        false,
    );
    let key_value = object(
        Some("foxglove.KeyValuePair"),
        json!({ "key": { "type": "string" }, "value": { "type": "string" } }),
        false,
    );
    let other =
        |title: &str| json!({ "type": "array", "items": { "title": title, "type": "object" } });
    let entity = object(
        Some("foxglove.SceneEntity"),
        json!({
            "timestamp": time(),
            "frame_id": { "type": "string" },
            "id": { "type": "string" },
            "lifetime": duration(),
            "frame_locked": { "type": "boolean" },
            "metadata": { "type": "array", "items": key_value },
            "arrows": other("foxglove.ArrowPrimitive"),
            "cubes": other("foxglove.CubePrimitive"),
            "spheres": other("foxglove.SpherePrimitive"),
            "cylinders": other("foxglove.CylinderPrimitive"),
            "lines": { "type": "array", "items": line },
            "triangles": other("foxglove.TriangleListPrimitive"),
            "texts": other("foxglove.TextPrimitive"),
            "models": other("foxglove.ModelPrimitive")
        }),
        false,
    );
    let deletion = object(
        Some("foxglove.SceneEntityDeletion"),
        json!({
            "timestamp": time(),
            "type": { "type": "integer", "minimum": 0, "maximum": 1 },
            "id": { "type": "string" }
        }),
        false,
    );
    let mut s = object(
        None,
        json!({
            "deletions": { "type": "array", "items": deletion },
            "entities": { "type": "array", "items": entity }
        }),
        false,
    );
    s["title"] = json!(SCENE_UPDATE);
    s["description"] = json!("An update to the entities displayed in a 3D scene");
    s
}
