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

fn read_lines(
    mut reader: Box<dyn BufRead>,
    compressed: bool,
    on_line: &mut impl FnMut(u64, LineOutcome),
) -> std::io::Result<u64> {
    let mut buffer = Vec::with_capacity(256);
    let mut line_no = 0u64;
    loop {
        buffer.clear();
        let n = match reader.read_until(b'\n', &mut buffer) {
            Ok(n) => n,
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
        if n == 0 {
            return Ok(line_no);
        }
        line_no += 1;
        let complete = buffer.last() == Some(&b'\n');
        let text = trim_line(&buffer);
        if text.is_empty() {
            on_line(
                line_no,
                LineOutcome::Rejected(LineError {
                    line: line_no,
                    kind: "blank",
                    message: "blank line".into(),
                }),
            );
            continue;
        }
        let outcome = match parse_line(text) {
            Some((envelope, message)) => LineOutcome::Message {
                topic: envelope.topic,
                recv_ns: envelope.recv_ns,
                t_ns: envelope.t_ns,
                seq: envelope.seq,
                message,
            },
            None => parse_general(text, complete, line_no),
        };
        on_line(line_no, outcome);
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
