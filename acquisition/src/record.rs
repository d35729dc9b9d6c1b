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
    let (client, eventloop) = AsyncClient::new(mqtt, 1024);
    let (_poller, mut incoming) = poll_events(eventloop);
    let (session_path, manifest_path) = session_files(options)?;
    let mut recording = Recording::new(SessionWriter::create(&session_path, Compression::Zstd)?);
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
                recording.writer.flush()?;
                let seconds = last_tick.elapsed().as_secs_f64();
                last_tick = Instant::now();
                recording.tick(seconds, &mut on_summary);
            }
            event = incoming.recv() => match event.expect("the event loop task outlives the recorder") {
                Ok(Event::Incoming(Packet::ConnAck(ack))) => {
                    recording.connected(ack.session_present);
                    if !ack.session_present {
                        subscribe_to_every_topic(&client, &options.prefix, &broker)?;
                    }
                }
                Ok(Event::Incoming(Packet::SubAck(_))) => recording.subscribed += 1,
                Ok(Event::Incoming(Packet::Publish(publish))) => {
                    recording.message(&options.prefix, &publish)?;
                }
                Ok(_) => {}
                Err(ConnectionError::ConnectionRefused(code)) => {
                    return Err(AcquisitionError::Broker { broker, message: format!("{} ({code:?})", refusal(code)) });
                }
                Err(error) => {
                    if recording.connections == 0 && started.elapsed() > Duration::from_secs(30) {
                        return Err(AcquisitionError::Broker { broker, message: format!("cannot connect for 30 s: {error}") });
                    }
                    recording.disconnected();
                    tracing::warn!("broker {broker}: {error}; reconnecting with back-off");
                }
            },
        }
    }
    recording.writer.finish()?;
    let topics = recording
        .trackers
        .iter_mut()
        .map(|(k, t)| (k.clone(), t.finish()))
        .collect();
    Ok(RecordOutcome {
        session_path,
        manifest_path,
        topics,
        connections: recording.connections,
        disconnections: recording.disconnections,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// The event loop turning in a task of its own, so that nothing cancels a poll half-way
/// through a packet; its events (and errors, after which it backs off) come through the
/// channel.
fn poll_events(
    mut eventloop: rumqttc::EventLoop,
) -> (
    AbortOnDrop<()>,
    tokio::sync::mpsc::Receiver<Result<Event, ConnectionError>>,
) {
    let (events, incoming) = tokio::sync::mpsc::channel(4096);
    let poller = AbortOnDrop(tokio::spawn(async move {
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
    (poller, incoming)
}

/// The session's file and its manifest's in the output directory, the manifest written.
fn session_files(options: &RecordOptions) -> Result<(PathBuf, PathBuf), AcquisitionError> {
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
    Ok((session_path, manifest_path))
}

fn subscribe_to_every_topic(
    client: &AsyncClient,
    prefix: &str,
    broker: &str,
) -> Result<(), AcquisitionError> {
    for topic in Topic::ALL {
        client
            .try_subscribe(mqtt_topic(prefix, topic), QoS::AtLeastOnce)
            .map_err(|e| AcquisitionError::Broker {
                broker: broker.to_owned(),
                message: format!("subscribing: {e}"),
            })?;
    }
    Ok(())
}

/// Why the broker refused the connection, in words.
fn refusal(code: ConnectReturnCode) -> &'static str {
    match code {
        ConnectReturnCode::BadUserNamePassword => "the broker refused the user name or password",
        // MQTT 3.1.1 brokers (mosquitto) answer a wrong password so.
        ConnectReturnCode::NotAuthorized => {
            "the broker refused the user name or password (not authorised)"
        }
        _ => "the broker refused the connection",
    }
}

/// The file being written and what the recorder has counted so far.
struct Recording {
    writer: SessionWriter,
    trackers: BTreeMap<String, TopicTracker>,
    connections: u64,
    disconnections: u64,
    /// Subscriptions acknowledged on the current connection.
    subscribed: usize,
}

impl Recording {
    fn new(writer: SessionWriter) -> Recording {
        Recording {
            writer,
            trackers: Topic::ALL
                .iter()
                .map(|t| (t.name().to_owned(), TopicTracker::default()))
                .collect(),
            connections: 0,
            disconnections: 0,
            subscribed: 0,
        }
    }

    /// A connection made; a broker that kept the session kept its subscriptions too.
    fn connected(&mut self, session_present: bool) {
        self.connections += 1;
        self.subscribed = if session_present { Topic::ALL.len() } else { 0 };
    }

    fn disconnected(&mut self) {
        if self.connections > self.disconnections {
            self.disconnections += 1;
        }
        self.subscribed = 0;
    }

    /// A message as it arrived: a session's message, or a malformed line that says why.
    fn message(
        &mut self,
        prefix: &str,
        publish: &rumqttc::Publish,
    ) -> Result<(), AcquisitionError> {
        let recv_ns = now_ns();
        let bytes = publish.payload.as_ref();
        let Some(topic) = session_topic(prefix, &publish.topic) else {
            self.writer.write_malformed(
                &publish.topic,
                recv_ns,
                bytes,
                "not a topic of the session",
            )?;
            return Ok(());
        };
        let tracker = self
            .trackers
            .get_mut(topic.name())
            .expect("every topic is tracked");
        match decode(topic, recv_ns, bytes) {
            Ok(envelope) => {
                self.writer.write_envelope(&envelope)?;
                tracker.message(bytes.len(), envelope.t_ns, envelope.seq);
            }
            Err(reason) => {
                self.writer
                    .write_malformed(&publish.topic, recv_ns, bytes, &reason)?;
                tracker.malformed(bytes.len());
            }
        }
        Ok(())
    }

    /// After a flush: the rates over the last `seconds`, and the summary handed out.
    fn tick(&mut self, seconds: f64, on_summary: &mut impl FnMut(&Live<'_>)) {
        for tracker in self.trackers.values_mut() {
            tracker.tick(seconds);
        }
        let topics = self
            .trackers
            .iter()
            .map(|(k, t)| (k.clone(), t.summary.clone()))
            .collect();
        on_summary(&Live {
            subscribed: self.subscribed >= Topic::ALL.len(),
            connections: self.connections,
            topics: &topics,
        });
    }
}

fn write_manifest(path: &Path, manifest: &Manifest) -> Result<(), AcquisitionError> {
    let bytes = serde_json::to_vec_pretty(manifest).expect("manifests serialise");
    std::fs::write(path, bytes).map_err(|e| AcquisitionError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}
