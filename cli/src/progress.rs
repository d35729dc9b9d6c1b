//! Progress on a terminal: one bar for the batch, one spinner per running stage. Piped, it
//! stays quiet except for failures.

use std::collections::HashMap;
use std::io::IsTerminal;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use tokio::sync::mpsc::UnboundedReceiver;
use xslider_pipeline::RunEvent;

pub async fn show_progress(mut events: UnboundedReceiver<RunEvent>) {
    let interactive = std::io::stderr().is_terminal();
    let multi = MultiProgress::new();
    let mut batch: Option<ProgressBar> = None;
    let mut nodes: HashMap<String, ProgressBar> = HashMap::new();
    // A stage that reports progress gets a bar; one that does not, only a spinner.
    let node_style =
        ProgressStyle::with_template("  {spinner} {msg} {elapsed}").expect("valid template");
    let counted_style =
        ProgressStyle::with_template("  {spinner} {msg} {bar:20} {pos}/{len} {elapsed}")
            .expect("valid template");
    while let Some(event) = events.recv().await {
        match event {
            RunEvent::Planned {
                total,
                cached,
                to_run,
            } => {
                if interactive {
                    let bar = multi.add(ProgressBar::new(to_run as u64));
                    bar.set_style(
                        ProgressStyle::with_template(
                            "{bar:30} {pos}/{len} nodes run ({msg}) {elapsed}",
                        )
                        .expect("valid template"),
                    );
                    bar.set_message(format!("{total} in all, {cached} cached"));
                    batch = Some(bar);
                }
            }
            RunEvent::NodeStarted { node_id, .. } => {
                if interactive {
                    let bar = multi.add(ProgressBar::new(0));
                    bar.set_style(node_style.clone());
                    bar.set_message(node_id.clone());
                    bar.enable_steady_tick(std::time::Duration::from_millis(200));
                    nodes.insert(node_id, bar);
                }
            }
            RunEvent::NodeProgress {
                node_id,
                done,
                total,
            } => {
                if let Some(bar) = nodes.get(&node_id) {
                    if bar.length() != Some(total) {
                        bar.set_style(counted_style.clone());
                        bar.set_length(total);
                    }
                    bar.set_position(done);
                }
            }
            RunEvent::NodeFinished { node_id, .. } => {
                if let Some(bar) = nodes.remove(&node_id) {
                    bar.finish_and_clear();
                }
                if let Some(b) = &batch {
                    b.inc(1);
                }
            }
            RunEvent::NodeFailed { node_id, error } => {
                if let Some(bar) = nodes.remove(&node_id) {
                    bar.finish_and_clear();
                }
                if let Some(b) = &batch {
                    b.inc(1);
                }
                if interactive {
                    let _ = multi.println(format!("failed {node_id}: {error}"));
                } else {
                    eprintln!("failed {node_id}: {error}");
                }
            }
            RunEvent::NodeCached { .. } | RunEvent::NodeSkipped { .. } => {}
            RunEvent::WaitingOnOtherRunner { node_id, host, pid } => {
                if interactive {
                    let _ = multi.println(format!("waiting: {node_id} is running in {host}:{pid}"));
                }
            }
            RunEvent::LeaseReclaimed { node_id, host, pid } => {
                let message = format!("reclaimed {node_id} from dead runner {host}:{pid}");
                if interactive {
                    let _ = multi.println(message);
                } else {
                    eprintln!("{message}");
                }
            }
        }
    }
    if let Some(b) = batch {
        b.finish_and_clear();
    }
}
