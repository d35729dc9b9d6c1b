use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::message::{Envelope, Message, Topic};
use crate::{Compression, RecordingError};

/// zstd's level for session files. On the sensors' JSON lines level 1 both compresses better
/// and decodes faster than the library's default of 3 (a simulated session: 111 MB against
/// 122 MB, decoded in a fifth less time; docs/benchmarks.md), and decoding the sessions is
/// a fifth of the data path's CPU time.
const ZSTD_LEVEL: i32 = 1;

enum Sink {
    Plain(BufWriter<File>),
    Zstd(zstd::stream::write::Encoder<'static, BufWriter<File>>),
}

/// Writes a session file, one JSON line per message, in the order given (the broker's receive
/// order).
pub struct SessionWriter {
    path: PathBuf,
    sink: Sink,
    line: Vec<u8>,
}

impl SessionWriter {
    pub fn create(path: &Path, compression: Compression) -> Result<SessionWriter, RecordingError> {
        let io = |source| RecordingError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = BufWriter::with_capacity(1 << 20, File::create(path).map_err(io)?);
        let sink = match compression {
            Compression::Zstd => {
                Sink::Zstd(zstd::stream::write::Encoder::new(file, ZSTD_LEVEL).map_err(io)?)
            }
            Compression::Plain => Sink::Plain(file),
        };
        Ok(SessionWriter {
            path: path.to_path_buf(),
            sink,
            line: Vec::with_capacity(256),
        })
    }

    pub fn write(
        &mut self,
        topic: Topic,
        recv_ns: i64,
        t_ns: i64,
        message: &Message,
    ) -> Result<(), RecordingError> {
        self.write_sequenced(topic, recv_ns, t_ns, None, message)
    }

    /// [`SessionWriter::write`] with the device's sequence number of the message.
    pub fn write_sequenced(
        &mut self,
        topic: Topic,
        recv_ns: i64,
        t_ns: i64,
        seq: Option<u64>,
        message: &Message,
    ) -> Result<(), RecordingError> {
        self.write_envelope(&Envelope {
            topic,
            recv_ns,
            t_ns,
            seq,
            payload: message.to_payload(),
        })
    }

    /// Writes one line as received (a recorder's: with the device's sequence number).
    pub fn write_envelope(&mut self, envelope: &Envelope) -> Result<(), RecordingError> {
        self.write_line(envelope)
    }

    /// One JSON line, serialised into the writer's reused buffer.
    fn write_line(&mut self, value: &impl serde::Serialize) -> Result<(), RecordingError> {
        let mut line = std::mem::take(&mut self.line);
        line.clear();
        serde_json::to_writer(&mut line, value).expect("lines serialise");
        line.push(b'\n');
        let written = self.write_raw(&line);
        self.line = line;
        written
    }

    /// Writes a line for a message that is not one of the format, so that nothing received is
    /// lost: `ingest` rejects and counts it, with its line number.
    pub fn write_malformed(
        &mut self,
        mqtt_topic: &str,
        recv_ns: i64,
        payload: &[u8],
        reason: &str,
    ) -> Result<(), RecordingError> {
        self.write_line(&serde_json::json!({
            "topic": mqtt_topic,
            "recv_ns": recv_ns,
            "malformed": String::from_utf8_lossy(payload),
            "reason": reason,
        }))
    }

    /// Makes everything written so far readable from the file, as one complete zstd block,
    /// and hands it to the operating system: a crash after this loses nothing before it.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        let result = match &mut self.sink {
            Sink::Plain(w) => w.flush(),
            Sink::Zstd(w) => w.flush(),
        };
        result.map_err(|source| RecordingError::Io {
            path: self.path.clone(),
            source,
        })
    }

    /// Writes bytes as they are: for tests that need broken lines.
    pub fn write_raw(&mut self, bytes: &[u8]) -> Result<(), RecordingError> {
        let result = match &mut self.sink {
            Sink::Plain(w) => w.write_all(bytes),
            Sink::Zstd(w) => w.write_all(bytes),
        };
        result.map_err(|source| RecordingError::Io {
            path: self.path.clone(),
            source,
        })
    }

    /// Flushes, ends the zstd frame and syncs the file to disk.
    pub fn finish(self) -> Result<(), RecordingError> {
        let io = |source| RecordingError::Io {
            path: self.path.clone(),
            source,
        };
        let file = match self.sink {
            Sink::Plain(w) => w.into_inner().map_err(|e| io(e.into_error()))?,
            Sink::Zstd(w) => w
                .finish()
                .map_err(io)?
                .into_inner()
                .map_err(|e| io(e.into_error()))?,
        };
        file.sync_all().map_err(io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{read_session, LineOutcome};

    #[test]
    fn written_messages_read_back_identically_plain_and_compressed() {
        let dir = tempfile::tempdir().unwrap();
        let messages = vec![
            (
                Topic::Imu2,
                10,
                9,
                Message::Imu {
                    acc: [0.01, -0.02, 9.81],
                    gyr: [0.0625, 0.0, -1.5],
                    mag: Some([20.5, -3.0, -40.25]),
                },
            ),
            (
                Topic::Fusion2,
                11,
                9,
                Message::Fusion {
                    heading: 359.9375,
                    lin_acc: [0.0, 0.01, 0.0],
                    gravity: [0.0, 0.0, 9.8],
                },
            ),
            (
                Topic::Slam,
                12,
                8,
                Message::Slam {
                    x: 1.2345,
                    y: -0.5,
                    heading: 3.1,
                },
            ),
            (
                Topic::Slider,
                13,
                1,
                Message::Slider {
                    index: 3,
                    offset_cm: 2.6,
                },
            ),
            (
                Topic::Imu1,
                14,
                12,
                Message::Imu {
                    acc: [1.0, 2.0, 3.0],
                    gyr: [4.0, 5.0, 6.0],
                    mag: None,
                },
            ),
        ];
        for compression in [Compression::Plain, Compression::Zstd] {
            let path = dir.path().join(format!("s{compression:?}.jsonl"));
            let mut writer = SessionWriter::create(&path, compression).unwrap();
            for (topic, recv, t, m) in &messages {
                writer.write(*topic, *recv, *t, m).unwrap();
            }
            writer.finish().unwrap();
            let mut read = Vec::new();
            read_session(&path, |_, outcome| match outcome {
                LineOutcome::Message {
                    topic,
                    recv_ns,
                    t_ns,
                    message,
                    ..
                } => read.push((topic, recv_ns, t_ns, message)),
                LineOutcome::Rejected(e) => panic!("{e:?}"),
            })
            .unwrap();
            assert_eq!(read, messages);
        }
    }

    #[test]
    fn broken_lines_are_rejected_with_their_number_and_kind() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.jsonl");
        let good =
            r#"{"topic":"slam","recv_ns":1,"t_ns":1,"payload":{"x":0.0,"y":0.0,"heading":0.0}}"#;
        let text = [
            good,
            r#"{"topic":"imu1","recv_ns":2,"t_ns":2,"payload":{"acc":[NaN,0,0],"gyr":[0,0,0]}}"#,
            "",
            r#"{"topic":"imu9","recv_ns":3,"t_ns":3,"payload":{}}"#,
            r#"{"topic":"imu1","recv_ns":4,"t_ns":4,"payload":{"acc":[0,0,0]}}"#,
            r#"{"topic":"slam","recv_ns":5,"t_ns":5,"payload":{"x":1e999,"y":0.0,"heading":0.0}}"#,
            r#"{"topic":"slam","recv_ns":6,"t_ns":6,"payload":{"x":0.0,"y""#,
        ]
        .join("\n");
        std::fs::write(&path, text).unwrap();
        let mut kinds = Vec::new();
        let lines = read_session(&path, |line, outcome| {
            if let LineOutcome::Rejected(e) = outcome {
                kinds.push((line, e.kind));
            }
        })
        .unwrap();
        assert_eq!(lines, 7);
        assert_eq!(
            kinds,
            vec![
                (2, "non-finite"),
                (3, "blank"),
                (4, "malformed"),
                (5, "invalid"),
                (6, "malformed"),
                (7, "truncated")
            ]
        );
    }

    #[test]
    fn a_recording_killed_mid_frame_reads_up_to_its_last_flush() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("killed.jsonl.zst");
        let message = Message::Imu {
            acc: [0.0, 0.0, 9.81],
            gyr: [0.0, 0.0, 0.0],
            mag: None,
        };
        let mut writer = SessionWriter::create(&path, Compression::Zstd).unwrap();
        for i in 0..100 {
            writer
                .write_sequenced(Topic::Imu1, i, i, Some(i as u64), &message)
                .unwrap();
        }
        writer.flush().unwrap();
        let flushed = std::fs::metadata(&path).unwrap().len();
        for i in 100..200 {
            writer
                .write_sequenced(Topic::Imu1, i, i, Some(i as u64), &message)
                .unwrap();
        }
        writer.flush().unwrap();
        let later = std::fs::metadata(&path).unwrap().len();
        // The process dies (SIGKILL: no frame end) with half the second block on disk.
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.jsonl.zst");
        std::fs::write(&cut, &bytes[..(flushed + (later - flushed) / 2) as usize]).unwrap();
        std::mem::forget(writer);
        let (mut messages, mut rejected) = (Vec::new(), Vec::new());
        read_session(&cut, |_, outcome| match outcome {
            LineOutcome::Message { seq, .. } => messages.push(seq.unwrap()),
            LineOutcome::Rejected(e) => rejected.push(e.kind),
        })
        .expect("a file cut mid-frame is read, not refused");
        assert!(
            messages.len() >= 100,
            "everything before the last flush: {}",
            messages.len()
        );
        assert_eq!(messages, (0..messages.len() as u64).collect::<Vec<_>>());
        assert_eq!(rejected, ["truncated"]);
    }
}
