//! Type registry: what tools (tap, the recorder) need to decode any shared type without knowing it
//! at compile time: its versioned name, field layout with units, JSON schema.

use crate::header::Header;
use iceoryx2::prelude::ZeroCopySend;
use serde::{Serialize, de::DeserializeOwned};

/// One field of a message's layout.
#[derive(Debug, Clone, Copy)]
pub struct FieldInfo {
    pub name: &'static str,
    /// The Rust type as written, e.g. `[f64; 2]`.
    pub ty: &'static str,
    /// SI unit, or "" for dimensionless / counters.
    pub unit: &'static str,
    pub doc: &'static str,
    /// Byte offset in the `#[repr(C)]` layout.
    pub offset: usize,
    pub size: usize,
}

/// Implemented by every payload type (by the `messages!` macro).
pub trait Message:
    Copy + Default + std::fmt::Debug + ZeroCopySend + Serialize + DeserializeOwned + Send + 'static
{
    /// The iceoryx2 type name, versioned (`ballbot/<Name>/vN`).
    const TYPE_NAME: &'static str;
    /// Fields after the header, in layout order.
    const FIELDS: &'static [FieldInfo];
    const DOC: &'static str;
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
}

/// Unit string of fields that hold a wall-clock time: they differ run to run, so deterministic
/// records zero them (like the header's `wall_ns`).
pub const WALL_CLOCK_UNIT: &str = "ns (wall)";

/// A copy of `msg` with every wall-clock field zeroed, as JSON (deterministic records).
pub fn deterministic_json<T: Message>(msg: &T) -> serde_json::Value {
    let mut v = serde_json::to_value(msg).unwrap_or(serde_json::Value::Null);
    if let Some(o) = v.as_object_mut() {
        if let Some(h) = o.get_mut("header").and_then(|h| h.as_object_mut()) {
            h.insert("wall_ns".into(), 0.into());
        }
        for f in T::FIELDS.iter().filter(|f| f.unit == WALL_CLOCK_UNIT) {
            o.insert(f.name.into(), 0.into());
        }
    }
    v
}

/// Generic code over every registered message type (a type-level callback).
pub trait MessageVisitor {
    type Output;
    fn visit<T: Message>(self) -> Self::Output;
}

/// Calls `visitor.visit::<T>()` for the registered type whose `TYPE_NAME` is `type_name`.
pub fn visit_type<V: MessageVisitor>(type_name: &str, visitor: V) -> Option<V::Output> {
    crate::messages::visit_registered(type_name, visitor)
}

/// Every registered type name (for `tap`'s error messages and tests).
pub fn registered_type_names() -> &'static [&'static str] {
    crate::messages::REGISTERED
}

/// JSON schema (draft 2020-12) of a message as its serde JSON form, for MCAP channels.
pub fn json_schema<T: Message>() -> serde_json::Value {
    use serde_json::{Map, Value, json};
    let mut props = Map::new();
    props.insert(
        "header".into(),
        json!({
            "type": "object",
            "properties": {
                "seq": {"type": "integer"},
                "stamp_ns": {"type": "integer", "description": "simulated time [ns]"},
                "wall_ns": {"type": "integer", "description": "publish time, CLOCK_REALTIME [ns]"},
                "generation": {"type": "integer"},
                "flags": {"type": "integer"}
            }
        }),
    );
    for f in T::FIELDS {
        let mut schema = type_schema(f.ty);
        if let Value::Object(m) = &mut schema {
            let mut d = f.doc.trim().to_string();
            if !f.unit.is_empty() {
                d = format!("{d} [{}]", f.unit);
            }
            if !d.is_empty() {
                m.insert("description".into(), Value::String(d));
            }
        }
        props.insert(f.name.into(), schema);
    }
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": T::TYPE_NAME,
        "description": T::DOC.trim(),
        "type": "object",
        "properties": Value::Object(props),
    })
}

/// Schema of a Rust type string as produced by `stringify!`: scalars, `[T; N]`, `FixedStr<N>`.
fn type_schema(ty: &str) -> serde_json::Value {
    use serde_json::json;
    let t: String = ty.chars().filter(|c| !c.is_whitespace()).collect();
    if let Some(inner) = t.strip_prefix('[').and_then(|s| s.strip_suffix(']')) {
        // Split at the last top-level ';'.
        let mut depth = 0i32;
        let mut split = None;
        for (i, c) in inner.char_indices() {
            match c {
                '[' | '<' => depth += 1,
                ']' | '>' => depth -= 1,
                ';' if depth == 0 => split = Some(i),
                _ => {}
            }
        }
        if let Some(i) = split {
            let n: u64 = inner[i + 1..].parse().unwrap_or(0);
            return json!({"type": "array", "items": type_schema(&inner[..i]), "minItems": n, "maxItems": n});
        }
    }
    if t.starts_with("FixedStr") {
        return json!({"type": "string"});
    }
    match t.as_str() {
        "f64" | "f32" => json!({"type": "number"}),
        "bool" => json!({"type": "boolean"}),
        _ => json!({"type": "integer"}),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::*;

    #[test]
    fn every_registered_name_resolves_and_is_versioned() {
        struct Name;
        impl MessageVisitor for Name {
            type Output = &'static str;
            fn visit<T: Message>(self) -> &'static str {
                T::TYPE_NAME
            }
        }
        for n in registered_type_names() {
            assert_eq!(visit_type(n, Name), Some(*n));
            assert!(n.starts_with("ballbot/") && n.contains("/v"), "{n}");
        }
        assert!(visit_type("ballbot/Nope/v1", Name).is_none());
    }

    #[test]
    fn iceoryx_type_name_matches_registry() {
        assert_eq!(
            unsafe { <BallbotState as ZeroCopySend>::type_name() },
            BallbotState::TYPE_NAME
        );
    }

    #[test]
    fn field_offsets_follow_layout() {
        for f in BallTorque::FIELDS {
            assert!(f.offset >= std::mem::size_of::<Header>(), "{}", f.name);
            assert!(f.offset + f.size <= std::mem::size_of::<BallTorque>());
        }
    }

    #[test]
    fn schema_describes_arrays_and_units() {
        let s = json_schema::<BallbotState>();
        let lean = &s["properties"]["lean_rad"];
        assert_eq!(lean["type"], "array");
        assert_eq!(lean["minItems"], 2);
        assert!(lean["description"].as_str().unwrap().contains("[rad]"));
        let p = json_schema::<NavPath>();
        assert_eq!(p["properties"]["points_m"]["items"]["minItems"], 2);
    }

    #[test]
    fn json_roundtrip_of_big_arrays() {
        let mut p = NavPath {
            len: 2,
            ..Default::default()
        };
        p.points_m[1] = [1.5, -2.0];
        let j = serde_json::to_string(&p).unwrap();
        let back: NavPath = serde_json::from_str(&j).unwrap();
        assert_eq!(back.points_m[1], [1.5, -2.0]);
    }
}

/// Name of the first field holding a NaN or infinite `f64`, if any. Inputs use it to reject
/// corrupt messages before they reach an algorithm.
pub fn first_non_finite<T: Message>(msg: &T) -> Option<&'static str> {
    let base = msg as *const T as *const u8;
    for f in T::FIELDS {
        if !f.ty.contains("f64") {
            continue;
        }
        let n = f.size / 8;
        for i in 0..n {
            // SAFETY: the field is an f64 or a (nested) array of f64, so its bytes are `n`
            // consecutive f64 starting at `offset` inside `msg`; read_unaligned avoids any
            // alignment assumption.
            let v = unsafe { (base.add(f.offset + 8 * i) as *const f64).read_unaligned() };
            if !v.is_finite() {
                return Some(f.name);
            }
        }
    }
    None
}

#[cfg(test)]
mod finite_tests {
    use super::*;
    use crate::messages::*;

    #[test]
    fn finds_nan_in_nested_arrays() {
        let mut m = ArmCommand::default();
        assert_eq!(first_non_finite(&m), None);
        m.force_body_n[1][2] = f64::NAN;
        assert_eq!(first_non_finite(&m), Some("force_body_n"));
        let v = VelocityCommand {
            omega_radps: f64::INFINITY,
            ..Default::default()
        };
        assert_eq!(first_non_finite(&v), Some("omega_radps"));
    }
}
