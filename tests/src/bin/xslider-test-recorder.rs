//! Records from a broker in its own process until it is killed, for the test that kills a
//! recorder with SIGKILL mid-session. It writes the file `subscribed` in the output directory
//! once it has subscribed, and flushes every second.
//!
//! usage: xslider-test-recorder PORT MANIFEST.json OUT_DIR CLIENT_ID

use std::path::PathBuf;
use std::time::Duration;

use xslider_acquisition::record::{record, RecordOptions};
use xslider_acquisition::{Broker, Credentials};
use xslider_recording::Manifest;

#[tokio::main]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let [_, port, manifest, out, client_id] = args.as_slice() else {
        panic!("usage: xslider-test-recorder PORT MANIFEST.json OUT_DIR CLIENT_ID");
    };
    let manifest: Manifest =
        serde_json::from_slice(&std::fs::read(manifest).expect("manifest")).expect("manifest");
    let out = PathBuf::from(out);
    let options = RecordOptions {
        broker: Broker::parse(&format!("mqtt://127.0.0.1:{port}")).expect("broker"),
        credentials: Credentials::default(),
        prefix: "rig".into(),
        client_id: client_id.clone(),
        manifest,
        out_dir: out.clone(),
        duration: None,
        flush_every: Duration::from_secs(1),
    };
    let ready = out.join("subscribed");
    record(&options, std::future::pending(), |live| {
        if live.subscribed {
            let _ = std::fs::write(&ready, b"");
        }
    })
    .await
    .expect("record");
}
