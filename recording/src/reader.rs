use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use crate::fast_line::parse_line;
use crate::message::{Envelope, Message, Topic};
use crate::RecordingError;

/// Why a line was rejected. Nothing is dropped silently: every rejected line reaches the caller
/// with its number.
#[derive(Clone, Debug, PartialEq)]
pub struct LineError {
    pub line: u64,
    pub kind: &'static str,
    pub message: String,
}

pub enum LineOutcome {
    Message {
        topic: Topic,
        recv_ns: i64,
        t_ns: i64,
        /// The device's sequence number, where the line has one.
        seq: Option<u64>,
        message: Message,
    },
    Rejected(LineError),
}

const ZSTD_MAGIC: [u8; 4] = [0x28, 0xB5, 0x2F, 0xFD];

/// Streams a session file (plain or zstd, told apart by its magic number) line by line.
/// Returns the number of lines read.
pub fn read_session(
    path: &Path,
    mut on_line: impl FnMut(u64, LineOutcome),
) -> Result<u64, RecordingError> {
    let io = |source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = File::open(path).map_err(io)?;
    let mut magic = [0u8; 4];
    let n = file.read(&mut magic).map_err(io)?;
    let file = File::open(path).map_err(io)?;
    let reader: Box<dyn BufRead> = if n == 4 && magic == ZSTD_MAGIC {
        Box::new(BufReader::with_capacity(
            1 << 20,
            zstd::stream::read::Decoder::new(file).map_err(io)?,
        ))
    } else {
        Box::new(BufReader::with_capacity(1 << 20, file))
    };
    read_lines(reader, n == 4 && magic == ZSTD_MAGIC, &mut on_line).map_err(io)
}

/// Each line is parsed where it lies in the reader's buffer; only a line that the buffer's end
/// cuts in two is copied, to join its pieces.
fn read_lines(
    mut reader: Box<dyn BufRead>,
    compressed: bool,
    on_line: &mut impl FnMut(u64, LineOutcome),
) -> std::io::Result<u64> {
    let mut cut = Vec::with_capacity(256);
    let mut line_no = 0u64;
    loop {
        let chunk = match reader.fill_buf() {
            Ok(chunk) => chunk,
            // A recording cut short (a crash, a full disk) ends mid zstd frame: what was
            // flushed before is read, the rest is counted as one truncated line.
            Err(e) if compressed => {
                line_no += 1;
                on_line(
                    line_no,
                    LineOutcome::Rejected(LineError {
                        line: line_no,
                        kind: "truncated",
                        message: format!(
                            "the compressed stream ends mid-frame ({e}); what came before is read"
                        ),
                    }),
                );
                return Ok(line_no);
            }
            Err(e) => return Err(e),
        };
        if chunk.is_empty() {
            if !cut.is_empty() {
                line_no += 1;
                on_line(line_no, line_outcome(&cut, line_no));
            }
            return Ok(line_no);
        }
        let mut start = 0;
        while let Some(length) = memchr::memchr(b'\n', &chunk[start..]) {
            let line = &chunk[start..start + length + 1];
            line_no += 1;
            if cut.is_empty() {
                on_line(line_no, line_outcome(line, line_no));
            } else {
                cut.extend_from_slice(line);
                on_line(line_no, line_outcome(&cut, line_no));
                cut.clear();
            }
            start += length + 1;
        }
        cut.extend_from_slice(&chunk[start..]);
        let read = chunk.len();
        reader.consume(read);
    }
}

/// What one line (with its newline, unless it is the file's unterminated last) holds.
fn line_outcome(line: &[u8], line_no: u64) -> LineOutcome {
    let complete = line.last() == Some(&b'\n');
    let text = trim_line(line);
    if text.is_empty() {
        return LineOutcome::Rejected(LineError {
            line: line_no,
            kind: "blank",
            message: "blank line".into(),
        });
    }
    match parse_line(text) {
        Some((header, message)) => LineOutcome::Message {
            topic: header.topic,
            recv_ns: header.recv_ns,
            t_ns: header.t_ns,
            seq: header.seq,
            message,
        },
        None => parse_general(text, complete, line_no),
    }
}

/// Any line, through serde: what the shortcut does not take, and every error's wording.
fn parse_general(text: &[u8], complete: bool, line_no: u64) -> LineOutcome {
    match serde_json::from_slice::<Envelope>(text) {
        Ok(envelope) => match Message::from_envelope(&envelope) {
            Ok(message) => match non_finite(&message) {
                None => LineOutcome::Message {
                    topic: envelope.topic,
                    recv_ns: envelope.recv_ns,
                    t_ns: envelope.t_ns,
                    seq: envelope.seq,
                    message,
                },
                Some(field) => LineOutcome::Rejected(LineError {
                    line: line_no,
                    kind: "non-finite",
                    message: format!("non-finite value in `{field}`"),
                }),
            },
            Err(message) => LineOutcome::Rejected(LineError {
                line: line_no,
                kind: "invalid",
                message,
            }),
        },
        Err(e) if !complete && e.is_eof() => LineOutcome::Rejected(LineError {
            line: line_no,
            kind: "truncated",
            message: "the last line ends mid-message (truncated file)".into(),
        }),
        Err(e) => {
            let text = String::from_utf8_lossy(text);
            // JSON has no NaN or Infinity; a logger that prints them breaks the line.
            let kind = if text.contains("NaN") || text.contains("Infinity") || text.contains("inf")
            {
                "non-finite"
            } else {
                "malformed"
            };
            LineOutcome::Rejected(LineError {
                line: line_no,
                kind,
                message: format!("column {}: {e}", e.column()),
            })
        }
    }
}

fn trim_line(buffer: &[u8]) -> &[u8] {
    let mut end = buffer.len();
    while end > 0
        && (buffer[end - 1] == b'\n' || buffer[end - 1] == b'\r' || buffer[end - 1] == b' ')
    {
        end -= 1;
    }
    &buffer[..end]
}

fn non_finite(message: &Message) -> Option<&'static str> {
    let all = |v: &[f64]| v.iter().all(|x| x.is_finite());
    match message {
        Message::Imu { acc, gyr, mag } => {
            if !all(acc) {
                Some("acc")
            } else if !all(gyr) {
                Some("gyr")
            } else if mag.is_some_and(|m| !all(&m)) {
                Some("mag")
            } else {
                None
            }
        }
        Message::Fusion {
            heading,
            lin_acc,
            gravity,
        } => {
            if !heading.is_finite() {
                Some("heading")
            } else if !all(lin_acc) {
                Some("lin_acc")
            } else if !all(gravity) {
                Some("gravity")
            } else {
                None
            }
        }
        Message::Slam { x, y, heading } => (!all(&[*x, *y, *heading])).then_some("slam pose"),
        Message::Slider { offset_cm, .. } => (!offset_cm.is_finite()).then_some("offset_cm"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A line's outcome as text, to compare two readings of the same lines.
    fn summary(line: u64, outcome: &LineOutcome) -> String {
        match outcome {
            LineOutcome::Message {
                topic,
                recv_ns,
                t_ns,
                seq,
                message,
            } => format!("{line} {topic:?} {recv_ns} {t_ns} {seq:?} {message:?}"),
            LineOutcome::Rejected(e) => format!("{line} rejected {} {}", e.line, e.kind),
        }
    }

    /// Lines of every length, blank and broken ones among them, one longer than the reader's
    /// buffer, and a last line without its newline.
    fn session_text() -> String {
        let mut text = String::new();
        for i in 0..40_000u64 {
            match i % 997 {
                0 => text.push('\n'),
                1 => text.push_str("{\"topic\":\"imu1\",\"recv_ns\":1,\"t_ns\":\n"),
                _ => text.push_str(&format!(
                    "{{\"topic\":\"imu1\",\"recv_ns\":{},\"t_ns\":{i},\"payload\":{{\"acc\":[0.{},-1,9.8],\"gyr\":[{},0,0]}}}}\n",
                    i + 5,
                    i % 89,
                    "1".repeat((i % 41) as usize + 1)
                )),
            }
            if i == 20_000 {
                text.push_str(&"x".repeat(3 << 20));
                text.push('\n');
            }
        }
        text.push_str(
            r#"{"topic":"slam","recv_ns":9,"t_ns":8,"payload":{"x":1.5,"y":-2,"heading":0.25}}"#,
        );
        text
    }

    #[test]
    fn lines_cut_by_the_buffers_end_read_as_the_whole_lines() {
        let text = session_text();
        let mut expected = Vec::new();
        let pieces: Vec<&str> = text.split_inclusive('\n').collect();
        for (i, piece) in pieces.iter().enumerate() {
            let line = i as u64 + 1;
            expected.push(summary(line, &line_outcome(piece.as_bytes(), line)));
        }
        // The line longer than the buffer is one rejected line, and numbering goes on after it.
        assert!(expected[20_001].starts_with("20002 rejected 20002"));
        assert!(expected[20_002].starts_with("20003 Imu1"));
        let dir = tempfile::tempdir().unwrap();
        let plain = dir.path().join("s.jsonl");
        let packed = dir.path().join("s.jsonl.zst");
        std::fs::write(&plain, &text).unwrap();
        std::fs::write(&packed, zstd::encode_all(text.as_bytes(), 1).unwrap()).unwrap();
        for path in [plain, packed] {
            let mut read = Vec::new();
            let lines =
                read_session(&path, |line, outcome| read.push(summary(line, &outcome))).unwrap();
            assert_eq!(lines as usize, expected.len());
            assert_eq!(read, expected, "{}", path.display());
        }
        let kinds = |kind: &str| expected.iter().filter(|e| e.ends_with(kind)).count();
        assert_eq!(kinds(" blank"), 41);
        assert_eq!(
            expected.iter().filter(|e| e.contains(" rejected ")).count(),
            41 + 41 + 1
        );
        assert!(expected.last().unwrap().contains("Slam"));
    }
}
