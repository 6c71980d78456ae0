//! The `foxglove.websocket.v1` protocol (the subset `tap serve` speaks), as pure encoding and
//! parsing functions: JSON text messages for control, little-endian binary frames for data.
//!
//! Server -> client: `serverInfo`, `status`, `advertise`, `unadvertise` (text) and message data
//! (binary: opcode 1, u32 subscription id, u64 timestamp [ns], payload). Client -> server:
//! `subscribe`, `unsubscribe`, `advertise`, `unadvertise` (text) and client message data (binary:
//! opcode 1, u32 client channel id, payload).

use crate::error::PayloadError;
use serde::Deserialize;
use serde_json::{Value, json};

pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Binary opcode of message data in both directions.
pub const OP_MESSAGE_DATA: u8 = 1;

/// `status` levels.
pub const INFO: u8 = 0;
pub const WARNING: u8 = 1;
pub const ERROR: u8 = 2;

/// A server channel: one topic with its schema.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    pub id: u32,
    pub topic: String,
    pub schema_name: String,
    /// The JSON schema, as text.
    pub schema: String,
}

pub fn server_info(name: &str, session_id: &str, client_publish: bool) -> String {
    let caps: &[&str] = if client_publish {
        &["clientPublish"]
    } else {
        &[]
    };
    json!({
        "op": "serverInfo",
        "name": name,
        "capabilities": caps,
        "supportedEncodings": ["json"],
        "metadata": {},
        "sessionId": session_id,
    })
    .to_string()
}

pub fn advertise<'a>(channels: impl IntoIterator<Item = &'a Channel>) -> String {
    let ch: Vec<Value> = channels
        .into_iter()
        .map(|c| {
            json!({
                "id": c.id,
                "topic": c.topic,
                "encoding": "json",
                "schemaName": c.schema_name,
                "schema": c.schema,
                "schemaEncoding": "jsonschema",
            })
        })
        .collect();
    json!({"op": "advertise", "channels": ch}).to_string()
}

pub fn status(level: u8, message: &str) -> String {
    json!({"op": "status", "level": level, "message": message}).to_string()
}

/// A message-data frame for one subscription.
pub fn message_data(subscription_id: u32, timestamp_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(13 + payload.len());
    b.push(OP_MESSAGE_DATA);
    b.extend_from_slice(&subscription_id.to_le_bytes());
    b.extend_from_slice(&timestamp_ns.to_le_bytes());
    b.extend_from_slice(payload);
    b
}

/// A channel a client wants to publish on.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct ClientChannel {
    pub id: u32,
    pub topic: String,
    pub encoding: String,
    #[serde(default)]
    pub schema_name: String,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct Subscription {
    pub id: u32,
    pub channel_id: u32,
}

/// A text message from a client.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientMessage {
    Subscribe(Vec<Subscription>),
    Unsubscribe(Vec<u32>),
    Advertise(Vec<ClientChannel>),
    Unadvertise(Vec<u32>),
    /// A valid operation this server does not implement (parameters, services, ...).
    Unsupported(String),
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct Raw {
    op: String,
    #[serde(default)]
    subscriptions: Option<Vec<Subscription>>,
    #[serde(default)]
    subscription_ids: Option<Vec<u32>>,
    #[serde(default)]
    channels: Option<Vec<ClientChannel>>,
    #[serde(default)]
    channel_ids: Option<Vec<u32>>,
}

pub fn parse_client_text(text: &str) -> Result<ClientMessage, PayloadError> {
    let r: Raw =
        serde_json::from_str(text).map_err(PayloadError::json("not a protocol message", ""))?;
    let need = |what: &str| PayloadError::Invalid(format!("'{}' without '{what}'", r.op));
    Ok(match r.op.as_str() {
        "subscribe" => {
            ClientMessage::Subscribe(r.subscriptions.ok_or_else(|| need("subscriptions"))?)
        }
        "unsubscribe" => {
            ClientMessage::Unsubscribe(r.subscription_ids.ok_or_else(|| need("subscriptionIds"))?)
        }
        "advertise" => ClientMessage::Advertise(r.channels.ok_or_else(|| need("channels"))?),
        "unadvertise" => {
            ClientMessage::Unadvertise(r.channel_ids.ok_or_else(|| need("channelIds"))?)
        }
        other => ClientMessage::Unsupported(other.to_string()),
    })
}

/// Client message data: (client channel id, payload).
pub fn parse_client_binary(b: &[u8]) -> Result<(u32, &[u8]), PayloadError> {
    let invalid = |m: String| Err(PayloadError::Invalid(m));
    match b.first() {
        None => invalid("empty binary message".into()),
        Some(&OP_MESSAGE_DATA) if b.len() >= 5 => {
            let id = u32::from_le_bytes([b[1], b[2], b[3], b[4]]);
            Ok((id, &b[5..]))
        }
        Some(&OP_MESSAGE_DATA) => invalid(format!(
            "message data of {} bytes has no channel id",
            b.len()
        )),
        Some(op) => invalid(format!(
            "binary opcode {op} is not supported (only 1, message data)"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn server_messages_have_the_protocol_fields() {
        let v: Value = serde_json::from_str(&server_info("tap", "s1", true)).unwrap();
        assert_eq!(v["op"], "serverInfo");
        assert_eq!(v["supportedEncodings"], json!(["json"]));
        assert!(
            v["capabilities"]
                .as_array()
                .unwrap()
                .contains(&json!("clientPublish"))
        );
        let c = Channel {
            id: 3,
            topic: "chair/odom".into(),
            schema_name: "ballbot/ChairOdometry/v1".into(),
            schema: "{}".into(),
        };
        let v: Value = serde_json::from_str(&advertise([&c])).unwrap();
        assert_eq!(v["channels"][0]["id"], 3);
        assert_eq!(v["channels"][0]["schemaEncoding"], "jsonschema");
        assert_eq!(v["channels"][0]["encoding"], "json");
        let v: Value = serde_json::from_str(&status(ERROR, "bad")).unwrap();
        assert_eq!(
            (v["level"].as_u64(), v["message"].as_str()),
            (Some(2), Some("bad"))
        );
        let f = message_data(7, 0x0102_0304_0506_0708, b"{}");
        assert_eq!(f[0], 1);
        assert_eq!(u32::from_le_bytes(f[1..5].try_into().unwrap()), 7);
        assert_eq!(
            u64::from_le_bytes(f[5..13].try_into().unwrap()),
            0x0102_0304_0506_0708
        );
        assert_eq!(&f[13..], b"{}");
    }

    #[test]
    fn client_messages_parse_and_bad_ones_are_named() {
        assert_eq!(
            parse_client_text(r#"{"op":"subscribe","subscriptions":[{"id":0,"channelId":4}]}"#)
                .unwrap(),
            ClientMessage::Subscribe(vec![Subscription {
                id: 0,
                channel_id: 4
            }])
        );
        assert_eq!(
            parse_client_text(r#"{"op":"unsubscribe","subscriptionIds":[0, 2]}"#).unwrap(),
            ClientMessage::Unsubscribe(vec![0, 2])
        );
        let a = parse_client_text(
            r#"{"op":"advertise","channels":[{"id":1,"topic":"nav/goal","encoding":"json","schemaName":"x"}]}"#,
        )
        .unwrap();
        assert!(matches!(&a, ClientMessage::Advertise(c) if c[0].topic == "nav/goal"));
        assert_eq!(
            parse_client_text(r#"{"op":"getParameters","parameterNames":[]}"#).unwrap(),
            ClientMessage::Unsupported("getParameters".into())
        );
        assert!(
            parse_client_text(r#"{"op":"subscribe"}"#)
                .unwrap_err()
                .to_string()
                .contains("subscriptions")
        );
        assert!(parse_client_text("nonsense").is_err());
        assert_eq!(
            parse_client_binary(&[1, 5, 0, 0, 0, b'x']).unwrap(),
            (5, &b"x"[..])
        );
        assert!(
            parse_client_binary(&[2, 0, 0, 0, 0])
                .unwrap_err()
                .to_string()
                .contains("opcode 2")
        );
        assert!(parse_client_binary(&[1, 0]).is_err());
        assert!(parse_client_binary(&[]).is_err());
    }
}
