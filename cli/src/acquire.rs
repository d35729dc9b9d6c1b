//! `record` and `replay`: the acquisition commands, and their live summary on the terminal.

use std::io::Write as _;
use std::path::Path;
use std::time::Duration;

use anyhow::Context as _;
use xslider_acquisition::record::{RecordOptions, RecordOutcome};
use xslider_acquisition::replay::{ReplayOptions, Speed};
use xslider_acquisition::summary::render;
use xslider_acquisition::{Broker, Credentials};

use crate::commands::print_json;
use crate::{BrokerArgs, Output};

fn credentials(link: &BrokerArgs) -> Credentials {
    Credentials {
        username: link.username.clone(),
        password: std::env::var("XSLIDER_MQTT_PASSWORD").ok(),
        ca_file: link.ca_file.clone(),
    }
}

pub async fn record(
    link: &BrokerArgs,
    manifest: &Path,
    out: &Path,
    duration: Option<f64>,
    output: Output,
) -> anyhow::Result<i32> {
    let broker = Broker::parse(&link.broker)?;
    let text =
        std::fs::read(manifest).with_context(|| format!("reading {}", manifest.display()))?;
    let manifest: xslider_recording::Manifest = serde_json::from_slice(&text)
        .with_context(|| format!("{}: not a session manifest", manifest.display()))?;
    let options = RecordOptions {
        broker,
        credentials: credentials(link),
        prefix: link.prefix.clone(),
        client_id: link
            .client_id
            .clone()
            .unwrap_or_else(|| "xslider-recorder".into()),
        manifest,
        out_dir: out.to_path_buf(),
        duration: duration.map(Duration::from_secs_f64),
        flush_every: Duration::from_secs(1),
    };
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let outcome: RecordOutcome = xslider_acquisition::record::record(
        &options,
        async {
            let _ = tokio::signal::ctrl_c().await;
        },
        |live| {
            if terminal {
                // Redraw the block of topic lines in place.
                let text = render(live.topics);
                let lines = text.lines().count();
                eprint!("{text}\n\x1b[{lines}A");
                let _ = std::io::stderr().flush();
            }
        },
    )
    .await?;
    if terminal {
        eprintln!("{}", render(&outcome.topics));
    }
    if output == Output::Json {
        print_json(&outcome)?;
    } else {
        let messages: u64 = outcome.topics.values().map(|t| t.messages).sum();
        let lost: u64 = outcome
            .topics
            .values()
            .filter_map(|t| t.sequence.as_ref())
            .map(|s| s.lost)
            .sum();
        println!(
            "{}: {messages} messages in {:.1} s, {lost} lost by sequence number, {} reconnections",
            outcome.session_path.display(),
            outcome.wall_s,
            outcome.disconnections
        );
    }
    Ok(0)
}

pub async fn replay(
    session: &Path,
    link: &BrokerArgs,
    speed: &str,
    output: Output,
) -> anyhow::Result<i32> {
    let options = ReplayOptions {
        broker: Broker::parse(&link.broker)?,
        credentials: credentials(link),
        prefix: link.prefix.clone(),
        client_id: link
            .client_id
            .clone()
            .unwrap_or_else(|| "xslider-replay".into()),
        speed: Speed::parse(speed)?,
    };
    let outcome = xslider_acquisition::replay::replay(session, &options).await?;
    if output == Output::Json {
        print_json(&outcome)?;
    } else {
        let published: u64 = outcome.published.values().sum();
        println!(
            "{}: {published} messages published, {} acknowledged, in {:.2} s ({:.0} per second)",
            session.display(),
            outcome.acknowledged,
            outcome.wall_s,
            published as f64 / outcome.wall_s.max(1e-9)
        );
    }
    Ok(0)
}
