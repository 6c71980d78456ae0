//! Decoding samples through the `shared-types` registry: bytes <-> typed message <-> JSON.
//! A type that is not registered is shown as hex with its type name.

use crate::error::{Error, PayloadError};
use serde_json::{Map, Value, json};
use shared_types::{FieldInfo, Header, Message, MessageVisitor, visit_type};
use std::mem::size_of;

/// What tap can do with one payload type.
pub trait Codec {
    fn type_name(&self) -> &str;
    fn size(&self) -> usize;
    fn alignment(&self) -> usize;
    /// Layout after the header (empty for unknown types).
    fn fields(&self) -> &'static [FieldInfo];
    fn doc(&self) -> &'static str;
    /// The message as JSON (serde form), or `{"type_name", "hex"}` for unknown types.
    fn to_json(&self, bytes: &[u8]) -> Result<Value, PayloadError>;
    /// `to_json` as text, without the intermediate `Value` (the bridge's hot path).
    fn to_json_bytes(&self, bytes: &[u8]) -> Result<Vec<u8>, PayloadError> {
        serde_json::to_vec(&self.to_json(bytes)?).map_err(PayloadError::json(
            format!("encoding {} as JSON", self.type_name()),
            "",
        ))
    }
    /// Builds a sample from JSON. Registered types accept a partial object (the rest is the
    /// default message); unknown types need the `hex` form.
    fn parse_json(&self, v: &Value) -> Result<Vec<u8>, PayloadError>;
    /// JSON schema of `to_json`'s output, for MCAP channels.
    fn schema(&self) -> Value;
    /// Whether the payload starts with our `Header`.
    fn has_header(&self) -> bool;
}

/// The header of a sample, for registered types.
pub fn header(codec: &dyn Codec, bytes: &[u8]) -> Option<Header> {
    if !codec.has_header() || bytes.len() < size_of::<Header>() {
        return None;
    }
    // SAFETY: registered payloads start with a `Header` (messages! macro, `#[repr(C)]`); every
    // bit pattern of its integer fields is valid; read_unaligned makes no alignment assumption.
    Some(unsafe { std::ptr::read_unaligned(bytes.as_ptr() as *const Header) })
}

/// Overwrites the header of a sample of a registered type (no-op for unknown types).
pub fn set_header(codec: &dyn Codec, bytes: &mut [u8], h: Header) {
    if codec.has_header() && bytes.len() >= size_of::<Header>() {
        // SAFETY: as in `header`, the first bytes are a `Header`; the buffer is large enough.
        unsafe { std::ptr::write_unaligned(bytes.as_mut_ptr() as *mut Header, h) }
    }
}

/// Stamps a sample like a real-time service: sequence `seq`, sim time = CLOCK_MONOTONIC, wall
/// clock now; generation and flags as given (no-op for unknown types).
pub fn stamp_realtime(codec: &dyn Codec, bytes: &mut [u8], seq: u64) {
    let mut h = header(codec, bytes).unwrap_or_default();
    h.seq = seq;
    h.stamp_ns = runtime::clock::monotonic_ns();
    h.wall_ns = runtime::clock::wall_ns();
    set_header(codec, bytes, h);
}

/// A message for `topic` given as JSON text (`tap pub`, a viewer's message data); a syntax error
/// names the type's fields.
pub fn parse_json_text(topic: &str, codec: &dyn Codec, text: &[u8]) -> Result<Value, Error> {
    serde_json::from_slice(text)
        .map_err(PayloadError::json(
            "",
            format!(
                "{} fields: {}",
                codec.type_name(),
                field_names(codec).join(", ")
            ),
        ))
        .map_err(Error::decode("bad JSON for", topic))
}

/// Overwrites the header's wall-clock publish time in a sample (replay re-stamps it).
pub fn set_wall_ns(codec: &dyn Codec, bytes: &mut [u8], wall_ns: u64) {
    if let Some(mut h) = header(codec, bytes) {
        h.wall_ns = wall_ns;
        set_header(codec, bytes, h);
    }
}

struct Typed<T: Message>(std::marker::PhantomData<T>);

fn expected_fields<T: Message>() -> String {
    let mut s = String::from("header {seq, stamp_ns, wall_ns, generation, flags}");
    for f in T::FIELDS {
        s.push_str(&format!(", {}: {}", f.name, f.ty));
    }
    s
}

/// Deep merge of `patch` onto `base`; objects merge key by key, anything else replaces.
fn merge(
    base: &mut Value,
    patch: &Value,
    path: &str,
    known: &dyn Fn(&str) -> bool,
) -> Result<(), PayloadError> {
    match (base, patch) {
        (Value::Object(b), Value::Object(p)) => {
            for (k, v) in p {
                let sub = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                match b.get_mut(k) {
                    Some(slot) => merge(slot, v, &sub, known)?,
                    None if known(&sub) => {
                        b.insert(k.clone(), v.clone());
                    }
                    None => return Err(PayloadError::Invalid(format!("unknown field '{sub}'"))),
                }
            }
            Ok(())
        }
        (b, p) => {
            *b = p.clone();
            Ok(())
        }
    }
}

impl<T: Message> Typed<T> {
    fn decode(&self, bytes: &[u8]) -> Result<T, PayloadError> {
        if bytes.len() != size_of::<T>() {
            return Err(PayloadError::Invalid(format!(
                "{} is {} bytes, the sample has {}",
                T::TYPE_NAME,
                size_of::<T>(),
                bytes.len()
            )));
        }
        // bool and char have invalid bit patterns: such a type must not be read from raw bytes.
        if let Some(f) = T::FIELDS
            .iter()
            .find(|f| f.ty.contains("bool") || f.ty.contains("char"))
        {
            return Err(PayloadError::Invalid(format!(
                "{} has a {} field ('{}'); not decodable from raw bytes",
                T::TYPE_NAME,
                f.ty,
                f.name
            )));
        }
        // SAFETY: the sample comes from a service of this exact type name and size (iceoryx2
        // checked both on open); every field is a number, array of numbers or FixedStr, for which
        // every bit pattern is valid; read_unaligned makes no alignment assumption.
        Ok(unsafe { std::ptr::read_unaligned(bytes.as_ptr() as *const T) })
    }

    fn encode(&self, m: &T) -> Vec<u8> {
        // Copies the header and each field into a zeroed buffer, so padding bytes between
        // fields (never initialized in a Rust value) are zeros, not undefined memory.
        let mut out = vec![0u8; size_of::<T>()];
        let base = m as *const T as *const u8;
        let mut copy = |off: usize, len: usize| {
            // SAFETY: [off, off+len) is one initialized field of `m` (header or a FIELDS entry,
            // whose offset/size come from offset_of!/size_of), inside both `m` and `out`.
            unsafe { std::ptr::copy_nonoverlapping(base.add(off), out.as_mut_ptr().add(off), len) }
        };
        copy(0, size_of::<Header>());
        for f in T::FIELDS {
            copy(f.offset, f.size);
        }
        out
    }
}

impl<T: Message> Codec for Typed<T> {
    fn type_name(&self) -> &str {
        T::TYPE_NAME
    }
    fn size(&self) -> usize {
        size_of::<T>()
    }
    fn alignment(&self) -> usize {
        std::mem::align_of::<T>()
    }
    fn fields(&self) -> &'static [FieldInfo] {
        T::FIELDS
    }
    fn doc(&self) -> &'static str {
        T::DOC
    }
    fn to_json(&self, bytes: &[u8]) -> Result<Value, PayloadError> {
        let m = self.decode(bytes)?;
        serde_json::to_value(m).map_err(encoding_error::<T>())
    }
    fn to_json_bytes(&self, bytes: &[u8]) -> Result<Vec<u8>, PayloadError> {
        let m = self.decode(bytes)?;
        serde_json::to_vec(&m).map_err(encoding_error::<T>())
    }
    fn parse_json(&self, v: &Value) -> Result<Vec<u8>, PayloadError> {
        let hint = || {
            format!(
                "expected fields of {}: {}",
                T::TYPE_NAME,
                expected_fields::<T>()
            )
        };
        if !v.is_object() {
            return Err(PayloadError::Invalid(format!(
                "a {} must be a JSON object; {}",
                T::TYPE_NAME,
                hint()
            )));
        }
        let mut full = serde_json::to_value(T::default()).map_err(encoding_error::<T>())?;
        merge(&mut full, v, "", &|_| false)
            .map_err(|e| PayloadError::Invalid(format!("{e}; {}", hint())))?;
        let m: T = serde_json::from_value(full).map_err(PayloadError::json("", hint()))?;
        Ok(self.encode(&m))
    }
    fn schema(&self) -> Value {
        shared_types::json_schema::<T>()
    }
    fn has_header(&self) -> bool {
        true
    }
}

fn encoding_error<T: Message>() -> impl FnOnce(serde_json::Error) -> PayloadError {
    PayloadError::json(format!("encoding {} as JSON", T::TYPE_NAME), "")
}

/// A sample as its registered type `T` (the bridge's scene reads typed messages).
pub fn decode_as<T: Message>(bytes: &[u8]) -> Result<T, PayloadError> {
    Typed::<T>(std::marker::PhantomData).decode(bytes)
}

/// A payload type we have no Rust type for.
pub struct Unknown {
    pub name: String,
    pub size: usize,
    pub alignment: usize,
}

pub fn hex(bytes: &[u8]) -> String {
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

pub fn unhex(s: &str) -> Result<Vec<u8>, PayloadError> {
    if !s.len().is_multiple_of(2) {
        return Err(PayloadError::invalid("hex string of odd length"));
    }
    (0..s.len())
        .step_by(2)
        .map(|i| {
            u8::from_str_radix(&s[i..i + 2], 16)
                .map_err(|_| PayloadError::Invalid(format!("bad hex at character {i}")))
        })
        .collect()
}

impl Codec for Unknown {
    fn type_name(&self) -> &str {
        &self.name
    }
    fn size(&self) -> usize {
        self.size
    }
    fn alignment(&self) -> usize {
        self.alignment
    }
    fn fields(&self) -> &'static [FieldInfo] {
        &[]
    }
    fn doc(&self) -> &'static str {
        ""
    }
    fn to_json(&self, bytes: &[u8]) -> Result<Value, PayloadError> {
        Ok(json!({"type_name": self.name, "size": bytes.len(), "hex": hex(bytes)}))
    }
    fn parse_json(&self, v: &Value) -> Result<Vec<u8>, PayloadError> {
        let h = v.get("hex").and_then(Value::as_str).ok_or_else(|| {
            PayloadError::Invalid(format!(
                "type '{}' is not registered: give the payload as {{\"hex\": \"...\"}}",
                self.name
            ))
        })?;
        let b = unhex(h)?;
        if b.len() != self.size {
            return Err(PayloadError::Invalid(format!(
                "'{}' is {} bytes, the hex gives {}",
                self.name,
                self.size,
                b.len()
            )));
        }
        Ok(b)
    }
    fn schema(&self) -> Value {
        json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": self.name,
            "description": "Payload of a type tap does not know, as hex",
            "type": "object",
            "properties": {
                "type_name": {"type": "string"},
                "size": {"type": "integer"},
                "hex": {"type": "string"}
            }
        })
    }
    fn has_header(&self) -> bool {
        false
    }
}

struct Maker;
impl MessageVisitor for Maker {
    type Output = Box<dyn Codec>;
    fn visit<T: Message>(self) -> Box<dyn Codec> {
        Box::new(Typed::<T>(std::marker::PhantomData))
    }
}

/// The codec of a type: decoded if registered (and the size matches), hex otherwise.
pub fn codec_for(type_name: &str, size: usize, alignment: usize) -> Box<dyn Codec> {
    match visit_type(type_name, Maker) {
        Some(c) if c.size() == size => c,
        _ => Box::new(Unknown {
            name: type_name.to_string(),
            size,
            alignment,
        }),
    }
}

/// The codec of a registered type.
pub fn registered(type_name: &str) -> Option<Box<dyn Codec>> {
    visit_type(type_name, Maker)
}

/// Looks up `path` (`a.b.0`, `a.b[0]`) in a JSON value.
pub fn field<'a>(v: &'a Value, path: &str) -> Option<&'a Value> {
    let norm = path.replace('[', ".").replace(']', "");
    let mut cur = v;
    for part in norm.split('.').filter(|p| !p.is_empty()) {
        cur = match cur {
            Value::Object(m) => m.get(part)?,
            Value::Array(a) => a.get(part.parse::<usize>().ok()?)?,
            _ => return None,
        };
    }
    Some(cur)
}

/// Every valid field path of a message, for error messages.
pub fn field_names(codec: &dyn Codec) -> Vec<String> {
    let mut v: Vec<String> = ["seq", "stamp_ns", "wall_ns", "generation", "flags"]
        .iter()
        .map(|f| format!("header.{f}"))
        .collect();
    v.extend(codec.fields().iter().map(|f| f.name.to_string()));
    v
}

fn short(v: &Value) -> String {
    match v {
        Value::Array(a) if a.len() > 8 => {
            let head: Vec<String> = a.iter().take(4).map(short).collect();
            format!("[{}, ... ({} items)]", head.join(", "), a.len())
        }
        Value::Array(a) => format!("[{}]", a.iter().map(short).collect::<Vec<_>>().join(", ")),
        Value::Number(n) => match n.as_f64() {
            Some(f) if n.is_f64() => format!("{f:.6}"),
            _ => n.to_string(),
        },
        other => other.to_string(),
    }
}

/// Human-readable form: a header line, then one line per field with its unit.
pub fn human(topic: &str, codec: &dyn Codec, bytes: &[u8], recv_wall_ns: u64) -> String {
    let mut out = String::new();
    let Ok(v) = codec.to_json(bytes) else {
        return format!(
            "--- {topic} [{}] undecodable: {}\n",
            codec.type_name(),
            hex(bytes)
        );
    };
    if !codec.has_header() {
        out.push_str(&format!(
            "--- {topic} [{} (not registered), {} bytes]\n",
            codec.type_name(),
            bytes.len()
        ));
        for (i, chunk) in bytes.chunks(32).enumerate() {
            out.push_str(&format!("  {:06x}  {}\n", i * 32, hex(chunk)));
        }
        return out;
    }
    let h = header(codec, bytes).unwrap_or_default();
    let age_ms = (recv_wall_ns as f64 - h.wall_ns as f64) * 1e-6;
    out.push_str(&format!(
        "--- {topic} [{}] seq {} stamp {:.6} s gen {} flags {} age {:.3} ms\n",
        codec.type_name(),
        h.seq,
        h.stamp_s(),
        h.generation,
        h.flags,
        age_ms
    ));
    let obj = v.as_object().cloned().unwrap_or_else(Map::new);
    for f in codec.fields() {
        let val = obj.get(f.name).map(short).unwrap_or_default();
        if f.unit.is_empty() {
            out.push_str(&format!("  {}: {}\n", f.name, val));
        } else {
            out.push_str(&format!("  {}: {} [{}]\n", f.name, val, f.unit));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::{BallbotState, SafetyCommand, VelocityCommand};

    #[test]
    fn partial_json_builds_a_message_and_roundtrips() {
        let c = registered(VelocityCommand::TYPE_NAME).unwrap();
        let b = c.parse_json(&json!({"v_mps": 0.5, "source": 4})).unwrap();
        assert_eq!(b.len(), size_of::<VelocityCommand>());
        let v = c.to_json(&b).unwrap();
        assert_eq!(v["v_mps"], 0.5);
        assert_eq!(v["source"], 4);
        assert_eq!(v["omega_radps"], 0.0);
        assert_eq!(c.parse_json(&v).unwrap(), b);
    }

    /// A recording replayed and recorded again must carry the same floats: this lean, from a
    /// CI run's recording, came back one unit in the last place off with serde_json's default
    /// (fast, inexact) float parser.
    #[test]
    fn recorded_floats_come_back_bit_for_bit() {
        let c = registered(BallbotState::TYPE_NAME).unwrap();
        for text in [
            "-2.1407956361037438e-7",
            "0.01708128945118765",
            "-0.00012733557795447926",
        ] {
            let line = format!("{{\"lean_rad\": [{text}, 0.0]}}");
            let v: serde_json::Value = serde_json::from_str(&line).unwrap();
            let b = c.parse_json(&v).unwrap();
            let back = serde_json::to_string(&c.to_json(&b).unwrap()["lean_rad"][0]).unwrap();
            assert_eq!(back, text);
        }
    }

    #[test]
    fn bad_json_names_the_problem_and_the_fields() {
        let c = registered(VelocityCommand::TYPE_NAME).unwrap();
        let e = c
            .parse_json(&json!({"speed": 1.0}))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown field 'speed'") && e.contains("v_mps: f64"),
            "{e}"
        );
        let err = c.parse_json(&json!({"v_mps": "fast"})).unwrap_err();
        let e = err.to_string();
        assert!(
            e.contains("invalid type") && e.contains("omega_radps"),
            "{e}"
        );
        // serde's own error is kept as the cause.
        let cause = std::error::Error::source(&err).expect("the serde error is the source");
        assert!(cause.to_string().contains("invalid type"), "{cause}");
        let e = c.parse_json(&json!([1, 2])).unwrap_err().to_string();
        assert!(e.contains("must be a JSON object"), "{e}");
    }

    #[test]
    fn strings_and_headers_survive_encoding() {
        let c = registered(SafetyCommand::TYPE_NAME).unwrap();
        let b = c
            .parse_json(&json!({"stop": 1, "reason": "test", "header": {"seq": 7, "stamp_ns": -3}}))
            .unwrap();
        let h = header(&*c, &b).unwrap();
        assert_eq!((h.seq, h.stamp_ns), (7, -3));
        assert_eq!(c.to_json(&b).unwrap()["reason"], "test");
        let mut b2 = b.clone();
        set_wall_ns(&*c, &mut b2, 42);
        assert_eq!(header(&*c, &b2).unwrap().wall_ns, 42);
    }

    #[test]
    fn unknown_types_are_hex_and_size_checked() {
        let c = codec_for("foreign/Thing", 3, 1);
        assert!(!c.has_header());
        let v = c.to_json(&[1, 2, 255]).unwrap();
        assert_eq!(v["hex"], "0102ff");
        assert_eq!(c.parse_json(&v).unwrap(), vec![1, 2, 255]);
        assert!(
            c.parse_json(&json!({"hex": "01"}))
                .unwrap_err()
                .to_string()
                .contains("3 bytes")
        );
        // A registered name with another size is not decoded as that type.
        assert!(!codec_for(BallbotState::TYPE_NAME, 8, 8).has_header());
    }

    #[test]
    fn field_paths() {
        let v = json!({"a": {"b": [1, [2, 3]]}});
        assert_eq!(field(&v, "a.b.1.0"), Some(&json!(2)));
        assert_eq!(field(&v, "a.b[1][1]"), Some(&json!(3)));
        assert_eq!(field(&v, "a.c"), None);
    }

    #[test]
    fn human_form_has_units() {
        let c = registered(BallbotState::TYPE_NAME).unwrap();
        let b = c.parse_json(&json!({"lean_rad": [0.5, 0.0]})).unwrap();
        let s = human("robot/state", &*c, &b, 0);
        assert!(s.contains("lean_rad: [0.500000, 0.000000] [rad]"), "{s}");
    }
}
