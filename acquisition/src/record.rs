//! `xslider record`: subscribes to a session's topics at QoS 1 with a persistent session and
//! writes what arrives, as it arrives, in the raw recording format (zstd, flushed every second),
//! with this machine's receive time of each message.

use std::collections::BTreeMap;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rumqttc::{AsyncClient, ConnectReturnCode, ConnectionError, Event, Packet, QoS};
use serde::Serialize;
use xslider_recording::{
    manifest_file_name, session_file_name, Compression, Manifest, SessionWriter, Topic,
};

use crate::summary::{TopicSummary, TopicTracker};
use crate::wire::{decode, mqtt_topic, session_topic};
use crate::{mqtt_options, now_ns, AbortOnDrop, AcquisitionError, Broker, Credentials};

pub struct RecordOptions {
    pub broker: Broker,
    pub credentials: Credentials,
    /// Topic prefix of the rig (`""`: the bare names).
    pub prefix: String,
    /// The MQTT client id: the broker keeps the session (subscriptions, queued messages) of
    /// this id while the recorder is away.
    pub client_id: String,
    pub manifest: Manifest,
    pub out_dir: PathBuf,
    pub duration: Option<Duration>,
    /// How often the file is flushed and the summary handed out.
    pub flush_every: Duration,
}

#[derive(Clone, Debug, Serialize)]
pub struct RecordOutcome {
    pub session_path: PathBuf,
    pub manifest_path: PathBuf,
    pub topics: BTreeMap<String, TopicSummary>,
    /// Times the connection was made, and lost.
    pub connections: u64,
    pub disconnections: u64,
    pub wall_s: f64,
}

/// What a recorder is doing, after every flush.
#[derive(Clone, Debug, Serialize)]
pub struct Live<'a> {
    /// Subscribed to every topic on the current connection (or the broker kept the session).
    pub subscribed: bool,
    pub connections: u64,
    pub topics: &'a BTreeMap<String, TopicSummary>,
}

/// Records until `stop` resolves or the duration ends; `on_summary` sees what is recorded
/// after every flush.
pub async fn record(
    options: &RecordOptions,
    stop: impl Future<Output = ()>,
    mut on_summary: impl FnMut(&Live<'_>),
) -> Result<RecordOutcome, AcquisitionError> {
    let started = Instant::now();
    let broker = options.broker.to_string();
    let mut mqtt = mqtt_options(&options.client_id, &options.broker, &options.credentials)?;
    mqtt.set_clean_session(false);
    let (client, mut eventloop) = AsyncClient::new(mqtt, 1024);
    // The event loop turns in a task of its own, so that nothing cancels a poll half-way
    // through a packet; its events (and errors, after which it backs off) come through here.
    let (events, mut incoming) = tokio::sync::mpsc::channel(4096);
    let _poller = AbortOnDrop(tokio::spawn(async move {
        let mut backoff = Duration::from_millis(100);
        loop {
            let event = eventloop.poll().await;
            let failed = event.is_err();
            if let Ok(Event::Incoming(Packet::ConnAck(_))) = &event {
                backoff = Duration::from_millis(100);
            }
            if events.send(event).await.is_err() {
                return;
            }
            if failed {
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    }));
    std::fs::create_dir_all(&options.out_dir).map_err(|e| AcquisitionError::File {
        path: options.out_dir.clone(),
        message: e.to_string(),
    })?;
    let id = &options.manifest.session_id;
    let session_path = options
        .out_dir
        .join(session_file_name(id, Compression::Zstd));
    let manifest_path = options.out_dir.join(manifest_file_name(id));
    write_manifest(&manifest_path, &options.manifest)?;
    let mut writer = SessionWriter::create(&session_path, Compression::Zstd)?;
    let mut trackers: BTreeMap<String, TopicTracker> = Topic::ALL
        .iter()
        .map(|t| (t.name().to_owned(), TopicTracker::default()))
        .collect();
    let mut connections = 0u64;
    let mut disconnections = 0u64;
    let mut subscribed = 0usize;
    let mut flush = tokio::time::interval(options.flush_every);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_tick = Instant::now();
    let deadline = options.duration.map(|d| tokio::time::Instant::now() + d);
    tokio::pin!(stop);
    loop {
        let until_deadline = async {
            match deadline {
                Some(at) => tokio::time::sleep_until(at).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = &mut stop => break,
            _ = until_deadline => break,
            _ = flush.tick() => {
                writer.flush()?;
                let seconds = last_tick.elapsed().as_secs_f64();
                last_tick = Instant::now();
                for tracker in trackers.values_mut() {
                    tracker.tick(seconds);
                }
                let topics = trackers.iter().map(|(k, t)| (k.clone(), t.summary.clone())).collect();
                on_summary(&Live { subscribed: subscribed >= Topic::ALL.len(), connections, topics: &topics });
            }
            event = incoming.recv() => match event.expect("the event loop task outlives the recorder") {
                Ok(Event::Incoming(Packet::ConnAck(ack))) => {
                    connections += 1;
                    subscribed = if ack.session_present { Topic::ALL.len() } else { 0 };
                    if !ack.session_present {
                        for topic in Topic::ALL {
                            client
                                .try_subscribe(mqtt_topic(&options.prefix, topic), QoS::AtLeastOnce)
                                .map_err(|e| AcquisitionError::Broker { broker: broker.clone(), message: format!("subscribing: {e}") })?;
                        }
                    }
                }
                Ok(Event::Incoming(Packet::SubAck(_))) => subscribed += 1,
                Ok(Event::Incoming(Packet::Publish(publish))) => {
                    let recv_ns = now_ns();
                    let bytes = publish.payload.as_ref();
                    match session_topic(&options.prefix, &publish.topic) {
                        Some(topic) => match decode(topic, recv_ns, bytes) {
                            Ok(envelope) => {
                                writer.write_envelope(&envelope)?;
                                trackers.get_mut(topic.name()).expect("every topic is tracked")
                                    .message(bytes.len(), envelope.t_ns, envelope.seq);
                            }
                            Err(reason) => {
                                writer.write_malformed(&publish.topic, recv_ns, bytes, &reason)?;
                                trackers.get_mut(topic.name()).expect("every topic is tracked")
                                    .malformed(bytes.len());
                            }
                        },
                        None => writer.write_malformed(&publish.topic, recv_ns, bytes, "not a topic of the session")?,
                    }
                }
                Ok(_) => {}
                Err(ConnectionError::ConnectionRefused(code)) => {
                    let reason = match code {
                        ConnectReturnCode::BadUserNamePassword => "the broker refused the user name or password",
                        // MQTT 3.1.1 brokers (mosquitto) answer a wrong password so.
                        ConnectReturnCode::NotAuthorized => "the broker refused the user name or password (not authorised)",
                        _ => "the broker refused the connection",
                    };
                    return Err(AcquisitionError::Broker { broker, message: format!("{reason} ({code:?})") });
                }
                Err(error) => {
                    if connections == 0 && started.elapsed() > Duration::from_secs(30) {
                        return Err(AcquisitionError::Broker { broker, message: format!("cannot connect for 30 s: {error}") });
                    }
                    if connections > disconnections {
                        disconnections += 1;
                    }
                    subscribed = 0;
                    tracing::warn!("broker {broker}: {error}; reconnecting with back-off");
                }
            },
        }
    }
    writer.finish()?;
    let topics = trackers
        .iter_mut()
        .map(|(k, t)| (k.clone(), t.finish()))
        .collect();
    Ok(RecordOutcome {
        session_path,
        manifest_path,
        topics,
        connections,
        disconnections,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

fn write_manifest(path: &Path, manifest: &Manifest) -> Result<(), AcquisitionError> {
    let bytes = serde_json::to_vec_pretty(manifest).expect("manifests serialise");
    std::fs::write(path, bytes).map_err(|e| AcquisitionError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}
