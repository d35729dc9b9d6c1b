//! `xslider replay`: publishes a recorded or simulated session as its sensors would, on their
//! topics, with the device time stamps in the payloads, at QoS 1, with the original timing
//! between messages (by receive time) scaled by a speed, or as fast as the broker takes them.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use rumqttc::{AsyncClient, Event, Packet, QoS};
use serde::Serialize;
use xslider_recording::{read_session, LineOutcome, Message, Topic};

use crate::wire::{encode, mqtt_topic};
use crate::{mqtt_options, AbortOnDrop, AcquisitionError, Broker, Credentials};

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Speed {
    /// The original timing divided by this factor (1: real time).
    Times(f64),
    /// No waiting: as fast as the broker acknowledges.
    Max,
}

impl Speed {
    pub fn parse(text: &str) -> Result<Speed, AcquisitionError> {
        if text == "max" {
            return Ok(Speed::Max);
        }
        match text.parse::<f64>() {
            Ok(x) if x > 0.0 && x.is_finite() => Ok(Speed::Times(x)),
            _ => Err(AcquisitionError::Usage(format!(
                "speed {text:?}: expected a positive number (1 is real time) or `max`"
            ))),
        }
    }
}

pub struct ReplayOptions {
    pub broker: Broker,
    pub credentials: Credentials,
    pub prefix: String,
    pub client_id: String,
    pub speed: Speed,
}

#[derive(Clone, Debug, Serialize)]
pub struct ReplayOutcome {
    /// Messages published per topic.
    pub published: BTreeMap<String, u64>,
    /// Acknowledged by the broker (QoS 1).
    pub acknowledged: u64,
    /// Lines of the file that were not messages (skipped, as ingest would reject them).
    pub skipped_lines: u64,
    pub wall_s: f64,
}

/// One message to publish.
type Outgoing = (Topic, i64, i64, Option<u64>, Message);

pub async fn replay(
    session: &Path,
    options: &ReplayOptions,
) -> Result<ReplayOutcome, AcquisitionError> {
    let started = Instant::now();
    let broker = options.broker.to_string();
    let mqtt = mqtt_options(&options.client_id, &options.broker, &options.credentials)?;
    let (client, eventloop) = AsyncClient::new(mqtt, 1024);
    let (reader, mut outgoing) = stream_session(session);
    let BrokerLink {
        mut acknowledged,
        mut connected,
        _poller,
    } = BrokerLink::poll(eventloop);
    wait_for_connection(&mut connected, &broker).await?;
    // The clock of the replay starts once the broker is there.
    let mut published: BTreeMap<String, u64> = BTreeMap::new();
    let mut next_seq: BTreeMap<Topic, u64> = BTreeMap::new();
    let mut first_recv = None;
    let clock = tokio::time::Instant::now();
    let mut total = 0u64;
    while let Some((topic, recv_ns, t_ns, seq, message)) = outgoing.recv().await {
        if let Speed::Times(factor) = options.speed {
            let first = *first_recv.get_or_insert(recv_ns);
            let offset = Duration::from_nanos(((recv_ns - first).max(0) as f64 / factor) as u64);
            tokio::time::sleep_until(clock + offset).await;
        }
        // A file without sequence numbers is numbered as its sensors would have.
        let counter = next_seq.entry(topic).or_insert(0);
        let seq = seq.unwrap_or(*counter);
        *counter = seq + 1;
        client
            .publish(
                mqtt_topic(&options.prefix, topic),
                QoS::AtLeastOnce,
                false,
                encode(t_ns, seq, &message),
            )
            .await
            .map_err(|e| AcquisitionError::Broker {
                broker: broker.clone(),
                message: format!("publishing: {e}"),
            })?;
        *published.entry(topic.name().to_owned()).or_default() += 1;
        total += 1;
    }
    let skipped_lines = reader
        .await
        .map_err(|e| AcquisitionError::Usage(format!("reading the session: {e}")))??;
    // Every message acknowledged before the client goes.
    let all_acked = tokio::time::timeout(Duration::from_secs(60), async {
        while *acknowledged.borrow_and_update() < total {
            if acknowledged.changed().await.is_err() {
                break;
            }
        }
    })
    .await;
    let acked = *acknowledged.borrow();
    let _ = client.disconnect().await;
    if all_acked.is_err() {
        return Err(AcquisitionError::Broker {
            broker,
            message: format!("{acked} of {total} messages acknowledged within 60 s"),
        });
    }
    Ok(ReplayOutcome {
        published,
        acknowledged: acked,
        skipped_lines,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// The session's messages, read on a blocking thread into a channel; the task's result is the
/// number of lines that were not messages.
fn stream_session(
    session: &Path,
) -> (
    tokio::task::JoinHandle<Result<u64, xslider_recording::RecordingError>>,
    tokio::sync::mpsc::Receiver<Outgoing>,
) {
    let (lines, outgoing) = tokio::sync::mpsc::channel::<Outgoing>(4096);
    let path = session.to_path_buf();
    let reader = tokio::task::spawn_blocking(move || {
        let mut skipped = 0u64;
        let read = read_session(&path, |_, outcome| match outcome {
            LineOutcome::Message {
                topic,
                recv_ns,
                t_ns,
                seq,
                message,
            } => {
                let _ = lines.blocking_send((topic, recv_ns, t_ns, seq, message));
            }
            LineOutcome::Rejected(_) => skipped += 1,
        });
        read.map(|_| skipped)
    });
    (reader, outgoing)
}

/// The event loop turning on a task of its own: the broker's acknowledgements counted, the
/// connection's state published, what was unacknowledged resent after a reconnection.
struct BrokerLink {
    /// Messages the broker has acknowledged so far.
    acknowledged: tokio::sync::watch::Receiver<u64>,
    /// Whether the client is connected, or why the broker refused it.
    connected: tokio::sync::watch::Receiver<Result<bool, String>>,
    _poller: AbortOnDrop<()>,
}

impl BrokerLink {
    fn poll(mut eventloop: rumqttc::EventLoop) -> BrokerLink {
        let (acks, acknowledged) = tokio::sync::watch::channel(0u64);
        let (connected_tx, connected) = tokio::sync::watch::channel(Ok::<bool, String>(false));
        let poller = AbortOnDrop(tokio::spawn(async move {
            let mut count = 0u64;
            // What was unacknowledged when the connection broke. rumqttc sends it again only
            // when the broker still has this client's session; a broker that comes back without
            // it (a restart that lost it, a clean session) would have it dropped, so it goes
            // again here: at least once is QoS 1's promise, and the recorder counts duplicates.
            let mut unacknowledged = std::collections::VecDeque::new();
            loop {
                match eventloop.poll().await {
                    Ok(Event::Incoming(Packet::PubAck(_))) => {
                        count += 1;
                        let _ = acks.send(count);
                    }
                    Ok(Event::Incoming(Packet::ConnAck(ack))) => {
                        if !ack.session_present {
                            eventloop.pending.extend(unacknowledged.drain(..));
                        }
                        unacknowledged.clear();
                        let _ = connected_tx.send(Ok(true));
                    }
                    Ok(_) => {}
                    Err(rumqttc::ConnectionError::ConnectionRefused(code)) => {
                        let _ = connected_tx
                            .send(Err(format!("the broker refused the connection ({code:?})")));
                        return;
                    }
                    Err(e) => {
                        if !eventloop.pending.is_empty() {
                            unacknowledged = eventloop.pending.clone();
                        }
                        tracing::warn!("replay connection: {e}; reconnecting");
                        tokio::time::sleep(Duration::from_millis(200)).await;
                    }
                }
            }
        }));
        BrokerLink {
            acknowledged,
            connected,
            _poller: poller,
        }
    }
}

/// Waits until the client is connected: an error if the broker refuses it or 30 s pass.
async fn wait_for_connection(
    connection: &mut tokio::sync::watch::Receiver<Result<bool, String>>,
    broker: &str,
) -> Result<(), AcquisitionError> {
    loop {
        match &*connection.borrow_and_update() {
            Ok(true) => return Ok(()),
            Err(message) => {
                return Err(AcquisitionError::Broker {
                    broker: broker.to_owned(),
                    message: message.clone(),
                })
            }
            Ok(false) => {}
        }
        if tokio::time::timeout(Duration::from_secs(30), connection.changed())
            .await
            .is_err()
        {
            return Err(AcquisitionError::Broker {
                broker: broker.to_owned(),
                message: "no connection within 30 s".into(),
            });
        }
    }
}
