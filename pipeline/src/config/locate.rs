//! Where each key and value of a YAML document sits, so that errors found after parsing (a
//! missing reference, a cycle, a parameter of the wrong type) still name the line and column.
//! serde_yaml keeps no spans, so the document is scanned a second time with yaml-rust2's
//! event parser.

use std::collections::HashMap;

use yaml_rust2::parser::{Event, MarkedEventReceiver, Parser};
use yaml_rust2::scanner::Marker;

/// A 1-based line and column.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Location {
    pub line: usize,
    pub column: usize,
}

#[derive(Default, Debug)]
pub struct LocationIndex {
    keys: HashMap<Vec<String>, Location>,
    values: HashMap<Vec<String>, Location>,
    /// Keys that appear twice in one mapping, at their second occurrence. serde would silently
    /// keep the last one.
    pub duplicates: Vec<(Vec<String>, Location)>,
}

impl LocationIndex {
    /// Indexes a document; a document that does not even scan yields an empty index (serde_yaml
    /// reports that error itself, with its location).
    pub fn build(text: &str) -> LocationIndex {
        let mut builder = Builder::default();
        let mut parser = Parser::new_from_str(text);
        let _ = parser.load(&mut builder, false);
        builder.index
    }

    /// The location of the key at `path`, or of its nearest indexed ancestor.
    pub fn key(&self, path: &[&str]) -> Location {
        self.nearest(path, &self.keys)
    }

    /// The location of the value at `path` (a list item for a numeric segment), falling back to
    /// its key and then to ancestors.
    pub fn value(&self, path: &[&str]) -> Location {
        let owned: Vec<String> = path.iter().map(|s| s.to_string()).collect();
        self.values
            .get(&owned)
            .copied()
            .unwrap_or_else(|| self.key(path))
    }

    fn nearest(&self, path: &[&str], map: &HashMap<Vec<String>, Location>) -> Location {
        let mut owned: Vec<String> = path.iter().map(|s| s.to_string()).collect();
        loop {
            if let Some(location) = map.get(&owned).or_else(|| self.values.get(&owned)) {
                return *location;
            }
            if owned.pop().is_none() {
                return Location { line: 1, column: 1 };
            }
        }
    }
}

enum Frame {
    Map {
        path: Vec<String>,
        key: Option<String>,
        seen: std::collections::HashSet<String>,
    },
    Seq {
        path: Vec<String>,
        next_index: usize,
    },
}

#[derive(Default)]
struct Builder {
    index: LocationIndex,
    stack: Vec<Frame>,
}

fn location(mark: Marker) -> Location {
    // yaml-rust2 counts lines from 1 and columns from 0.
    Location {
        line: mark.line(),
        column: mark.col() + 1,
    }
}

impl Builder {
    /// The path of the node that starts now, or None when it is a mapping key.
    fn place(&mut self, ev: &Event, mark: Marker) -> Option<Vec<String>> {
        match self.stack.last_mut() {
            None => Some(Vec::new()),
            Some(Frame::Map { path, key, seen }) => match key.take() {
                None => {
                    let name = match ev {
                        Event::Scalar(s, ..) => s.clone(),
                        _ => "<complex key>".to_owned(),
                    };
                    let mut key_path = path.clone();
                    key_path.push(name.clone());
                    if !seen.insert(name.clone()) {
                        self.index
                            .duplicates
                            .push((key_path.clone(), location(mark)));
                    }
                    self.index.keys.insert(key_path, location(mark));
                    *key = Some(name);
                    None
                }
                Some(name) => {
                    let mut value_path = path.clone();
                    value_path.push(name);
                    Some(value_path)
                }
            },
            Some(Frame::Seq { path, next_index }) => {
                let mut item_path = path.clone();
                item_path.push(next_index.to_string());
                *next_index += 1;
                Some(item_path)
            }
        }
    }
}

impl MarkedEventReceiver for Builder {
    fn on_event(&mut self, ev: Event, mark: Marker) {
        match &ev {
            Event::Scalar(..) | Event::Alias(_) => {
                if let Some(path) = self.place(&ev, mark) {
                    self.index.values.insert(path, location(mark));
                }
            }
            Event::MappingStart(..) | Event::SequenceStart(..) => {
                let path = self.place(&ev, mark);
                // A container used as a mapping key is skipped over as a whole.
                let path = path.unwrap_or_else(|| vec!["<complex key>".to_owned()]);
                self.index.values.insert(path.clone(), location(mark));
                self.stack.push(match ev {
                    Event::MappingStart(..) => Frame::Map {
                        path,
                        key: None,
                        seen: Default::default(),
                    },
                    _ => Frame::Seq {
                        path,
                        next_index: 0,
                    },
                });
            }
            Event::MappingEnd | Event::SequenceEnd => {
                self.stack.pop();
            }
            _ => {}
        }
    }
}
