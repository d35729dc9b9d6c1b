//! A parser for the line shape the format's writers produce: compact JSON (no whitespace), the
//! envelope's keys in the writer's order, the payload's keys in any order and plain numbers.
//! Such lines are nearly all of a session, and parsing them by hand instead of through serde
//! takes a session's ingest from about 1.2 µs per line to a fraction of that.
//!
//! It is only a shortcut: it accepts a line only where serde would read the same values, and
//! gives up (`None`) on anything else, which the reader then hands to serde, so every error,
//! rejection kind and column stays serde's. Numbers are checked against JSON's grammar and read
//! correctly rounded, which is what serde_json with `float_roundtrip` does too: a decimal of up
//! to 2^53 in its digits and at most 22 after the point is one exact division (Clinger's fast
//! path), anything else goes to Rust's parser; a value that would not be finite gives up, as
//! serde refuses it.

use crate::message::{Message, Payload, Topic};

/// The largest integer below which every integer is exact in f64.
const EXACT_INTEGER: u64 = 1 << 53;

/// 10^0 ..= 10^22, every one exact in f64.
const POWERS_OF_TEN: [f64; 23] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16,
    1e17, 1e18, 1e19, 1e20, 1e21, 1e22,
];

/// The envelope's fields but the payload, which the message holds checked.
#[derive(Debug, PartialEq)]
pub(crate) struct Header {
    pub topic: Topic,
    pub recv_ns: i64,
    pub t_ns: i64,
    pub seq: Option<u64>,
}

/// A line of the writers' shape as its envelope's header and checked message, or `None` where
/// the line must go through the general parser.
pub(crate) fn parse_line(text: &[u8]) -> Option<(Header, Message)> {
    let mut cursor = Cursor { text, at: 0 };
    cursor.literal(b"{\"topic\":\"")?;
    let topic = cursor.topic()?;
    cursor.literal(b",\"recv_ns\":")?;
    let recv_ns = cursor.int64()?;
    cursor.literal(b",\"t_ns\":")?;
    let t_ns = cursor.int64()?;
    let seq = if cursor.peek(b",\"seq\":") {
        cursor.at += b",\"seq\":".len();
        Some(cursor.uint64()?)
    } else {
        None
    };
    cursor.literal(b",\"payload\":{")?;
    let payload = cursor.payload()?;
    // The payload's brace, then the envelope's.
    cursor.literal(b"}}")?;
    if cursor.at != text.len() {
        return None;
    }
    // A payload that does not fit its topic is an error, and errors are serde's path's to word.
    let message = Message::from_payload(topic, &payload).ok()?;
    let header = Header {
        topic,
        recv_ns,
        t_ns,
        seq,
    };
    Some((header, message))
}

/// Whether all eight bytes of a little-endian word are ASCII digits: adding 0x46 carries a
/// byte above '9' into its top bit, subtracting 0x30 borrows one below '0' into it.
fn are_eight_digits(word: u64) -> bool {
    let above = word.wrapping_add(0x4646_4646_4646_4646);
    let below = word.wrapping_sub(0x3030_3030_3030_3030);
    (above | below) & 0x8080_8080_8080_8080 == 0
}

/// The value of eight ASCII digits (the first in the lowest byte), by combining neighbours:
/// pairs of digits into bytes of 0..=99, then pairs of those into 0..=9999, then the two halves.
fn eight_digits(word: u64) -> u64 {
    let digits = word - 0x3030_3030_3030_3030;
    let pairs = digits * 10 + (digits >> 8);
    let low = (pairs & 0x0000_00FF_0000_00FF).wrapping_mul(100 + (1_000_000 << 32));
    let high = ((pairs >> 16) & 0x0000_00FF_0000_00FF).wrapping_mul(1 + (10_000 << 32));
    low.wrapping_add(high) >> 32
}

struct Cursor<'a> {
    text: &'a [u8],
    at: usize,
}

impl Cursor<'_> {
    fn peek(&self, expected: &[u8]) -> bool {
        self.text[self.at..].starts_with(expected)
    }

    fn literal(&mut self, expected: &[u8]) -> Option<()> {
        if self.peek(expected) {
            self.at += expected.len();
            Some(())
        } else {
            None
        }
    }

    /// The topic's name and its closing quote.
    fn topic(&mut self) -> Option<Topic> {
        let rest = &self.text[self.at..];
        let end = rest.iter().position(|&b| b == b'"')?;
        let topic = match &rest[..end] {
            b"imu1" => Topic::Imu1,
            b"imu2" => Topic::Imu2,
            b"imu1/fusion" => Topic::Fusion1,
            b"imu2/fusion" => Topic::Fusion2,
            b"slam" => Topic::Slam,
            b"slider" => Topic::Slider,
            _ => return None,
        };
        self.at += end + 1;
        Some(topic)
    }

    /// The digits of a JSON integer (no leading zero but `0` itself), then nothing that would
    /// make it a float.
    fn digits(&mut self) -> Option<u64> {
        let start = self.at;
        let mut value: u64 = 0;
        // Eight digits a step while they last: a time stamp's nineteen take two steps and three
        // digits, not nineteen dependent multiplications.
        while let Some(eight) = self.text.get(self.at..self.at + 8) {
            let word = u64::from_le_bytes(eight.try_into().expect("eight bytes"));
            if !are_eight_digits(word) {
                break;
            }
            value = value
                .checked_mul(100_000_000)?
                .checked_add(eight_digits(word))?;
            self.at += 8;
        }
        while let Some(&b) = self.text.get(self.at) {
            if !b.is_ascii_digit() {
                break;
            }
            value = value.checked_mul(10)?.checked_add((b - b'0') as u64)?;
            self.at += 1;
        }
        let n = self.at - start;
        if n == 0 || (n > 1 && self.text[start] == b'0') {
            return None;
        }
        if matches!(self.text.get(self.at), Some(b'.' | b'e' | b'E')) {
            return None;
        }
        Some(value)
    }

    fn uint64(&mut self) -> Option<u64> {
        self.digits()
    }

    fn int64(&mut self) -> Option<i64> {
        let negative = self.literal(b"-").is_some();
        let magnitude = self.digits()?;
        // serde reads `-0` as a float, which no integer field accepts.
        if negative {
            (magnitude > 0).then_some(())?;
            0i64.checked_sub_unsigned(magnitude)
        } else {
            i64::try_from(magnitude).ok()
        }
    }

    /// A JSON number as f64: the grammar checked here, the value correctly rounded, by the
    /// exact fast path where it applies and by Rust's parser elsewhere.
    fn float(&mut self) -> Option<f64> {
        let text = self.text;
        let start = self.at;
        let mut at = start;
        // The digits as one integer, which nineteen digits cannot overflow; it is exact in f64
        // where there are at most that many and it is at most 2^53 (appending a digit never
        // makes it smaller, so it was never larger on the way).
        let mut mantissa = 0u64;
        let mut taken = 0;
        let mut digits = |at: &mut usize| {
            let from = *at;
            while let Some(&d) = text.get(*at) {
                let digit = d.wrapping_sub(b'0');
                if digit > 9 {
                    break;
                }
                mantissa = mantissa.wrapping_mul(10).wrapping_add(u64::from(digit));
                *at += 1;
            }
            taken += *at - from;
            *at - from
        };
        let negative = text.get(at) == Some(&b'-');
        if negative {
            at += 1;
        }
        let integer_start = at;
        let n = digits(&mut at);
        if n == 0 || (n > 1 && text[integer_start] == b'0') {
            return None;
        }
        let mut fraction_digits = 0;
        if text.get(at) == Some(&b'.') {
            at += 1;
            fraction_digits = digits(&mut at);
            if fraction_digits == 0 {
                return None;
            }
        }
        let mut has_exponent = false;
        if matches!(text.get(at), Some(b'e' | b'E')) {
            has_exponent = true;
            at += 1;
            if matches!(text.get(at), Some(b'+' | b'-')) {
                at += 1;
            }
            let from = at;
            while text.get(at).is_some_and(u8::is_ascii_digit) {
                at += 1;
            }
            if at == from {
                return None;
            }
        }
        let exact = taken <= 19 && mantissa <= EXACT_INTEGER;
        let value = if exact && !has_exponent && fraction_digits < POWERS_OF_TEN.len() {
            // m / 10^f with m and 10^f exact in f64 is one correctly rounded division: the
            // same bits as the general parser.
            let magnitude = mantissa as f64 / POWERS_OF_TEN[fraction_digits];
            if negative {
                -magnitude
            } else {
                magnitude
            }
        } else {
            // Only ASCII digits, signs, '.' and 'e' were taken, so the slice is UTF-8.
            let number = std::str::from_utf8(&text[start..at]).ok()?;
            number.parse().ok()?
        };
        if !value.is_finite() {
            return None;
        }
        self.at = at;
        Some(value)
    }

    fn vector(&mut self) -> Option<[f64; 3]> {
        self.literal(b"[")?;
        let x = self.float()?;
        self.literal(b",")?;
        let y = self.float()?;
        self.literal(b",")?;
        let z = self.float()?;
        self.literal(b"]")?;
        Some([x, y, z])
    }

    fn index(&mut self) -> Option<u32> {
        u32::try_from(self.digits()?).ok()
    }

    /// The payload's fields, in any order, each at most once, up to (not including) its `}`.
    fn payload(&mut self) -> Option<Payload> {
        let mut payload = Payload::default();
        if self.peek(b"}") {
            return Some(payload);
        }
        loop {
            self.literal(b"\"")?;
            let rest = &self.text[self.at..];
            let end = rest.iter().position(|&b| b == b'"')?;
            let key = &rest[..end];
            self.at += end + 1;
            self.literal(b":")?;
            let fresh = match key {
                b"acc" => set(&mut payload.acc, self.vector()?),
                b"gyr" => set(&mut payload.gyr, self.vector()?),
                b"mag" => set(&mut payload.mag, self.vector()?),
                b"heading" => set(&mut payload.heading, self.float()?),
                b"lin_acc" => set(&mut payload.lin_acc, self.vector()?),
                b"gravity" => set(&mut payload.gravity, self.vector()?),
                b"x" => set(&mut payload.x, self.float()?),
                b"y" => set(&mut payload.y, self.float()?),
                b"index" => set(&mut payload.index, self.index()?),
                b"offset_cm" => set(&mut payload.offset_cm, self.float()?),
                _ => return None,
            };
            // serde refuses a repeated field; so does this shortcut, by handing the line on.
            if !fresh {
                return None;
            }
            if self.literal(b",").is_none() {
                return Some(payload);
            }
        }
    }
}

/// Sets a field that was absent; false if it was already there.
fn set<T>(field: &mut Option<T>, value: T) -> bool {
    field.replace(value).is_none()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Envelope;

    /// What serde makes of a line: its envelope's header and its message, or nothing where it
    /// refuses it.
    fn general(text: &str) -> Option<(Header, Message)> {
        let envelope: Envelope = serde_json::from_str(text).ok()?;
        let message = Message::from_envelope(&envelope).ok()?;
        let header = Header {
            topic: envelope.topic,
            recv_ns: envelope.recv_ns,
            t_ns: envelope.t_ns,
            seq: envelope.seq,
        };
        Some((header, message))
    }

    /// The next of Marsaglia's xorshift64 sequence: every bit pattern, reproducibly.
    fn xorshift(state: &mut u64) -> u64 {
        *state ^= *state << 13;
        *state ^= *state >> 7;
        *state ^= *state << 17;
        *state
    }

    /// The shortcut either gives exactly serde's values, or hands the line on.
    fn check(text: &str, taken: bool) {
        let fast = parse_line(text.as_bytes());
        assert_eq!(fast.is_some(), taken, "{text}");
        if let Some(fast) = fast {
            let slow = general(text).expect("serde reads what the shortcut reads");
            assert_eq!(format!("{fast:?}"), format!("{slow:?}"), "{text}");
        }
    }

    #[test]
    fn the_writers_shapes_are_taken_with_serdes_values() {
        for line in [
            r#"{"topic":"imu1","recv_ns":1734000000000000000,"t_ns":1733999999990000000,"seq":17,"payload":{"acc":[0.012,-0.5,9.80665],"gyr":[-0.0,1e-7,-2.5E+3],"mag":[20.5,-3,-40.25]}}"#,
            r#"{"topic":"imu2","recv_ns":-5,"t_ns":0,"payload":{"acc":[1.0,2.0,3.0],"gyr":[4.0,5.0,6.0]}}"#,
            r#"{"topic":"imu2/fusion","recv_ns":11,"t_ns":9,"payload":{"heading":359.9375,"lin_acc":[0.0,0.01,0.0],"gravity":[0.0,0.0,9.8]}}"#,
            r#"{"topic":"imu1/fusion","recv_ns":11,"t_ns":9,"payload":{"gravity":[0.0,0.0,9.8],"heading":0.1,"lin_acc":[0.0,0.01,0.0]}}"#,
            r#"{"topic":"slam","recv_ns":12,"t_ns":8,"seq":0,"payload":{"heading":3.1,"x":1.2345,"y":-0.5}}"#,
            r#"{"topic":"slider","recv_ns":13,"t_ns":1,"payload":{"index":3,"offset_cm":2.6}}"#,
            // Digits beyond what a double holds, and values at its edges: rounded as serde does.
            r#"{"topic":"slam","recv_ns":1,"t_ns":1,"payload":{"heading":0.30000000000000004441,"x":2.2250738585072011e-308,"y":1.7976931348623157e308}}"#,
            r#"{"topic":"slam","recv_ns":1,"t_ns":1,"payload":{"heading":123456789012345678901234567890,"x":4.9e-324,"y":1e-400}}"#,
        ] {
            check(line, true);
        }
    }

    /// The fast path and its fallback give the bits of Rust's correctly rounded parser for
    /// every decimal, with the edges of the fast path's conditions among them.
    #[test]
    fn numbers_are_rounded_as_rusts_parser_rounds_them() {
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let mut next = |bound: u64| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state % bound
        };
        let mut numbers: Vec<String> = [
            "0",
            "-0",
            "-0.0",
            "0.1",
            "0.30000000000000004",
            "9007199254740992",
            "9007199254740993",
            "-9007199254740993.5",
            "0.0000000000000000000001",
            "1.0000000000000000000001",
            "123456789.0123456789",
            "1e22",
            "1.5e-7",
            "2.5E+3",
            "17976931348623157e292",
            "4.9e-324",
        ]
        .map(String::from)
        .to_vec();
        for _ in 0..20_000 {
            let integer_digits = 1 + next(18) as usize;
            let fraction_digits = next(26) as usize;
            let mut text = String::new();
            if next(2) == 0 {
                text.push('-');
            }
            text.push(char::from(b'1' + next(9) as u8));
            for _ in 1..integer_digits {
                text.push(char::from(b'0' + next(10) as u8));
            }
            if fraction_digits > 0 {
                text.push('.');
                for _ in 0..fraction_digits {
                    text.push(char::from(b'0' + next(10) as u8));
                }
            }
            numbers.push(text);
        }
        for number in numbers {
            let exact: f64 = number.parse().unwrap();
            // Alone, where the text ends with the number, and as in a line, where it goes on.
            for text in [number.clone(), format!("{number},\"y\":0.25}}}}")] {
                let mut cursor = Cursor {
                    text: text.as_bytes(),
                    at: 0,
                };
                let fast = cursor.float().expect("a JSON number");
                assert_eq!(fast.to_bits(), exact.to_bits(), "{text}");
                assert_eq!(cursor.at, number.len(), "{text}");
            }
        }
    }

    /// What JSON's grammar refuses is refused whether or not the line goes on after it.
    #[test]
    fn malformed_numbers_are_refused_alone_and_within_a_line() {
        for number in [
            "01", "-01.5", "00", "1.", "-", ".5", "1e", "1e+", "-.5", "1.e5", "+1",
        ] {
            for text in [number.to_owned(), format!("{number},\"y\":0.25}}}}")] {
                let mut cursor = Cursor {
                    text: text.as_bytes(),
                    at: 0,
                };
                assert_eq!(cursor.float(), None, "{text}");
            }
        }
    }

    #[test]
    fn every_line_the_writer_serialises_is_taken() {
        let messages = [
            Message::Imu {
                acc: [0.1, -9.81, 1e-9],
                gyr: [0.0, -0.0, 123.456],
                mag: Some([20.5, -3.0, 1e21]),
            },
            Message::Imu {
                acc: [1.0, 2.0, 3.0],
                gyr: [4.0, 5.0, 6.0],
                mag: None,
            },
            Message::Fusion {
                heading: 359.9375,
                lin_acc: [0.0, 0.01, 0.0],
                gravity: [0.0, 0.0, 9.8],
            },
            Message::Slam {
                x: 1.2345,
                y: -0.5,
                heading: 3.1,
            },
            Message::Slider {
                index: 3,
                offset_cm: 2.6,
            },
        ];
        let topics = [
            Topic::Imu2,
            Topic::Imu1,
            Topic::Fusion1,
            Topic::Slam,
            Topic::Slider,
        ];
        for (topic, message) in topics.into_iter().zip(&messages) {
            for seq in [None, Some(u64::MAX)] {
                let envelope = Envelope {
                    topic,
                    recv_ns: i64::MIN,
                    t_ns: i64::MAX,
                    seq,
                    payload: message.to_payload(),
                };
                check(&serde_json::to_string(&envelope).unwrap(), true);
            }
        }
    }

    #[test]
    fn anything_else_is_handed_to_serde() {
        for line in [
            // Whitespace, another key order, unknown or repeated keys, null.
            r#"{"topic": "imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}}"#,
            r#"{"recv_ns":1,"topic":"imu1","t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0],"foo":1}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[0,0,0],"acc":[0,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"seq":null,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0],"mag":null}}"#,
            // Numbers outside JSON's grammar or out of range.
            r#"{"topic":"imu1","recv_ns":01,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":-0,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1.0,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":9223372036854775808,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[.5,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[5.,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[+5,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[1e,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[NaN,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[inf,0,0],"gyr":[0,0,0]}}"#,
            r#"{"topic":"slam","recv_ns":5,"t_ns":5,"payload":{"x":1e999,"y":0.0,"heading":0.0}}"#,
            r#"{"topic":"slider","recv_ns":1,"t_ns":1,"payload":{"index":4294967296,"offset_cm":1}}"#,
            r#"{"topic":"slider","recv_ns":1,"t_ns":1,"payload":{"index":-1,"offset_cm":1}}"#,
            // Fields that do not fit the topic, a wrong topic, trailing bytes, a cut line.
            r#"{"topic":"imu1","recv_ns":4,"t_ns":4,"payload":{"acc":[0,0,0]}}"#,
            r#"{"topic":"slam","recv_ns":4,"t_ns":4,"payload":{"acc":[0,0,0],"x":0,"y":0,"heading":0}}"#,
            r#"{"topic":"imu9","recv_ns":3,"t_ns":3,"payload":{}}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}}x"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0]}"#,
            r#"{"topic":"imu1","recv_ns":1,"t_ns":1,"payload":{"acc":[0,0,0],"gyr":[0,0,0,0]}}"#,
        ] {
            check(line, false);
        }
    }

    #[test]
    fn eight_digits_at_a_time_read_as_one_at_a_time() {
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        for _ in 0..10_000 {
            let text = format!("{:08}", xorshift(&mut state) % 100_000_000);
            let word = u64::from_le_bytes(text.as_bytes().try_into().unwrap());
            assert!(are_eight_digits(word), "{text}");
            assert_eq!(eight_digits(word), text.parse::<u64>().unwrap(), "{text}");
            // Any one byte that is not a digit, the neighbours of the digits' range among them.
            for (at, byte) in [
                (0, b'/'),
                (3, b':'),
                (7, 0x80),
                (5, 0xB9),
                (2, b'.'),
                (6, 0),
            ] {
                let mut bytes = text.clone().into_bytes();
                bytes[at] = byte;
                assert!(!are_eight_digits(u64::from_le_bytes(
                    bytes.try_into().unwrap()
                )));
            }
        }
    }

    #[test]
    fn integers_of_every_length_read_as_serde_reads_them() {
        let line = |recv: &str, seq: &str| {
            format!(
                r#"{{"topic":"slam","recv_ns":{recv},"t_ns":7,"seq":{seq},"payload":{{"heading":0.0,"x":0.5,"y":-0.25}}}}"#
            )
        };
        let mut digits = String::new();
        for d in (1..=9).cycle().take(19) {
            digits.push(char::from(b'0' + d));
            check(&line(&digits, &digits), true);
            check(&line(&format!("-{digits}"), "0"), true);
        }
        for (recv, seq, taken) in [
            ("9223372036854775807", "18446744073709551615", true),
            ("-9223372036854775808", "1", true),
            ("9223372036854775808", "1", false),
            ("1", "18446744073709551616", false),
            ("1", "99999999999999999999", false),
            ("12345678.0", "1", false),
            ("1234567812345678e0", "1", false),
            ("0123456789", "1", false),
        ] {
            check(&line(recv, seq), taken);
        }
    }

    #[test]
    fn random_numbers_read_as_serde_reads_them() {
        // Bit patterns of every magnitude, printed as the writer prints them and in longer and
        // exponent forms, must come back with serde's exact bits.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..20_000 {
            let value = f64::from_bits(xorshift(&mut state));
            if !value.is_finite() {
                continue;
            }
            for printed in [
                serde_json::to_string(&value).unwrap(),
                format!("{value:.20e}"),
                format!("{:.3}", value / 1e300),
            ] {
                let line = format!(
                    r#"{{"topic":"slam","recv_ns":1,"t_ns":1,"payload":{{"heading":{printed},"x":0.5,"y":-0.25}}}}"#
                );
                check(&line, true);
            }
        }
    }
}
