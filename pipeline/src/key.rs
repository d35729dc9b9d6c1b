//! Cache keys and why a node must run.
//!
//! | in the key                                   | deliberately not in the key              |
//! |----------------------------------------------|------------------------------------------|
//! | stage kind and its implementation `version`  | stage and node names (renaming is free)  |
//! | canonical resolved parameters (sorted, ints  | paths of inputs and of the store         |
//! |   and floats normalised, defaults filled in) | mtimes, hosts, wall-clock time           |
//! | the seed                                     | the experiment's name                    |
//! | per input slot, the content hashes of every  | upstream parameters (their effect is in  |
//! |   upstream artifact, in binding order        |   the content of what they wrote)        |
//! | the bound inputs' coordinates along the axes | data sources' paths (an instance is its  |
//! |   the stage reads (`Stage::reads_axes`)      |   content, and where read its values)    |
//!
//! Keying on content gives early cutoff: an upstream node that re-runs and writes the same
//! bytes leaves everything downstream cached. The pre-image is stored beside each key so that
//! any two keys can be compared ([`diff_preimages`]).

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};
use xslider_store::{hash_bytes, ContentHash};

use crate::params::ParamValue;

/// Bumped only if the pre-image's own layout changes; every key changes with it.
const KEY_FORMAT: &str = "xslider-key-1";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyPreimage {
    pub kind: String,
    pub version: u32,
    pub params: BTreeMap<String, ParamValue>,
    pub seed: u64,
    /// Slot -> one artifact map (name -> content hash) per bound upstream node or data source.
    pub inputs: BTreeMap<String, Vec<BTreeMap<String, ContentHash>>>,
    /// Slot -> the coordinates of each bound input along the axes the stage reads (a domain
    /// index, the labelled domains), for the slots whose inputs have any: the same bytes can sit
    /// at other coordinates (a folder renamed from `imu3` to `imu4`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub coordinates: BTreeMap<String, Vec<BTreeMap<String, ParamValue>>>,
}

impl KeyPreimage {
    pub fn canonical_json(&self) -> String {
        serde_json::to_string(self).expect("pre-images serialise")
    }
    pub fn key(&self) -> ContentHash {
        hash_bytes(format!("{KEY_FORMAT}\n{}", self.canonical_json()).as_bytes())
    }
}

/// Why a node must run (or is waiting); the plan shows these and tests assert them.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum DirtyReason {
    /// No execution of this node, or of this key, was ever recorded.
    New,
    KindChanged {
        old: String,
        new: String,
    },
    VersionChanged {
        kind: String,
        old: u32,
        new: u32,
    },
    ParamChanged {
        name: String,
        old: Option<ParamValue>,
        new: Option<ParamValue>,
    },
    SeedChanged {
        old: u64,
        new: u64,
    },
    InputChanged {
        slot: String,
    },
    /// The same artifacts bound at other coordinates (a data folder's value changed).
    InputCoordinatesChanged {
        slot: String,
    },
    ArtifactMissing {
        name: String,
        hash: ContentHash,
    },
    ArtifactCorrupt {
        name: String,
        hash: ContentHash,
        actual: ContentHash,
    },
    /// The last attempt did not succeed.
    PreviousAttempt {
        state: String,
        error: Option<String>,
    },
    /// An input will be (re)computed first; this node may still hit the cache afterwards.
    UpstreamPending {
        upstream: Vec<String>,
    },
}

impl fmt::Display for DirtyReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let show = |v: &Option<ParamValue>| {
            v.as_ref()
                .map(|v| v.to_string())
                .unwrap_or_else(|| "(unset)".into())
        };
        match self {
            DirtyReason::New => f.write_str("new"),
            DirtyReason::KindChanged { old, new } => {
                write!(f, "stage kind changed: {old} -> {new}")
            }
            DirtyReason::VersionChanged { kind, old, new } => {
                write!(f, "code version of `{kind}` bumped: {old} -> {new}")
            }
            DirtyReason::ParamChanged { name, old, new } => write!(
                f,
                "parameter `{name}` changed: {} -> {}",
                show(old),
                show(new)
            ),
            DirtyReason::SeedChanged { old, new } => write!(f, "seed changed: {old} -> {new}"),
            DirtyReason::InputChanged { slot } => write!(f, "input `{slot}` changed"),
            DirtyReason::InputCoordinatesChanged { slot } => {
                write!(f, "input `{slot}` is bound at other coordinates")
            }
            DirtyReason::ArtifactMissing { name, hash } => {
                write!(f, "artifact `{name}` ({}) missing", hash.short())
            }
            DirtyReason::ArtifactCorrupt { name, hash, actual } => {
                write!(
                    f,
                    "artifact `{name}` corrupt: named {} but hashes to {}",
                    hash.short(),
                    actual.short()
                )
            }
            DirtyReason::PreviousAttempt { state, error } => match error {
                Some(e) => write!(f, "previous attempt {state}: {e}"),
                None => write!(f, "previous attempt {state}"),
            },
            DirtyReason::UpstreamPending { upstream } => {
                let shown: Vec<&str> = upstream.iter().take(3).map(String::as_str).collect();
                let more = upstream.len().saturating_sub(3);
                write!(
                    f,
                    "waits on {}{}",
                    shown.join(", "),
                    if more > 0 {
                        format!(" and {more} more")
                    } else {
                        String::new()
                    }
                )
            }
        }
    }
}

/// Whether a new pre-image's input hashes are known yet, or placeholders for upstream work.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputHashes {
    Known,
    Pending,
}

/// What differs between two pre-images, input by input and parameter by parameter. With the
/// inputs pending, the new pre-image's inputs are placeholders and are not compared.
pub fn diff_preimages(
    old: &KeyPreimage,
    new: &KeyPreimage,
    inputs: InputHashes,
) -> Vec<DirtyReason> {
    let mut reasons = Vec::new();
    if old.kind != new.kind {
        reasons.push(DirtyReason::KindChanged {
            old: old.kind.clone(),
            new: new.kind.clone(),
        });
    } else if old.version != new.version {
        reasons.push(DirtyReason::VersionChanged {
            kind: new.kind.clone(),
            old: old.version,
            new: new.version,
        });
    }
    let names: std::collections::BTreeSet<&String> =
        old.params.keys().chain(new.params.keys()).collect();
    for name in names {
        let (o, n) = (old.params.get(name), new.params.get(name));
        if o != n {
            reasons.push(DirtyReason::ParamChanged {
                name: name.clone(),
                old: o.cloned(),
                new: n.cloned(),
            });
        }
    }
    if old.seed != new.seed {
        reasons.push(DirtyReason::SeedChanged {
            old: old.seed,
            new: new.seed,
        });
    }
    if inputs == InputHashes::Known {
        let slots: std::collections::BTreeSet<&String> =
            old.inputs.keys().chain(new.inputs.keys()).collect();
        for slot in slots {
            if old.inputs.get(slot) != new.inputs.get(slot) {
                reasons.push(DirtyReason::InputChanged { slot: slot.clone() });
            } else if old.coordinates.get(slot) != new.coordinates.get(slot) {
                reasons.push(DirtyReason::InputCoordinatesChanged { slot: slot.clone() });
            }
        }
    }
    reasons
}
