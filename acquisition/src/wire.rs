//! The MQTT payload a sensor publishes: one JSON object with the device's time stamp `t_ns`, its
//! per-topic sequence number `seq` and the topic's payload fields (docs/recording-format.md).

use serde_json::{Map, Value};
use xslider_recording::{Envelope, Message, Payload, Topic};

/// The topic a session's messages go to under `prefix` (`""`: the names themselves).
pub fn mqtt_topic(prefix: &str, topic: Topic) -> String {
    if prefix.is_empty() {
        topic.name().to_owned()
    } else {
        format!("{}/{}", prefix.trim_end_matches('/'), topic.name())
    }
}

/// The session topic an MQTT topic under `prefix` stands for.
pub fn session_topic(prefix: &str, mqtt: &str) -> Option<Topic> {
    let name = if prefix.is_empty() {
        mqtt
    } else {
        mqtt.strip_prefix(prefix.trim_end_matches('/'))?
            .strip_prefix('/')?
    };
    Topic::ALL.into_iter().find(|t| t.name() == name)
}

/// The bytes a sensor publishes for one message.
pub fn encode(t_ns: i64, seq: u64, message: &Message) -> Vec<u8> {
    let mut object = Map::new();
    object.insert("t_ns".into(), t_ns.into());
    object.insert("seq".into(), seq.into());
    if let Value::Object(fields) =
        serde_json::to_value(message.to_payload()).expect("payloads serialise")
    {
        object.extend(fields);
    }
    serde_json::to_vec(&Value::Object(object)).expect("JSON objects serialise")
}

/// A received payload as a line of the recording format, or why it is not one.
pub fn decode(topic: Topic, recv_ns: i64, bytes: &[u8]) -> Result<Envelope, String> {
    let value: Value =
        serde_json::from_slice(bytes).map_err(|e| format!("payload is not JSON: {e}"))?;
    let Value::Object(mut object) = value else {
        return Err("payload is not a JSON object".into());
    };
    let t_ns = object
        .remove("t_ns")
        .and_then(|v| v.as_i64())
        .ok_or("payload has no integer `t_ns`")?;
    let seq = match object.remove("seq") {
        None => None,
        Some(v) => Some(v.as_u64().ok_or("`seq` is not an unsigned integer")?),
    };
    let payload: Payload = serde_json::from_value(Value::Object(object))
        .map_err(|e| format!("payload fields: {e}"))?;
    let envelope = Envelope {
        topic,
        recv_ns,
        t_ns,
        seq,
        payload,
    };
    Message::from_envelope(&envelope)?;
    Ok(envelope)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_survives_the_wire_and_bad_payloads_say_why() {
        let message = Message::Imu {
            acc: [0.12, -0.03, 9.81],
            gyr: [0.0625, -0.125, 1.5],
            mag: None,
        };
        let bytes = encode(1_622_505_600_119_000_000, 41_873, &message);
        let text = String::from_utf8(bytes.clone()).unwrap();
        assert!(
            text.contains("\"t_ns\":1622505600119000000") && text.contains("\"seq\":41873"),
            "{text}"
        );
        let envelope = decode(Topic::Imu2, 7, &bytes).unwrap();
        assert_eq!(
            (envelope.t_ns, envelope.seq, envelope.recv_ns),
            (1_622_505_600_119_000_000, Some(41_873), 7)
        );
        assert_eq!(Message::from_envelope(&envelope).unwrap(), message);
        assert!(decode(Topic::Imu2, 0, b"not json")
            .unwrap_err()
            .contains("not JSON"));
        assert!(decode(Topic::Imu2, 0, b"{\"seq\":1}")
            .unwrap_err()
            .contains("t_ns"));
        assert!(decode(Topic::Slam, 0, &bytes)
            .unwrap_err()
            .contains("topic `slam`"));
        assert_eq!(
            mqtt_topic("lab/rig1", Topic::Fusion2),
            "lab/rig1/imu2/fusion"
        );
        assert_eq!(
            session_topic("lab/rig1", "lab/rig1/imu2/fusion"),
            Some(Topic::Fusion2)
        );
        assert_eq!(session_topic("", "imu1"), Some(Topic::Imu1));
        assert_eq!(session_topic("lab", "other/imu1"), None);
    }
}
