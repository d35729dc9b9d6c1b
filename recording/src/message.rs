use serde::{Deserialize, Serialize};

/// The MQTT topics of a session.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Topic {
    #[serde(rename = "imu1")]
    Imu1,
    #[serde(rename = "imu2")]
    Imu2,
    #[serde(rename = "imu1/fusion")]
    Fusion1,
    #[serde(rename = "imu2/fusion")]
    Fusion2,
    #[serde(rename = "slam")]
    Slam,
    #[serde(rename = "slider")]
    Slider,
}

impl Topic {
    pub const ALL: [Topic; 6] = [
        Topic::Imu1,
        Topic::Imu2,
        Topic::Fusion1,
        Topic::Fusion2,
        Topic::Slam,
        Topic::Slider,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Topic::Imu1 => "imu1",
            Topic::Imu2 => "imu2",
            Topic::Fusion1 => "imu1/fusion",
            Topic::Fusion2 => "imu2/fusion",
            Topic::Slam => "slam",
            Topic::Slider => "slider",
        }
    }
}

/// A message's payload as it appears on the wire: every field optional, so that one pass of
/// serde reads any topic; [`Message::from_envelope`] checks the fields against the topic.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Payload {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acc: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gyr: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mag: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heading: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lin_acc: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gravity: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub x: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub y: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub index: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offset_cm: Option<f64>,
}

/// One line of a session file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Envelope {
    pub topic: Topic,
    /// The broker's receive time, ns since the Unix epoch.
    pub recv_ns: i64,
    /// The device's NTP-synchronised time stamp, ns since the Unix epoch.
    pub t_ns: i64,
    /// The device's count of messages on this topic (0, 1, 2, ...; back to 0 when it restarts),
    /// so that a loss can be counted; absent in files of sources that send none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq: Option<u64>,
    pub payload: Payload,
}

/// A checked message, in the units of the manifest.
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    /// Raw 9-DoF of one IMU; `mag` is absent on sensors without a magnetometer.
    Imu {
        acc: [f64; 3],
        gyr: [f64; 3],
        mag: Option<[f64; 3]>,
    },
    /// The BNO055's on-chip fusion: heading, linear acceleration (gravity removed), gravity.
    Fusion {
        heading: f64,
        lin_acc: [f64; 3],
        gravity: [f64; 3],
    },
    /// SLAM pose of the robot's front anchor.
    Slam {
        x: f64,
        y: f64,
        heading: f64,
    },
    Slider {
        index: u32,
        offset_cm: f64,
    },
}

impl Message {
    pub fn from_envelope(envelope: &Envelope) -> Result<Message, String> {
        Message::from_payload(envelope.topic, &envelope.payload)
    }

    /// The message a topic's payload holds, or why the payload does not fit the topic.
    pub fn from_payload(topic: Topic, p: &Payload) -> Result<Message, String> {
        let need = |name: &str, present: bool| {
            if present {
                Ok(())
            } else {
                Err(format!(
                    "topic `{}` needs payload field `{name}`",
                    topic.name()
                ))
            }
        };
        let only = |allowed: &[&str]| -> Result<(), String> {
            let present = [
                ("acc", p.acc.is_some()),
                ("gyr", p.gyr.is_some()),
                ("mag", p.mag.is_some()),
                ("heading", p.heading.is_some()),
                ("lin_acc", p.lin_acc.is_some()),
                ("gravity", p.gravity.is_some()),
                ("x", p.x.is_some()),
                ("y", p.y.is_some()),
                ("index", p.index.is_some()),
                ("offset_cm", p.offset_cm.is_some()),
            ];
            match present
                .iter()
                .find(|(name, is)| *is && !allowed.contains(name))
            {
                Some((name, _)) => Err(format!(
                    "topic `{}` has no payload field `{name}`",
                    topic.name()
                )),
                None => Ok(()),
            }
        };
        let message = match topic {
            Topic::Imu1 | Topic::Imu2 => {
                only(&["acc", "gyr", "mag"])?;
                need("acc", p.acc.is_some())?;
                need("gyr", p.gyr.is_some())?;
                Message::Imu {
                    acc: p.acc.unwrap(),
                    gyr: p.gyr.unwrap(),
                    mag: p.mag,
                }
            }
            Topic::Fusion1 | Topic::Fusion2 => {
                only(&["heading", "lin_acc", "gravity"])?;
                need("heading", p.heading.is_some())?;
                need("lin_acc", p.lin_acc.is_some())?;
                need("gravity", p.gravity.is_some())?;
                Message::Fusion {
                    heading: p.heading.unwrap(),
                    lin_acc: p.lin_acc.unwrap(),
                    gravity: p.gravity.unwrap(),
                }
            }
            Topic::Slam => {
                only(&["x", "y", "heading"])?;
                need("x", p.x.is_some())?;
                need("y", p.y.is_some())?;
                need("heading", p.heading.is_some())?;
                Message::Slam {
                    x: p.x.unwrap(),
                    y: p.y.unwrap(),
                    heading: p.heading.unwrap(),
                }
            }
            Topic::Slider => {
                only(&["index", "offset_cm"])?;
                need("index", p.index.is_some())?;
                need("offset_cm", p.offset_cm.is_some())?;
                Message::Slider {
                    index: p.index.unwrap(),
                    offset_cm: p.offset_cm.unwrap(),
                }
            }
        };
        Ok(message)
    }

    pub fn to_payload(&self) -> Payload {
        match *self {
            Message::Imu { acc, gyr, mag } => Payload {
                acc: Some(acc),
                gyr: Some(gyr),
                mag,
                ..Payload::default()
            },
            Message::Fusion {
                heading,
                lin_acc,
                gravity,
            } => Payload {
                heading: Some(heading),
                lin_acc: Some(lin_acc),
                gravity: Some(gravity),
                ..Payload::default()
            },
            Message::Slam { x, y, heading } => Payload {
                x: Some(x),
                y: Some(y),
                heading: Some(heading),
                ..Payload::default()
            },
            Message::Slider { index, offset_cm } => Payload {
                index: Some(index),
                offset_cm: Some(offset_cm),
                ..Payload::default()
            },
        }
    }
}
