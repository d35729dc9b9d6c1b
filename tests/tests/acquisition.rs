//! Recording from and replaying into a real MQTT broker: Debian's mosquitto, started by each test
//! on loopback with a configuration of its own (`XSLIDER_MOSQUITTO` names the binary, default
//! `/usr/sbin/mosquitto`; where there is none the tests say so and skip, unless
//! `XSLIDER_REQUIRE_MOSQUITTO` is set, as in CI).

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use xslider_acquisition::record::{record, RecordOptions, RecordOutcome};
use xslider_acquisition::replay::{replay, ReplayOptions, Speed};
use xslider_acquisition::{Broker, Credentials};
use xslider_recording::Manifest;
use xslider_sim::{simulate_session, SessionSpec};
use xslider_stages::{ingest_session, IngestedSession};

struct Mosquitto {
    child: Option<Child>,
    port: u16,
    dir: PathBuf,
    config: String,
}

fn mosquitto_binary() -> Option<PathBuf> {
    let path = PathBuf::from(
        std::env::var("XSLIDER_MOSQUITTO").unwrap_or_else(|_| "/usr/sbin/mosquitto".into()),
    );
    if path.exists() {
        return Some(path);
    }
    assert!(
        std::env::var_os("XSLIDER_REQUIRE_MOSQUITTO").is_none(),
        "XSLIDER_REQUIRE_MOSQUITTO is set but {} does not exist",
        path.display()
    );
    eprintln!("skipped: no mosquitto (apt-get install mosquitto)");
    None
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl Mosquitto {
    /// A broker on a free loopback port with persistence on and room for a replay at full speed.
    fn start(dir: &Path, extra: &str) -> Option<Mosquitto> {
        let port = free_port();
        let root = Command::new("id").arg("-u").output().unwrap().stdout == b"0\n";
        let config = format!(
            "listener {port} 127.0.0.1\npersistence true\npersistence_location {}/\nmax_queued_messages 1000000\nmax_inflight_messages 1000\n{}{extra}\n",
            dir.display(),
            if root { "user root\n" } else { "" },
        );
        let mut broker = Mosquitto {
            child: None,
            port,
            dir: dir.to_path_buf(),
            config,
        };
        broker.launch()?;
        Some(broker)
    }

    fn launch(&mut self) -> Option<()> {
        let binary = mosquitto_binary()?;
        let config_path = self.dir.join("mosquitto.conf");
        std::fs::write(&config_path, &self.config).unwrap();
        let child = self.child.insert(
            Command::new(binary)
                .arg("-c")
                .arg(&config_path)
                .stdout(std::process::Stdio::null())
                .stderr(std::fs::File::create(self.dir.join("mosquitto.log")).unwrap())
                .spawn()
                .unwrap(),
        );
        let deadline = Instant::now() + Duration::from_secs(10);
        // Listening, and it is this broker that listens (not another test's on the same port).
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err()
            || child.try_wait().unwrap().is_some()
        {
            if child.try_wait().unwrap().is_some() {
                panic!(
                    "mosquitto exited: {}",
                    std::fs::read_to_string(self.dir.join("mosquitto.log")).unwrap_or_default()
                );
            }
            assert!(
                Instant::now() < deadline,
                "mosquitto did not start: {}",
                std::fs::read_to_string(self.dir.join("mosquitto.log")).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        Some(())
    }

    fn stop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    fn broker(&self) -> Broker {
        Broker::parse(&format!("mqtt://127.0.0.1:{}", self.port)).unwrap()
    }
}

impl Drop for Mosquitto {
    fn drop(&mut self) {
        self.stop();
    }
}

fn simulated(dir: &Path, domain: u32, seconds: f64) -> (PathBuf, Manifest) {
    let spec = SessionSpec::with_duration(domain, seconds, 7);
    let summary = simulate_session(&spec, dir).unwrap();
    let manifest: Manifest =
        serde_json::from_slice(&std::fs::read(&summary.manifest_path).unwrap()).unwrap();
    (summary.session_path, manifest)
}

/// A name no other test of this process uses: client ids and topic prefixes.
fn unique(what: &str) -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    format!(
        "{what}-{}-{}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::SeqCst)
    )
}

fn recorder_options(
    broker: Broker,
    out: &Path,
    manifest: Manifest,
    credentials: Credentials,
) -> RecordOptions {
    RecordOptions {
        broker,
        credentials,
        prefix: "rig".into(),
        client_id: unique("recorder"),
        manifest,
        out_dir: out.to_path_buf(),
        duration: None,
        flush_every: Duration::from_millis(200),
    }
}

fn replay_options(broker: Broker) -> ReplayOptions {
    ReplayOptions {
        broker,
        credentials: Credentials::default(),
        prefix: "rig".into(),
        client_id: unique("replay"),
        speed: Speed::Max,
    }
}

/// Records in the background until told to stop; `received` counts what has arrived.
struct Recording {
    stop: tokio::sync::oneshot::Sender<()>,
    received: Arc<AtomicU64>,
    /// Connections made and subscribed.
    ready: Arc<AtomicU64>,
    task: tokio::task::JoinHandle<Result<RecordOutcome, xslider_acquisition::AcquisitionError>>,
}

/// Starts a recorder and waits until it has subscribed.
async fn start_recording(options: RecordOptions) -> Recording {
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let received = Arc::new(AtomicU64::new(0));
    let ready = Arc::new(AtomicU64::new(0));
    let (seen, connected) = (received.clone(), ready.clone());
    let task = tokio::spawn(async move {
        record(
            &options,
            async {
                let _ = stopped.await;
            },
            move |live| {
                seen.store(
                    live.topics.values().map(|t| t.messages + t.malformed).sum(),
                    Ordering::SeqCst,
                );
                let ready = if live.subscribed { live.connections } else { 0 };
                connected.store(ready, Ordering::SeqCst);
            },
        )
        .await
    });
    let recording = Recording {
        stop,
        received,
        ready,
        task,
    };
    recording.subscribed(1).await;
    recording
}

impl Recording {
    /// Until the recorder has subscribed on its `n`th connection.
    async fn subscribed(&self, n: u64) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.ready.load(Ordering::SeqCst) < n {
            assert!(Instant::now() < deadline, "the recorder never subscribed");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    async fn wait_for(&self, n: u64) {
        let deadline = Instant::now() + Duration::from_secs(60);
        while self.received.load(Ordering::SeqCst) < n {
            assert!(
                Instant::now() < deadline,
                "received {} of {n}",
                self.received.load(Ordering::SeqCst)
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    async fn finish(self) -> RecordOutcome {
        let _ = self.stop.send(());
        self.task.await.unwrap().unwrap()
    }
}

/// The session ingested as the `ingest` stage does by default.
fn ingest(session: &Path, manifest: &Path) -> IngestedSession {
    let required = vec!["imu1".to_owned(), "imu2".to_owned(), "slam".to_owned()];
    ingest_session(session, manifest, &required, 0.1, 10.0).expect("the recording ingests")
}

/// Every stream's device times and values (as bits: absent magnetometers are NaN).
fn streams_of(session: &Path, manifest: &Path) -> Vec<(Vec<i64>, Vec<Vec<u64>>)> {
    let ingested = ingest(session, manifest);
    let mut streams = Vec::new();
    for stream in ingested
        .imu
        .iter()
        .chain(ingested.fusion.iter())
        .chain([&ingested.slam])
    {
        let bits = stream
            .channels
            .iter()
            .map(|c| c.iter().map(|v| v.to_bits()).collect())
            .collect();
        streams.push((stream.t_ns.clone(), bits));
    }
    streams
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replayed_session_recorded_back_ingests_to_the_same_streams_with_every_message_accounted_for(
) {
    let dir = tempfile::tempdir().unwrap();
    let Some(broker) = Mosquitto::start(dir.path(), "allow_anonymous true") else {
        return;
    };
    let (session, manifest) = simulated(&dir.path().join("sim"), 3, 30.0);
    let manifest_path = dir
        .path()
        .join("sim")
        .join(xslider_recording::manifest_file_name(&manifest.session_id));
    let recording = start_recording(recorder_options(
        broker.broker(),
        &dir.path().join("rec"),
        manifest.clone(),
        Credentials::default(),
    ))
    .await;
    let started = Instant::now();
    let replayed = replay(&session, &replay_options(broker.broker()))
        .await
        .unwrap();
    let published: u64 = replayed.published.values().sum();
    assert_eq!(replayed.acknowledged, published);
    recording.wait_for(published).await;
    let wall = started.elapsed().as_secs_f64();
    let outcome = recording.finish().await;
    eprintln!(
        "replayed and recorded {published} messages in {wall:.2} s ({:.0} per second)",
        published as f64 / wall
    );
    for (topic, summary) in &outcome.topics {
        let sequence = summary.sequence.clone().unwrap_or_default();
        let sent = replayed.published.get(topic).copied().unwrap_or(0);
        // Received = sent + duplicates (QoS 1 may deliver twice); none lost on loopback.
        assert_eq!(
            sequence.received,
            sent + sequence.duplicates,
            "{topic}: {summary:?}"
        );
        assert_eq!(sequence.lost, 0, "{topic}");
        assert_eq!(summary.malformed, 0, "{topic}");
    }
    assert_eq!(outcome.connections, 1);
    // Ingested, the recording is the original: every stream's device times and values.
    assert_eq!(
        streams_of(&outcome.session_path, &outcome.manifest_path),
        streams_of(&session, &manifest_path)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_payloads_are_recorded_and_counted_never_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let Some(broker) = Mosquitto::start(dir.path(), "allow_anonymous true") else {
        return;
    };
    let (session, manifest) = simulated(&dir.path().join("sim"), 1, 5.0);
    let recording = start_recording(recorder_options(
        broker.broker(),
        &dir.path().join("rec"),
        manifest,
        Credentials::default(),
    ))
    .await;
    let replayed = replay(&session, &replay_options(broker.broker()))
        .await
        .unwrap();
    let published: u64 = replayed.published.values().sum();
    // A misbehaving device: garbage, a JSON array, a payload of the wrong topic, no time stamp.
    let mut options = rumqttc::MqttOptions::new("bad-device", "127.0.0.1", broker.port);
    options.set_keep_alive(Duration::from_secs(5));
    let (client, mut eventloop) = rumqttc::AsyncClient::new(options, 16);
    let poller = tokio::spawn(async move { while eventloop.poll().await.is_ok() {} });
    for payload in [
        &b"\xff\xfe not json"[..],
        b"[1, 2, 3]",
        b"{\"t_ns\": 5, \"x\": 1.0}",
        b"{\"acc\": [0, 0, 9.8]}",
    ] {
        client
            .publish(
                "rig/imu2",
                rumqttc::QoS::AtLeastOnce,
                false,
                payload.to_vec(),
            )
            .await
            .unwrap();
    }
    recording.wait_for(published + 4).await;
    let outcome = recording.finish().await;
    poller.abort();
    assert_eq!(outcome.topics["imu2"].malformed, 4);
    let ingested = ingest(&outcome.session_path, &outcome.manifest_path);
    let rejected: u64 = ingested.report.rejected_lines.values().sum();
    assert_eq!(rejected, 4, "{:?}", ingested.report.rejected_lines);
    assert_eq!(ingested.report.rejected_examples.len(), 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_password_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    if mosquitto_binary().is_none() {
        return;
    }
    let passwords = dir.path().join("passwords");
    let made = Command::new("mosquitto_passwd")
        .args(["-b", "-c"])
        .arg(&passwords)
        .args(["lab", "right-password"])
        .status()
        .unwrap();
    assert!(made.success());
    let Some(broker) = Mosquitto::start(
        dir.path(),
        &format!(
            "allow_anonymous false\npassword_file {}",
            passwords.display()
        ),
    ) else {
        return;
    };
    let (_, manifest) = simulated(&dir.path().join("sim"), 0, 2.0);
    let wrong = Credentials {
        username: Some("lab".into()),
        password: Some("wrong-password".into()),
        ca_file: None,
    };
    let options = recorder_options(broker.broker(), &dir.path().join("rec"), manifest, wrong);
    let error = tokio::time::timeout(
        Duration::from_secs(20),
        record(&options, std::future::pending(), |_| {}),
    )
    .await
    .expect("refused at once")
    .unwrap_err()
    .to_string();
    assert!(
        error.contains("refused the user name or password"),
        "{error}"
    );
    assert!(!error.contains("wrong-password"), "{error}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_broker_restart_mid_recording_reconnects_and_the_file_stays_whole() {
    let dir = tempfile::tempdir().unwrap();
    let Some(mut broker) = Mosquitto::start(dir.path(), "allow_anonymous true") else {
        return;
    };
    // Over 1,024 messages per topic, so that the second session's numbers read as a restart.
    let (first, manifest) = simulated(&dir.path().join("a"), 2, 20.0);
    let (second, _) = simulated(&dir.path().join("b"), 2, 5.0);
    let recording = start_recording(recorder_options(
        broker.broker(),
        &dir.path().join("rec"),
        manifest,
        Credentials::default(),
    ))
    .await;
    let a = replay(&first, &replay_options(broker.broker()))
        .await
        .unwrap();
    let n_a: u64 = a.published.values().sum();
    recording.wait_for(n_a).await;
    broker.stop();
    tokio::time::sleep(Duration::from_millis(500)).await;
    broker.launch().unwrap();
    // The recorder is back once the broker has handed it its session again.
    recording.subscribed(2).await;
    let b = replay(&second, &replay_options(broker.broker()))
        .await
        .unwrap();
    let n_b: u64 = b.published.values().sum();
    recording.wait_for(n_a + n_b).await;
    let outcome = recording.finish().await;
    assert_eq!(
        (outcome.connections, outcome.disconnections),
        (2, 1),
        "{outcome:?}"
    );
    let imu2 = outcome.topics["imu2"].sequence.clone().unwrap();
    assert_eq!(
        imu2.restarts, 1,
        "the second session's numbers start again: {imu2:?}"
    );
    assert_eq!(imu2.lost, 0);
    let ingested = ingest(&outcome.session_path, &outcome.manifest_path);
    assert!(
        ingested.report.rejected_lines.is_empty(),
        "{:?}",
        ingested.report.rejected_lines
    );
    let kept = ingested.report.topics["imu2"].messages;
    assert_eq!(
        kept,
        a.published["imu2"] + b.published["imu2"] + imu2.duplicates
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_broker_killed_mid_replay_and_restarted_gets_what_was_in_flight_again() {
    let dir = tempfile::tempdir().unwrap();
    let Some(mut broker) = Mosquitto::start(dir.path(), "allow_anonymous true") else {
        return;
    };
    // About 100,000 messages: seconds at full speed, so that the kill lands mid-replay with
    // messages in flight.
    let (session, _) = simulated(&dir.path().join("sim"), 4, 600.0);
    let options = replay_options(broker.broker());
    let task = tokio::spawn(async move { replay(&session, &options).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    if task.is_finished() {
        panic!(
            "the replay ended before the kill: {:?}",
            task.await.unwrap().map(|o| o.acknowledged)
        );
    }
    broker.stop(); // SIGKILL
    tokio::time::sleep(Duration::from_millis(300)).await;
    broker.launch().unwrap();
    let replayed = task.await.unwrap().unwrap_or_else(|e| panic!("{e}"));
    let published: u64 = replayed.published.values().sum();
    assert!(published > 90_000, "{published}");
    assert_eq!(replayed.acknowledged, published);
}

/// A certificate authority and a broker certificate for `localhost` and 127.0.0.1, made with
/// openssl in `dir`: (ca.crt, server.crt, server.key).
fn certificates(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let run = |args: &[&str]| {
        let out = Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "openssl {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run(&[
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.crt",
        "-days",
        "2",
        "-subj",
        "/CN=xslider test CA",
    ]);
    run(&[
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
        "-subj",
        "/CN=localhost",
    ]);
    std::fs::write(
        dir.join("san.ext"),
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n",
    )
    .unwrap();
    run(&[
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.crt",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "server.crt",
        "-days",
        "2",
        "-extfile",
        "san.ext",
    ]);
    (
        dir.join("ca.crt"),
        dir.join("server.crt"),
        dir.join("server.key"),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_goes_over_tls_with_the_brokers_ca() {
    let dir = tempfile::tempdir().unwrap();
    let (ca, cert, key) = certificates(dir.path());
    let Some(broker) = Mosquitto::start(
        dir.path(),
        &format!(
            "allow_anonymous true\ncafile {}\ncertfile {}\nkeyfile {}",
            ca.display(),
            cert.display(),
            key.display()
        ),
    ) else {
        return;
    };
    let tls = Broker::parse(&format!("mqtts://localhost:{}", broker.port)).unwrap();
    let with_ca = Credentials {
        ca_file: Some(ca.clone()),
        ..Credentials::default()
    };
    let (session, manifest) = simulated(&dir.path().join("sim"), 5, 5.0);
    // Without the CA, TLS is refused before anything is sent.
    let error = replay(&session, &replay_options(tls.clone()))
        .await
        .unwrap_err()
        .to_string();
    assert!(error.contains("--ca-file"), "{error}");
    let recording = start_recording(recorder_options(
        tls.clone(),
        &dir.path().join("rec"),
        manifest,
        with_ca.clone(),
    ))
    .await;
    let mut options = replay_options(tls);
    options.credentials = with_ca;
    let replayed = replay(&session, &options).await.unwrap();
    let published: u64 = replayed.published.values().sum();
    recording.wait_for(published).await;
    let outcome = recording.finish().await;
    let lost: u64 = outcome
        .topics
        .values()
        .filter_map(|t| t.sequence.as_ref())
        .map(|s| s.lost)
        .sum();
    assert_eq!(lost, 0);
    assert_eq!(outcome.connections, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_killed_with_sigkill_leaves_a_file_ingestible_up_to_its_last_flush() {
    let dir = tempfile::tempdir().unwrap();
    let Some(broker) = Mosquitto::start(dir.path(), "allow_anonymous true") else {
        return;
    };
    let (session, manifest) = simulated(&dir.path().join("sim"), 6, 60.0);
    let manifest_path = dir
        .path()
        .join("sim")
        .join(xslider_recording::manifest_file_name(&manifest.session_id));
    let out = dir.path().join("rec");
    std::fs::create_dir_all(&out).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_xslider-test-recorder"))
        .arg(broker.port.to_string())
        .arg(&manifest_path)
        .arg(&out)
        .arg(unique("recorder"))
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !out.join("subscribed").exists() {
        assert!(Instant::now() < deadline, "the recorder never subscribed");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Real time, so that the kill lands mid-session: a minute of messages, killed after 2.5 s.
    let mut options = replay_options(broker.broker());
    options.speed = Speed::Times(1.0);
    let replaying = tokio::spawn(async move { replay(&session, &options).await });
    tokio::time::sleep(Duration::from_millis(2500)).await;
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    replaying.abort();
    let file = out.join(xslider_recording::session_file_name(
        &manifest.session_id,
        xslider_recording::Compression::Zstd,
    ));
    let ingested = ingest(
        &file,
        &out.join(xslider_recording::manifest_file_name(&manifest.session_id)),
    );
    let imu2 = &ingested.report.topics["imu2"];
    // At least the first flush (after a second of messages at 70 Hz), and none lost before it.
    assert!(imu2.messages >= 70, "{imu2:?}");
    assert_eq!(imu2.sequence.as_ref().unwrap().lost, 0, "{imu2:?}");
    let truncated = ingested
        .report
        .rejected_lines
        .get("truncated")
        .copied()
        .unwrap_or(0);
    assert!(truncated <= 1, "{:?}", ingested.report.rejected_lines);
}
