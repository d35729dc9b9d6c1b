//! The engine: an artifact store, a registry and the stage kinds, and the plan that says, for
//! every node, whether it is cached or must run and why.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use serde::Serialize;
use xslider_store::registry::{Lease, OutputRecord, RegistryLocation};
use xslider_store::{
    hash_bytes, ArtifactCheck, ArtifactStore, ContentHash, FileHashMemo, Registry,
};

use crate::config::{load_experiment_with, Experiment, Override};
use crate::dag::{Dag, InputRef, NodeSpec};
use crate::key::{diff_preimages, DirtyReason, InputHashes, KeyPreimage};
use crate::lease::new_lease;
use crate::stage::{InputArtifacts, StageRegistry};
use crate::PipelineError;

/// The artifact name under which a data source's path is bound.
pub const DATA_ARTIFACT: &str = "path";

pub struct Engine {
    pub store: ArtifactStore,
    pub registry: Registry,
    pub kinds: StageRegistry,
    pub(crate) memo: Arc<Mutex<FileHashMemo>>,
    pub(crate) lease: Lease,
}

/// What the registry knew when a plan or run started.
pub(crate) struct Snapshot {
    pub done: HashMap<String, Vec<OutputRecord>>,
    pub last_done: HashMap<String, (String, String)>,
    pub last_attempt: HashMap<String, (String, Option<String>)>,
    /// By data source and instance.
    pub data_hashes: BTreeMap<(String, usize), ContentHash>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NodeState {
    Cached,
    /// Must run; its key is known.
    Run,
    /// Must wait for an input to be computed before its key is known.
    Pending,
}

#[derive(Clone, Debug, Serialize)]
pub struct PlannedNode {
    pub node_id: String,
    pub stage: String,
    pub kind: String,
    pub seed: u64,
    pub state: NodeState,
    pub key: Option<String>,
    pub reasons: Vec<DirtyReason>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Plan {
    pub experiment: String,
    pub nodes: Vec<PlannedNode>,
}

impl Plan {
    pub fn count(&self, state: NodeState) -> usize {
        self.nodes.iter().filter(|n| n.state == state).count()
    }
}

/// The verdict on one node whose inputs are all known.
pub(crate) enum Assessment {
    Cached {
        key: ContentHash,
        outputs: BTreeMap<String, ContentHash>,
    },
    Run {
        key: ContentHash,
        preimage: KeyPreimage,
        reasons: Vec<DirtyReason>,
        corrupt: Vec<ContentHash>,
    },
}

impl Engine {
    /// Opens the store at `root` (created if missing) and its registry.
    pub async fn open(root: &Path, kinds: StageRegistry) -> Result<Engine, PipelineError> {
        Self::open_with_registry(root, kinds, None).await
    }

    /// [`Engine::open`] with the registry elsewhere than the SQLite file beside the store: a
    /// PostgreSQL database that runners on many machines share.
    pub async fn open_with_registry(
        root: &Path,
        kinds: StageRegistry,
        registry: Option<&RegistryLocation>,
    ) -> Result<Engine, PipelineError> {
        let store = ArtifactStore::open(root)?;
        let registry = match registry {
            Some(location) => Registry::open_at(location).await?,
            None => Registry::open(&store.registry_path()).await?,
        };
        let memo = FileHashMemo::from_entries(registry.load_file_hashes().await?);
        Ok(Engine {
            store,
            registry,
            kinds,
            memo: Arc::new(Mutex::new(memo)),
            lease: new_lease(),
        })
    }

    pub fn load(&self, file: &Path) -> Result<Experiment, PipelineError> {
        self.load_with(file, &[])
    }

    /// [`Engine::load`] with command-line overrides applied before validation.
    pub fn load_with(
        &self,
        file: &Path,
        overrides: &[Override],
    ) -> Result<Experiment, PipelineError> {
        Ok(load_experiment_with(file, &self.kinds, overrides)?)
    }

    /// Writes memoised file hashes back so the next run only `stat`s unchanged files.
    pub async fn save_memo(&self) -> Result<(), PipelineError> {
        let changed = self.memo.lock().expect("memo lock").take_changed();
        self.registry.save_file_hashes(&changed).await?;
        Ok(())
    }

    pub(crate) async fn snapshot(
        &self,
        experiment: &Experiment,
    ) -> Result<Snapshot, PipelineError> {
        let experiment_id = self.registry.experiment_id(&experiment.name).await?;
        let (last_done, last_attempt) = match experiment_id {
            Some(id) => (
                self.registry.last_done_preimages(id).await?,
                self.registry.last_attempts(id).await?,
            ),
            None => Default::default(),
        };
        let mut data_hashes = BTreeMap::new();
        for (name, source) in &experiment.data {
            for (i, instance) in source.instances.iter().enumerate() {
                data_hashes.insert((name.clone(), i), self.hash_data_source(&instance.path)?);
            }
        }
        Ok(Snapshot {
            done: self.registry.done_outputs().await?,
            last_done,
            last_attempt,
            data_hashes,
        })
    }

    /// A file's content hash, or for a directory the hash of its sorted (relative path, content
    /// hash) list, so that a renamed or edited file anywhere in it changes the key.
    fn hash_data_source(&self, path: &Path) -> Result<ContentHash, PipelineError> {
        let mut memo = self.memo.lock().expect("memo lock");
        if path.is_file() {
            return Ok(memo.hash(path)?);
        }
        let mut files = Vec::new();
        collect_files(path, &mut files).map_err(|e| {
            PipelineError::Usage(format!(
                "cannot list data directory {}: {e}",
                path.display()
            ))
        })?;
        files.sort();
        let mut listing = String::new();
        for file in files {
            let hash = memo.hash(&file)?;
            let relative = file.strip_prefix(path).unwrap_or(&file);
            listing.push_str(&format!("{}\0{hash}\n", relative.display()));
        }
        Ok(hash_bytes(listing.as_bytes()))
    }

    /// The pre-image of a node given what is known of its inputs, with the upstream nodes whose
    /// outputs are still unknown.
    pub(crate) fn preimage(
        &self,
        node: &NodeSpec,
        known: &HashMap<usize, BTreeMap<String, ContentHash>>,
        snapshot: &Snapshot,
    ) -> (KeyPreimage, Vec<usize>) {
        let stage = self.kinds.get(&node.kind).expect("validated kinds exist");
        let mut pending = Vec::new();
        let mut inputs = BTreeMap::new();
        for (slot, refs) in &node.inputs {
            let mut bound = Vec::with_capacity(refs.len());
            for r in refs {
                match r {
                    InputRef::Node(i) => match known.get(i) {
                        Some(outputs) => bound.push(outputs.clone()),
                        None => pending.push(*i),
                    },
                    InputRef::Data { source, instance } => {
                        bound.push(BTreeMap::from([(
                            DATA_ARTIFACT.to_owned(),
                            snapshot.data_hashes[&(source.clone(), *instance)].clone(),
                        )]));
                    }
                }
            }
            inputs.insert(slot.clone(), bound);
        }
        let preimage = KeyPreimage {
            kind: node.kind.clone(),
            version: stage.version(),
            params: node.params.0.clone(),
            seed: node.seed,
            inputs,
            coordinates: node.coordinates.clone(),
        };
        (preimage, pending)
    }

    /// Cached or must run, for a node whose inputs are all known.
    pub(crate) fn assess(
        &self,
        node: &NodeSpec,
        preimage: KeyPreimage,
        snapshot: &Snapshot,
    ) -> Result<Assessment, PipelineError> {
        let key = preimage.key();
        let mut reasons = Vec::new();
        let mut corrupt = Vec::new();
        if let Some(outputs) = snapshot.done.get(key.as_str()) {
            let mut memo = self.memo.lock().expect("memo lock");
            for output in outputs {
                match self.store.check(&output.hash, &mut memo)? {
                    ArtifactCheck::Intact => {}
                    ArtifactCheck::Missing => reasons.push(DirtyReason::ArtifactMissing {
                        name: output.name.clone(),
                        hash: output.hash.clone(),
                    }),
                    ArtifactCheck::Corrupt { actual } => {
                        corrupt.push(output.hash.clone());
                        reasons.push(DirtyReason::ArtifactCorrupt {
                            name: output.name.clone(),
                            hash: output.hash.clone(),
                            actual,
                        });
                    }
                }
            }
            if reasons.is_empty() {
                let outputs = outputs
                    .iter()
                    .map(|o| (o.name.clone(), o.hash.clone()))
                    .collect();
                return Ok(Assessment::Cached { key, outputs });
            }
            return Ok(Assessment::Run {
                key,
                preimage,
                reasons,
                corrupt,
            });
        }
        if let Some((_, old_json)) = snapshot.last_done.get(&node.id) {
            if let Ok(old) = serde_json::from_str::<KeyPreimage>(old_json) {
                reasons = diff_preimages(&old, &preimage, InputHashes::Known);
            }
        }
        if reasons.is_empty() {
            reasons.push(match snapshot.last_attempt.get(&node.id) {
                Some((state, error)) if state != "done" && state != "cached" => {
                    DirtyReason::PreviousAttempt {
                        state: state.clone(),
                        error: error.clone(),
                    }
                }
                _ => DirtyReason::New,
            });
        }
        Ok(Assessment::Run {
            key,
            preimage,
            reasons,
            corrupt,
        })
    }

    /// Reasons for a node that waits on upstream work: what is already known to differ, and
    /// what it waits on.
    pub(crate) fn pending_reasons(
        &self,
        dag: &Dag,
        node: &NodeSpec,
        preimage: &KeyPreimage,
        pending: &[usize],
        snapshot: &Snapshot,
    ) -> Vec<DirtyReason> {
        let mut reasons = Vec::new();
        match snapshot
            .last_done
            .get(&node.id)
            .and_then(|(_, json)| serde_json::from_str::<KeyPreimage>(json).ok())
        {
            Some(old) => reasons.extend(diff_preimages(&old, preimage, InputHashes::Pending)),
            None => reasons.push(DirtyReason::New),
        }
        let mut upstream: Vec<String> = pending.iter().map(|&i| dag.nodes[i].id.clone()).collect();
        upstream.sort();
        upstream.dedup();
        reasons.push(DirtyReason::UpstreamPending { upstream });
        reasons
    }

    /// Which nodes are cached and which must run, and why; reads the registry, writes nothing.
    pub async fn plan(
        &self,
        experiment: &Experiment,
        dag: &Dag,
        targets: &[String],
    ) -> Result<Plan, PipelineError> {
        let selected = dag.select(targets).map_err(PipelineError::Usage)?;
        let snapshot = self.snapshot(experiment).await?;
        let nodes = self.plan_with(dag, &selected, &snapshot)?;
        Ok(Plan {
            experiment: experiment.name.clone(),
            nodes,
        })
    }

    pub(crate) fn plan_with(
        &self,
        dag: &Dag,
        selected: &BTreeSet<usize>,
        snapshot: &Snapshot,
    ) -> Result<Vec<PlannedNode>, PipelineError> {
        let mut known: HashMap<usize, BTreeMap<String, ContentHash>> = HashMap::new();
        let mut planned = Vec::with_capacity(selected.len());
        for &i in &dag.order {
            if !selected.contains(&i) {
                continue;
            }
            let node = &dag.nodes[i];
            let (preimage, pending) = self.preimage(node, &known, snapshot);
            let (state, key, reasons) = if pending.is_empty() {
                match self.assess(node, preimage, snapshot)? {
                    Assessment::Cached { key, outputs } => {
                        known.insert(i, outputs);
                        (NodeState::Cached, Some(key), Vec::new())
                    }
                    Assessment::Run { key, reasons, .. } => (NodeState::Run, Some(key), reasons),
                }
            } else {
                let reasons = self.pending_reasons(dag, node, &preimage, &pending, snapshot);
                (NodeState::Pending, None, reasons)
            };
            planned.push(PlannedNode {
                node_id: node.id.clone(),
                stage: node.stage.clone(),
                kind: node.kind.clone(),
                seed: node.seed,
                state,
                key: key.map(|k| k.to_string()),
                reasons,
            });
        }
        Ok(planned)
    }

    /// The artifacts bound to each input slot of a node whose inputs are all known.
    pub(crate) fn bind_inputs(
        &self,
        experiment: &Experiment,
        dag: &Dag,
        node: &NodeSpec,
        known: &HashMap<usize, BTreeMap<String, ContentHash>>,
    ) -> BTreeMap<String, Vec<InputArtifacts>> {
        let mut bound = BTreeMap::new();
        for (slot, refs) in &node.inputs {
            // The coordinates the stage reads, as its key holds them.
            let axes_of = |k: usize| {
                node.coordinates
                    .get(slot)
                    .map(|c| c[k].clone())
                    .unwrap_or_default()
            };
            let artifacts = refs
                .iter()
                .enumerate()
                .map(|(k, r)| match r {
                    InputRef::Node(i) => InputArtifacts {
                        source: dag.nodes[*i].id.clone(),
                        axes: axes_of(k),
                        artifacts: known[i]
                            .iter()
                            .map(|(name, hash)| (name.clone(), self.store.object_path(hash)))
                            .collect(),
                    },
                    InputRef::Data { source, instance } => {
                        let data = experiment.data[source].instance(*instance);
                        InputArtifacts {
                            source: crate::dag::data_id(experiment, source, *instance),
                            axes: axes_of(k),
                            artifacts: BTreeMap::from([(
                                DATA_ARTIFACT.to_owned(),
                                data.path.clone(),
                            )]),
                        }
                    }
                })
                .collect();
            bound.insert(slot.clone(), artifacts);
        }
        bound
    }

    /// Removes every object no done execution references, leftovers of interrupted writes, and
    /// work directories of keys that are done.
    pub async fn gc(&self, mode: GcMode) -> Result<GcReport, PipelineError> {
        let referenced = self.registry.referenced_artifacts().await?;
        let mut report = GcReport::default();
        let mut removed = Vec::new();
        let mut memo = FileHashMemo::default();
        for (hash, size) in self.store.list_objects()? {
            if referenced.contains(hash.as_str()) {
                report.kept += 1;
                continue;
            }
            report.removed += 1;
            report.removed_bytes += size;
            if mode == GcMode::Delete {
                self.store.remove(&hash, &mut memo)?;
                removed.push(hash.to_string());
            }
        }
        if mode == GcMode::Delete {
            self.registry.forget_artifacts(&removed).await?;
            report.temporaries_removed = self.store.sweep_temp(crate::lease::pid_alive)?;
            let done = self.registry.done_outputs().await?;
            let work = self.store.root().join("work");
            if let Ok(entries) = std::fs::read_dir(&work) {
                for entry in entries.flatten() {
                    let name = entry.file_name().to_string_lossy().into_owned();
                    if let Some(key) =
                        ContentHash::from_hex(&name).filter(|k| done.contains_key(k.as_str()))
                    {
                        self.store.remove_work_dir(&key)?;
                        report.work_dirs_removed += 1;
                    }
                }
            }
        }
        Ok(report)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GcMode {
    DryRun,
    Delete,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct GcReport {
    pub kept: usize,
    pub removed: usize,
    pub removed_bytes: u64,
    pub temporaries_removed: usize,
    pub work_dirs_removed: usize,
}

fn collect_files(dir: &Path, files: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            collect_files(&path, files)?;
        } else {
            files.push(path);
        }
    }
    Ok(())
}
